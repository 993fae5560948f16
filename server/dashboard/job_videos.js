// The episode videos (artifacts episode-000.mp4, ...; worker/episode_video.py). They
// are rendered by the robot after the job's end, so a final job may still be
// "pending" or "rendering" (JobPublic.video_state, policy_interface/protocol/names.py
// VideoState). A video needs the token: it is fetched as a blob and played from a blob
// URL (the page's CSP allows media from blob:), each file once per checksum.

import { explain, fill, h } from "./common.js";
import { formatSize } from "./job_format.js";

const VIDEO_NAME = /^episode-(\d{3,})\.mp4$/;
/** The states in which the robot is still to deliver (the page polls meanwhile). */
export const VIDEOS_COMING = new Set(["pending", "rendering"]);

/** name -> {sha256, url}: the blob URLs made so far. */
const loaded = new Map();

export function videoArtifacts(artifacts) {
  return artifacts
    .map((a) => ({ artifact: a, match: a.name.match(VIDEO_NAME) }))
    .filter((v) => v.match)
    .map((v) => ({ ...v.artifact, episodeIndex: Number(v.match[1]) }))
    .sort((a, b) => a.episodeIndex - b.episodeIndex);
}

function statusText(job, nVideos) {
  const state = job.video_state || "off";
  const why = job.video_message ? ` (${job.video_message})` : "";
  switch (state) {
    case "off":
      return `No videos: this job did not ask for them${why}.`;
    case "pending":
      return job.is_final
        ? `Rendering: waiting for the robot to start on the videos${why}…`
        : "Videos are rendered from the log after the job's end; they will appear here.";
    case "rendering":
      return `Rendering the episode videos${why}… They appear here when they are ready.`;
    case "ready":
      return `${nVideos} episode video${nVideos === 1 ? "" : "s"}${why}.`;
    case "unavailable":
      return `No videos: ${job.video_message || "the robot could not make them"}.`;
    default:
      return `Videos: ${state}${why}`;
  }
}

async function blobUrl(artifact, api) {
  const known = loaded.get(artifact.name);
  if (known && known.sha256 === artifact.sha256) return known.url;
  const response = await api(artifact.url, { raw: true });
  // typed, whatever the download's content type: the <video> element needs to know
  const blob = new Blob([await response.blob()], { type: "video/mp4" });
  const url = URL.createObjectURL(blob);
  if (known) URL.revokeObjectURL(known.url);
  loaded.set(artifact.name, { sha256: artifact.sha256, url });
  return url;
}

function placeholder(index, text) {
  return h(
    "figure",
    { class: "video video-placeholder", dataset: { episode: index } },
    h("div", { class: "video-box" }, h("span", { class: "spinner" }), text),
    h("figcaption", {}, `episode ${index + 1}`),
  );
}

/**
 * Shows where the videos stand, and a player for each one once they are ready.
 * `job` is JobPublic plus is_final; `api` is common.js's api().
 */
export async function renderVideos(status, container, job, artifacts, api) {
  const state = job.video_state || "off";
  const videos = videoArtifacts(artifacts);
  status.textContent = statusText(job, videos.length);
  status.dataset.videoState = state;
  status.classList.toggle("rendering", job.is_final && VIDEOS_COMING.has(state));
  if (state !== "ready") {
    if (job.is_final && VIDEOS_COMING.has(state)) {
      fill(container, Array.from({ length: job.n_episodes }, (_, i) => placeholder(i, state === "rendering" ? "rendering…" : "waiting…")));
    } else {
      fill(container);
    }
    return;
  }
  const shown = new Map([...container.querySelectorAll("video[data-name]")].map((v) => [v.dataset.name, v]));
  const figures = [];
  for (const artifact of videos) {
    const existing = shown.get(artifact.name);
    if (existing && existing.dataset.sha256 === artifact.sha256) {
      figures.push(existing.closest("figure"));
      continue;
    }
    let player;
    try {
      player = h("video", {
        src: await blobUrl(artifact, api),
        controls: true,
        muted: true,
        playsinline: true,
        preload: "auto",
        class: "episode-video",
        id: `video-${artifact.episodeIndex}`,
        dataset: { name: artifact.name, sha256: artifact.sha256, episode: artifact.episodeIndex },
        "aria-label": `video of episode ${artifact.episodeIndex + 1}`,
      });
      player.muted = true; // the attribute alone is not the property (autoplay rules)
    } catch (error) {
      player = h("p", { class: "error-text" }, explain(error, `Loading ${artifact.name}`));
    }
    figures.push(
      h(
        "figure",
        { class: "video", dataset: { episode: artifact.episodeIndex } },
        player,
        h("figcaption", {}, `episode ${artifact.episodeIndex + 1}`, h("span", { class: "muted" }, ` · ${formatSize(artifact.size)}`)),
      ),
    );
  }
  fill(container, figures.length ? figures : h("p", { class: "empty" }, "the videos are ready, but none was uploaded"));
}
