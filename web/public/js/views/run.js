// Run page: the verdict, summary, measurements with outcomes, Table 1, the full trace (zoom
// fetches finer data), events, operator notes, downloads in every export format and the test
// report, "Run again", and the link to the 3D view.

import {api, download} from "../api.js";
import {CHART_CHANNELS, TraceCharts} from "../charts.js";
import {fill, h, num, when} from "../dom.js";
import {setEstopBench} from "../estop.js";
import {isFinal} from "../states.js";
import {measurementsTable, verdictBadge, verdictBanner} from "../verdict.js";
import {openView3d} from "../view3d.js";
import {badge} from "../widgets.js";

const FORMATS = [["csv", "CSV"], ["parquet", "Parquet"], ["mat", "MATLAB .mat"],
                        ["mf4", "MDF4 .mf4"]];

// Metrics beside the judged measurements: [label, value(metrics), unit]
const METRICS = [
  ["Sync deviation, mean of the last 1 s", (m) => m.sync_deviation_final, "rad/s"],
  ["Response time, mean", (m) => m.response_time_ms?.mean, "ms"],
  ["Response windows", (m) => m.response_time_ms?.windows, ""],
  ["Loop lateness p99", (m) => (m.lateness_p99 ?? null) === null ? null : m.lateness_p99 * 1000,
   "ms"],
  ["Loop overruns", (m) => m.overruns, ""],
  ["Simulated time", (m) => m.simulated_time_s, "s"],
  ["Wall time", (m) => m.wall_time_s, "s"],
  ["Samples", (m) => m.samples, ""],
];

const POLL_MS = 2000;

export function render(main, runIdText) {
  const runId = Number(runIdText);
  let charts = null;
  let stopped = false;
  let timer = null;
  const view = h("div", {id: "run-page"}, h("p", {class: "muted"}, "Loading…"));
  main.append(view);
  load().catch((error) => fill(view, h("p", {class: "error"}, `Run ${runId}: ${error.message}`)));

  async function load() {
    const [run, events] = await Promise.all([
      api("GET", `/runs/${runId}`), api("GET", `/runs/${runId}/events`)]);
    if (stopped) return;
    setEstopBench(run.bench);
    const chartsEl = h("div", {class: "charts", id: "trace-charts"});
    const zoomInfo = h("span", {class: "muted small", id: "zoom-info"});
    const tableEl = h("div", {id: "table1"});
    fill(view,
      header(run),
      isFinal(run.state) ? verdictBanner(run)
        : h("p", {class: "muted", id: "verdict"}, "The verdict comes when the run ends."),
      facts(run),
      h("h2", {}, "Measurements"), metricsTable(run),
      h("h2", {}, "Table 1: theoretical vs measured over the stable phase"), tableEl,
      h("h2", {}, "Trace"),
      h("div", {class: "row"}, zoomInfo, h("span", {class: "spacer"}),
        h("button", {type: "button", id: "reset-zoom", onclick: () => charts?.resetZoom()},
          "Whole run")),
      h("p", {class: "muted small"}, "Drag over a chart to zoom in (a finer resolution is " +
        "fetched); double-click to see the whole run."),
      chartsEl,
      h("h2", {}, "Events"), eventsTable(events),
      h("h2", {}, "Operator notes"), notesPanel(run, reload));
    showTable1(tableEl, runId);
    if (!isFinal(run.state)) timer = setTimeout(watch, POLL_MS);
    if (!run.trace || !run.trace.n_samples) {
      fill(chartsEl, h("p", {class: "muted"}, "No trace recorded yet."));
      return;
    }
    charts = new TraceCharts(chartsEl, (start, end, points) => api("GET", `/runs/${runId}/trace`, {
      query: {channels: CHART_CHANNELS.join(","), start, end, points}}), {
      onLoad: (trace, window) => {
        zoomInfo.textContent = `${window ? `${num(window[0], 3)} – ${num(window[1], 3)} s` :
          "whole run"}: ${trace.time.length} points per channel` +
          `${trace.downsampled ? " (min/max of " + trace.n_samples + " samples)" : " (every sample)"}`;
        zoomInfo.dataset.points = trace.time.length;
        zoomInfo.dataset.downsampled = trace.downsampled;
      }});
    await charts.load();
  }

  async function reload() {
    charts?.destroy();
    charts = null;
    await load();
  }

  /** A run that has not ended: keep its state current; show everything again once it ends. */
  async function watch() {
    if (stopped) return;
    try {
      const run = await api("GET", `/runs/${runId}`);
      if (isFinal(run.state)) {
        charts?.destroy();
        charts = null;
        await load();
        return;
      }
      const el = view.querySelector(".badge[data-state]"); // the header's state badge
      if (el && el.dataset.state !== run.state) el.replaceWith(badge(run.state));
    } catch { /* the connection monitor shows it; try again */ }
    if (!stopped) timer = setTimeout(watch, POLL_MS);
  }

  return () => {
    stopped = true;
    clearTimeout(timer);
    charts?.destroy();
    setEstopBench(null);
  };
}

function header(run) {
  const live = !isFinal(run.state);
  return h("div", {class: "row"},
    h("h1", {}, `Run ${run.id}: ${run.profile_name} v${run.profile_version}`),
    badge(run.state), live ? null : verdictBadge(run.verdict), h("span", {class: "spacer"}),
    live ? h("a", {class: "button primary", href: `#/runs/${run.id}/live`}, "Live view") : null,
    h("button", {type: "button", id: "run-again", onclick: () => runAgain(run)}, "Run again"),
    h("button", {type: "button", id: "open-3d", onclick: () => openView3d(run.id)}, "3D view"),
    h("span", {class: "downloads", id: "downloads"}, "Download: ",
      FORMATS.map(([format, label]) => h("button", {type: "button", "data-format": format,
        onclick: (event) => save(event.target, run.id, format)}, label))),
    live ? null : h("span", {class: "downloads", id: "report-downloads"}, "Report: ",
      [["html", "HTML"], ["pdf", "PDF"]].map(([format, label]) => h("button", {type: "button",
        "data-report": format, onclick: (event) => save(event.target, run.id, format,
          "report")}, label))),
    h("span", {id: "view3d-link", class: "small"}));
}

/** Queue the same profile version on the same bench and clock, and go to its live view. */
async function runAgain(run) {
  try {
    const again = await api("POST", "/runs", {body: {profile_id: run.profile_id,
      version: run.profile_version, bench: run.bench, realtime: run.realtime}});
    location.hash = `#/runs/${again.id}/live`;
  } catch (error) {
    alert(`Run again failed: ${error.message}`);
  }
}

function notesPanel(run, reload) {
  const text = h("textarea", {id: "note-text", rows: 2, cols: 60,
                              placeholder: "A note for the record and the report"});
  const add = async () => {
    if (!text.value.trim()) return;
    try {
      await api("POST", `/runs/${run.id}/notes`, {body: {text: text.value}});
      await reload();
    } catch (error) {
      alert(`The note was not saved: ${error.message}`);
    }
  };
  return h("div", {class: "panel", id: "notes"},
    (run.notes || []).length ? h("ul", {}, run.notes.map((n) => h("li", {},
      h("span", {class: "muted small"}, `${when(n.time)} ${n.user}: `), n.text)))
      : h("p", {class: "muted"}, "No notes."),
    h("div", {class: "row"}, text,
      h("button", {type: "button", id: "add-note", onclick: add}, "Add note")));
}

async function save(button, runId, format, what = "export") {
  button.disabled = true;
  try {
    await download(`/runs/${runId}/${what}`, {format});
  } catch (error) {
    alert(`Download failed: ${error.message}`);
  } finally {
    button.disabled = false;
  }
}

function facts(run) {
  const params = Object.entries(run.parameters || {});
  return h("dl", {class: "facts panel"},
    h("dt", {}, "Bench"), h("dd", {}, run.bench),
    h("dt", {}, "Profile"), h("dd", {}, h("a", {href: `#/profiles/${run.profile_id}`},
      `${run.profile_name} version ${run.profile_version}`)),
    h("dt", {}, "Queued"), h("dd", {}, `${when(run.created_at)} by ${run.created_by || "—"}`),
    h("dt", {}, "Started"), h("dd", {}, when(run.started_at)),
    h("dt", {}, "Finished"), h("dd", {}, when(run.finished_at)),
    h("dt", {}, "Clock"), h("dd", {}, run.realtime ? "real time" : "as fast as possible"),
    run.campaign_id ? [h("dt", {}, "Campaign"), h("dd", {}, String(run.campaign_id))] : null,
    params.length ? [h("dt", {}, "Parameters"),
      h("dd", {}, params.map(([k, v]) => `${k} = ${JSON.stringify(v)}`).join(", "))] : null,
    run.message ? [h("dt", {}, "Message"), h("dd", {}, run.message)] : null,
    h("dt", {}, "Trace"), h("dd", {}, run.trace
      ? `${run.trace.n_samples} samples, ${run.trace.channels.length} channels` +
        `${run.trace.complete ? "" : " (incomplete)"}` : "none"));
}

function metricsTable(run) {
  const m = run.metrics;
  if (!m) {
    return h("p", {class: "muted", id: "metrics"}, isFinal(run.state)
      ? `No measurements: the run ended ${run.state} before any were taken.`
      : "Measurements come when the run ends.");
  }
  const rows = METRICS.map(([label, value, unit]) => h("tr", {"data-metric": label},
    h("td", {}, label), h("td", {class: "num"}, num(value(m), unit === "" ? 0 : 3)),
    h("td", {}, unit)));
  return h("div", {class: "panel", id: "metrics", tabindex: 0, role: "region",
                   "aria-label": "Measurements"},
    (run.measurements || []).length ? measurementsTable(run.measurements)
      : h("p", {class: "muted"}, "This run has no judged measurements."),
    h("h3", {}, "Other metrics"),
    h("table", {}, h("tr", {}, h("th", {}, "Metric"), h("th", {class: "num"}, "Value"),
      h("th", {}, "")), rows));
}

async function showTable1(el, runId) {
  try {
    const t = await api("GET", `/console/runs/${runId}/table`);
    fill(el, h("div", {class: "panel", tabindex: 0, role: "region", "aria-label": "Table 1"},
      h("table", {class: "table1"},
        h("tr", {}, h("th", {}, "Simulated object"), h("th", {class: "num"}, "Theoretical speed (km/h)"),
          h("th", {class: "num"}, "Measured speed (km/h)"), h("th", {class: "num"}, "Error (%)"),
          h("th", {class: "num"}, "Theoretical torque (kN·m)"),
          h("th", {class: "num"}, "Measured torque (kN·m)"), h("th", {class: "num"}, "Error (%)")),
        t.rows.map((r) => h("tr", {},
          h("td", {}, `${r.side === "left" ? "Left" : "Right"}-side sprocket`),
          h("td", {class: "num"}, num(r.theoretical_speed_kmh, 2)),
          h("td", {class: "num"}, num(r.measured_speed_kmh, 2)),
          h("td", {class: "num"}, num(r.speed_error_pct, 2)),
          h("td", {class: "num"}, num(r.theoretical_torque_knm, 2)),
          h("td", {class: "num"}, num(r.measured_torque_knm, 2)),
          h("td", {class: "num"}, num(r.torque_error_pct, 2))))),
      h("p", {class: "muted small"}, `Means over ${num(t.start, 2)} – ${num(t.end, 2)} s ` +
        `(${t.samples} samples). Theoretical: the upper layer's target speed and road load; ` +
        `measured: speed sensor and torque flange; km/h = ω·r·3.6 with r = ${t.sprocket_radius} m.`)));
  } catch (error) {
    fill(el, h("p", {class: "muted"}, typeof error.detail === "string" ? error.detail : error.message));
  }
}

function eventsTable(events) {
  if (!events.length) return h("p", {class: "muted"}, "No events.");
  return h("div", {class: "panel events"}, h("table", {},
    h("tr", {}, h("th", {}, "When"), h("th", {class: "num"}, "t (s)"), h("th", {}, "Kind"),
      h("th", {}, "Message"), h("th", {}, "Who")),
    events.map((e) => h("tr", {class: e.kind},
      h("td", {}, when(e.time)), h("td", {class: "num"}, e.run_time === null ? "" : num(e.run_time, 3)),
      h("td", {}, e.kind), h("td", {}, e.message), h("td", {}, e.user || "")))));
}
