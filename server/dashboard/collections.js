// The data-collection page: a researcher's collections (an operator's: everybody's, as
// GET {API}/collections decides), one collection's settings, progress and jobs, and its
// dataset: the build, its files, the download and the card (stats.json and figures).
//
// The chosen collection lives in the page's query string (?name=), so it can be linked.
// While a collection runs or the chosen one's dataset builds, the page reloads every
// REFRESH_MS. The dataset section is collection_dataset.js; the number formats are
// collections_format.js. Every number keeps the API's own value in a data-value
// attribute beside its text.

import { API, api, badge, explain, fill, h, localTime, loginBar } from "./common.js";
import { datasetPanel } from "./collection_dataset.js";
import { MISSING, collectionPath, count, duration, fact, hours, noiseText, numberFact, valueAttr } from "./collections_format.js";

const REFRESH_MS = 3000;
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
  // a newer load makes an older one's late answers void
  generation: 0,
  timer: null,
};

const login = loginBar($("login"), { onLogin: start, onLogout: clear });
const dataset = datasetPanel({
  failed,
  message,
  hideMessage,
  expired: (error) => login.expired(error),
  rebuilt: () => refresh(),
  isCurrent: (generation) => generation === page.generation,
});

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

// -- loading --------------------------------------------------------------------------

async function start() {
  await refresh();
}

function clear() {
  page.generation += 1;
  stopRefreshing();
  for (const id of ["detail-section", "dataset-section"]) $(id).classList.add("hidden");
  fill(document.querySelector("#collections tbody"));
  dataset.reset();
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
  let built = null;
  if (name) {
    let collection;
    try {
      [collection, built] = await Promise.all([api(collectionPath(name)), api(`${collectionPath(name)}/dataset`)]);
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
    dataset.render(built);
    await dataset.loadCard(name, built, generation);
    if (generation !== page.generation) return;
  }
  document.body.dataset.loaded = String(generation);
  const moving =
    list.some((c) => c.state === "running") || (built !== null && built.state === "building");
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
  dataset.reset();
  const url = new URL(location.href);
  url.search = new URLSearchParams({ name }).toString();
  history.pushState(null, "", url);
  refresh();
}

window.addEventListener("popstate", () => {
  page.name = new URLSearchParams(location.search).get("name");
  dataset.reset();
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
  renderJobs(c.jobs, c.jobs_total);
  $("detail-section").classList.remove("hidden");
}

function selfTestText(passed) {
  if (passed === null) return h("span", { class: "muted" }, "not yet");
  return passed ? h("span", { class: "passed" }, "passed") : h("span", { class: "failed" }, "failed");
}

function renderJobs(jobs, total) {
  // the API shows the newest jobs of a long collection; the count says how many exist
  $("jobs-count").textContent = total > jobs.length ? `(the newest ${jobs.length} of ${total})` : `(${jobs.length})`;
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

// -- the controls ---------------------------------------------------------------------

$("refresh").addEventListener("click", () => refresh());
$("cancel").addEventListener("click", () => cancelCollection());
