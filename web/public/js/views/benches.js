// Benches overview: each bench's state, current run, loop and drive health, and its queue.

import {ApiError, api, onConnection, session} from "../api.js";
import {fill, h, num, seconds, when} from "../dom.js";
import {rememberBenches, setEstopBench} from "../estop.js";
import {pauseBench, resumeBench} from "../latch.js";
import {badge, confirmDialog, indicator, markUnknown} from "../widgets.js";

const REFRESH_MS = 2000;

export function render(main) {
  setEstopBench(null);
  const list = h("div", {class: "grid", id: "benches"});
  const starter = h("div", {class: "panel", id: "start-run"});
  main.append(h("h1", {}, "Benches"), list, h("h2", {}, "Start a run"), starter);
  let timer = null;
  let stopped = false;

  async function refresh() {
    clearTimeout(timer);
    try {
      const benches = await api("GET", "/benches");
      rememberBenches(benches.map((b) => b.name));
      const cards = await Promise.all(benches.map(benchCard));
      if (!stopped) fill(list, cards.length ? cards : h("p", {class: "muted"}, "No bench."));
    } catch (error) {
      if (!stopped) showUnknown(list, error);
    }
    if (!stopped) timer = setTimeout(refresh, REFRESH_MS);
  }

  const unsubscribe = onConnection((online) => {
    if (!online) showUnknown(list);
    else refresh();
  });
  refresh();
  startForm(starter);
  return () => {
    stopped = true;
    clearTimeout(timer);
    unsubscribe();
  };
}

/** The connection is gone: keep the cards but say their states are unknown. */
function showUnknown(list, error) {
  markUnknown(list.querySelectorAll(".badge[data-state]"));
  if (!list.querySelector(".stale")) {
    const why = error && !(error instanceof ApiError) ? "" : (error ? `: ${error.message}` : "");
    list.prepend(h("p", {class: "stale error"},
      `Not connected${why}. Bench states are unknown until the server answers.`));
  }
}

async function benchCard(bench) {
  const name = encodeURIComponent(bench.name);
  const status = bench.status;
  const [current, queue, last, faults] = await Promise.all([
    status.run_id ? api("GET", `/runs/${status.run_id}`) : null,
    api("GET", "/runs", {query: {bench: bench.name, state: "queued", limit: 20}}),
    api("GET", "/runs", {query: {bench: bench.name, state: "completed", limit: 1}}),
    api("GET", `/benches/${name}/events`, {query: {kind: "fault", limit: 1000}}),
  ]);
  return h("section", {class: "panel bench", "data-bench": bench.name},
    h("div", {class: "row"},
      h("h2", {}, bench.name), badge(status.state),
      status.paused ? badge("queued", "queue paused") : null,
      h("span", {class: "spacer"}),
      status.state === "estopped" && session.can("operator")
        ? h("button", {type: "button", onclick: () => reset(bench.name)}, "Reset e-stop") : null,
      queueButton(bench.name, status)),
    h("p", {class: "muted small"}, `${bench.kind} bench. ${bench.description || ""}`),
    status.estop_reason ? h("p", {class: "error"}, status.estop_reason) : null,
    currentRun(current),
    health(status, last.items[0], faults),
    chamberPanel(bench),
    queueList(queue.items));
}

/** Pause or resume the bench's queue (a server without the pause reports no `paused`). */
function queueButton(name, status) {
  if (!session.can("operator") || status.paused === undefined) return null;
  if (status.paused) {
    return h("button", {type: "button", class: "primary", "data-resume": name,
                        onclick: () => resumeBench(name, status.next_run)}, "Resume queue…");
  }
  return h("button", {type: "button", "data-pause": name, onclick: () => pauseBench(name)},
    "Pause queue");
}

function currentRun(run) {
  if (!run) return h("p", {class: "muted"}, "No run active.");
  const elapsed = seconds(run.started_at);
  const duration = run.metrics?.simulated_time_s;
  return h("div", {class: "current"},
    h("h3", {}, "Current run"),
    h("p", {}, h("a", {href: `#/runs/${run.id}/live`}, `Run ${run.id}`), " · ",
      run.profile_name, ` v${run.profile_version} · `, badge(run.state),
      elapsed !== null ? ` · ${num(elapsed, 0)} s` : "", duration ? ` of ${num(duration, 0)} s` : ""),
    h("a", {class: "button", href: `#/runs/${run.id}/live`}, "Live view"));
}

function health(status, lastRun, faults) {
  const m = lastRun?.metrics || {};
  const lateness = m.lateness_p99;
  const lateClass = lateness === undefined || lateness === null ? "unknown"
    : lateness < 0.001 ? "ok" : lateness < 0.005 ? "warn" : "bad";
  const lastFault = faults.length ? faults[faults.length - 1] : null;
  return h("div", {class: "status-strip"},
    indicator("Worker", status.worker_alive ? "connected" : "offline",
              status.worker_alive ? "ok" : "bad",
              status.worker ? `pid ${status.worker.pid ?? "?"} on ${status.worker.host ?? "?"}` : ""),
    indicator("Loop lateness p99 (last run)",
              lateness === undefined || lateness === null ? "—" : `${num(lateness * 1000, 2)} ms`,
              lateClass, lastRun ? `run ${lastRun.id}: ${m.overruns ?? 0} overruns, ${m.missed_periods ?? 0} missed periods` : "no completed run"),
    indicator("Drives", lastFault ? "fault" : "no fault",
              lastFault ? "bad" : "ok",
              lastFault ? `${when(lastFault.time)}: ${lastFault.message}` : "no fault on record"));
}

/** The bench's chamber: the last reading in a run's frames (an idle chamber is not polled). */
function chamberPanel(bench) {
  const config = bench.config?.chamber;
  const reading = bench.status.chamber;
  if (!config && !reading) return null;
  const where = config ? `${config.host}${config.port ? `:${config.port}` : ""}` : "emulated";
  if (!reading) {
    return h("div", {class: "chamber", "data-chamber": bench.name},
      h("h3", {}, `Chamber (${where})`),
      h("p", {class: "muted"}, "No reading yet: the chamber is read during a run."));
  }
  const alarmed = ["alarm", "fault"].includes(reading.state) || reading.alarms.length > 0;
  const set = reading.setpoints || {};
  return h("div", {class: "chamber", "data-chamber": bench.name},
    h("h3", {}, `Chamber (${where})`),
    h("div", {class: "status-strip"},
      indicator("Chamber temperature", `${num(reading.temperature_c, 1)} °C`, "ok",
                `set-point ${num(set.temperature_c, 1)} °C`),
      indicator("Chamber humidity", `${num(reading.humidity_pct, 1)} %`, "ok",
                `set-point ${num(set.humidity_pct, 1)} %`),
      indicator("Chamber state", reading.state ?? "unknown", alarmed ? "bad" : "ok",
                reading.alarms.length ? `alarms: ${reading.alarms.join(", ")}` : "no alarm")),
    h("p", {class: "muted small"},
      `Last reading: run ${reading.run_id} at ${num(reading.time, 1)} s.`));
}

function queueList(runs) {
  if (!runs.length) return h("p", {class: "muted"}, "Queue empty.");
  return h("div", {},
    h("h3", {}, `Queue (${runs.length})`),
    h("table", {class: "queue"},
      h("tr", {}, h("th", {}, "Run"), h("th", {}, "Profile"), h("th", {}, "Queued"), h("th", {})),
      runs.slice().reverse().map((run) => h("tr", {},
        h("td", {}, h("a", {href: `#/runs/${run.id}`}, String(run.id))),
        h("td", {}, `${run.profile_name} v${run.profile_version}`, run.hold ? " (held)" : ""),
        h("td", {}, when(run.created_at)),
        h("td", {}, session.can("operator") ? [
          run.hold ? h("button", {type: "button", onclick: () => startRun(run.id)}, "Start") : null,
          h("button", {type: "button", onclick: () => cancelRun(run.id)}, "Cancel")] : null)))));
}

async function reset(bench) {
  try {
    await api("POST", `/benches/${encodeURIComponent(bench)}/reset`);
  } catch (error) {
    alert(`Reset failed: ${error.message}`);
  }
}

async function startRun(id) {
  try {
    await api("POST", `/runs/${id}/start`);
    location.hash = `#/runs/${id}/live`;
  } catch (error) {
    alert(`Could not start run ${id}: ${error.message}`);
  }
}

async function cancelRun(id) {
  if (!(await confirmDialog(`Cancel queued run ${id}?`, "Cancel run"))) return;
  try {
    await api("POST", `/runs/${id}/abort`);
  } catch (error) {
    alert(`Could not cancel run ${id}: ${error.message}`);
  }
}

/** Queue a run of a preset or a stored profile. */
async function startForm(panel) {
  if (!session.can("operator")) {
    fill(panel, h("p", {class: "muted"}, "Starting runs needs the operator role."));
    return;
  }
  let loaded;
  try {
    loaded = await Promise.all([
      api("GET", "/presets"), api("GET", "/profiles"), api("GET", "/benches")]);
  } catch (error) {
    fill(panel, h("p", {class: "error"}, `Could not load the profiles: ${error.message}`));
    return;
  }
  const [presets, profiles, benches] = loaded;
  const source = h("select", {id: "run-source"},
    h("optgroup", {label: "Presets"},
      presets.map((p) => h("option", {value: `preset:${p.name}`}, `${p.name} (${p.duration} s)`))),
    h("optgroup", {label: "Profiles"},
      profiles.filter((p) => !p.name.startsWith("preset:"))
        .map((p) => h("option", {value: `profile:${p.id}`}, `${p.name} v${p.latest.version}`))));
  const bench = h("select", {id: "run-bench"}, benches.map((b) => h("option", {value: b.name}, b.name)));
  const realtime = h("input", {type: "checkbox", id: "run-realtime", checked: true});
  const message = h("span", {class: "error", role: "alert"});
  fill(panel, h("div", {class: "row"},
    h("label", {for: "run-source"}, "Profile"), source,
    h("label", {for: "run-bench"}, "Bench"), bench,
    h("label", {}, realtime, " real time"),
    h("button", {type: "button", class: "primary", id: "run-start", onclick: start}, "Queue run"),
    message));

  async function start() {
    const [kind, value] = source.value.split(/:(.*)/s);
    const body = {bench: bench.value, realtime: realtime.checked};
    if (kind === "preset") body.preset = value; else body.profile_id = Number(value);
    message.textContent = "";
    try {
      const run = await api("POST", "/runs", {body});
      location.hash = `#/runs/${run.id}/live`;
    } catch (error) {
      message.textContent = error.message;
    }
  }
}


