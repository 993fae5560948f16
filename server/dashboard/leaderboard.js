// The leaderboard page, for everyone signed in: pick a board (task, dataset, robot set),
// a metric and whom the best must beat for a star; see the board (algorithms ranked),
// its per-robot view, the task's table (datasets × algorithms), the three plots and the
// exports. All of it is GET {API}/leaderboards/...; the plots and the exports need the
// token, so they are fetched with it and shown or saved through blob URLs.
//
// The choice lives in the page's query string (?task=&dataset=&robot_set=&metric=&
// comparison=), so a board can be linked. No comparison there means the server's
// default for the task (the paper's: all others on Push, the second best on Lift).

import { API, api, explain, fill, h, loginBar } from "./common.js";

// As the server formats its exports (server/leaderboard_export.py): success rates with
// two decimals, returns with none, normalised values with two.
const DECIMALS = { success: 2, return: 0 };
const NORMALISED_DECIMALS = 2;
const METRIC_HEADERS = { success: "Success rate", return: "Return" };
const COMPARED_WITH = { "all-others": "all other algorithms", "second-best": "the second best" };
// The star thresholds of server/leaderboard_stats.py (ONE_STAR_P, TWO_STARS_P).
const ONE_STAR_P = 0.05;
const TWO_STARS_P = 0.01;
const MISSING = "–";
// A campaign's robots when it names no robot set (benchmark_api.STANDARD_ROBOT_SET): the
// board shown first, before a hold-out set.
const STANDARD_ROBOT_SET = "standard";
const EXPORTS = [
  { format: "csv", label: "CSV" },
  { format: "markdown", label: "Markdown" },
  { format: "latex", label: "LaTeX" },
];
const PLOTS = [
  { id: "momentary-success", board: true, alt: "momentary success over an episode, one line per algorithm" },
  { id: "success-per-robot", board: true, alt: "the metric per robot, one bar per algorithm" },
  { id: "normalised", board: false, alt: "normalised performance per algorithm over the task's datasets" },
];

const $ = (id) => document.getElementById(id);

const page = {
  index: [],
  // a newer load makes an older one's late answers void
  generation: 0,
  plotUrls: [],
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

/**
 * As the exports' format_number (Python's f"{value:.{decimals}f}"): a fixed number of
 * decimals, no sign on a zero. Both round the exact binary value; they differ on an
 * exact tie only (0.125 to 2 decimals), which toFixed rounds up and Python to even.
 */
function formatNumber(value, decimals) {
  const sign = value < 0 ? "-" : "";
  const magnitude = Math.abs(value);
  let text = magnitude.toFixed(decimals);
  // 25 more digits tell a tie from a near one for any value of a leaderboard
  const long = magnitude.toFixed(decimals + 25);
  const cut = long.length - 25;
  if (/^50*$/.test(long.slice(cut))) {
    const down = long.slice(0, decimals ? cut : cut - 1); // without a bare "."
    const lastDigit = Number(down[down.length - 1]);
    text = lastDigit % 2 === 0 ? down : (Number(down) + 10 ** -decimals).toFixed(decimals);
  }
  return sign && Number(text) !== 0 ? sign + text : text;
}

/** The seeds the mean is over: "5", or "3/5" when only 3 of the 5 have results
 * (LeaderboardRow.seeds_text in benchmark_api.py). */
function seedsText(row) {
  const withValues = row.cell.values.length;
  return withValues === row.n_seeds ? String(withValues) : `${withValues}/${row.n_seeds}`;
}

function optional(value, decimals) {
  return typeof value === "number" ? formatNumber(value, decimals) : MISSING;
}

function formatP(p) {
  return p < 0.001 ? p.toExponential(2) : p.toFixed(4);
}

/** How the numbers were made, in the exports' wording (method_note). */
function methodNote(ddof, comparison) {
  return (
    `mean ± std over seeds (ddof=${ddof}); * p < ${ONE_STAR_P}, ** p < ${TWO_STARS_P}, ` +
    `Welch's t-test against ${COMPARED_WITH[comparison] || comparison}`
  );
}

/** A cell of mean ± std: bold for the best, its stars after it, the p-value as a tooltip. */
function cellNode(cell, decimals, comparison, attrs = {}) {
  if (!cell || typeof cell.mean !== "number") {
    return h("td", { class: "num cell no-value", ...attrs }, MISSING);
  }
  let text = formatNumber(cell.mean, decimals);
  if (typeof cell.std === "number") text += ` ± ${formatNumber(cell.std, decimals)}`;
  const tip = [];
  if (typeof cell.p_value === "number") {
    tip.push(`Welch's t-test against ${COMPARED_WITH[comparison] || comparison}: p = ${formatP(cell.p_value)}`);
  } else if (cell.bold) {
    tip.push("no t-test (fewer than 2 seeds on a side, or nothing to compare with)");
  }
  tip.push(`${cell.values.length} seeds: ${cell.values.map((v) => formatNumber(v, decimals + 2)).join(", ")}`);
  return h(
    "td",
    {
      class: `num cell${cell.bold ? " best" : ""}`,
      title: tip.join("\n"),
      dataset: {
        mean: String(cell.mean),
        std: cell.std === null ? "" : String(cell.std),
        bold: String(cell.bold),
        stars: String(cell.stars),
        pValue: cell.p_value === null ? "" : String(cell.p_value),
      },
      ...attrs,
    },
    cell.bold ? h("strong", { class: "value" }, text) : h("span", { class: "value" }, text),
    cell.stars ? h("span", { class: "stars" }, "*".repeat(cell.stars)) : null,
  );
}

// -- the choice -----------------------------------------------------------------------

function unique(values) {
  return [...new Set(values)];
}

function options(select, values, wanted, preferred) {
  fill(
    select,
    values.map((value) => h("option", { value }, value)),
  );
  const fallback = values.includes(preferred) ? preferred : values[0] || "";
  select.value = values.includes(wanted) ? wanted : fallback;
}

/** Fill the selects from the index, keeping what is asked for where it exists. */
function choose(wanted) {
  const tasks = unique(page.index.map((e) => e.task));
  options($("task"), tasks, wanted.task);
  const ofTask = page.index.filter((e) => e.task === $("task").value);
  options($("dataset"), unique(ofTask.map((e) => e.dataset)), wanted.dataset);
  const ofDataset = ofTask.filter((e) => e.dataset === $("dataset").value);
  options($("robot-set"), unique(ofDataset.map((e) => e.robot_set)), wanted.robot_set, STANDARD_ROBOT_SET);
  if (wanted.metric in DECIMALS) $("metric").value = wanted.metric;
  $("comparison").value = wanted.comparison in COMPARED_WITH ? wanted.comparison : "";
}

function current() {
  return {
    task: $("task").value,
    dataset: $("dataset").value,
    robot_set: $("robot-set").value,
    metric: $("metric").value,
    comparison: $("comparison").value,
  };
}

function fromUrl() {
  const params = new URLSearchParams(location.search);
  return Object.fromEntries(["task", "dataset", "robot_set", "metric", "comparison"].map((k) => [k, params.get(k)]));
}

function query(choice, { comparison = true, extra = {} } = {}) {
  const params = new URLSearchParams({ robot_set: choice.robot_set, metric: choice.metric, ...extra });
  if (comparison && choice.comparison) params.set("comparison", choice.comparison);
  return `?${params}`;
}

function boardPath(choice) {
  return `${API}/leaderboards/${encodeURIComponent(choice.task)}/${encodeURIComponent(choice.dataset)}`;
}

function taskPath(choice) {
  return `${API}/leaderboards/${encodeURIComponent(choice.task)}`;
}

// -- loading --------------------------------------------------------------------------

async function start() {
  try {
    page.index = await api(`${API}/leaderboards`);
  } catch (error) {
    failed(error, "Listing the leaderboards");
    return;
  }
  const count = page.index.length;
  $("boards-count").textContent = `(${count} board${count === 1 ? "" : "s"})`;
  $("no-boards").classList.toggle("hidden", count > 0);
  if (!count) {
    clear();
    return;
  }
  choose(fromUrl());
  await load();
}

function clear() {
  page.generation += 1;
  for (const id of ["board-section", "per-robot-section", "task-section", "plots-section"]) {
    $(id).classList.add("hidden");
  }
  revokePlots();
}

async function load() {
  const choice = current();
  if (!choice.task || !choice.dataset) return;
  const generation = ++page.generation;
  const url = new URL(location.href);
  url.search = new URLSearchParams(
    Object.entries(choice).filter(([key, value]) => value && !(key === "metric" && value === "success")),
  ).toString();
  history.replaceState(null, "", url);
  document.body.dataset.loading = "true";
  let board;
  let table;
  try {
    [board, table] = await Promise.all([
      api(boardPath(choice) + query(choice)),
      api(taskPath(choice) + query(choice)),
    ]);
  } catch (error) {
    if (generation === page.generation) {
      delete document.body.dataset.loading;
      failed(error, `Loading the leaderboard ${choice.task} / ${choice.dataset}`);
    }
    return;
  }
  if (generation !== page.generation) return;
  hideMessage();
  $("comparison-default").textContent = choice.comparison
    ? "the task's default"
    : `the task's default (${COMPARED_WITH[board.comparison] || board.comparison})`;
  renderBoard(board, choice);
  renderPerRobot(board);
  renderTaskTable(table, choice);
  delete document.body.dataset.loading;
  document.body.dataset.loaded = String(generation);
  await loadPlots(choice, generation);
}

// -- the board: rows are algorithms ---------------------------------------------------

function renderBoard(board, choice) {
  const decimals = DECIMALS[board.metric];
  fill($("board-title"), `${board.task} / ${board.dataset}`, h("span", { class: "count" }, ` on robot set ${board.robot_set}`));
  fill(
    document.querySelector("#board thead"),
    h(
      "tr",
      {},
      h("th", { class: "num" }, "#"),
      h("th", {}, "Algorithm"),
      h("th", { class: "num" }, `${METRIC_HEADERS[board.metric]} (mean ± std)`),
      h("th", { class: "num", title: "mean / data" }, "Normalised"),
      h("th", { class: "num", title: "seeds with results" }, "Seeds"),
      h("th", { class: "num", title: "trials (seed × robot) whose job succeeded" }, "Trials counted"),
      h("th", { class: "num" }, "Failed"),
      h("th", { class: "num", title: "the robot stayed out of service" }, "Missing"),
      h("th", {}, "Campaign"),
    ),
  );
  const dataRow = h(
    "tr",
    { class: "data-row", id: "board-data" },
    h("td", {}),
    h("td", {}, "data"),
    h(
      "td",
      { class: "num", title: board.data_source || "no reference value", dataset: { value: board.data === null ? "" : String(board.data) } },
      optional(board.data, decimals),
    ),
    h("td", { colspan: 6, class: "muted" }, board.data_source ? `the dataset's own mean (${board.data_source})` : "no reference value for this dataset"),
  );
  // the server ranks them: the best mean first, algorithms without results last (unranked)
  const rows = board.rows.map((row, i) =>
    h(
      "tr",
      { class: row.cell.bold ? "best-row" : "", dataset: { algorithm: row.algorithm, rank: String(i + 1) } },
      h("td", { class: "num" }, typeof row.cell.mean === "number" ? String(i + 1) : MISSING),
      h("td", { class: "algorithm" }, row.algorithm),
      cellNode(row.cell, decimals, board.comparison, { "data-column": "metric" }),
      h(
        "td",
        { class: "num", dataset: { column: "normalised", value: row.normalised === null ? "" : String(row.normalised) } },
        optional(row.normalised, NORMALISED_DECIMALS),
      ),
      h("td", { class: "num", dataset: { column: "seeds" } }, seedsText(row)),
      h("td", { class: "num", dataset: { column: "counted" } }, String(row.n_counted)),
      h("td", { class: `num${row.n_failed ? " failed" : ""}`, dataset: { column: "failed" } }, String(row.n_failed)),
      h("td", { class: `num${row.n_missing ? " failed" : ""}`, dataset: { column: "missing" } }, String(row.n_missing)),
      h("td", { dataset: { column: "campaign" } }, row.campaign),
    ),
  );
  fill(document.querySelector("#board tbody"), dataRow, rows);
  $("board-method").textContent = methodNote(board.ddof, board.comparison);
  $("board-source").textContent =
    "A seed's value is the metric over the episodes of its counted trials; failed and missing trials are counted beside, never as zeros.";
  exportLinks($("board-downloads"), boardPath(choice), choice, "board");
  $("board-section").classList.remove("hidden");
}

// -- the per-robot view: algorithms × robots ------------------------------------------

function renderPerRobot(board) {
  const decimals = DECIMALS[board.metric];
  $("per-robot-title").textContent = `${METRIC_HEADERS[board.metric]} per robot`;
  fill(
    document.querySelector("#per-robot thead"),
    h("tr", {}, h("th", {}, "Algorithm"), board.robots.map((robot) => h("th", { class: "num" }, robot))),
  );
  fill(
    document.querySelector("#per-robot tbody"),
    board.rows.map((row) =>
      h(
        "tr",
        { dataset: { algorithm: row.algorithm } },
        h("td", { class: "algorithm" }, row.algorithm),
        board.robots.map((robot) => cellNode(row.per_robot[robot], decimals, board.comparison, { "data-robot": robot })),
      ),
    ),
  );
  $("per-robot-section").classList.remove("hidden");
}

// -- the task's table: rows are datasets ----------------------------------------------

function renderTaskTable(table, choice) {
  const decimals = DECIMALS[table.metric];
  fill($("task-title"), `${table.task}: every dataset`, h("span", { class: "count" }, ` on robot set ${table.robot_set}`));
  fill(
    document.querySelector("#task-table thead"),
    h(
      "tr",
      {},
      h("th", {}, "Dataset"),
      h("th", { class: "num" }, "data"),
      table.algorithms.map((name) => h("th", { class: "num" }, name)),
    ),
  );
  const rows = table.rows.map((row) =>
    h(
      "tr",
      { dataset: { dataset: row.dataset }, class: row.dataset === choice.dataset ? "chosen" : "" },
      h("td", {}, row.dataset),
      h("td", { class: "num", title: row.data_source || "no reference value", dataset: { column: "data" } }, optional(row.data, decimals)),
      table.algorithms.map((name) => cellNode(row.cells[name], decimals, table.comparison, { "data-algorithm": name })),
    ),
  );
  const normalised = h(
    "tr",
    { class: "normalised-row", id: "task-normalised" },
    h("td", {}, "normalised"),
    h("td", {}),
    table.algorithms.map((name) => {
      const value = table.normalised[name];
      const over = table.normalised_over[name] || 0;
      let text = optional(value, NORMALISED_DECIMALS);
      if (typeof value === "number" && over < table.rows.length) text += ` (${over}/${table.rows.length})`;
      return h(
        "td",
        {
          class: "num",
          title: `mean over ${over} of ${table.rows.length} datasets of mean / data`,
          dataset: { algorithm: name, value: value === null || value === undefined ? "" : String(value) },
        },
        text,
      );
    }),
  );
  fill(document.querySelector("#task-table tbody"), rows, normalised);
  $("task-method").textContent =
    `${methodNote(table.ddof, table.comparison)}; bold and stars within each dataset; ` +
    "normalised is the mean over datasets of mean / data, (k/n) where only k of the n datasets have both";
  exportLinks($("task-downloads"), taskPath(choice), choice, "task");
  $("task-section").classList.remove("hidden");
}

// -- exports --------------------------------------------------------------------------

function filenameOf(response, fallback) {
  const disposition = response.headers.get("content-disposition") || "";
  const match = disposition.match(/filename="([^"]+)"/);
  return match ? match[1] : fallback;
}

/** Save an export (it needs the token, so no plain link can fetch it). */
async function saveExport(path, fallback) {
  const response = await api(path, { raw: true });
  const url = URL.createObjectURL(await response.blob());
  const link = h("a", { href: url, download: filenameOf(response, fallback), class: "hidden" });
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

function exportLinks(container, path, choice, kind) {
  fill(
    container,
    EXPORTS.map(({ format, label }) => {
      const href = path + query(choice, { extra: { format } });
      return h(
        "a",
        {
          href,
          class: "download",
          dataset: { format, kind },
          onclick: (event) => {
            event.preventDefault();
            saveExport(href, `${kind}.${format}`).catch((error) => failed(error, `Exporting ${label}`));
          },
        },
        label,
      );
    }),
  );
}

// -- plots ----------------------------------------------------------------------------

function revokePlots() {
  for (const url of page.plotUrls) URL.revokeObjectURL(url);
  page.plotUrls = [];
}

async function loadPlots(choice, generation) {
  $("plots-section").classList.remove("hidden");
  $("figure-success-per-robot").querySelector("figcaption").textContent =
    `${METRIC_HEADERS[choice.metric]} per robot (mean ± std over seeds)`;
  const fetched = await Promise.all(
    PLOTS.map(async (plot) => {
      const base = plot.board ? boardPath(choice) : taskPath(choice);
      try {
        const response = await api(`${base}/plots/${plot.id}.png${query(choice, { comparison: false })}`, { raw: true });
        return { plot, blob: await response.blob() };
      } catch (error) {
        return { plot, error };
      }
    }),
  );
  if (generation !== page.generation) return;
  revokePlots();
  for (const { plot, blob, error } of fetched) {
    const box = $(`figure-${plot.id}`).querySelector(".plot-box");
    if (error) {
      if (error.status === 401) login.expired(error);
      fill(box, h("p", { class: "error-text" }, explain(error, `Loading the plot ${plot.id}`)));
      continue;
    }
    const url = URL.createObjectURL(blob);
    page.plotUrls.push(url);
    fill(box, h("img", { src: url, alt: plot.alt, id: `plot-${plot.id}`, class: "plot" }));
  }
}

// -- the controls ---------------------------------------------------------------------

for (const id of ["task", "dataset", "robot-set"]) {
  $(id).addEventListener("change", () => {
    choose(current());
    load();
  });
}
for (const id of ["metric", "comparison"]) $(id).addEventListener("change", () => load());
$("refresh").addEventListener("click", () => start());
$("chooser").addEventListener("submit", (event) => event.preventDefault());
