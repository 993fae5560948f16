// The per-episode table and the aggregate line, from results.json (or, while the job
// runs, the episode summaries of the live stream). Each number's cell carries the exact
// value in data-value; the text is that value rounded.

import { fill, h } from "./common.js";
import { meanStd, number } from "./job_format.js";

const COLUMNS = 10;

function valueCell(value, digits, field) {
  return h(
    "td",
    { class: "num", dataset: { field, value: typeof value === "number" ? String(value) : "" } },
    digits === null ? (value ?? "—") : number(value, digits),
  );
}

function yesNo(value, field, strong) {
  const yes = Boolean(value);
  return h(
    "td",
    { class: strong ? (yes ? "passed" : "failed") : "", dataset: { field, value: String(Number(yes)) } },
    strong ? (yes ? "✓ yes" : "✗ no") : yes ? "yes" : "no",
  );
}

function episodeRow(episode, i) {
  const index = episode.episode_index ?? i;
  return h(
    "tr",
    { class: episode.success ? "success" : "no-success", dataset: { episode: index } },
    h("td", { class: "num", dataset: { field: "episode_index", value: String(index) } }, String(index + 1)),
    yesNo(episode.success, "success", true),
    yesNo(episode.transient_success, "transient_success", false),
    valueCell(episode.mean_momentary_success, 3, "mean_momentary_success"),
    valueCell(episode.return, 3, "return"),
    valueCell(episode.n_steps, null, "n_steps"),
    valueCell(episode.late_steps, null, "late_steps"),
    valueCell(episode.policy_latency_p50_ms, 2, "policy_latency_p50_ms"),
    valueCell(episode.policy_latency_p99_ms, 2, "policy_latency_p99_ms"),
    h("td", { dataset: { field: "end", value: episode.end || "" }, title: episode.message || "" }, episode.end || ""),
  );
}

/** Fills the table's body and the aggregate line; aggregate is null while live. */
export function renderEpisodes(table, aggregateLine, episodes, aggregate) {
  const tbody = table.querySelector("tbody");
  if (!episodes.length) {
    fill(tbody, h("tr", {}, h("td", { colspan: COLUMNS, class: "empty" }, "no episodes yet")));
  } else {
    fill(tbody, episodes.map(episodeRow));
  }
  const successes = episodes.filter((e) => e.success).length;
  aggregateLine.textContent = aggregate
    ? `${successes} of ${aggregate.n_episodes} episodes succeeded (${aggregate.n_completed} completed) · ` +
      `success ${meanStd(aggregate.success)} · transient ${meanStd(aggregate.transient_success)} · ` +
      `momentary ${meanStd(aggregate.mean_momentary_success)} · return ${meanStd(aggregate.return)} · ` +
      `late steps ${aggregate.late_steps}`
    : episodes.length
      ? `${successes} of ${episodes.length} episodes so far succeeded (live)`
      : "";
}
