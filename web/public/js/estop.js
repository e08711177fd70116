// The e-stop button: always in the header, no confirmation, fired on pointer-down (before a
// click completes) so a busy page cannot delay it. It reports what the bench confirmed:
//
// - "confirmed": the server latched the bench e-stopped and, if a run was active, the bench's
//   worker reported the run stopped (the bench no longer has an active run);
// - "not confirmed": the server could not be reached, the worker is offline, or the run was
//   still active after CONFIRM_TIMEOUT_MS. The operator then uses the hardware e-stop.

import {ApiError, api, session} from "./api.js";
import {refreshLatch} from "./latch.js";

const CONFIRM_TIMEOUT_MS = 5000;
const POLL_MS = 150;
const SEND_ATTEMPTS = 3;

let contextBench = null; // the bench of the page shown (a run's), else every bench
let knownBenches = [];
let statusEl = null;
// No pointer yet: -Infinity, not 0. performance.now() counts from the page's load, so with 0
// a keyboard e-stop in the page's first second looked like the pointer's and was dropped.
let lastPointer = -Infinity;
let lastTargets = []; // the benches the last e-stop was for
let seenLatched = false; // a bench list has shown the last e-stop's benches latched

/** The bench the e-stop stops while this page is shown (null: every bench). */
export function setEstopBench(name) {
  contextBench = name;
  const button = document.getElementById("estop");
  if (button) button.textContent = name ? `E-STOP ${name}` : "E-STOP";
}

/** Benches the e-stop stops when no page names one (kept fresh by the views that list them). */
export function rememberBenches(names) {
  knownBenches = [...names];
}

export function installEstop(button, status) {
  statusEl = status;
  button.addEventListener("pointerdown", (event) => {
    if (event.button !== 0) return;
    lastPointer = performance.now();
    estop();
  });
  button.addEventListener("click", () => {
    if (performance.now() - lastPointer < 1000) return; // the pointer already fired it
    estop(); // keyboard (Enter / Space)
  });
}

/**
 * The benches' states as fetched (every page polls them): feedback that no longer holds goes.
 * A confirmation goes once no stopped bench is latched any more (it was reset); "not
 * confirmed" goes once the bench's state is known again (the latch banner then shows it
 * latched, or this says that it is not).
 */
export function benchesKnown(benches) {
  const kind = statusEl?.dataset.result;
  if (!kind || kind === "pending") return;
  const targets = benches.filter((b) => lastTargets.includes(b.name));
  if (!targets.length) return;
  const latched = targets.filter((b) => b.status?.state === "estopped");
  // A list fetched before the stop landed shows the bench unlatched: the confirmation goes only
  // once a list has shown it latched and a later one shows it released.
  if (kind === "confirmed" && latched.length) seenLatched = true;
  if (kind === "confirmed" && !latched.length && seenLatched) clearReport();
  if (kind !== "unconfirmed") return;
  const stopped = (b) => b.status?.state === "estopped" && b.status.run_id === null;
  if (targets.every(stopped)) {
    clearReport();
    return;
  }
  const loose = targets.filter((b) => b.status?.state !== "estopped");
  if (loose.length) {
    report("unlatched", `State known again: ${loose.map((b) => `${b.name} is ` +
      `${b.status?.state ?? "unknown"}`).join(", ")}, not e-stopped.`);
  }
}

function clearReport() {
  statusEl.className = "estop-status";
  delete statusEl.dataset.result;
  statusEl.textContent = "";
}

function report(kind, text) {
  if (!statusEl) return;
  seenLatched = false;
  statusEl.className = `estop-status ${kind}`;
  statusEl.dataset.result = kind;
  statusEl.textContent = `${new Date().toLocaleTimeString()} ${text}`;
}

/** Stop the bench(es) now; resolves to the list of {bench, confirmed, text}. */
export async function estop() {
  if (!session.token) {
    report("unconfirmed", "Not signed in: the console cannot stop the bench. Use the hardware e-stop.");
    return [];
  }
  report("pending", "E-STOP sent…");
  let benches = contextBench ? [contextBench] : knownBenches;
  if (!benches.length) {
    try {
      benches = (await api("GET", "/benches")).map((b) => b.name);
    } catch {
      benches = ["emulated"];
    }
  }
  lastTargets = benches;
  const results = await Promise.all(benches.map(stopBench));
  const confirmed = results.every((r) => r.confirmed);
  report(confirmed ? "confirmed" : "unconfirmed", results.map((r) => r.text).join(" · "));
  refreshLatch(); // the red latch banner at once
  return results;
}

async function send(bench) {
  let lastError = null;
  for (let attempt = 0; attempt < SEND_ATTEMPTS; attempt += 1) {
    try {
      return await api("POST", `/benches/${encodeURIComponent(bench)}/estop`);
    } catch (error) {
      lastError = error;
      if (error instanceof ApiError) break; // the server answered: retrying will not help
      await sleep(200);
    }
  }
  throw lastError;
}

async function stopBench(bench) {
  let answer;
  try {
    answer = await send(bench);
  } catch (error) {
    const why = error instanceof ApiError ? error.message : "the server cannot be reached";
    return {bench, confirmed: false,
            text: `${bench}: STOP NOT CONFIRMED (${why}). Use the hardware e-stop!`};
  }
  const status = answer.status;
  if (status.state !== "estopped") {
    return {bench, confirmed: false, text: `${bench}: NOT CONFIRMED (bench is ${status.state})`};
  }
  if (!status.worker_alive) {
    return {bench, confirmed: false,
            text: `${bench}: latched, but its worker is offline: stop NOT confirmed by the bench`};
  }
  if (status.run_id === null) {
    return {bench, confirmed: true, text: `${bench}: stopped and latched (no run was active)`};
  }
  return waitForStop(bench, status.run_id);
}

/** Poll until the bench reports no active run (its worker stopped it), or time out. */
async function waitForStop(bench, runId) {
  const deadline = performance.now() + CONFIRM_TIMEOUT_MS;
  while (performance.now() < deadline) {
    await sleep(POLL_MS);
    try {
      const status = (await api("GET", `/benches/${encodeURIComponent(bench)}`)).status;
      if (status.run_id === null && status.state === "estopped") {
        const run = await api("GET", `/runs/${runId}`);
        return {bench, confirmed: true,
                text: `${bench}: bench confirmed the stop (run ${runId} ${run.state})`};
      }
    } catch { /* keep trying until the deadline */ }
  }
  return {bench, confirmed: false,
          text: `${bench}: run ${runId} still active after ${CONFIRM_TIMEOUT_MS / 1000} s: ` +
                "stop NOT confirmed. Use the hardware e-stop!"};
}

function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}
