// The dataset part of the data-collections page: the last build's state, the Build
// button, the files with their sizes and checksums, the download, and the card
// (stats.json in tables, its PNG figures). The files need the token: the card and the
// figures are fetched with it (the figures shown through blob URLs), the archive saved
// the same way. The card loads once per build, not on every refresh.

import { api, badge, explain, fill, h, localTime } from "./common.js";
import { bytes, collectionPath, count, fact, filePath, number, numberFact, valueAttr } from "./collections_format.js";

const $ = (id) => document.getElementById(id);

// the card's statistics row (datasets/card.py stats()), in the paper's order
const CARD_ROW = [
  { key: "duration_h", label: "Duration (h)", decimals: 3 },
  { key: "n_episodes", label: "Episodes" },
  { key: "n_transitions", label: "Transitions" },
  { key: "success_rate", label: "Success rate", decimals: 3 },
  { key: "mean_return", label: "Mean return", decimals: 1 },
  { key: "transient_success_rate", label: "Transient success rate", decimals: 3 },
  { key: "n_episodes_self_test_failed", label: "Episodes flagged (self-test failed)" },
  { key: "n_images", label: "Camera images" },
];

/**
 * The dataset section's behaviour. failed(error, what) and message(text, kind) report;
 * expired(error) logs out; rebuilt() reloads the page once a build is requested;
 * isCurrent(generation) says whether the page's load that asked is still the newest.
 */
export function datasetPanel({ failed, message, hideMessage, expired, rebuilt, isCurrent }) {
  const state = {
    dataset: null,
    // the build whose card is shown (its files' checksums)
    cardKey: null,
    figureUrls: [],
  };

  function renderDataset(d) {
    state.dataset = d;
    const built = d.state;
    fill($("dataset-state"), badge(built));
    $("dataset-state").dataset.state = built;
    const facts =
      built === "none"
        ? [fact("none", "Built", "never: build it once episodes are recorded")]
        : [
            fact("requested_at", "Requested", localTime(d.requested_at)),
            fact("finished_at", "Finished", localTime(d.finished_at)),
            fact("include_failed_self_test", "Self-test-failed episodes", d.include_failed_self_test ? "included (flagged)" : "dropped"),
          ];
    if (built === "ready") {
      facts.push(
        numberFact("episodes", "Episodes", d.episodes, count(d.episodes)),
        numberFact("transitions", "Transitions", d.transitions, count(d.transitions)),
      );
    }
    // each fact is a [dt, dd] pair
    fill($("dataset-facts"), ...facts);
    $("dataset-error").textContent = built === "failed" ? `The build failed: ${d.error || "no error given"}` : "";
    $("dataset-error").classList.toggle("hidden", built !== "failed");
    $("build").disabled = built === "building";
    $("build").textContent = built === "none" ? "Build the dataset" : "Build again";
    const ready = built === "ready";
    $("dataset-ready").classList.toggle("hidden", !ready);
    if (ready) renderFiles(d);
    $("dataset-section").classList.remove("hidden");
  }

  function renderFiles(d) {
    const total = d.files.reduce((sum, f) => sum + f.size, 0);
    const download = $("download");
    download.href = `${collectionPath(d.collection)}/dataset/archive`;
    download.dataset.bytes = String(total);
    $("download-size").textContent = `${d.files.length} files, ${bytes(total)}`;
    fill(
      document.querySelector("#files tbody"),
      d.files.map((f) =>
        h(
          "tr",
          { dataset: { file: f.name } },
          h("td", { dataset: { column: "name" } }, f.name),
          h("td", { class: "num", title: `${count(f.size)} bytes`, dataset: { column: "size", value: String(f.size) } }, bytes(f.size)),
          h("td", { class: "sha", dataset: { column: "sha256" } }, f.sha256),
        ),
      ),
    );
  }

  function filenameOf(response, fallback) {
    const disposition = response.headers.get("content-disposition") || "";
    const match = disposition.match(/filename="([^"]+)"/);
    return match ? match[1] : fallback;
  }

  /** Save the archive (it needs the token, so no plain link can fetch it). */
  async function saveArchive(event) {
    event.preventDefault();
    const d = state.dataset;
    if (!d || d.state !== "ready") return;
    message(`Preparing ${d.collection}.tar …`, "pending");
    try {
      const response = await api(`${collectionPath(d.collection)}/dataset/archive`, { raw: true });
      const url = URL.createObjectURL(await response.blob());
      const link = h("a", { href: url, download: filenameOf(response, `${d.collection}.tar`), class: "hidden" });
      document.body.append(link);
      link.click();
      link.remove();
      setTimeout(() => URL.revokeObjectURL(url), 60_000);
      hideMessage();
    } catch (error) {
      failed(error, `Downloading the dataset of ${d.collection}`);
    }
  }

  async function buildDataset(event) {
    event.preventDefault();
    const d = state.dataset;
    if (!d) return;
    $("build").disabled = true;
    try {
      await api(`${collectionPath(d.collection)}/dataset`, {
        method: "POST",
        body: { include_failed_self_test: $("include-failed").checked },
      });
    } catch (error) {
      $("build").disabled = false;
      failed(error, `Building the dataset of ${d.collection}`);
      return;
    }
    state.cardKey = null;
    await rebuilt();
  }

  // -- the card -------------------------------------------------------------------------

  function revokeFigures() {
    for (const url of state.figureUrls) URL.revokeObjectURL(url);
    state.figureUrls = [];
  }

  async function loadCard(name, d, generation) {
    if (d.state !== "ready") {
      state.cardKey = null;
      return;
    }
    const key = `${name}:${d.finished_at}:${d.files.map((f) => f.sha256).join(",")}`;
    if (key === state.cardKey) return;
    const figures = d.files.filter((f) => f.name.startsWith("card/") && f.name.endsWith(".png"));
    const hasStats = d.files.some((f) => f.name === "card/stats.json");
    let stats = null;
    let fetched;
    try {
      [stats, fetched] = await Promise.all([
        hasStats ? api(filePath(name, "card/stats.json")) : null,
        Promise.all(
          figures.map(async (f) => {
            try {
              const response = await api(filePath(name, f.name), { raw: true });
              return { file: f, blob: await response.blob() };
            } catch (error) {
              return { file: f, error };
            }
          }),
        ),
      ]);
    } catch (error) {
      if (isCurrent(generation)) failed(error, `Loading the card of ${name}`);
      return;
    }
    if (!isCurrent(generation)) return;
    state.cardKey = key;
    renderStats(typeof stats === "string" ? JSON.parse(stats) : stats);
    revokeFigures();
    fill(
      $("card-figures"),
      fetched.map(({ file, blob, error }) => {
        const base = file.name.slice("card/".length);
        const caption = base.replace(/\.png$/, "").replaceAll("_", " ");
        if (error) {
          if (error.status === 401) expired(error);
          return h("figure", {}, h("p", { class: "error-text" }, explain(error, `Loading ${file.name}`)));
        }
        const url = URL.createObjectURL(blob);
        state.figureUrls.push(url);
        return h(
          "figure",
          { dataset: { file: file.name } },
          h("img", { src: url, alt: caption, class: "plot card-figure", dataset: { file: file.name } }),
          h("figcaption", {}, caption),
        );
      }),
    );
  }

  function renderStats(stats) {
    const body = document.querySelector("#card-stats tbody");
    if (!stats) {
      fill(body, h("tr", {}, h("td", { colspan: 2, class: "empty" }, "no stats.json in this build")));
      fill(document.querySelector("#card-per-robot tbody"));
      $("card-checks").textContent = "";
      return;
    }
    const known = new Set(CARD_ROW.map((r) => r.key));
    // any other top-level number of stats.json, after the paper's row
    const others = Object.keys(stats)
      .filter((key) => !known.has(key) && typeof stats[key] === "number")
      .map((key) => ({ key, label: key.replaceAll("_", " ") }));
    fill(
      body,
      [...CARD_ROW, ...others]
        .filter((row) => row.key in stats)
        .map((row) =>
          h(
            "tr",
            { dataset: { stat: row.key } },
            h("td", {}, row.label),
            h("td", { class: "num", dataset: { value: valueAttr(stats[row.key]) } }, number(stats[row.key], row.decimals)),
          ),
        ),
    );
    const perRobot = stats.success_rate_per_robot || {};
    fill(
      document.querySelector("#card-per-robot tbody"),
      Object.entries(perRobot).map(([robot, v]) =>
        h(
          "tr",
          { dataset: { robot } },
          h("td", {}, robot),
          h("td", { class: "num", dataset: { column: "episodes", value: valueAttr(v.n_episodes) } }, count(v.n_episodes)),
          h("td", { class: "num", dataset: { column: "success", value: valueAttr(v.success_rate) } }, number(v.success_rate, 3)),
        ),
      ),
    );
    const checks = [];
    const length = stats.episode_length;
    if (length) {
      checks.push(
        length.ok
          ? `Episode length: every episode has the task's ${length.expected} steps.`
          : `Episode length NOT ok: expected ${length.expected} steps, found ${length.found.join(", ")}.`,
      );
    }
    const left = Object.entries(stats.left_out || {});
    if (left.length) checks.push(`Left out (did not complete): ${left.map(([end, n]) => `${n} ${end}`).join(", ")}.`);
    $("card-checks").textContent = checks.join(" ");
  }

  function reset() {
    state.cardKey = null;
    revokeFigures();
    fill($("card-figures"));
  }

  $("build-form").addEventListener("submit", buildDataset);
  $("download").addEventListener("click", saveArchive);
  return { render: renderDataset, loadCard, reset };
}
