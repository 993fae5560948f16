// The job's timeline (GET {API}/jobs/{id}/timeline): the states it went through, queued
// -> ... -> final, with how long it spent in each, then the steps of its videos
// (rendering -> ready). The current state's duration grows on the page every second,
// counted from the server's figure at fetch time (the browser's clock may be off; only
// the time elapsed since the fetch is the browser's).

import { badge, fill, h, localTime } from "./common.js";
import { formatDuration } from "./job_format.js";

const TICK_MS = 1000;

let fetchedAt = 0;
let ticker = null;

function durationText(entry, now) {
  if (entry.duration_s === null || entry.duration_s === undefined) {
    return entry.kind === "state" ? "final" : "";
  }
  const seconds = entry.current ? entry.duration_s + (now - fetchedAt) / 1000 : entry.duration_s;
  return formatDuration(seconds) + (entry.current ? " so far" : "");
}

function entryItem(entry, now) {
  const duration = h(
    "span",
    { class: "tl-duration", dataset: { seconds: entry.duration_s ?? "" } },
    durationText(entry, now),
  );
  duration.timelineEntry = entry;
  return h(
    "li",
    {
      class: `tl-entry tl-${entry.kind}${entry.current ? " tl-current" : ""}`,
      dataset: { kind: entry.kind, state: entry.state, current: entry.current ? "true" : "false" },
    },
    h("span", { class: "tl-marker" }),
    h(
      "span",
      { class: "tl-body" },
      badge(entry.state),
      " ",
      duration,
      h(
        "span",
        { class: "muted tl-at", title: entry.at },
        ` · since ${localTime(entry.at)}`,
        entry.attempt > 1 ? ` · attempt ${entry.attempt}` : "",
        entry.robot ? ` · ${entry.robot}` : "",
      ),
      entry.message ? h("span", { class: "tl-message" }, entry.message) : null,
    ),
  );
}

function tick(container) {
  const now = Date.now();
  for (const span of container.querySelectorAll(".tl-current .tl-duration")) {
    span.textContent = durationText(span.timelineEntry, now);
  }
}

/** Draws `timeline` into the <ol> `container`; keeps the current state's duration live. */
export function renderTimeline(container, timeline) {
  fetchedAt = Date.now();
  const states = timeline.entries.filter((e) => e.kind === "state");
  const videos = timeline.entries.filter((e) => e.kind === "video");
  if (!states.length && !videos.length) {
    fill(container, h("li", { class: "empty" }, "no states yet"));
  } else {
    fill(
      container,
      states.map((e) => entryItem(e, fetchedAt)),
      videos.length ? h("li", { class: "tl-heading muted" }, "videos") : null,
      videos.map((e) => entryItem(e, fetchedAt)),
    );
  }
  const live = timeline.entries.some((e) => e.current);
  if (live && ticker === null) ticker = setInterval(() => tick(container), TICK_MS);
  if (!live && ticker !== null) {
    clearInterval(ticker);
    ticker = null;
  }
}
