// uPlot charts: the channel groups the console draws, live charts that follow a run, and
// trace charts whose zoom fetches a finer resolution from the server.

import uPlot from "uplot";

const LEFT = "#1565c0";
const RIGHT = "#c62828";

/** The four chart groups of the live view and the run page. */
export const CHARTS = [
  {id: "speed", title: "Sprocket speed: target vs measured", axes: [{scale: "rad/s"}], series: [
    {name: "target_speed_l", label: "target L", stroke: LEFT, dash: [6, 4]},
    {name: "speed_l", label: "measured L", stroke: LEFT},
    {name: "target_speed_r", label: "target R", stroke: RIGHT, dash: [6, 4]},
    {name: "speed_r", label: "measured R", stroke: RIGHT},
  ]},
  {id: "torque", title: "Sprocket torque", axes: [{scale: "N·m"}], series: [
    {name: "torque_l", label: "torque L", stroke: LEFT},
    {name: "torque_r", label: "torque R", stroke: RIGHT},
  ]},
  {id: "sync", title: "Sync error (ω_l − ω_l*) − (ω_r − ω_r*)", axes: [{scale: "rad/s"}], series: [
    {name: "sync_error", label: "sync error", stroke: "#6a1b9a"},
  ]},
  {id: "load", title: "Upper layer: road load and J_equ", axes: [{scale: "N·m"}, {scale: "kg·m²"}],
   series: [
     {name: "road_load_l", label: "road load L", stroke: LEFT, scale: "N·m"},
     {name: "road_load_r", label: "road load R", stroke: RIGHT, scale: "N·m"},
     {name: "inertia_l", label: "J_equ L", stroke: "#0097a7", scale: "kg·m²", dash: [3, 3]},
     {name: "inertia_r", label: "J_equ R", stroke: "#ef6c00", scale: "kg·m²", dash: [3, 3]},
   ]},
];

export const CHART_CHANNELS = CHARTS.flatMap((c) => c.series.map((s) => s.name));

/** Colours for runs in an overlay. */
export const RUN_COLOURS = ["#1565c0", "#c62828", "#2e7d32", "#6a1b9a", "#ef6c00", "#00838f",
                            "#5d4037", "#ad1457"];

function axisFor(spec, index) {
  return {scale: spec.scale, label: spec.scale, side: index === 0 ? 3 : 1,
          grid: {show: index === 0}, size: 62};
}

/** uPlot options for one chart group. */
export function chartOptions(spec, width, {range, syncKey, height = 210, hooks} = {}) {
  const firstScale = spec.axes[0].scale;
  const scales = {x: {time: false, range}};
  for (const axis of spec.axes) scales[axis.scale] = {auto: true};
  return {
    width, height,
    scales,
    // With a setSelect hook the caller zooms (and fetches); otherwise uPlot zooms by itself.
    cursor: {
      ...(syncKey ? {sync: {key: syncKey}} : {}),
      drag: {x: true, y: false, setScale: !(hooks && hooks.setSelect)},
    },
    legend: {live: true},
    axes: [{label: "t (s)", size: 40}, ...spec.axes.map(axisFor)],
    series: [
      {label: "t (s)", value: (u, v) => (v === null || v === undefined ? "—" : v.toFixed(3))},
      ...spec.series.map((s) => ({
        // width 1: a fractional width costs ~5x more to rasterise without a GPU
        label: s.label, stroke: s.stroke, width: 1, dash: s.dash, scale: s.scale || firstScale,
        points: {show: false}, spanGaps: false,
        value: (u, v) => (v === null || v === undefined ? "—" : v.toPrecision(5)),
      })),
    ],
    hooks: hooks || {},
  };
}

/** A chart panel (title + uPlot) inside `container`; returns {chart, el}. */
export function makeChart(container, spec, data, opts = {}) {
  const el = document.createElement("div");
  el.className = "chart";
  el.dataset.chart = spec.id;
  const title = document.createElement("h3");
  title.textContent = spec.title;
  el.append(title);
  container.append(el);
  const width = Math.max(200, el.clientWidth - 10);
  const chart = new uPlot(chartOptions(spec, width, opts), data, el);
  return {chart, el};
}

/** Resize charts with their panels. Returns the observer (disconnect it on cleanup). */
export function followSize(entries) {
  const observer = new ResizeObserver(() => {
    for (const {chart, el} of entries) {
      const width = Math.max(200, el.clientWidth - 10);
      if (Math.abs(width - chart.width) > 2) chart.setSize({width, height: chart.height});
    }
  });
  for (const {el} of entries) observer.observe(el);
  return observer;
}

/**
 * uPlot draws a gap only at null (a NaN is joined across): a series with NaN (the buffer's
 * gaps, missing values) becomes a plain array with null there; others stay typed arrays.
 */
export function withGaps(data) {
  return data.map((column, i) => {
    if (i === 0 || !column.some((v) => v !== v)) return column;
    return Array.from(column, (v) => (v === v ? v : null));
  });
}

// --- live charts ---------------------------------------------------------------------------

export const DRAW_MEASURE = "trackbench:live-charts-draw";

/**
 * Charts that follow a SampleBuffer: redrawn at most once per animation frame when new
 * samples came, showing the last `windowSeconds` (follow) or holding still (pause; drag to
 * zoom then). Each redraw is a User Timing measure named DRAW_MEASURE (its duration: the
 * four charts' redraw; its detail: the samples in the window), which bench/bench_console.py
 * reads with a PerformanceObserver.
 */
export class LiveCharts {
  constructor(container, buffer, {windowSeconds = 10, specs = CHARTS, markers} = {}) {
    this.buffer = buffer;
    this.windowSeconds = windowSeconds;
    this.following = true;
    this.dirty = true;
    this.specs = specs;
    const range = (u, min, max) => {
      if (!this.following) return [min, max];
      const end = this.buffer.lastTime ?? 0;
      return [Math.max(end - this.windowSeconds, 0), Math.max(end, this.windowSeconds)];
    };
    const hooks = markers ? markerHooks(markers) : undefined;
    this.entries = specs.map((spec) => makeChart(container, spec, this.data(spec, null),
                                                 {range, hooks}));
    this.observer = followSize(this.entries);
    this.running = true;
    const tick = () => {
      if (!this.running) return;
      if (this.dirty && this.following) this.draw();
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  }

  /** The window's data for one chart: about two points per pixel column (min and max). */
  data(spec, chart) {
    const end = this.buffer.lastTime ?? 0;
    const pixels = chart ? chart.bbox.width / devicePixelRatio : 1000;
    return withGaps(this.buffer.view(spec.series.map((s) => s.name), end - this.windowSeconds,
                                     Math.max(200, Math.round(2 * pixels))));
  }

  draw() {
    const started = performance.now();
    this.dirty = false;
    for (let i = 0; i < this.entries.length; i += 1) {
      const {chart} = this.entries[i];
      chart.setData(this.data(this.specs[i], chart));
    }
    const end = this.buffer.lastTime ?? 0;
    const detail = {samples: this.buffer.countSince(end - this.windowSeconds)};
    // uPlot redraws in a microtask queued by setData: this one runs after all of them.
    // Cleared at once: an observer still gets it, and a long run's timeline does not grow.
    queueMicrotask(() => {
      performance.measure(DRAW_MEASURE, {start: started, detail});
      performance.clearMeasures(DRAW_MEASURE);
    });
  }

  markDirty() { this.dirty = true; }

  setWindow(seconds) {
    this.windowSeconds = seconds;
    this.dirty = true;
  }

  pause() { this.following = false; }

  follow() {
    this.following = true;
    this.dirty = true;
  }

  destroy() {
    this.running = false;
    this.observer.disconnect();
    for (const {chart} of this.entries) chart.destroy();
  }
}

// --- trace charts (finished or running runs, from the trace endpoint) ------------------------

/**
 * Charts of a stored trace. `fetchTrace(start, end, points)` returns the trace endpoint's
 * answer. Dragging over a chart zooms all of them and fetches that window at the charts'
 * resolution; double-click (or `resetZoom`) goes back to the whole run.
 */
export class TraceCharts {
  constructor(container, fetchTrace, {specs = CHARTS, onLoad} = {}) {
    this.fetchTrace = fetchTrace;
    this.specs = specs;
    this.onLoad = onLoad || (() => {});
    this.window = null; // [start, end] loaded, null for the whole run
    this.loading = 0;
    this.entries = [];
    this.container = container;
  }

  async load(start = null, end = null) {
    const ticket = ++this.loading;
    const width = this.entries[0]?.chart.bbox.width / devicePixelRatio
      || this.container.clientWidth || 800;
    const points = Math.min(Math.max(Math.round(width * 2), 200), 8000);
    const trace = await this.fetchTrace(start, end, points);
    if (ticket !== this.loading) return trace; // a newer zoom came first
    this.window = start === null ? null : [start, end];
    this.show(trace, start, end);
    this.onLoad(trace, this.window);
    return trace;
  }

  tableFor(spec, trace) {
    return [trace.time, ...spec.series.map((s) => trace.channels[s.name].map(
      (v) => (v === null ? null : v)))];
  }

  show(trace, start, end) {
    if (!this.entries.length) {
      const hooks = {setSelect: [(u) => this.zoomed(u)]};
      this.entries = this.specs.map((spec) => makeChart(this.container, spec,
        this.tableFor(spec, trace), {syncKey: "trace", hooks}));
      for (const {chart} of this.entries) {
        chart.over.addEventListener("dblclick", (event) => {
          event.stopPropagation();
          this.resetZoom();
        }, true);
      }
      this.observer = followSize(this.entries);
      return;
    }
    this.specs.forEach((spec, i) => {
      const {chart} = this.entries[i];
      chart.setData(this.tableFor(spec, trace), start === null);
      if (start !== null) chart.setScale("x", {min: start, max: end});
    });
  }

  /** A drag selection: zoom every chart to it and fetch that window. */
  zoomed(u) {
    if (u.select.width < 5) return;
    const start = u.posToVal(u.select.left, "x");
    const end = u.posToVal(u.select.left + u.select.width, "x");
    u.setSelect({left: 0, top: 0, width: 0, height: 0}, false);
    this.load(Math.max(start, 0), end).catch((error) => console.error(error));
  }

  resetZoom() {
    return this.load(null, null);
  }

  destroy() {
    this.observer?.disconnect();
    for (const {chart} of this.entries) chart.destroy();
  }
}

// --- markers: disturbances (bands from start to end, or a line from start on) and events -----

/** The disturbances of a profile spec as markers {start, end, label, colour}. */
export function disturbanceMarkers(spec) {
  return (spec?.disturbances || []).map((d) => ({
    start: d.start,
    end: d.duration ? d.start + d.duration : null,
    label: `${d.type} ${d.side ?? ""}`.trim(),
    colour: "rgba(239, 108, 0, 0.16)",
  }));
}

/**
 * uPlot hooks drawing `markers()` over the plot: a shaded band for a marker with an end, a
 * dashed vertical line (with its label) for one without.
 */
export function markerHooks(markers) {
  return {draw: [(u) => drawMarkers(u, markers())]};
}

function drawMarkers(u, list) {
  if (!list.length) return;
  const {ctx} = u;
  const {left, top, width, height} = u.bbox;
  const [min, max] = [u.scales.x.min, u.scales.x.max];
  ctx.save();
  ctx.beginPath();
  ctx.rect(left, top, width, height);
  ctx.clip();
  ctx.font = `${Math.round(10 * devicePixelRatio)}px sans-serif`;
  for (const m of list) {
    if (m.start === null || m.start === undefined || m.start > max) continue;
    if (m.end !== null && m.end !== undefined && m.end < min) continue;
    const x0 = u.valToPos(m.start, "x", true);
    if (m.end !== null && m.end !== undefined && m.end > m.start) {
      ctx.fillStyle = m.colour || "rgba(239, 108, 0, 0.16)";
      ctx.fillRect(x0, top, u.valToPos(m.end, "x", true) - x0, height);
    } else {
      ctx.strokeStyle = m.line || "#ef6c00";
      ctx.setLineDash([4 * devicePixelRatio, 3 * devicePixelRatio]);
      ctx.lineWidth = devicePixelRatio;
      ctx.beginPath();
      ctx.moveTo(x0, top);
      ctx.lineTo(x0, top + height);
      ctx.stroke();
    }
    ctx.fillStyle = m.line || "#8d4b00";
    ctx.fillText(m.label || "", x0 + 3 * devicePixelRatio, top + 11 * devicePixelRatio);
  }
  ctx.restore();
}
