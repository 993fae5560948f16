// What the job page draws from results.json's episodes and aggregate (or the live
// episode summaries): the reward and momentary success over time, and the policy
// latency histogram with its counts. Drawing itself is job_charts.js's.

import { fill, h } from "./common.js";
import { latencyHistogram, lineChart } from "./job_charts.js";
import { DEFAULT_BIN_STEPS, STEP_SECONDS } from "./job_format.js";

const episodeLabel = (e, i) => `episode ${(e.episode_index ?? i) + 1}${e.success ? " ✓" : ""}`;

/** The mean over episodes bin by bin, a bin an episode lacks counting as 0 (as
 * worker/results.py momentary_success_curve does for the aggregate). */
function meanCurve(curves) {
  const n = Math.max(0, ...curves.map((c) => c.length));
  return Array.from({ length: n }, (_, k) => curves.reduce((sum, c) => sum + (c[k] ?? 0), 0) / curves.length);
}

/** The episodes' histograms added up (they share the task's bins). */
export function mergedHistogram(episodes) {
  const all = episodes.map((e) => e.policy_latency_histogram).filter(Boolean);
  if (!all.length) return null;
  const merged = { ...all[0], counts: all[0].counts.map(() => 0) };
  for (const key of ["above_ms", "over_budget", "unanswered"]) merged[key] = 0;
  for (const one of all) {
    one.counts.forEach((c, i) => (merged.counts[i] += c));
    for (const key of ["above_ms", "over_budget", "unanswered"]) merged[key] += one[key];
  }
  return merged;
}

/** The reward chart; false when no episode has reward bins (results from before they
 * existed: the caller shows reward.png instead). */
export function renderRewardChart(container, episodes, aggregate) {
  const withBins = episodes.filter((e) => Array.isArray(e.reward_bins));
  if (!withBins.length) return false;
  const binSteps = aggregate?.curve_bin_steps ?? DEFAULT_BIN_STEPS;
  fill(
    container,
    lineChart(
      "reward-chart",
      withBins.map((e, i) => ({ key: `episode-${e.episode_index ?? i}`, label: episodeLabel(e, i), values: e.reward_bins })),
      {
        binSeconds: binSteps * (aggregate?.step_s ?? STEP_SECONDS),
        xLabel: "time in episode [s]",
        yLabel: `reward (mean of ${binSteps} steps)`,
        summary: `reward over time of ${withBins.length} episodes`,
      },
    ),
  );
  return true;
}

export function renderSuccessChart(container, episodes, aggregate) {
  const withBins = episodes.filter((e) => Array.isArray(e.momentary_success_bins));
  if (!withBins.length) {
    fill(container, h("p", { class: "empty" }, "no episodes yet"));
    return;
  }
  const binSteps = aggregate?.curve_bin_steps ?? DEFAULT_BIN_STEPS;
  const mean = aggregate?.momentary_success_curve ?? meanCurve(withBins.map((e) => e.momentary_success_bins));
  const series = withBins.map((e, i) => ({
    key: `episode-${e.episode_index ?? i}`,
    label: episodeLabel(e, i),
    values: e.momentary_success_bins,
  }));
  series.push({ key: "mean", label: "mean over the episodes", values: mean, emphasis: true });
  fill(
    container,
    lineChart("success-chart-svg", series, {
      binSeconds: binSteps * (aggregate?.step_s ?? STEP_SECONDS),
      xLabel: "time in episode [s]",
      yLabel: "goal achieved (fraction)",
      yMin: 0,
      yMax: 1,
      summary: `momentary success over time of ${withBins.length} episodes`,
    }),
  );
}

export function renderLatency(container, countsLine, episodes, aggregate) {
  const histogram = aggregate?.policy_latency_histogram ?? mergedHistogram(episodes);
  if (!histogram) {
    fill(container, h("p", { class: "empty" }, "no latencies yet"));
    countsLine.textContent = "";
    return;
  }
  fill(container, latencyHistogram("latency-histogram", histogram));
  const lateSteps = aggregate?.late_steps ?? episodes.reduce((sum, e) => sum + (e.late_steps ?? 0), 0);
  const top = histogram.edges_ms[histogram.edges_ms.length - 1];
  const count = (key, value, text) =>
    h("span", { class: `latency-count count-${key}`, dataset: { key, value: String(value) } }, h("strong", {}, String(value)), ` ${text}`);
  fill(
    countsLine,
    count("over_budget", histogram.over_budget, `answers over the ${histogram.budget_ms} ms budget`),
    " · ",
    count("above_ms", histogram.above_ms, `beyond ${top} ms (the last bar)`),
    " · ",
    count("unanswered", histogram.unanswered, "steps unanswered"),
    " · ",
    count("late_steps", lateSteps, "late steps of the job (an action applied after its tick)"),
  );
}
