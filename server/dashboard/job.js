// A researcher's job page: state, progress, the reward plot (reward.png, fetched with the
// token and shown through a blob URL), per-episode success (results.json, or the episode
// summaries of the live stream until it exists) and downloads.
//
// The live part reads GET {API}/jobs/{id}/events with fetch(), which, unlike
// EventSource, can send the Authorization header: no ticket is needed here.

import { API, api, badge, download, explain, fill, getToken, h, localTime, loginBar, progressBar } from "./common.js";

const FINAL = new Set(["succeeded", "failed", "cancelled", "timed_out"]);
const RETRY_MS = 3000;

const match = location.pathname.match(/\/dashboard\/jobs\/(\d+)/);
const jobId = match ? Number(match[1]) : null;

const page = {
  job: null,
  follow: null,
  lastEventId: 0,
  plotUrl: null,
  plotSha: null,
  haveResults: false,
  liveEpisodes: new Map(),
};

const $ = (id) => document.getElementById(id);

const login = loginBar($("login"), { onLogin: load, onLogout: stopFollowing });

function message(text, kind = "error") {
  const box = $("message");
  box.textContent = text;
  box.className = `action-message ${kind}`;
}

function setLive(kind, text) {
  $("live").className = `live ${kind}`;
  $("live").textContent = text;
}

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
  await loadArtifacts();
  if (FINAL.has(job.state)) {
    stopFollowing();
    setLive("off", job.state);
  } else if (!page.follow) {
    followEvents();
  }
}

function fact(term, ...value) {
  return [h("dt", {}, term), h("dd", {}, ...value)];
}

function renderJob(job) {
  page.job = job;
  document.title = `TriFinger cluster — job #${job.id}`;
  fill($("job-title"), `Job #${job.id} `, badge(job.state));
  $("job-title").dataset.state = job.state;
  fill(
    $("job-facts"),
    fact("User", job.user),
    fact("Task", job.task),
    fact("Repository", `${job.repository} @ ${job.ref}`, job.commit ? ` (${job.commit.slice(0, 12)})` : ""),
    fact("Robot", job.robot || "—"),
    fact("Attempt", String(job.attempt)),
    fact("Clock", job.clock),
    job.queue_position !== null && job.queue_position !== undefined
      ? fact("Queue position", String(job.queue_position))
      : [],
    fact("Submitted", localTime(job.created_at)),
    fact("Started", localTime(job.started_at)),
    fact("Finished", localTime(job.finished_at)),
  );
  fill($("job-progress"), progressBar(job.progress, job.state));
  const error = $("job-error");
  error.textContent = job.error || "";
  error.classList.toggle("hidden", !job.error);
}

async function loadArtifacts() {
  let artifacts;
  try {
    artifacts = (await api(`${API}/jobs/${jobId}/artifacts`)).data;
  } catch (error) {
    message(explain(error, "Listing the artifacts"));
    return;
  }
  const list = $("downloads");
  if (!artifacts.length) {
    fill(list, h("li", { class: "empty" }, "no artifacts yet"));
  } else {
    fill(
      list,
      artifacts.map((artifact) =>
        h(
          "li",
          {},
          h(
            "a",
            {
              href: artifact.url,
              class: "download",
              dataset: { name: artifact.name },
              onclick: (event) => {
                event.preventDefault();
                download(artifact.url, artifact.name).catch((e) => message(explain(e, `Downloading ${artifact.name}`)));
              },
            },
            artifact.name,
          ),
          h("span", { class: "muted" }, ` ${formatSize(artifact.size)} · sha256 ${artifact.sha256.slice(0, 12)}…`),
        ),
      ),
    );
  }
  const plot = artifacts.find((a) => a.name === "reward.png");
  if (plot && plot.sha256 !== page.plotSha) await showPlot(plot);
  const results = artifacts.find((a) => a.name === "results.json");
  if (results) await showResults(results);
}

function formatSize(bytes) {
  if (bytes < 1024) return `${bytes} B`;
  if (bytes < 1024 ** 2) return `${(bytes / 1024).toFixed(1)} KiB`;
  return `${(bytes / 1024 ** 2).toFixed(1)} MiB`;
}

async function showPlot(artifact) {
  try {
    const response = await api(artifact.url, { raw: true });
    const url = URL.createObjectURL(await response.blob());
    if (page.plotUrl) URL.revokeObjectURL(page.plotUrl);
    page.plotUrl = url;
    page.plotSha = artifact.sha256;
    fill($("plot"), h("img", { src: url, alt: "reward over time, one line per episode", id: "reward-plot" }));
  } catch (error) {
    fill($("plot"), h("p", { class: "error-text" }, explain(error, "Loading reward.png")));
  }
}

async function showResults(artifact) {
  try {
    const document_ = await api(artifact.url);
    page.haveResults = true;
    renderEpisodes(document_.episodes || [], document_.aggregate || null);
  } catch (error) {
    message(explain(error, "Loading results.json"));
  }
}

const number = (value, digits = 3) => (typeof value === "number" ? value.toFixed(digits) : "—");
const meanStd = (metric) =>
  metric && typeof metric.mean === "number" ? `${metric.mean.toFixed(3)} ± ${(metric.std ?? 0).toFixed(3)}` : "—";

function renderEpisodes(episodes, aggregate) {
  const tbody = document.querySelector("#episodes tbody");
  if (!episodes.length) {
    fill(tbody, h("tr", {}, h("td", { colspan: 8, class: "empty" }, "no episodes yet")));
  } else {
    fill(
      tbody,
      episodes.map((episode, i) =>
        h(
          "tr",
          { class: episode.success ? "success" : "no-success", dataset: { episode: i } },
          h("td", { class: "num" }, String((episode.episode_index ?? i) + 1)),
          h("td", { class: episode.success ? "passed" : "failed" }, episode.success ? "✓ yes" : "✗ no"),
          h("td", {}, episode.transient_success ? "yes" : "no"),
          h("td", { class: "num" }, number(episode.mean_momentary_success)),
          h("td", { class: "num" }, number(episode.return)),
          h("td", { class: "num" }, episode.n_steps ?? "—"),
          h("td", { class: "num" }, episode.late_steps ?? "—"),
          h("td", { title: episode.message || "" }, episode.end || ""),
        ),
      ),
    );
  }
  const successes = episodes.filter((e) => e.success).length;
  $("aggregate").textContent = aggregate
    ? `${successes} of ${aggregate.n_episodes} episodes succeeded (${aggregate.n_completed} completed) · ` +
      `success ${meanStd(aggregate.success)} · return ${meanStd(aggregate.return)} · late steps ${aggregate.late_steps}`
    : episodes.length
      ? `${successes} of ${episodes.length} episodes so far succeeded (live)`
      : "";
}

// -- live events ----------------------------------------------------------------------

function stopFollowing() {
  if (page.follow) page.follow.abort();
  page.follow = null;
}

async function followEvents() {
  const controller = new AbortController();
  page.follow = controller;
  setLive("connecting", "connecting…");
  try {
    const response = await fetch(`${API}/jobs/${jobId}/events?after=${page.lastEventId}`, {
      headers: { Authorization: `Bearer ${getToken()}`, Accept: "text/event-stream" },
      signal: controller.signal,
    });
    if (!response.ok) throw new Error(`${response.status} ${response.statusText}`);
    setLive("on", "live");
    const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += value;
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const frame = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        await onFrame(frame);
      }
    }
  } catch (error) {
    if (controller.signal.aborted) return;
    setLive("error", "reconnecting…");
    message(`Live updates interrupted (${error.message}); retrying.`, "pending");
  }
  if (page.follow !== controller) return;
  page.follow = null;
  setTimeout(load, RETRY_MS); // the stream ended: the job is final, or it broke
}

async function onFrame(frame) {
  let kind = "message";
  let data = "";
  for (const line of frame.split("\n")) {
    if (line.startsWith("event:")) kind = line.slice(6).trim();
    else if (line.startsWith("data:")) data += line.slice(5).trim();
    else if (line.startsWith("id:")) page.lastEventId = Number(line.slice(3).trim()) || page.lastEventId;
  }
  if (!data) return;
  const event = JSON.parse(data);
  if (kind === "progress" && page.job) {
    const payload = event.data;
    page.job.progress = { ...page.job.progress, ...payload, n_episodes: page.job.progress.n_episodes };
    fill($("job-progress"), progressBar(page.job.progress, page.job.state));
    if (payload.summary && !page.haveResults) {
      page.liveEpisodes.set(payload.summary.episode_index ?? page.liveEpisodes.size, payload.summary);
      renderEpisodes([...page.liveEpisodes.values()], null);
    }
  } else if (kind === "state") {
    const job = await api(`${API}/jobs/${jobId}`).catch(() => null);
    if (job) renderJob(job);
    if (job && FINAL.has(job.state)) await loadArtifacts();
  } else if (kind === "end") {
    stopFollowing();
    await load();
  }
}
