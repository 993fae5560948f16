// A researcher's job page, where `trifinger-submit submit` sends them: the job's state
// and progress, its timeline, the episode table, the reward and momentary success over
// time, the policy latency against the task's budget, the self-test, a video per
// episode and every artifact with its checksum. docs/job-page.md tells where each figure
// comes from.
//
// While the job runs the page follows its event stream (job_events.js): progress,
// episodes as they end, state changes. After the job's end the videos may still be on
// their way: the page then polls GET {API}/jobs/{id} every VIDEO_POLL_MS until they are
// ready (or unavailable), and shows them without a reload.

import { API, api, badge, explain, fill, h, localTime, loginBar, progressBar } from "./common.js";
import { renderDownloads } from "./job_downloads.js";
import { renderEpisodes } from "./job_episodes.js";
import { followEvents } from "./job_events.js";
import { renderLatency, renderRewardChart, renderSuccessChart } from "./job_figures.js";
import { renderSelfTest } from "./job_self_test.js";
import { renderTimeline } from "./job_timeline.js";
import { VIDEOS_COMING, renderVideos } from "./job_videos.js";

const FINAL = new Set(["succeeded", "failed", "cancelled", "timed_out"]);
const RETRY_MS = 3000;
const VIDEO_POLL_MS = 3000;

const match = location.pathname.match(/\/dashboard\/jobs\/(\d+)/);
const jobId = match ? Number(match[1]) : null;

const page = {
  job: null,
  follow: null,
  lastEventId: 0,
  poll: null,
  artifacts: [],
  /** artifact name -> sha256 of the copy already shown (results.json, report.json, reward.png) */
  shown: new Map(),
  plotUrl: null,
  results: null,
  liveEpisodes: new Map(),
  /** one artifact refresh at a time: a poll and a state event may both ask for one */
  refreshing: Promise.resolve(),
};

const $ = (id) => document.getElementById(id);

const login = loginBar($("login"), { onLogin: load, onLogout: stopAll });

function message(text, kind = "error") {
  const box = $("message");
  box.textContent = text;
  box.className = `action-message ${kind}`;
}

function setLive(kind, text) {
  $("live").className = `live ${kind}`;
  $("live").textContent = text;
}

const isFinal = (job) => FINAL.has(job.state);

async function load() {
  if (jobId === null) {
    message("This page needs a job id: /dashboard/jobs/<id>.");
    return;
  }
  let job;
  try {
    job = await api(`${API}/jobs/${jobId}`);
  } catch (error) {
    if (error.status === 401) login.expired(error);
    else message(explain(error, `Loading job ${jobId}`));
    return;
  }
  renderJob(job);
  await Promise.all([loadTimeline(), refreshArtifacts()]);
  if (isFinal(job)) {
    stopFollowing();
    setLive("off", job.state);
    pollVideos();
  } else if (!page.follow) {
    startFollowing();
  }
}

function fact(term, ...value) {
  return [h("dt", {}, term), h("dd", {}, ...value)];
}

function renderJob(job) {
  page.job = { ...job, is_final: isFinal(job) };
  document.title = `TriFinger cluster — job #${job.id}`;
  fill($("job-title"), `Job #${job.id} `, badge(job.state));
  $("job-title").dataset.state = job.state;
  fill(
    $("job-facts"),
    fact("User", job.user),
    fact("Task", job.task),
    fact("Repository", `${job.repository} @ ${job.ref}`, job.commit ? ` (${job.commit.slice(0, 12)})` : ""),
    fact("Robot", job.robot || "—"),
    fact("Episodes", `${job.n_episodes}`, job.episode_length ? ` × ${job.episode_length} steps` : ""),
    fact("Attempt", String(job.attempt)),
    fact("Clock", job.clock),
    job.queue_position !== null && job.queue_position !== undefined
      ? fact("Queue position", String(job.queue_position))
      : [],
    job.waiting_reason ? fact("Waiting", job.waiting_reason) : [],
    fact("Submitted", localTime(job.created_at)),
    fact("Started", localTime(job.started_at)),
    fact("Finished", localTime(job.finished_at)),
    fact("Videos", h("span", { id: "video-state-fact", dataset: { videoState: job.video_state || "off" } }, job.video_state || "off")),
  );
  fill($("job-progress"), progressBar(job.progress, job.state));
  const error = $("job-error");
  error.textContent = job.error || "";
  error.classList.toggle("hidden", !job.error);
}

async function loadTimeline() {
  try {
    renderTimeline($("timeline"), await api(`${API}/jobs/${jobId}/timeline`));
  } catch (error) {
    message(explain(error, "Loading the timeline"));
  }
}

/** Re-lists the artifacts and shows what changed; one refresh at a time. */
function refreshArtifacts() {
  page.refreshing = page.refreshing.then(loadArtifacts, loadArtifacts);
  return page.refreshing;
}

const changed = (artifact) => artifact && page.shown.get(artifact.name) !== artifact.sha256;

async function loadArtifacts() {
  let artifacts;
  try {
    artifacts = (await api(`${API}/jobs/${jobId}/artifacts`)).data;
  } catch (error) {
    message(explain(error, "Listing the artifacts"));
    return;
  }
  page.artifacts = artifacts;
  renderDownloads($("downloads"), artifacts, message);
  const byName = new Map(artifacts.map((a) => [a.name, a]));
  const results = byName.get("results.json");
  if (changed(results)) await showResults(results);
  const plot = byName.get("reward.png");
  if (!page.results && page.liveEpisodes.size === 0) showFigures([], null);
  if (changed(plot) && !hasRewardBins()) await showPlot(plot);
  const report = byName.get("report.json");
  if (changed(report)) await showReport(report);
  else if (!report) renderSelfTest($("self-test"), null, page.job);
  await renderVideos($("video-status"), $("videos"), page.job, artifacts, api);
  showRenderButton(byName.has("episodes.hdf5"));
}

function hasRewardBins() {
  const episodes = page.results ? page.results.episodes || [] : [...page.liveEpisodes.values()];
  return episodes.some((e) => Array.isArray(e.reward_bins));
}

async function showResults(artifact) {
  try {
    const document_ = await api(artifact.url);
    page.shown.set(artifact.name, artifact.sha256);
    page.results = document_;
    showEpisodes(document_.episodes || [], document_.aggregate || null);
  } catch (error) {
    message(explain(error, "Loading results.json"));
  }
}

async function showReport(artifact) {
  try {
    const report = await api(artifact.url);
    page.shown.set(artifact.name, artifact.sha256);
    renderSelfTest($("self-test"), report.self_test ?? null, page.job);
  } catch (error) {
    message(explain(error, "Loading report.json"));
  }
}

/** reward.png, for results from before the episodes had reward bins. */
async function showPlot(artifact) {
  try {
    const response = await api(artifact.url, { raw: true });
    const url = URL.createObjectURL(await response.blob());
    if (page.plotUrl) URL.revokeObjectURL(page.plotUrl);
    page.plotUrl = url;
    page.shown.set(artifact.name, artifact.sha256);
    fill($("plot"), h("img", { src: url, alt: "reward over time, one line per episode", id: "reward-plot" }));
  } catch (error) {
    fill($("plot"), h("p", { class: "error-text" }, explain(error, "Loading reward.png")));
  }
}

function showEpisodes(episodes, aggregate) {
  renderEpisodes($("episodes"), $("aggregate"), episodes, aggregate);
  showFigures(episodes, aggregate);
}

function showFigures(episodes, aggregate) {
  if (!renderRewardChart($("plot"), episodes, aggregate) && !page.shown.has("reward.png")) {
    fill($("plot"), h("p", { class: "empty" }, "no rewards yet (they appear as episodes end)"));
  }
  renderSuccessChart($("success-chart"), episodes, aggregate);
  renderLatency($("latency-chart"), $("latency-counts"), episodes, aggregate);
}

// -- while the job runs: its events ------------------------------------------------------

function stopFollowing() {
  if (page.follow) page.follow.abort();
  page.follow = null;
}

function stopAll() {
  stopFollowing();
  if (page.poll) clearTimeout(page.poll);
  page.poll = null;
}

function startFollowing() {
  setLive("connecting", "connecting…");
  const controller = followEvents(jobId, page.lastEventId, {
    onOpen: () => setLive("on", "live"),
    onEvent: onEvent,
    onClose: (error, lastId) => {
      page.lastEventId = lastId;
      if (page.follow !== controller) return;
      page.follow = null;
      if (error) {
        setLive("error", "reconnecting…");
        message(`Live updates interrupted (${error.message}); retrying.`, "pending");
      }
      setTimeout(load, error ? RETRY_MS : 0); // the stream ended: the job is final, or it broke
    },
  });
  page.follow = controller;
}

async function onEvent(kind, event, lastId) {
  page.lastEventId = lastId;
  if (kind === "progress" && page.job) {
    const payload = event.data;
    page.job.progress = { ...page.job.progress, ...payload, n_episodes: page.job.progress.n_episodes };
    fill($("job-progress"), progressBar(page.job.progress, page.job.state));
    if (payload.summary && !page.results) {
      page.liveEpisodes.set(payload.summary.episode_index ?? page.liveEpisodes.size, payload.summary);
      showEpisodes([...page.liveEpisodes.values()], null);
    }
  } else if (kind === "state") {
    const job = await api(`${API}/jobs/${jobId}`).catch(() => null);
    if (job) renderJob(job);
    await loadTimeline();
    if (job && isFinal(job)) await refreshArtifacts();
    else if (job && !page.shown.has("report.json")) renderSelfTest($("self-test"), null, page.job);
  } else if (kind === "end") {
    stopFollowing();
    await load();
  }
}

// -- after the job's end: its videos ------------------------------------------------------

/** An ended job without videos (not asked for, or unavailable) whose log is there may
 * have them rendered now by the robot that ran it (POST {API}/jobs/{id}/videos). */
function showRenderButton(hasLog) {
  const state = page.job ? page.job.video_state || "off" : "off";
  const may = page.job && page.job.is_final && hasLog && (state === "off" || state === "unavailable");
  $("render-videos").classList.toggle("hidden", !may);
}

$("render-videos").addEventListener("click", async () => {
  const button = $("render-videos");
  button.disabled = true;
  try {
    renderJob(await api(`${API}/jobs/${jobId}/videos`, { method: "POST" }));
    message("Asked the robot that ran the job to render its videos.", "ok");
    await Promise.all([loadTimeline(), refreshArtifacts()]);
    pollVideos();
  } catch (error) {
    if (error.status === 401) login.expired(error);
    else message(explain(error, "Asking for the videos"));
  } finally {
    button.disabled = false;
  }
});

/** While the robot still renders the videos, re-reads the job every VIDEO_POLL_MS; a
 * change of the videos' state brings the new timeline and artifacts (the videos). */
function pollVideos() {
  if (page.poll || !page.job || !VIDEOS_COMING.has(page.job.video_state)) return;
  page.poll = setTimeout(async () => {
    page.poll = null;
    let job;
    try {
      job = await api(`${API}/jobs/${jobId}`);
    } catch (error) {
      message(explain(error, "Checking on the videos"), "pending");
      pollVideos();
      return;
    }
    const before = page.job.video_state;
    renderJob(job);
    if (job.video_state !== before) await Promise.all([loadTimeline(), refreshArtifacts()]);
    pollVideos();
  }, VIDEO_POLL_MS);
}
