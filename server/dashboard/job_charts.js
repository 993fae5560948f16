// The job page's figures, drawn by the page itself as inline SVG (DOM calls only: no
// library, no inline style; colours come from style.css classes):
// - lineChart: values over time in bins (reward, momentary success), one line a series;
// - latencyHistogram: the policy's answer times against the task's budget.

import { h, svg } from "./common.js";

const WIDTH = 560;
const HEIGHT = 250;
const PAD = { left: 52, right: 14, top: 14, bottom: 38 };
const PLOT_W = WIDTH - PAD.left - PAD.right;
const PLOT_H = HEIGHT - PAD.top - PAD.bottom;
/** Colour classes (.series-0 ...) in style.css; more series reuse them. */
const N_COLOURS = 8;

/** About `count` round tick values covering [lo, hi]. */
export function niceTicks(lo, hi, count = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / count;
  const magnitude = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * magnitude).find((s) => s >= raw) || raw;
  const ticks = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    ticks.push(Number(v.toPrecision(12)));
  }
  return ticks;
}

const label = (v) => String(Number(v.toPrecision(6)));

function frame(root, xTicks, yTicks, x, y, xLabel, yLabel, xText = label, yText = label) {
  const axes = svg("g", { class: "axes" });
  for (const v of yTicks) {
    axes.append(
      svg("line", { x1: PAD.left, x2: WIDTH - PAD.right, y1: y(v), y2: y(v), class: "grid" }),
      svg("text", { x: PAD.left - 6, y: y(v) + 4, class: "tick tick-y" }, yText(v)),
    );
  }
  for (const v of xTicks) {
    axes.append(
      svg("line", { x1: x(v), x2: x(v), y1: HEIGHT - PAD.bottom, y2: HEIGHT - PAD.bottom + 4, class: "axis" }),
      svg("text", { x: x(v), y: HEIGHT - PAD.bottom + 16, class: "tick tick-x" }, xText(v)),
    );
  }
  axes.append(
    svg("line", { x1: PAD.left, x2: PAD.left, y1: PAD.top, y2: HEIGHT - PAD.bottom, class: "axis" }),
    svg("line", {
      x1: PAD.left,
      x2: WIDTH - PAD.right,
      y1: HEIGHT - PAD.bottom,
      y2: HEIGHT - PAD.bottom,
      class: "axis",
    }),
    svg("text", { x: PAD.left + PLOT_W / 2, y: HEIGHT - 4, class: "axis-label" }, xLabel),
    svg(
      "text",
      { x: 12, y: PAD.top + PLOT_H / 2, class: "axis-label", transform: `rotate(-90 12 ${PAD.top + PLOT_H / 2})` },
      yLabel,
    ),
  );
  root.append(axes);
}

function chartRoot(id, summary) {
  return svg(
    "svg",
    { id, class: "chart-svg", viewBox: `0 0 ${WIDTH} ${HEIGHT}`, role: "img", "aria-label": summary },
    svg("title", {}, summary),
  );
}

/**
 * Lines of binned values over time.
 * series: [{label, values: (number|null)[], emphasis?: bool, key}]; a null breaks a line.
 * binSeconds: the time one value covers; it is drawn at its bin's middle.
 */
export function lineChart(id, series, { binSeconds, xLabel, yLabel, yMin = null, yMax = null, summary }) {
  const finite = series.flatMap((s) => s.values.filter((v) => typeof v === "number"));
  const nBins = Math.max(1, ...series.map((s) => s.values.length));
  let lo = yMin ?? Math.min(0, ...finite);
  let hi = yMax ?? Math.max(...finite, lo + 1e-9);
  if (hi - lo < 1e-9) hi = lo + 1;
  const span = nBins * binSeconds;
  const x = (t) => PAD.left + (t / span) * PLOT_W;
  const y = (v) => PAD.top + PLOT_H - ((v - lo) / (hi - lo)) * PLOT_H;
  const root = chartRoot(id, summary);
  root.dataset.series = String(series.length);
  frame(root, niceTicks(0, span), niceTicks(lo, hi), x, y, xLabel, yLabel);
  series.forEach((s, i) => {
    const group = svg("g", {
      class: `series series-${i % N_COLOURS}${s.emphasis ? " emphasis" : ""}`,
      "data-key": s.key,
      "data-points": s.values.filter((v) => typeof v === "number").length,
    });
    let run = [];
    const flush = () => {
      if (run.length === 1) group.append(svg("circle", { cx: run[0][0], cy: run[0][1], r: 2 }));
      else if (run.length) group.append(svg("polyline", { points: run.map((p) => p.join(",")).join(" ") }));
      run = [];
    };
    s.values.forEach((v, k) => {
      if (typeof v !== "number") return flush();
      run.push([x((k + 0.5) * binSeconds).toFixed(1), y(v).toFixed(1)]);
    });
    flush();
    group.append(svg("title", {}, s.label));
    root.append(group);
  });
  return h(
    "figure",
    { class: "line-chart" },
    root,
    h(
      "figcaption",
      { class: "legend" },
      series.map((s, i) =>
        h(
          "span",
          { class: `legend-item series-${i % N_COLOURS}${s.emphasis ? " emphasis" : ""}` },
          h("span", { class: "swatch" }),
          s.label,
        ),
      ),
    ),
  );
}

/**
 * The policy-latency histogram (worker/results.py latency_histogram): bars for
 * edges_ms/counts, a last bar for the answers beyond the range (above_ms), the budget as
 * a line; bars past the budget are marked late.
 */
export function latencyHistogram(id, histogram) {
  const { budget_ms: budget, edges_ms: edges, counts, above_ms: above } = histogram;
  const top = edges[edges.length - 1];
  const binWidth = edges[1] - edges[0];
  const xMax = top + binWidth * 1.5; // room for the "beyond" bar
  const x = (ms) => PAD.left + (ms / xMax) * PLOT_W;
  const biggest = Math.max(1, above, ...counts);
  // a log scale: a single late step must stay visible beside hundreds on time
  const scale = (c) => Math.log10(1 + c) / Math.log10(1 + biggest);
  const y = (c) => PAD.top + PLOT_H - scale(c) * PLOT_H;
  const steps = counts.reduce((a, b) => a + b, 0) + above + histogram.unanswered;
  const summary =
    `policy latency of ${steps} steps: budget ${budget} ms, ${histogram.over_budget} over budget, ` +
    `${above} beyond ${top} ms, ${histogram.unanswered} unanswered`;
  const root = chartRoot(id, summary);
  root.dataset.budgetMs = String(budget);
  root.dataset.steps = String(steps);
  const yTicks = [0, 1, 10, 100, 1000, 10000, 100000].filter((c) => c <= biggest);
  // the range's end is labelled by the beyond bar (">20"), not as a tick of its own
  const xTicks = niceTicks(0, top).filter((v) => v < top);
  frame(root, xTicks, yTicks, x, y, "policy answer time [ms]", "steps (log scale)");
  const bars = svg("g", { class: "bars" });
  const bar = (from, to, count, late, extra, text) => {
    const rect = svg(
      "rect",
      {
        x: x(from) + 0.5,
        y: y(count),
        width: Math.max(0.5, x(to) - x(from) - 1),
        height: Math.max(0, PAD.top + PLOT_H - y(count)),
        class: `bar${late ? " late" : ""}${extra ? ` ${extra}` : ""}`,
        "data-count": count,
        "data-from-ms": from,
        "data-to-ms": to,
      },
      svg("title", {}, `${text}: ${count} steps${late ? " (late)" : ""}`),
    );
    bars.append(rect);
    if (count > 0) {
      bars.append(svg("text", { x: (x(from) + x(to)) / 2, y: y(count) - 3, class: "bar-count" }, String(count)));
    }
  };
  counts.forEach((count, i) => {
    bar(edges[i], edges[i + 1], count, edges[i] >= budget, "", `${edges[i]}–${edges[i + 1]} ms`);
  });
  bar(top + binWidth * 0.25, top + binWidth * 1.25, above, true, "beyond", `beyond ${top} ms`);
  root.append(
    bars,
    svg("line", {
      x1: x(budget),
      x2: x(budget),
      y1: PAD.top - 4,
      y2: PAD.top + PLOT_H,
      class: "budget-line",
      "data-budget-ms": budget,
    }),
    svg("text", { x: x(budget) + 4, y: PAD.top + 6, class: "budget-label" }, `budget ${budget} ms`),
    svg("text", { x: x(top + binWidth * 0.75), y: HEIGHT - PAD.bottom + 16, class: "tick tick-x" }, `>${label(top)}`),
  );
  return h("figure", { class: "histogram" }, root);
}
