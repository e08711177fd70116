// The benches' latches, on every page: a red full-width banner per e-stopped bench (who, when,
// why, and the reset) and a notice per paused bench (after a reset its queue holds until an
// operator resumes it) with Resume, confirmed by naming the run that will start, and Pause.
//
// The server's bench status carries `paused` and `next_run` ({id, profile} or null); a server
// without them shows no pause notice (the fields are optional here).

import {api, onConnection, session} from "./api.js";
import {fill, h, when} from "./dom.js";
import {confirmDialog} from "./widgets.js";

const POLL_MS = 2000;

let container = null;
let listeners = [];
let timer = null;

/** Show the latches in `el`; `onBenches(benches)` gets every bench list fetched. */
export function installLatch(el, onBenches) {
  container = el;
  listeners.push(onBenches);
  onConnection((online) => { if (online) refreshLatch(); });
  refreshLatch();
}

/** Fetch the benches now (after an e-stop, a reset, a resume) and every POLL_MS. */
export async function refreshLatch() {
  clearTimeout(timer);
  timer = setTimeout(refreshLatch, POLL_MS);
  if (!container) return;
  if (!session.token) {
    fill(container);
    return;
  }
  let benches;
  try {
    benches = await api("GET", "/benches");
  } catch {
    return; // the connection banner says so; the last latches shown stay
  }
  fill(container, benches.flatMap(latchNotices));
  for (const listener of listeners) listener(benches);
}

function latchNotices(bench) {
  const status = bench.status || {};
  if (status.state === "estopped") return [estopBanner(bench.name, status)];
  if (status.paused) return [pausedNotice(bench.name, status)];
  return [];
}

/** "e-stopped by alice" → alice; another reason (a trip) names no one. */
function who(reason) {
  const match = /\bby (\S+)/.exec(reason || "");
  return match ? match[1] : "the bench";
}

function estopBanner(name, status) {
  const reason = status.estop_reason || "e-stopped";
  return h("div", {class: "latch estop-latch", role: "alert", "data-latched": name},
    h("strong", {}, `${name} is E-STOPPED`),
    h("span", {}, ` by ${who(reason)}, ${when(status.estopped_at)}. Why: ${reason}. `),
    h("span", {}, "The bench stays stopped until it is reset; after the reset its queue is " +
      "paused until resumed."),
    session.can("operator")
      ? h("button", {type: "button", class: "latch-reset", "data-reset": name,
                     onclick: () => resetBench(name)}, `Reset e-stop of ${name}…`)
      : h("span", {class: "small"}, " (an operator resets it)"));
}

function pausedNotice(name, status) {
  const next = status.next_run;
  return h("div", {class: "latch paused-latch", role: "status", "data-paused": name},
    h("strong", {}, `${name}: queue paused. `),
    h("span", {}, next ? `Next: run ${next.id} (${next.profile}).` : "No run is queued."),
    session.can("operator")
      ? h("button", {type: "button", "data-resume": name, onclick: () => resume(name, next)},
        "Resume queue…")
      : null);
}

async function resetBench(name) {
  const ok = await confirmDialog(`Reset the e-stop of ${name}? Make sure the bench is safe. ` +
    "Its queue stays paused until you resume it.", "Reset e-stop");
  if (!ok) return;
  await act(name, "reset");
}

async function resume(name, next) {
  const starts = next ? `Run ${next.id} (${next.profile}) starts at once.`
    : "No run is queued: the next run queued starts at once.";
  if (!(await confirmDialog(`Resume the queue of ${name}? ${starts}`, "Resume"))) return;
  await act(name, "resume");
}

/** Pause a bench's queue (no confirmation: it starts nothing). */
export async function pauseBench(name) {
  await act(name, "pause");
}

export async function resumeBench(name, next) {
  await resume(name, next);
}

async function act(name, action) {
  try {
    await api("POST", `/benches/${encodeURIComponent(name)}/${action}`);
  } catch (error) {
    alert(`${action} of ${name} failed: ${error.message}`);
  }
  refreshLatch();
}
