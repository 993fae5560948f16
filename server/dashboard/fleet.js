// The fleet view: robots, alerts, queue per user, running jobs and recent failures,
// live from GET {API}/dashboard/events (an EventSource with a short-lived ticket),
// and the operators' actions on robots and alerts.

import {
  API,
  ApiError,
  api,
  badge,
  explain,
  fill,
  getToken,
  h,
  localTime,
  loginBar,
  progressBar,
  sparkline,
  timeAgo,
} from "./common.js";

const ACTIONS = [
  { action: "drain", label: "Drain", title: "finish the current job, take no new one" },
  { action: "resume", label: "Resume", title: "back in service (runs the self-test first if deactivated)" },
  { action: "deactivate", label: "Deactivate", title: "take out of service now" },
  { action: "selftest", label: "Self-test", title: "run the self-test" },
];
const RECONNECT_MS = 2000;
const ALERTS_FALLBACK_MS = 5000;

const view = {
  me: null,
  source: null,
  reconnectTimer: null,
  rows: new Map(),
  snapshot: null,
  alertsFetchedAt: 0,
};

const $ = (id) => document.getElementById(id);

const login = loginBar($("login"), { onLogin: start, onLogout: stop });

function start(me) {
  view.me = me;
  document.body.classList.toggle("is-operator", me.operator);
  const note = $("scope-note");
  if (me.operator) {
    note.classList.add("hidden");
  } else {
    note.textContent =
      "You are logged in as a researcher: you see the robots and your own jobs. " +
      "Alerts, other users' jobs and robot actions need an operator token.";
    note.classList.remove("hidden");
  }
  connect();
}

function stop() {
  view.me = null;
  closeSource();
  document.body.classList.remove("is-operator");
  setLive("off", "offline");
  for (const id of ["fleet", "queue", "running", "failures", "queued"]) {
    fill(document.querySelector(`#${id} tbody`));
  }
  view.rows.clear();
  fill($("alerts"), h("p", { class: "empty" }, "—"));
}

function closeSource() {
  clearTimeout(view.reconnectTimer);
  if (view.source) view.source.close();
  view.source = null;
}

function setLive(kind, text) {
  const live = $("live");
  live.className = `live ${kind}`;
  live.textContent = text;
}

async function connect() {
  closeSource();
  if (!getToken()) return;
  let ticket;
  try {
    ticket = await api(`${API}/dashboard/ticket`, { method: "POST" });
  } catch (error) {
    if (error.status === 401) {
      login.expired(error);
      return;
    }
    setLive("error", "not connected");
    showMessage(explain(error, "Connecting to the live stream"), "error");
    view.reconnectTimer = setTimeout(connect, RECONNECT_MS * 2);
    return;
  }
  const source = new EventSource(ticket.url);
  view.source = source;
  setLive("connecting", "connecting…");
  source.addEventListener("snapshot", (event) => {
    setLive("on", "live");
    render(JSON.parse(event.data));
  });
  source.addEventListener("end", (event) => {
    source.close();
    const reason = JSON.parse(event.data || "{}").reason;
    if (reason === "unauthorized") login.expired(new ApiError(401, "the token was revoked", "stream"));
    else connect();
  });
  source.addEventListener("error", () => {
    // A closed connection or a refused (expired) ticket: a new ticket, a new stream.
    if (view.source !== source) return;
    source.close();
    setLive("error", "reconnecting…");
    view.reconnectTimer = setTimeout(connect, RECONNECT_MS);
  });
}

// -- messages -------------------------------------------------------------------------

function showMessage(text, kind) {
  const box = $("action-message");
  box.textContent = text;
  box.className = `action-message ${kind}`;
  box.dataset.kind = kind;
}

// -- rendering ------------------------------------------------------------------------

function render(snapshot) {
  view.snapshot = snapshot;
  const now = Date.now();
  renderRobots(snapshot.robots, now);
  renderQueue(snapshot.queue);
  renderJobs($("running"), snapshot.running, runningRow);
  $("running-count").textContent = `(${snapshot.running.length})`;
  renderJobs($("failures"), snapshot.failures, failureRow);
  const queued = $("queued-section");
  if (snapshot.queued) {
    queued.classList.remove("hidden");
    renderJobs($("queued"), snapshot.queued, queuedRow);
  } else {
    queued.classList.add("hidden");
  }
  if (snapshot.scope === "fleet") {
    if (Array.isArray(snapshot.alerts)) renderAlerts(snapshot.alerts, null);
    else alertsFallback();
  }
  $("updated").textContent = `updated ${new Date(snapshot.at).toLocaleTimeString()} · ${snapshot.scope} view · ${snapshot.user.name}`;
  document.body.dataset.updated = snapshot.at;
}

function robotRow(name) {
  let row = view.rows.get(name);
  if (row) return row;
  const cells = {};
  const tr = h("tr", { dataset: { robot: name } });
  for (const key of ["name", "state", "job", "selftest", "history", "heartbeat"]) {
    cells[key] = h("td", { class: `col-${key}` });
    tr.append(cells[key]);
  }
  // The buttons are made once and kept: a click never lands on a re-rendered button.
  cells.actions = h(
    "td",
    { class: "col-actions operator-only" },
    ACTIONS.map(({ action, label, title }) =>
      h(
        "button",
        {
          type: "button",
          class: `action action-${action}`,
          title,
          dataset: { action, robot: name },
          onclick: (event) => act(name, action, event.currentTarget),
        },
        label,
      ),
    ),
  );
  tr.append(cells.actions);
  row = { tr, cells };
  view.rows.set(name, row);
  return row;
}

function renderRobots(robots, now) {
  const tbody = document.querySelector("#fleet tbody");
  const seen = new Set();
  robots.forEach((robot, index) => {
    seen.add(robot.name);
    const { tr, cells } = robotRow(robot.name);
    if (tbody.children[index] !== tr) tbody.insertBefore(tr, tbody.children[index] || null);
    tr.dataset.state = robot.state;
    fill(cells.name, h("strong", {}, robot.name), h("div", { class: "muted" }, robot.backend));
    fill(
      cells.state,
      badge(robot.state),
      robot.state_reason ? h("div", { class: "muted reason", title: robot.state_reason }, robot.state_reason) : null,
      robot.state_changed_by
        ? h("div", { class: "muted" }, `by ${robot.state_changed_by}, ${timeAgo(robot.state_changed_at, now)}`)
        : null,
    );
    const job = robot.current_job;
    if (job) {
      fill(
        cells.job,
        h("a", { href: `/dashboard/jobs/${job.id}`, class: "job-link" }, `#${job.id}`),
        ` ${job.user} · `,
        badge(job.state),
        progressBar(job.progress, job.state),
      );
    } else if (robot.current_job_id) {
      fill(cells.job, h("span", { class: "muted" }, `job #${robot.current_job_id}`));
    } else {
      fill(cells.job, h("span", { class: "muted" }, "—"));
    }
    const test = robot.last_self_test;
    fill(
      cells.selftest,
      test
        ? h(
            "span",
            { class: test.passed ? "passed" : "failed", title: test.summary },
            test.passed ? "✓ passed" : "✗ failed",
            h("div", { class: "muted" }, timeAgo(test.at, now)),
            test.passed ? null : h("div", { class: "muted reason" }, test.summary),
          )
        : h("span", { class: "muted" }, "none yet"),
    );
    fill(
      cells.history,
      robot.self_tests
        ? sparkline(robot.self_tests, { label: "max joint error (reach_pose_*)" })
        : h("span", { class: "muted" }, "operators only"),
    );
    fill(cells.heartbeat, timeAgo(robot.last_heartbeat_at, now));
  });
  for (const [name, row] of view.rows) {
    if (!seen.has(name)) {
      row.tr.remove();
      view.rows.delete(name);
    }
  }
  $("robots-count").textContent = `(${robots.length})`;
}

function renderQueue(queue) {
  const tbody = document.querySelector("#queue tbody");
  if (!queue.length) {
    fill(tbody, h("tr", {}, h("td", { colspan: 5, class: "empty" }, "nobody is waiting")));
    return;
  }
  fill(
    tbody,
    queue.map((entry) =>
      h(
        "tr",
        { dataset: { user: entry.user } },
        h("td", {}, entry.user),
        h("td", { class: "num" }, entry.queued),
        h("td", { class: "num" }, entry.dispatched),
        h("td", { class: "num" }, entry.running),
        h(
          "td",
          {},
          entry.next_job_id
            ? [
                h("a", { href: `/dashboard/jobs/${entry.next_job_id}` }, `#${entry.next_job_id}`),
                ` position ${entry.next_position ?? "?"}, waiting since ${timeAgo(entry.waiting_since)}`,
              ]
            : "—",
        ),
      ),
    ),
  );
}

function renderJobs(table, jobs, makeRow) {
  const tbody = table.querySelector("tbody");
  const columns = table.querySelectorAll("thead th").length;
  if (!jobs.length) {
    fill(tbody, h("tr", {}, h("td", { colspan: columns, class: "empty" }, "none")));
    return;
  }
  fill(tbody, jobs.map(makeRow));
}

const jobLink = (job) => h("a", { href: `/dashboard/jobs/${job.id}` }, `#${job.id}`);

function runningRow(job) {
  return h(
    "tr",
    { dataset: { job: job.id } },
    h("td", {}, jobLink(job)),
    h("td", {}, job.user),
    h("td", {}, job.robot || "—"),
    h("td", {}, badge(job.state)),
    h("td", {}, progressBar(job.progress, job.state)),
  );
}

function failureRow(job) {
  return h(
    "tr",
    { dataset: { job: job.id } },
    h("td", {}, jobLink(job)),
    h("td", {}, job.user),
    h("td", {}, job.robot || "—"),
    h("td", {}, badge(job.state)),
    h("td", { class: "num" }, job.host_errors),
    h("td", { title: localTime(job.state_changed_at) }, timeAgo(job.state_changed_at)),
    h("td", { class: "error-text", title: job.error || "" }, job.error || ""),
  );
}

function queuedRow(job) {
  return h(
    "tr",
    { dataset: { job: job.id } },
    h("td", {}, jobLink(job)),
    h("td", {}, job.task),
    h("td", {}, localTime(job.created_at)),
  );
}

// -- alerts ---------------------------------------------------------------------------

function pick(object, ...keys) {
  for (const key of keys) {
    if (object[key] !== undefined && object[key] !== null && object[key] !== "") return object[key];
  }
  return null;
}

async function alertsFallback() {
  // A server whose snapshots carry no alerts: ask the alerts endpoint now and then.
  if (Date.now() - view.alertsFetchedAt < ALERTS_FALLBACK_MS) return;
  view.alertsFetchedAt = Date.now();
  try {
    const answer = await api(`${API}/alerts?open=true`);
    renderAlerts(Array.isArray(answer) ? answer : answer.data || [], null);
  } catch (error) {
    renderAlerts([], explain(error, "Loading the alerts"));
  }
}

function alertText(alert) {
  const what = pick(alert, "message", "summary", "text", "detail");
  return typeof what === "string" ? what : JSON.stringify(what ?? alert.details ?? alert);
}

function deliveryText(deliveries) {
  // Every channel's status; a failed or retrying delivery is what an operator must see.
  return (deliveries || []).map((d) =>
    h(
      "span",
      { class: `delivery delivery-${d.status}`, title: d.last_error || "" },
      `${d.channel}: ${d.status}${d.attempts > 1 ? ` (${d.attempts} attempts)` : ""}${d.last_error ? ` — ${d.last_error}` : ""}`,
    ),
  );
}

function renderAlerts(alerts, problem) {
  const box = $("alerts");
  $("alerts-count").textContent = problem ? "" : `(${alerts.length})`;
  if (problem) {
    fill(box, h("p", { class: "error-text", id: "alerts-error" }, problem));
    return;
  }
  if (!alerts.length) {
    fill(box, h("p", { class: "empty" }, "no open alerts"));
    return;
  }
  fill(
    box,
    h(
      "ul",
      { class: "alerts" },
      alerts.map((alert) => {
        const robot = pick(alert, "robot", "robot_name");
        const kind = pick(alert, "kind", "type", "category", "reason");
        const at = pick(alert, "last_seen_at", "updated_at", "created_at", "opened_at");
        const job = pick(alert, "job_id");
        const count = pick(alert, "count", "occurrences");
        return h(
          "li",
          { class: "alert", dataset: { alert: alert.id } },
          h(
            "div",
            { class: "alert-head" },
            h("strong", {}, robot ?? "cluster"),
            kind ? h("span", { class: "badge alert-kind" }, kind) : null,
            at ? h("span", { class: "muted" }, ` ${timeAgo(at)}`) : null,
            alert.resolved_at ? h("span", { class: "badge state-idle" }, "resolved") : null,
            count && count > 1 ? h("span", { class: "muted" }, ` ×${count}`) : null,
            job ? [" · job ", h("a", { href: `/dashboard/jobs/${job}` }, `#${job}`)] : null,
            h(
              "button",
              {
                type: "button",
                class: "ack",
                dataset: { alert: alert.id },
                onclick: (event) => ack(alert.id, event.currentTarget),
              },
              "Ack",
            ),
          ),
          alert.title ? h("div", { class: "alert-title" }, alert.title) : null,
          h("div", { class: "alert-text" }, alertText(alert)),
          alert.deliveries && alert.deliveries.length
            ? h("div", { class: "deliveries muted" }, deliveryText(alert.deliveries))
            : null,
        );
      }),
    ),
  );
}

// -- actions --------------------------------------------------------------------------

async function act(robot, action, button) {
  const reason = $("action-reason").value.trim();
  // drain and deactivate record a reason; resume and selftest take no body
  const takesReason = action === "drain" || action === "deactivate";
  const body = takesReason ? { reason: reason || `${action} from the dashboard` } : undefined;
  button.disabled = true;
  showMessage(`${action} ${robot}…`, "pending");
  try {
    const answer = await api(`${API}/robots/${encodeURIComponent(robot)}/${action}`, {
      method: "POST",
      body,
    });
    const state = answer && (answer.state || (answer.robot && answer.robot.state));
    const detail = answer && (answer.summary || answer.message || answer.detail);
    showMessage(
      `${action} ${robot}: done${state ? ` — the robot is ${state}` : ""}${detail ? ` (${detail})` : ""}`,
      "ok",
    );
    if (state) {
      const row = view.rows.get(robot);
      if (row) {
        row.tr.dataset.state = state;
        fill(row.cells.state, badge(state));
      }
    }
  } catch (error) {
    showMessage(explain(error, `${action} ${robot}`), "error");
  } finally {
    button.disabled = false;
  }
}

async function ack(id, button) {
  button.disabled = true;
  try {
    await api(`${API}/alerts/${encodeURIComponent(id)}/ack`, { method: "POST" });
    showMessage(`alert ${id} acknowledged`, "ok");
    button.closest("li").remove();
    view.alertsFetchedAt = 0;
  } catch (error) {
    showMessage(explain(error, `Acknowledging alert ${id}`), "error");
    button.disabled = false;
  }
}
