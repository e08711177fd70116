// Compare two or more runs: one chart per channel with one line per run (each run its own
// colour and dash), a side-by-side table of every measurement and of the run records, and the
// difference B − A of one channel (B the second run, A the first).

import uPlot from "uplot";

import {api} from "../api.js";
import {RUN_COLOURS, followSize, withGaps} from "../charts.js";
import {fill, h, hashQuery, num} from "../dom.js";
import {setEstopBench} from "../estop.js";
import {measurementTitle, verdictBadge} from "../verdict.js";
import {passBadge} from "../widgets.js";

// [group, [[channel, human name, unit]]]
const GROUPS = [
  ["Speeds", [["speed_l", "Sprocket speed left", "rad/s"], ["speed_r", "Sprocket speed right", "rad/s"],
    ["target_speed_l", "Target speed left", "rad/s"], ["target_speed_r", "Target speed right", "rad/s"],
    ["sync_error", "Sync error", "rad/s"], ["vehicle_speed", "Vehicle speed", "m/s"]]],
  ["Torques", [["torque_l", "Sprocket torque left", "N·m"], ["torque_r", "Sprocket torque right", "N·m"],
    ["command_l", "Drive command left", "N·m"], ["command_r", "Drive command right", "N·m"]]],
  ["Road load", [["road_load_l", "Road load left", "N·m"], ["road_load_r", "Road load right", "N·m"],
    ["normal_load_l", "Normal load left", "N"], ["normal_load_r", "Normal load right", "N"],
    ["slip_l", "Slip left", "1"], ["slip_r", "Slip right", "1"]]],
  ["Inertia", [["inertia_l", "J_equ left", "kg·m²"], ["inertia_r", "J_equ right", "kg·m²"]]],
  ["Course", [["curvature", "Curvature", "1/m"], ["slope", "Slope", "rad"],
    ["heading", "Heading", "rad"]]],
  ["Chamber", [["chamber_temperature", "Chamber temperature", "°C"],
    ["chamber_temperature_setpoint", "Chamber temperature set-point", "°C"],
    ["chamber_humidity", "Chamber humidity", "%"],
    ["chamber_humidity_setpoint", "Chamber humidity set-point", "%"]]],
];
const CHANNELS = GROUPS.flatMap(([, list]) => list);
const NAMES = Object.fromEntries(CHANNELS.map(([c, name, unit]) => [c, `${name} (${unit})`]));
const DEFAULT = ["speed_l", "speed_r", "sync_error", "torque_l", "torque_r"];
const DASHES = [null, [8, 4], [2, 3], [10, 3, 2, 3]];
const DASH_NAMES = ["solid", "dashed", "dotted", "dash-dot"];
const POINTS = 2000;

export function render(main) {
  setEstopBench(null);
  const query = hashQuery();
  const ids = (query.get("runs") || "").split(",").map(Number).filter((n) => n > 0);
  const chosen = new Set((query.get("channels") || DEFAULT.join(",")).split(","));
  const diffChannel = query.get("diff") || "speed_l";
  const legend = h("div", {class: "panel", id: "overlay-runs", tabindex: 0, role: "region",
                           "aria-label": "Runs compared"});
  const compare = h("div", {class: "panel", id: "compare", tabindex: 0, role: "region",
                            "aria-label": "Measurements and run records side by side"});
  const chartsEl = h("div", {class: "charts", id: "overlay-charts"});
  const diffEl = h("div", {id: "overlay-diff"});
  const addInput = h("input", {type: "number", min: 1, placeholder: "run id", id: "overlay-add",
                               "aria-label": "Run id to add"});
  const go = (changes) => navigate({ids, chosen, diff: diffChannel, ...changes});
  const picker = h("div", {class: "panel", id: "overlay-channels"},
    GROUPS.map(([group, list]) => h("fieldset", {class: "channel-group"},
      h("legend", {}, group),
      list.map(([name]) => h("label", {class: "channel"}, h("input", {type: "checkbox",
        value: name, checked: chosen.has(name), onchange: (event) => {
          const next = new Set(chosen);
          if (event.target.checked) next.add(name); else next.delete(name);
          go({chosen: next});
        }}), ` ${NAMES[name]}`)))));
  const diffSelect = h("select", {id: "diff-channel", "aria-label": "Channel of the difference",
    onchange: () => go({diff: diffSelect.value})},
    GROUPS.map(([group, list]) => h("optgroup", {label: group},
      list.map(([name]) => h("option", {value: name, selected: name === diffChannel},
        NAMES[name])))));
  main.append(
    h("div", {class: "row"}, h("h1", {}, `Compare runs ${ids.join(", ")}`),
      h("span", {class: "spacer"}), addInput,
      h("button", {type: "button", onclick: () => {
        const id = Number(addInput.value);
        if (id > 0 && !ids.includes(id)) go({ids: [...ids, id]});
      }}, "Add run")),
    legend, h("h2", {}, "Measurements and run records"), compare,
    h("h2", {}, "Difference"), h("div", {class: "row"}, diffSelect), diffEl,
    h("h2", {}, "Channels"), picker, chartsEl);
  if (ids.length < 2) {
    fill(chartsEl, h("p", {class: "muted"}, "Pick two or more runs on the results page."));
  }
  let entries = [];
  let observer = null;
  load().catch((error) => fill(chartsEl, h("p", {class: "error"}, error.message)));

  async function load() {
    const runs = await Promise.all(ids.map((id) => api("GET", `/runs/${id}`)));
    fill(legend, runsTable(runs, (id) => go({ids: ids.filter((other) => other !== id)})));
    fill(compare, compareTable(runs));
    if (ids.length < 2) return;
    const names = CHANNELS.map(([c]) => c).filter((c) => chosen.has(c));
    const withTrace = runs.filter((r) => r.trace && r.trace.n_samples);
    const wanted = [...new Set([...names, diffChannel])];
    const traces = await Promise.all(withTrace.map((run) => api("GET", `/runs/${run.id}/trace`,
      {query: {channels: wanted.join(","), points: POINTS}})));
    fill(chartsEl, names.length ? null : h("p", {class: "muted"}, "Pick a channel."));
    entries = names.map((name) => overlayChart(chartsEl, name, withTrace, traces, runs));
    if (withTrace.length >= 2) {
      entries.push(diffChart(diffEl, diffChannel, withTrace.slice(0, 2), traces.slice(0, 2)));
    } else {
      fill(diffEl, h("p", {class: "muted"}, "A difference needs two runs with a trace."));
    }
    observer = followSize(entries);
  }

  return () => {
    observer?.disconnect();
    for (const {chart} of entries) chart.destroy();
  };
}

function navigate({ids, chosen, diff}) {
  location.hash = `#/overlay?runs=${ids.join(",")}&channels=${[...chosen].join(",")}` +
    `&diff=${diff}`;
}

function styleOf(i) {
  return {stroke: RUN_COLOURS[i % RUN_COLOURS.length], dash: DASHES[i % DASHES.length],
          dashName: DASH_NAMES[i % DASH_NAMES.length]};
}

/** A swatch drawn like the run's line (colour and dash). */
function swatch(i) {
  const style = styleOf(i);
  return h("span", {class: `swatch ${style.dashName}`, style: `border-color: ${style.stroke}`,
                    "aria-hidden": "true"});
}

function runsTable(runs, remove) {
  return h("table", {},
    h("tr", {}, h("th", {}, "Line"), h("th", {}, "Run"), h("th", {}, "Profile"), h("th", {}, "State"),
      h("th", {}, "Result"), h("th", {}, "Parameters"), h("th", {})),
    runs.map((run, i) => h("tr", {"data-run": run.id},
      h("td", {}, swatch(i), ` ${styleOf(i).dashName}`),
      h("td", {}, h("a", {href: `#/runs/${run.id}`}, `${i === 0 ? "A" : i === 1 ? "B" : ""} ${run.id}`)),
      h("td", {}, `${run.profile_name} v${run.profile_version}`), h("td", {}, run.state),
      h("td", {}, passBadge(run.passed)),
      h("td", {}, Object.entries(run.parameters || {}).map(([k, v]) => `${k}=${v}`).join(", ")),
      h("td", {}, h("button", {type: "button", "data-remove": run.id,
        "aria-label": `Remove run ${run.id} from the comparison`, onclick: () => remove(run.id)},
        "Remove")))));
}

/** Every measurement and record entry of each run, one column per run. */
function compareTable(runs) {
  const names = [...new Set(runs.flatMap((r) => (r.measurements || []).map((m) => m.name)))];
  const records = runs.map((r) => flatten(r.record || {}));
  const keys = [...new Set(records.flatMap((rec) => Object.keys(rec)))].sort();
  const head = h("tr", {}, h("th", {}, ""), runs.map((r, i) => h("th", {class: "num"},
    swatch(i), ` run ${r.id}`)));
  const verdicts = h("tr", {"data-verdicts": ""}, h("td", {}, "Verdict"),
    runs.map((r) => h("td", {class: "num"}, verdictBadge(r.verdict))));
  const rows = names.map((name) => h("tr", {"data-measurement": name},
    h("td", {title: name}, measurementTitle(name)),
    runs.map((r) => {
      const m = (r.measurements || []).find((x) => x.name === name);
      return h("td", {class: "num", "data-value": m?.value ?? ""},
        m ? `${num(m.value, 3)} ${m.unit} ` : "—", m ? verdictBadge(m.outcome) : null);
    })));
  const recordRows = keys.map((key) => h("tr", {"data-record": key}, h("td", {}, key),
    records.map((rec) => h("td", {class: "num", title: key in rec ? String(rec[key]) : ""},
      key in rec ? short(rec[key]) : "—"))));
  return h("table", {class: "compare"}, head, verdicts, rows,
    keys.length ? h("tr", {}, h("th", {colspan: runs.length + 1}, "Run record")) : null,
    recordRows);
}

/** A record value as shown: a hash by its first 12 digits (the whole in the title). */
function short(value) {
  const text = String(value);
  return /^[0-9a-f]{40,}$/.test(text) ? `${text.slice(0, 12)}…` : text;
}

/** {a: {b: 1}} → {"a.b": 1}; lists as text. */
function flatten(object, prefix = "", out = {}) {
  for (const [key, value] of Object.entries(object)) {
    const path = prefix ? `${prefix}.${key}` : key;
    if (value && typeof value === "object" && !Array.isArray(value)) flatten(value, path, out);
    else out[path] = Array.isArray(value) ? value.join(", ") : value;
  }
  return out;
}

function chartBox(container, id, title) {
  const el = h("div", {class: "chart", "data-chart": id}, h("h3", {}, title));
  container.append(el);
  return el;
}

function overlayChart(container, name, runs, traces, allRuns) {
  const el = chartBox(container, name, NAMES[name] || name);
  const data = uPlot.join(traces.map((t) => [t.time, t.channels[name]]));
  const chart = new uPlot({
    width: Math.max(200, el.clientWidth - 10), height: 220,
    scales: {x: {time: false}},
    cursor: {sync: {key: "overlay"}},
    axes: [{label: "t (s)", size: 40}, {size: 62}],
    series: [{label: "t (s)"}, ...runs.map((run) => {
      const style = styleOf(allRuns.indexOf(run));
      return {label: `run ${run.id}`, stroke: style.stroke, dash: style.dash ?? undefined,
              width: 1.5, spanGaps: false, points: {show: false}};
    })],
  }, withGaps(data), el);
  return {chart, el};
}

/** B − A of one channel on A's time grid (B linearly interpolated; none outside B's time). */
function diffChart(container, name, [a, b], [traceA, traceB]) {
  fill(container);
  const el = chartBox(container, `diff-${name}`,
    `${NAMES[name] || name}: run ${b.id} − run ${a.id}`);
  const time = traceA.time;
  const valuesA = traceA.channels[name];
  const diff = time.map((t, i) => {
    const vb = interpolate(traceB.time, traceB.channels[name], t);
    return vb === null || valuesA[i] === null ? null : vb - valuesA[i];
  });
  const chart = new uPlot({
    width: Math.max(200, el.clientWidth - 10), height: 200,
    scales: {x: {time: false}},
    axes: [{label: "t (s)", size: 40}, {size: 62}],
    series: [{label: "t (s)"}, {label: "B − A", stroke: "#37474f", width: 1.5, spanGaps: false,
                                points: {show: false}}],
  }, [time, diff], el);
  return {chart, el};
}

function interpolate(times, values, t) {
  if (!times.length || t < times[0] || t > times[times.length - 1]) return null;
  let lo = 0;
  let hi = times.length - 1;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (times[mid] <= t) lo = mid; else hi = mid;
  }
  const [v0, v1] = [values[lo], values[hi]];
  if (v0 === null || v1 === null) return null;
  const span = times[hi] - times[lo];
  return span > 0 ? v0 + ((v1 - v0) * (t - times[lo])) / span : v0;
}
