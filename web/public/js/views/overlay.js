// Overlay of two or more runs: one chart per channel, one line per run, time since start.

import uPlot from "uplot";

import {api} from "../api.js";
import {RUN_COLOURS, followSize} from "../charts.js";
import {fill, h, hashQuery, num} from "../dom.js";
import {setEstopBench} from "../estop.js";
import {passBadge} from "../widgets.js";

const CHANNELS = ["speed_l", "speed_r", "target_speed_l", "target_speed_r", "torque_l",
                  "torque_r", "sync_error", "road_load_l", "road_load_r", "inertia_l",
                  "inertia_r", "vehicle_speed", "curvature", "slope", "heading", "normal_load_l",
                  "normal_load_r", "slip_l", "slip_r", "command_l", "command_r"];
const DEFAULT = ["speed_l", "speed_r", "sync_error", "torque_l", "torque_r"];
const POINTS = 2000;

export function render(main) {
  setEstopBench(null);
  const ids = (hashQuery().get("runs") || "").split(",").map(Number).filter((n) => n > 0);
  const chosen = new Set((hashQuery().get("channels") || DEFAULT.join(",")).split(","));
  const legend = h("div", {class: "panel", id: "overlay-runs"});
  const chartsEl = h("div", {class: "charts", id: "overlay-charts"});
  const addInput = h("input", {type: "number", min: 1, placeholder: "run id", id: "overlay-add"});
  const picker = h("div", {class: "row panel", id: "overlay-channels"},
    CHANNELS.map((name) => h("label", {}, h("input", {type: "checkbox", value: name,
      checked: chosen.has(name), onchange: (event) => {
        if (event.target.checked) chosen.add(name); else chosen.delete(name);
        navigate(ids, chosen);
      }}), ` ${name}`)));
  main.append(
    h("div", {class: "row"}, h("h1", {}, `Overlay of runs ${ids.join(", ")}`),
      h("span", {class: "spacer"}), addInput,
      h("button", {type: "button", onclick: () => {
        const id = Number(addInput.value);
        if (id > 0 && !ids.includes(id)) navigate([...ids, id], chosen);
      }}, "Add run")),
    legend, picker, chartsEl);
  if (ids.length < 2) {
    fill(chartsEl, h("p", {class: "muted"}, "Pick two or more runs on the results page."));
    return null;
  }
  let entries = [];
  let observer = null;
  load().catch((error) => fill(chartsEl, h("p", {class: "error"}, error.message)));

  async function load() {
    const names = CHANNELS.filter((c) => chosen.has(c));
    const runs = await Promise.all(ids.map((id) => api("GET", `/runs/${id}`)));
    fill(legend, h("table", {},
      h("tr", {}, h("th", {}, ""), h("th", {}, "Run"), h("th", {}, "Profile"), h("th", {}, "State"),
        h("th", {}, "Result"), h("th", {}, "Parameters"), h("th", {class: "num"}, "Sync max")),
      runs.map((run, i) => h("tr", {"data-run": run.id},
        h("td", {}, h("span", {class: "badge", style: `background:${colour(i)};color:#fff`}, " ")),
        h("td", {}, h("a", {href: `#/runs/${run.id}`}, String(run.id))),
        h("td", {}, `${run.profile_name} v${run.profile_version}`), h("td", {}, run.state),
        h("td", {}, passBadge(run.passed)),
        h("td", {}, Object.entries(run.parameters || {}).map(([k, v]) => `${k}=${v}`).join(", ")),
        h("td", {class: "num"}, num(run.metrics?.sync_deviation_max, 3))))));
    const withTrace = runs.filter((r) => r.trace && r.trace.n_samples);
    if (!names.length) {
      fill(chartsEl, h("p", {class: "muted"}, "Pick a channel."));
      return;
    }
    const traces = await Promise.all(withTrace.map((run) => api("GET", `/runs/${run.id}/trace`,
      {query: {channels: names.join(","), points: POINTS}})));
    fill(chartsEl);
    entries = names.map((name) => overlayChart(chartsEl, name, withTrace, traces, runs));
    observer = followSize(entries);
  }

  return () => {
    observer?.disconnect();
    for (const {chart} of entries) chart.destroy();
  };
}

function navigate(ids, chosen) {
  location.hash = `#/overlay?runs=${ids.join(",")}&channels=${[...chosen].join(",")}`;
}

function colour(i) {
  return RUN_COLOURS[i % RUN_COLOURS.length];
}

function overlayChart(container, name, runs, traces, allRuns) {
  const el = h("div", {class: "chart", "data-chart": name},
    h("h3", {}, `${name} [${traces[0]?.units?.[name] ?? ""}]`));
  container.append(el);
  const data = uPlot.join(traces.map((t) => [t.time, t.channels[name]]));
  const chart = new uPlot({
    width: Math.max(300, el.clientWidth - 10), height: 220,
    scales: {x: {time: false}},
    cursor: {sync: {key: "overlay"}},
    axes: [{label: "t (s)", size: 40}, {size: 62}],
    series: [{label: "t (s)"}, ...runs.map((run) => ({
      label: `run ${run.id}`, stroke: colour(allRuns.indexOf(run)), width: 1, spanGaps: true,
      points: {show: false},
    }))],
  }, data, el);
  return {chart, el};
}
