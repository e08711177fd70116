// The server's REST API: the token, requests, errors, and the connection monitor.
//
// Every request goes through `api`. A network failure (server down, cable out) marks the
// connection lost: the banner shows it, views show states as unknown, and /api/health is
// retried until the server answers again. A 401 ends the session (back to sign-in).

const TOKEN_KEY = "trackbench.token";
const USER_KEY = "trackbench.user";
const TIMEOUT_MS = 10000;
const RETRY_DELAYS_S = [1, 2, 3, 5];

export const API = "/api";

/** A refused request: `status` and the server's `detail` (a message or a list of errors). */
export class ApiError extends Error {
  constructor(status, detail) {
    super(ApiError.describe(status, detail));
    this.status = status;
    this.detail = detail;
  }

  static describe(status, detail) {
    if (Array.isArray(detail)) {
      return detail.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
    }
    return `${status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`;
  }

  /** The 422 list of {loc, msg} (empty for other errors). */
  get errors() {
    return Array.isArray(this.detail) ? this.detail : [];
  }
}

/** The server could not be reached at all. */
export class ConnectionLost extends Error {}

// --- the session -----------------------------------------------------------------------------

export const session = {
  get token() { return sessionStorage.getItem(TOKEN_KEY); },
  get user() {
    const text = sessionStorage.getItem(USER_KEY);
    return text ? JSON.parse(text) : null;
  },
  save(token, user) {
    sessionStorage.setItem(TOKEN_KEY, token);
    sessionStorage.setItem(USER_KEY, JSON.stringify(user));
  },
  clear() {
    sessionStorage.removeItem(TOKEN_KEY);
    sessionStorage.removeItem(USER_KEY);
  },
  /** True if the user's role is at least `role`. */
  can(role) {
    const rank = {viewer: 0, operator: 1, admin: 2};
    const user = this.user;
    return Boolean(user) && rank[user.role] >= rank[role];
  },
};

let onSignedOut = () => {};
export function whenSignedOut(handler) { onSignedOut = handler; }

export async function signIn(username, password) {
  const form = new URLSearchParams({username, password});
  const token = await api("POST", "/auth/token", {form, anonymous: true});
  sessionStorage.setItem(TOKEN_KEY, token.access_token);
  const user = await api("GET", "/auth/me");
  session.save(token.access_token, user);
  return user;
}

export async function signOut() {
  try { await api("POST", "/auth/revoke"); } catch { /* the token dies with the session */ }
  session.clear();
  onSignedOut();
}

// --- requests --------------------------------------------------------------------------------

/**
 * One API call. `body`: JSON; `form`: URLSearchParams; `query`: object of query parameters
 * (null values left out); `blob`: return the body as a Blob (downloads).
 */
export async function api(method, path, {body, form, query, blob, anonymous} = {}) {
  const url = new URL(API + path, location.origin);
  for (const [key, value] of Object.entries(query || {})) {
    if (value !== null && value !== undefined && value !== "") url.searchParams.set(key, value);
  }
  const headers = {};
  if (!anonymous && session.token) headers.Authorization = `Bearer ${session.token}`;
  let payload;
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  } else if (form) {
    payload = form;
  }
  let response;
  try {
    response = await fetch(url, {method, headers, body: payload,
                                 signal: AbortSignal.timeout(TIMEOUT_MS)});
  } catch (error) {
    connectionFailed();
    throw new ConnectionLost(`the server did not answer (${error.message})`);
  }
  connectionWorks();
  if (response.status === 401 && !anonymous) {
    session.clear();
    onSignedOut();
  }
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail; } catch { /* not JSON */ }
    throw new ApiError(response.status, detail);
  }
  if (blob) return response;
  if (response.status === 204) return null;
  return response.json();
}

/** Download an export (with the token, so not a plain link) as a file named by the server. */
export async function download(path, query) {
  const response = await api("GET", path, {query, blob: true});
  const disposition = response.headers.get("Content-Disposition") || "";
  const match = /filename="?([^";]+)"?/.exec(disposition);
  const name = match ? match[1] : path.split("/").pop();
  const url = URL.createObjectURL(await response.blob());
  const link = document.createElement("a");
  link.href = url;
  link.download = name;
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60000);
  return name;
}

/** ws:// URL of a run's live stream. */
// The token goes in the subprotocols, never in the URL (URLs end up in logs).
export function liveProtocols() {
  return ["trackbench", `bearer.${session.token || ""}`];
}

export function liveUrl(runId, params) {
  const url = new URL(`${API}/runs/${runId}/live`, location.origin);
  url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
  for (const [key, value] of Object.entries(params || {})) {
    if (value !== null && value !== undefined) url.searchParams.set(key, value);
  }
  return url.toString();
}

// --- the connection monitor ------------------------------------------------------------------

export const connection = {online: true, attempt: 0, lostAt: null, nextRetryAt: null};
const listeners = new Set();
let retryTimer = null;

/** Call `listener(online)` on every change; returns the unsubscribe function. */
export function onConnection(listener) {
  listeners.add(listener);
  return () => listeners.delete(listener);
}

function notify() {
  for (const listener of [...listeners]) {
    try { listener(connection.online); } catch (error) { console.error(error); }
  }
}

function connectionWorks() {
  if (connection.online) return;
  connection.online = true;
  connection.attempt = 0;
  connection.lostAt = null;
  clearTimeout(retryTimer);
  retryTimer = null;
  notify();
}

/** Something failed to reach the server: mark the connection lost and start probing. */
export function connectionFailed() {
  if (!connection.online) return;
  connection.online = false;
  connection.lostAt = Date.now();
  notify();
  scheduleProbe();
}

function scheduleProbe() {
  const delay = RETRY_DELAYS_S[Math.min(connection.attempt, RETRY_DELAYS_S.length - 1)];
  connection.nextRetryAt = Date.now() + delay * 1000;
  notify();
  retryTimer = setTimeout(probe, delay * 1000);
}

async function probe() {
  connection.attempt += 1;
  try {
    const response = await fetch(`${API}/health`, {signal: AbortSignal.timeout(3000)});
    if (response.ok) {
      connectionWorks();
      return;
    }
  } catch { /* still down */ }
  scheduleProbe();
}
