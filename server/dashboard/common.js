// Shared by the dashboard pages: the token, API calls, error messages, DOM helpers,
// and the inline-SVG sparkline. Plain ES module, no build step.
//
// Every value from the server goes into the page through textContent or an attribute,
// never parsed as HTML: job errors and self-test summaries are not trusted text.

/** Where the server's API lives (its API_PREFIX, policy_interface/protocol/names.py). */
export const API = "/api/v1";
const TOKEN_KEY = "trifinger-cluster.token";
const SVG_NS = "http://www.w3.org/2000/svg";

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function setToken(token) {
  sessionStorage.setItem(TOKEN_KEY, token);
}

export function clearToken() {
  sessionStorage.removeItem(TOKEN_KEY);
}

export class ApiError extends Error {
  constructor(status, detail, path) {
    super(`${status}: ${detail}`);
    this.status = status;
    this.detail = detail;
    this.path = path;
  }
}

function detailOf(body, fallback) {
  if (body && body.detail !== undefined) {
    return typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail);
  }
  return fallback;
}

/** fetch() with the stored token; JSON in and out; throws ApiError on a non-2xx answer. */
export async function api(path, { method = "GET", body, raw = false } = {}) {
  const headers = {};
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  const init = { method, headers };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (error) {
    throw new ApiError(0, `the server cannot be reached (${error.message})`, path);
  }
  if (!response.ok) {
    let parsed = null;
    try {
      parsed = await response.json();
    } catch {
      parsed = null;
    }
    throw new ApiError(response.status, detailOf(parsed, response.statusText), path);
  }
  if (raw) return response;
  if (response.status === 204) return null;
  const type = response.headers.get("content-type") || "";
  return type.includes("json") ? response.json() : response.text();
}

/** A sentence for a failed call, with what to do about it. */
export function explain(error, what = "the request") {
  if (!(error instanceof ApiError)) return `${what} failed: ${error.message || error}`;
  switch (error.status) {
    case 0:
      return `${what} failed: ${error.detail}`;
    case 401:
      return `${what} refused (401 Unauthorized): the token is missing, mistyped or revoked — log in again. (${error.detail})`;
    case 403:
      return `${what} refused (403 Forbidden): this needs an operator token. (${error.detail})`;
    case 404:
      return `${what} failed (404 Not Found): ${error.detail}`;
    case 409:
      return `${what} refused (409 Conflict): ${error.detail}`;
    default:
      return `${what} failed (${error.status}): ${error.detail}`;
  }
}

/** h("a", {href: "/x", class: "c", onclick: fn}, "text", child) */
export function h(tag, attrs = {}, ...children) {
  const element = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") element.className = value;
    else if (key === "dataset") Object.assign(element.dataset, value);
    else if (key.startsWith("on") && typeof value === "function") {
      element.addEventListener(key.slice(2), value);
    } else if (value === true) element.setAttribute(key, "");
    else element.setAttribute(key, String(value));
  }
  append(element, children);
  return element;
}

function append(element, children) {
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    element.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

export function svg(tag, attrs = {}, ...children) {
  const element = document.createElementNS(SVG_NS, tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value !== undefined && value !== null) element.setAttribute(key, String(value));
  }
  append(element, children);
  return element;
}

export function fill(container, ...children) {
  container.replaceChildren();
  append(container, children);
}

export function timeAgo(iso, now = Date.now()) {
  if (!iso) return "never";
  const seconds = Math.max(0, Math.round((now - Date.parse(iso)) / 1000));
  if (seconds < 90) return `${seconds} s ago`;
  if (seconds < 90 * 60) return `${Math.round(seconds / 60)} min ago`;
  if (seconds < 36 * 3600) return `${Math.round(seconds / 3600)} h ago`;
  return `${Math.round(seconds / 86400)} d ago`;
}

export function localTime(iso) {
  return iso ? new Date(iso).toLocaleString() : "—";
}

export function badge(state) {
  return h("span", { class: `badge state-${state}`, "data-state": state }, state);
}

/** A <progress> bar and its text, from a snapshot's or a job's progress. */
export function progressBar(progress, state) {
  const fraction =
    progress.fraction !== undefined
      ? progress.fraction
      : progress.episode > 0 && progress.n_episodes > 0
        ? Math.min(
            1,
            (progress.episode - 1 + (progress.episode_length ? progress.step / progress.episode_length : 0)) /
              progress.n_episodes,
          )
        : state === "succeeded"
          ? 1
          : 0;
  const label =
    progress.episode > 0
      ? `episode ${progress.episode}/${progress.n_episodes}, step ${progress.step}/${progress.episode_length || "?"}`
      : `${progress.n_episodes} episodes`;
  return h(
    "span",
    { class: "progress" },
    h("progress", { max: 1, value: fraction.toFixed(4), title: label }),
    h("span", { class: "progress-text" }, `${Math.round(fraction * 100)}% · ${label}`),
  );
}

/**
 * An inline-SVG sparkline of self-test values over time.
 * points: [{value, threshold, passed, at}], oldest first; value may be null.
 */
export function sparkline(points, { width = 140, height = 30, unit = "rad", label = "value" } = {}) {
  const usable = points.filter((p) => typeof p.value === "number");
  const root = svg("svg", {
    class: "sparkline",
    width,
    height,
    viewBox: `0 0 ${width} ${height}`,
    role: "img",
    "data-points": usable.length,
  });
  if (usable.length === 0) {
    root.append(svg("text", { x: 2, y: height / 2 + 4, class: "spark-empty" }, "no self-tests"));
    root.setAttribute("aria-label", "no self-test history");
    return root;
  }
  const thresholds = usable.map((p) => p.threshold).filter((t) => typeof t === "number");
  const threshold = thresholds.length ? Math.min(...thresholds) : null;
  const values = usable.map((p) => p.value);
  const top = Math.max(...values, threshold ?? -Infinity) * 1.1 || 1;
  const pad = 3;
  const x = (i) => (usable.length === 1 ? width / 2 : pad + (i * (width - 2 * pad)) / (usable.length - 1));
  const y = (v) => height - pad - (Math.max(0, v) / top) * (height - 2 * pad);
  if (threshold !== null) {
    root.append(
      svg("line", { x1: 0, x2: width, y1: y(threshold), y2: y(threshold), class: "spark-threshold" }),
    );
  }
  root.append(
    svg("polyline", {
      points: usable.map((p, i) => `${x(i).toFixed(1)},${y(p.value).toFixed(1)}`).join(" "),
      class: "spark-line",
    }),
  );
  usable.forEach((p, i) => {
    const last = i === usable.length - 1;
    if (!p.passed || last) {
      root.append(
        svg(
          "circle",
          { cx: x(i), cy: y(p.value), r: last ? 2.5 : 2, class: p.passed ? "spark-last" : "spark-fail" },
          svg("title", {}, `${localTime(p.at)}: ${p.value.toPrecision(3)} ${unit}${p.passed ? "" : " (failed)"}`),
        ),
      );
    }
  });
  const latest = usable[usable.length - 1].value;
  const summary =
    `${label}: latest ${latest.toPrecision(3)} ${unit}` +
    (threshold !== null ? `, threshold ${threshold} ${unit}` : "") +
    `, ${usable.length} self-tests`;
  root.setAttribute("aria-label", summary);
  root.prepend(svg("title", {}, summary));
  return root;
}

/**
 * The login bar: a token form, or who is logged in and a log-out button.
 * onLogin(me) runs after a token checked out; onLogout() after logging out.
 */
export function loginBar(container, { onLogin, onLogout }) {
  const message = h("span", { class: "login-message", role: "alert", id: "login-message" });

  function showForm(text = "") {
    const input = h("input", {
      type: "password",
      id: "token-input",
      name: "token",
      autocomplete: "off",
      placeholder: "API token (tfc_…)",
      "aria-label": "API token",
    });
    const form = h(
      "form",
      {
        class: "login-form",
        id: "login-form",
        onsubmit: async (event) => {
          event.preventDefault();
          const token = input.value.trim();
          if (!token) return;
          setToken(token);
          await check();
        },
      },
      input,
      h("button", { type: "submit", id: "login-button" }, "Log in"),
    );
    message.textContent = text;
    fill(container, form, message);
  }

  async function check() {
    try {
      const me = await api(`${API}/dashboard/me`);
      message.textContent = "";
      fill(
        container,
        h(
          "span",
          { class: "who", id: "who" },
          "Logged in as ",
          h("strong", {}, me.name),
          ` (${me.role})`,
        ),
        h(
          "button",
          {
            type: "button",
            id: "logout-button",
            onclick: () => {
              clearToken();
              showForm("Logged out.");
              onLogout();
            },
          },
          "Log out",
        ),
        message,
      );
      onLogin(me);
      return me;
    } catch (error) {
      clearToken();
      showForm(explain(error, "Log-in"));
      onLogout();
      return null;
    }
  }

  function expired(error) {
    clearToken();
    showForm(explain(error, "Loading"));
    onLogout();
  }

  if (getToken()) check();
  else showForm("Enter an API token to see the cluster.");
  return { check, expired, showForm };
}

/** Saves a response body as a file (downloads need the token, so no plain link works). */
export async function download(path, filename) {
  const response = await api(path, { raw: true });
  const url = URL.createObjectURL(await response.blob());
  const link = h("a", { href: url, download: filename, class: "hidden" });
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}
