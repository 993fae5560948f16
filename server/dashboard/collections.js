// The data-collection page: a researcher's collections (an operator's: everybody's, as
// GET {API}/collections decides), one collection's settings, progress and jobs, and its
// dataset: the build, its files, the download and the card (stats.json and figures).
//
// The chosen collection lives in the page's query string (?name=), so it can be linked.
// The dataset's files need the token, so the card and the figures are fetched with it
// and the figures shown through blob URLs; the download is saved the same way. While the
// collection runs or its dataset builds, the page reloads both every REFRESH_MS.
//
// Every number keeps the API's own value in a data-value attribute beside its text.

import { API, api, badge, explain, fill, h, localTime, loginBar } from "./common.js";

const REFRESH_MS = 3000;
const MISSING = "—";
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
const USE_TEXT = {
  counted: "counted",
  pending: "pending",
  host_error: "host error: left out",
  self_test_failed: "self-test failed: flagged",
  empty: "empty",
};

const $ = (id) => document.getElementById(id);

const page = {
  name: new URLSearchParams(location.search).get("name"),
  collection: null,
  dataset: null,
  // a newer load makes an older one's late answers void
  generation: 0,
  timer: null,
  // the build whose card is shown (its files' checksums): the card loads once per build
  cardKey: null,
  figureUrls: [],
};

const login = loginBar($("login"), { onLogin: start, onLogout: clear });

function message(text, kind = "error") {
  const box = $("message");
  box.textContent = text;
  box.className = `action-message ${kind}`;
}

function hideMessage() {
  $("message").className = "action-message hidden";
}

function failed(error, what) {
  if (error.status === 401) login.expired(error);
  else message(explain(error, what));
}

// -- numbers --------------------------------------------------------------------------

/** A count with thousands separators, as Python's f"{n:,}". */
function count(n) {
  return Number(n).toLocaleString("en-US");
}

/** Robot hours: two decimals, two significant digits below 0.01 h (a short drill). */
function hours(value) {
  if (value > 0 && value < 0.01) return value.toPrecision(2);
  return value.toFixed(2);
}

/** A duration for people: "45 s", "12 min 5 s", "3 h 20 min", "2 d 4 h". */
function duration(seconds) {
  if (seconds === null || seconds === undefined) return MISSING;
  const total = Math.round(seconds);
  if (total < 60) return `${total} s`;
  if (total < 3600) return `${Math.floor(total / 60)} min ${total % 60} s`;
  if (total < 48 * 3600) return `${Math.floor(total / 3600)} h ${Math.floor((total % 3600) / 60)} min`;
  return `${Math.floor(total / 86400)} d ${Math.floor((total % 86400) / 3600)} h`;
}

function bytes(n) {
  if (n < 1024) return `${n} B`;
  const units = ["KiB", "MiB", "GiB", "TiB"];
  let value = n / 1024;
  let unit = 0;
  while (value >= 1024 && unit < units.length - 1) {
    value /= 1024;
    unit += 1;
  }
  return `${value.toFixed(1)} ${units[unit]}`;
}

function number(value, decimals) {
  if (typeof value !== "number") return MISSING;
  return decimals === undefined ? count(value) : value.toFixed(decimals);
}

function valueAttr(value) {
  return value === null || value === undefined ? "" : String(value);
}

function noiseText(noise) {
  if (!noise) return "none";
  return `${noise.std_nm}:${noise.period_steps} (σ ${noise.std_nm} Nm, resampled every ${noise.period_steps} steps)`;
}

function collectionPath(name) {
  return `${API}/collections/${encodeURIComponent(name)}`;
}

function filePath(name, file) {
  return `${collectionPath(name)}/dataset/files/${file.split("/").map(encodeURIComponent).join("/")}`;
}

// -- loading --------------------------------------------------------------------------

async function start() {
  await refresh();
}

function clear() {
  page.generation += 1;
  stopRefreshing();
  for (const id of ["detail-section", "dataset-section"]) $(id).classList.add("hidden");
  fill(document.querySelector("#collections tbody"));
  revokeFigures();
  page.cardKey = null;
}

function stopRefreshing() {
  if (page.timer !== null) clearTimeout(page.timer);
  page.timer = null;
  $("live").className = "live off";
  $("live").textContent = "idle";
}

/** Reload the list and the chosen collection; again in REFRESH_MS while anything moves. */
async function refresh() {
  if (page.timer !== null) clearTimeout(page.timer);
  page.timer = null;
  const generation = ++page.generation;
  const name = page.name;
  let list;
  try {
    list = await api(`${API}/collections`);
  } catch (error) {
    if (generation === page.generation) failed(error, "Listing the collections");
    return;
  }
  if (generation !== page.generation) return;
  hideMessage();
  renderList(list);
  let dataset = null;
  if (name) {
    let collection;
    try {
      [collection, dataset] = await Promise.all([api(collectionPath(name)), api(`${collectionPath(name)}/dataset`)]);
    } catch (error) {
      if (generation !== page.generation) return;
      $("detail-section").classList.add("hidden");
      $("dataset-section").classList.add("hidden");
      failed(error, `Loading the collection ${name}`);
      stopRefreshing();
      return;
    }
    if (generation !== page.generation) return;
    renderCollection(collection);
    renderDataset(dataset);
    await loadCard(name, dataset, generation);
    if (generation !== page.generation) return;
  }
  document.body.dataset.loaded = String(generation);
  const moving =
    list.some((c) => c.state === "running") || (dataset !== null && dataset.state === "building");
  if (moving) {
    page.timer = setTimeout(refresh, REFRESH_MS);
    $("live").className = "live on";
    $("live").textContent = "refreshing";
  } else {
    stopRefreshing();
  }
}

function choose(name) {
  if (name === page.name) return;
  page.name = name;
  page.cardKey = null;
  revokeFigures();
  fill($("card-figures"));
  const url = new URL(location.href);
  url.search = new URLSearchParams({ name }).toString();
  history.pushState(null, "", url);
  refresh();
}

window.addEventListener("popstate", () => {
  page.name = new URLSearchParams(location.search).get("name");
  page.cardKey = null;
  if (!page.name) {
    $("detail-section").classList.add("hidden");
    $("dataset-section").classList.add("hidden");
  }
  refresh();
});

// -- the list -------------------------------------------------------------------------

function progressCell(progress) {
  const target = progress.target_episodes;
  const label = `${count(progress.episodes)}/${count(target)}`;
  return h(
    "td",
    { class: "collection-progress", dataset: { column: "progress" } },
    h(
      "span",
      { class: "progress" },
      h("progress", { max: target, value: Math.min(progress.episodes, target), title: label }),
      h("span", { class: "progress-text" }, `${Math.floor((100 * progress.episodes) / target)}% · ${label} episodes`),
    ),
  );
}

function numberCell(column, value, text) {
  return h("td", { class: "num", dataset: { column, value: valueAttr(value) } }, text);
}

function renderList(list) {
  $("collections-count").textContent = `(${list.length})`;
  $("no-collections").classList.toggle("hidden", list.length > 0);
  fill(
    document.querySelector("#collections tbody"),
    list.map((c) =>
      h(
        "tr",
        { class: c.name === page.name ? "chosen" : "", dataset: { name: c.name, state: c.state } },
        h(
          "td",
          { dataset: { column: "name" } },
          h(
            "a",
            {
              href: `/dashboard/collections?${new URLSearchParams({ name: c.name })}`,
              class: "collection-link",
              onclick: (event) => {
                event.preventDefault();
                choose(c.name);
              },
            },
            c.name,
          ),
        ),
        h("td", { dataset: { column: "owner" } }, c.owner),
        h("td", { dataset: { column: "task" } }, c.task),
        h("td", { dataset: { column: "state" } }, badge(c.state)),
        progressCell(c.progress),
        numberCell("transitions", c.progress.transitions, count(c.progress.transitions)),
        numberCell("hours", c.progress.hours, hours(c.progress.hours)),
        numberCell("eta", c.progress.eta_s, duration(c.progress.eta_s)),
        numberCell("pending", c.progress.episodes_pending, count(c.progress.episodes_pending)),
      ),
    ),
  );
}

// -- one collection -------------------------------------------------------------------

function fact(key, term, ...value) {
  return [h("dt", {}, term), h("dd", { dataset: { field: key } }, ...value)];
}

function numberFact(key, term, value, text, title) {
  return [
    h("dt", title ? { title } : {}, term),
    h("dd", { class: "num-fact", dataset: { field: key, value: valueAttr(value) } }, text),
  ];
}

function renderCollection(c) {
  page.collection = c;
  document.title = `TriFinger cluster — collection ${c.name}`;
  fill($("detail-title"), `Collection ${c.name} `, badge(c.state));
  $("detail-title").dataset.state = c.state;
  fill(
    $("settings"),
    fact("owner", "Owner", c.owner),
    fact("task", "Task", c.task),
    fact("policy", "Policy", `${c.repository}@${c.ref}`),
    fact("robots", "Robots", c.robots.join(", ")),
    fact("episodes_per_job", "Episodes per job", String(c.episodes_per_job)),
    fact("episode_length", "Episode length", c.episode_length === null ? "the task's" : `${c.episode_length} steps`),
    fact("clock", "Clock", c.clock),
    fact("action_noise", "Action noise", noiseText(c.action_noise)),
    fact("record_images", "Camera images", c.record_images ? "recorded" : "not recorded"),
    fact(
      "target",
      "Target",
      c.target_hours === null
        ? `${count(c.progress.target_episodes)} episodes`
        : `${c.target_hours} h of robot time (${count(c.progress.target_episodes)} episodes)`,
    ),
    fact("created_at", "Created", localTime(c.created_at)),
    c.finished_at ? fact("finished_at", "Finished", localTime(c.finished_at)) : [],
    c.cancelled_at ? fact("cancelled_at", "Cancelled", localTime(c.cancelled_at)) : [],
  );
  const p = c.progress;
  fill($("detail-progress"), progressCell(p).firstChild);
  fill(
    $("progress-facts"),
    numberFact("episodes", "Episodes", p.episodes, count(p.episodes), "completed episodes of counted jobs: what the dataset holds"),
    numberFact("target_episodes", "Target episodes", p.target_episodes, count(p.target_episodes)),
    numberFact("transitions", "Transitions", p.transitions, count(p.transitions)),
    numberFact("hours", "Hours of robot time", p.hours, hours(p.hours)),
    numberFact("eta_s", "ETA", p.eta_s, duration(p.eta_s), "at the rate collected so far"),
    numberFact("episodes_pending", "Pending episodes", p.episodes_pending, count(p.episodes_pending), "what the queued and running jobs will add"),
    numberFact("episodes_host_error", "Host-error episodes", p.episodes_host_error, count(p.episodes_host_error), "left out: their jobs ended in host errors, and are collected again"),
    numberFact(
      "episodes_self_test_failed",
      "Self-test-failed episodes",
      p.episodes_self_test_failed,
      count(p.episodes_self_test_failed),
      "flagged: the robot failed its self-test after the job; dropped from the dataset by default",
    ),
    numberFact("jobs_counted", "Jobs counted", p.jobs_counted, count(p.jobs_counted)),
    numberFact("jobs_pending", "Jobs pending", p.jobs_pending, count(p.jobs_pending)),
  );
  $("reason").textContent = c.reason ? `Stopped: ${c.reason}` : "";
  $("reason").classList.toggle("hidden", !c.reason);
  const cancel = $("cancel");
  cancel.classList.toggle("hidden", c.state !== "running");
  cancel.disabled = false;
  renderJobs(c.jobs);
  $("detail-section").classList.remove("hidden");
}

function selfTestText(passed) {
  if (passed === null) return h("span", { class: "muted" }, "not yet");
  return passed ? h("span", { class: "passed" }, "passed") : h("span", { class: "failed" }, "failed");
}

function renderJobs(jobs) {
  $("jobs-count").textContent = `(${jobs.length})`;
  $("no-jobs").classList.toggle("hidden", jobs.length > 0);
  fill(
    document.querySelector("#jobs tbody"),
    jobs.map((job) =>
      h(
        "tr",
        {
          // left out or flagged: not in the dataset (by default)
          class: job.use === "host_error" || job.use === "self_test_failed" ? "job-flagged" : "",
          dataset: { jobId: String(job.job_id), use: job.use },
        },
        h("td", { dataset: { column: "job" } }, h("a", { href: `/dashboard/jobs/${job.job_id}` }, `#${job.job_id}`)),
        h("td", { dataset: { column: "robot" } }, job.robot || MISSING),
        h("td", { dataset: { column: "state" } }, badge(job.state)),
        h("td", { dataset: { column: "use" } }, h("span", { class: `use use-${job.use}`, title: job.use }, USE_TEXT[job.use] || job.use)),
        numberCell("completed", job.n_completed, count(job.n_completed)),
        h("td", { dataset: { column: "self-test", value: valueAttr(job.self_test_passed) } }, selfTestText(job.self_test_passed)),
        h("td", { class: "error-text", dataset: { column: "error" } }, job.error || ""),
      ),
    ),
  );
}

async function cancelCollection() {
  const c = page.collection;
  if (!c || !window.confirm(`Cancel the collection ${c.name}? No further jobs start; what was recorded stays.`)) return;
  $("cancel").disabled = true;
  try {
    await api(`${collectionPath(c.name)}/cancel`, { method: "POST" });
  } catch (error) {
    $("cancel").disabled = false;
    failed(error, `Cancelling ${c.name}`);
    return;
  }
  await refresh();
  message(`Collection ${c.name} cancelled: running jobs end at their next heartbeat.`, "ok");
}

// -- its dataset ----------------------------------------------------------------------

function renderDataset(d) {
  page.dataset = d;
  const state = d.state;
  fill($("dataset-state"), badge(state));
  $("dataset-state").dataset.state = state;
  const facts =
    state === "none"
      ? [fact("none", "Built", "never: build it once episodes are recorded")]
      : [
          fact("requested_at", "Requested", localTime(d.requested_at)),
          fact("finished_at", "Finished", localTime(d.finished_at)),
          fact("include_failed_self_test", "Self-test-failed episodes", d.include_failed_self_test ? "included (flagged)" : "dropped"),
        ];
  if (state === "ready") {
    facts.push(
      numberFact("episodes", "Episodes", d.episodes, count(d.episodes)),
      numberFact("transitions", "Transitions", d.transitions, count(d.transitions)),
    );
  }
  // each fact is a [dt, dd] pair
  fill($("dataset-facts"), ...facts);
  $("dataset-error").textContent = state === "failed" ? `The build failed: ${d.error || "no error given"}` : "";
  $("dataset-error").classList.toggle("hidden", state !== "failed");
  $("build").disabled = state === "building";
  $("build").textContent = state === "none" ? "Build the dataset" : "Build again";
  const ready = state === "ready";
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
  const d = page.dataset;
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
  const c = page.collection;
  if (!c) return;
  $("build").disabled = true;
  try {
    await api(`${collectionPath(c.name)}/dataset`, {
      method: "POST",
      body: { include_failed_self_test: $("include-failed").checked },
    });
  } catch (error) {
    $("build").disabled = false;
    failed(error, `Building the dataset of ${c.name}`);
    return;
  }
  page.cardKey = null;
  await refresh();
}

// -- the card -------------------------------------------------------------------------

function revokeFigures() {
  for (const url of page.figureUrls) URL.revokeObjectURL(url);
  page.figureUrls = [];
}

async function loadCard(name, d, generation) {
  if (d.state !== "ready") {
    page.cardKey = null;
    return;
  }
  const key = `${name}:${d.finished_at}:${d.files.map((f) => f.sha256).join(",")}`;
  if (key === page.cardKey) return;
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
    if (generation === page.generation) failed(error, `Loading the card of ${name}`);
    return;
  }
  if (generation !== page.generation) return;
  page.cardKey = key;
  renderStats(typeof stats === "string" ? JSON.parse(stats) : stats);
  revokeFigures();
  fill(
    $("card-figures"),
    fetched.map(({ file, blob, error }) => {
      const base = file.name.slice("card/".length);
      const caption = base.replace(/\.png$/, "").replaceAll("_", " ");
      if (error) {
        if (error.status === 401) login.expired(error);
        return h("figure", {}, h("p", { class: "error-text" }, explain(error, `Loading ${file.name}`)));
      }
      const url = URL.createObjectURL(blob);
      page.figureUrls.push(url);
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

// -- the controls ---------------------------------------------------------------------

$("refresh").addEventListener("click", () => refresh());
$("cancel").addEventListener("click", () => cancelCollection());
$("build-form").addEventListener("submit", buildDataset);
$("download").addEventListener("click", saveArchive);
