// Run live view: charts that follow the run, status indicators, the event log, abort.

import {api, onConnection, session} from "../api.js";
import {CHART_CHANNELS, LiveCharts, disturbanceMarkers} from "../charts.js";
import {fill, h, num} from "../dom.js";
import {setEstopBench} from "../estop.js";
import {LiveStream, SampleBuffer} from "../live.js";
import {isFinal} from "../states.js";
import {verdictBanner} from "../verdict.js";
import {openView3d} from "../view3d.js";
import {badge, confirmDialog, indicator} from "../widgets.js";

const WINDOWS = [5, 10, 30, 60];
const STATUS_MS = 250;
const BENCH_POLL_MS = 2000;
const MARGIN_SPAN_S = 2; // limit margins over the last seconds
const RATE_SPAN_MS = 2000; // frames come every 50 ms: count over a few dozen
const FLAG_TEXT = {1: "bad sample", 2: "no steady state"};
const MARKED_EVENTS = ["fault", "limit_trip", "operator_action", "estop"]; // lines on the charts
const READOUTS = [
  ["Left", [["speed_l", "speed", "rad/s"], ["target_speed_l", "target", "rad/s"],
            ["torque_l", "torque", "N·m"]]],
  ["Right", [["speed_r", "speed", "rad/s"], ["target_speed_r", "target", "rad/s"],
             ["torque_r", "torque", "N·m"]]],
  ["Both", [["sync_error", "sync error", "rad/s"]]],
];
// the environmental chamber's channels (core/loop.py; null/NaN: the run has no chamber)
const CHAMBER_CHANNELS = ["chamber_temperature", "chamber_humidity",
  "chamber_temperature_setpoint", "chamber_humidity_setpoint", "chamber_state"];
const CHAMBER_STATES = ["stopped", "running", "alarm", "fault"];

export function render(main, runIdText) {
  const runId = Number(runIdText);
  const view = new LiveView(main, runId);
  return () => view.destroy();
}

class LiveView {
  constructor(main, runId) {
    this.runId = runId;
    this.state = "unknown";
    this.connected = false;
    this.ended = false;
    this.t0 = null;
    this.clockOffset = 0; // server clock − local clock, s
    this.limits = null;
    this.safety = null;
    this.bench = null;
    this.benchStatus = null;
    this.faults = [];
    this.events = new Map();
    this.rate = {total: 0, at: performance.now(), hz: null};
    this.build(main);
    this.buffer = new SampleBuffer([...CHART_CHANNELS, "flags", ...CHAMBER_CHANNELS],
      Math.max(...WINDOWS) * 2);
    this.charts = new LiveCharts(this.chartsEl, this.buffer,
                                 {windowSeconds: 10, markers: () => this.markers()});
    this.timers = [setInterval(() => this.showStatus(), STATUS_MS)];
    this.unsubscribe = onConnection(() => this.showState());
    this.start().catch((error) => fill(this.banner, h("div", {class: "banner offline"},
      `Could not open run ${runId}: ${error.message}`)));
  }

  build(main) {
    this.title = h("h1", {}, `Run ${this.runId}`);
    this.stateEl = h("span", {id: "run-state"});
    this.timeEl = h("strong", {id: "run-time", class: "progress-time"}, "t = —");
    this.windowSelect = h("select", {id: "window", onchange: () =>
      this.charts.setWindow(Number(this.windowSelect.value))},
      WINDOWS.map((s) => h("option", {value: s, selected: s === 10}, `${s} s window`)));
    this.followButton = h("button", {type: "button", id: "follow", onclick: () => this.toggle()},
      "Pause");
    this.abortButton = h("button", {type: "button", class: "danger", id: "abort",
      onclick: () => this.abort(), disabled: !session.can("operator")}, "Abort run…");
    this.banner = h("div", {id: "live-banner"});
    this.progressText = h("span", {class: "row"});
    this.progressBar = h("span", {});
    this.progressMeter = h("div", {class: "meter progress-meter", role: "progressbar",
      "aria-label": "Run progress", "aria-valuemin": 0, "aria-valuemax": 100, "aria-valuenow": 0},
      this.progressBar);
    this.descriptionEl = h("div", {class: "small muted"});
    this.progressEl = h("div", {class: "panel progress", id: "progress", role: "group",
                                "aria-label": "Progress"},
      h("div", {class: "row"}, this.timeEl, this.progressText), this.progressMeter,
      this.descriptionEl);
    this.readoutsEl = h("div", {class: "readouts idle", id: "readouts", role: "group",
                                "aria-label": "Readouts"}, READOUTS.map(([side, items]) =>
      h("div", {class: "readout-side"}, h("h3", {}, side), items.map(([name, label, unit]) =>
        h("div", {class: "readout", "data-readout": name},
          h("span", {class: "label"}, label),
          h("span", {class: "reading"}, "—"), h("span", {class: "unit"}, unit))))));
    this.strip = h("div", {class: "status-strip", id: "indicators"});
    this.chartsEl = h("div", {class: "charts", id: "live-charts"});
    this.eventsEl = h("tbody");
    main.append(
      h("div", {class: "row"}, this.title, this.stateEl, h("span", {class: "spacer"}),
        h("a", {class: "button", href: `#/runs/${this.runId}`}, "Run page"),
        h("button", {type: "button", onclick: () => openView3d(this.runId)}, "3D view")),
      this.banner, this.progressEl, this.readoutsEl,
      h("div", {class: "row panel"}, h("label", {for: "window", class: "sr-only"}, "Chart window"),
        this.windowSelect, this.followButton,
        h("span", {class: "muted small wide-only"},
          "Paused: drag over a chart to zoom, double-click to reset."),
        h("span", {class: "spacer"}), this.abortButton),
      this.chartsEl,
      h("h2", {}, "Status"), this.strip,
      h("h2", {}, "Event log"),
      h("div", {class: "panel events", tabindex: 0, role: "region", "aria-label": "Event log"},
        h("table", {id: "events"},
        h("thead", {}, h("tr", {}, h("th", {class: "num"}, "t (s)"), h("th", {}, "kind"),
                         h("th", {}, "message"), h("th", {}, "who"))), this.eventsEl)));
  }

  async start() {
    const [run, config, events] = await Promise.all([
      api("GET", `/runs/${this.runId}`),
      this.config(),
      api("GET", `/runs/${this.runId}/events`),
    ]);
    this.run = run;
    this.bench = run.bench;
    setEstopBench(run.bench);
    this.safety = config.safety_limits;
    fill(this.title, `Run ${run.id}: ${run.profile_name} v${run.profile_version} on ${run.bench}`);
    try {
      const version = await api("GET", `/profiles/${run.profile_id}/versions/${run.profile_version}`);
      this.spec = version.spec;
      this.limits = version.spec.limits;
    } catch { /* the indicators then show the safety limits only */ }
    for (const event of events) this.addEvent(event);
    this.setState(run.state);
    this.stream = new LiveStream(this.runId, {
      channels: [...CHART_CHANNELS, "flags", ...CHAMBER_CHANNELS],
      onMessage: (message) => this.receive(message),
      onStatus: (status) => {
        this.connected = status.connected;
        this.attempt = status.attempt;
        this.showState();
        this.showStatus();
      },
    });
    this.pollBench();
  }

  /** The console settings, and the server clock's offset from the shortest of three round
   * trips (for the loop lag: the loop stamps samples with the server's clock). */
  async config() {
    let best = null;
    let config = null;
    for (let i = 0; i < 3; i += 1) {
      const sent = Date.now() / 1000;
      config = await api("GET", "/console/config");
      const received = Date.now() / 1000;
      if (best === null || received - sent < best.trip) {
        best = {trip: received - sent, offset: config.server_time - (sent + received) / 2};
      }
    }
    this.clockOffset = best.offset;
    return config;
  }

  /** The bench's status now, then every BENCH_POLL_MS (one timer at a time). */
  async pollBench() {
    clearTimeout(this.benchTimer);
    if (this.destroyed) return;
    try {
      this.benchStatus = (await api("GET", `/benches/${encodeURIComponent(this.bench)}`)).status;
    } catch {
      this.benchStatus = null;
    }
    if (!this.destroyed) this.benchTimer = setTimeout(() => this.pollBench(), BENCH_POLL_MS);
  }

  receive(message) {
    switch (message.type) {
      case "hello": this.setState(message.state); break;
      case "state": this.setState(message.state); break;
      case "frame":
        if (message.t0 !== undefined) this.t0 = message.t0;
        if (this.buffer.append(message.time, message.channels)) this.charts.markDirty();
        break;
      case "event": this.addEvent(message); break;
      case "dropped":
        this.addEvent({kind: "info", message: `the console missed ${message.count} live ` +
          "messages (too slow); the stored trace is complete", time: null});
        break;
      case "end": this.end(message); break;
      default: break;
    }
  }

  setState(state) {
    this.state = state;
    this.showState();
  }

  /** The state badge: never "running" unless the stream is connected. */
  showState() {
    let shown = this.state;
    if (!this.ended && !isFinal(this.state) && !this.connected) shown = "unknown";
    fill(this.stateEl, badge(shown, shown === "unknown" && !this.ended
      ? "unknown (connection lost, retrying)" : shown));
    if (!this.connected && !this.ended && this.stream) {
      fill(this.banner, h("div", {class: "banner offline", id: "live-lost"},
        `Live connection to run ${this.runId} lost; reconnecting (attempt ` +
        `${this.attempt || 1}). The state shown is unknown until it is back.`));
    } else if (!this.ended) {
      fill(this.banner);
    }
    this.abortButton.disabled = !session.can("operator") || isFinal(this.state) || this.ended;
  }

  end(message) {
    this.ended = true;
    this.setState(message.state);
    this.pollBench(); // the bench's state now (e-stopped, idle) rather than in 2 s
    const why = h("span", {}, message.message || "");
    const verdict = h("div", {id: "live-verdict"});
    const stopped = this.benchStatus?.state === "estopped" || /e-?stop/i.test(message.message || "");
    fill(this.banner, h("div", {class: `banner ${stopped ? "stopped" : "ended"}`, id: "live-ended",
                                role: "status"},
      `Run ended: ${message.state}. `, why, " ",
      h("a", {href: `#/runs/${this.runId}`}, "Open the results"), verdict));
    this.charts.markDirty();
    // the verdict and the reason are in the stored run (a late joiner's end carries no reason)
    api("GET", `/runs/${this.runId}`).then((run) => {
      if (!message.message) why.textContent = run.message;
      if (/e-?stop/i.test(run.message || "")) {
        this.banner.firstChild?.classList.replace("ended", "stopped");
      }
      fill(verdict, verdictBanner(run));
    }).catch(() => {});
  }

  addEvent(event) {
    // REST events carry run_time (and a wall-clock time); live ones the loop time as time
    const t = event.run_time ?? (typeof event.time === "number" ? event.time : null);
    const key = `${t}|${event.message}`;
    if (this.events.has(key)) return;
    this.events.set(key, event);
    const kind = event.kind;
    if (kind === "fault") this.faults.push(event);
    if (/chamber/.test(event.message || "")) this.chamberEvent = event;
    this.eventsEl.prepend(h("tr", {class: kind},
      h("td", {class: "num"}, typeof t === "number" ? num(t, 3) : ""),
      h("td", {}, event.loop_kind ? `${kind} (${event.loop_kind})` : kind),
      h("td", {}, event.message), h("td", {}, event.user || "")));
  }

  toggle() {
    if (this.charts.following) {
      this.charts.pause();
      this.followButton.textContent = "Follow";
    } else {
      this.charts.follow();
      this.followButton.textContent = "Pause";
    }
  }

  async abort() {
    const ok = await confirmDialog(`Abort run ${this.runId}? The bench ramps its torque down ` +
      "and the run ends aborted (its data is kept).", "Abort run");
    if (!ok) return;
    try {
      await api("POST", `/runs/${this.runId}/abort`);
      this.addEvent({kind: "operator_action", message: "abort requested from the console",
                     time: this.buffer.lastTime});
    } catch (error) {
      fill(this.banner, h("div", {class: "banner offline"}, `Abort failed: ${error.message}`));
    }
  }

  // --- indicators ----------------------------------------------------------------------------

  showStatus() {
    const b = this.buffer;
    const t = b.lastTime;
    this.timeEl.dataset.t = t ?? "";
    const now = performance.now();
    if (now - this.rate.at >= RATE_SPAN_MS) {
      this.rate.hz = ((b.total - this.rate.total) * 1000) / (now - this.rate.at);
      this.rate.total = b.total;
      this.rate.at = now;
    }
    const live = this.connected && !this.ended;
    this.showProgress(t);
    this.showReadouts(live && this.state === "running");
    if (live && this.state !== "running") { // queued or conditioning: the drives do not run yet
      fill(this.strip, ["Loop lag", "Samples", "Drives", "Upper layer", "Limit margins"].map(
        (label) => indicator(label, "—", "unknown", `run ${this.state}`)),
        this.chamberIndicator()); // conditioning: the chamber is what runs
      return;
    }
    if (this.ended) { // nothing runs: the indicators rest, but a stop's cause stays red
      const causes = [this.driveIndicator(), this.chamberIndicator()]
        .filter((el) => el.classList.contains("bad"));
      fill(this.strip, causes,
        indicator("Run", "ended", "unknown", "nothing runs: the indicators rest"));
      return;
    }
    if (!live) { // nothing shown may look current while the link is down
      fill(this.strip, ["Loop lag", "Samples", "Drives", "Upper layer", "Chamber",
                        "Limit margins"].map(
        (label) => indicator(label, "unknown", "unknown", "not connected")));
      return;
    }
    fill(this.strip,
      this.lagIndicator(live, t), this.rateIndicator(live),
      this.driveIndicator(), this.flagIndicator(), this.chamberIndicator(),
      ...this.marginIndicators());
  }

  /** t of the duration, the time left, the current segment in words, the stable phase. */
  showProgress(t) {
    const spec = this.spec;
    const duration = spec?.duration ?? null;
    const now = t ?? 0;
    const segments = spec?.segments || [];
    const index = segments.findIndex((seg) => now >= seg.start && now < (seg.end ?? Infinity));
    const current = segments[index === -1 ? segments.length - 1 : index];
    const stable = spec?.stable_phase;
    const inStable = stable && now >= stable.start && now <= stable.end;
    const share = duration ? Math.min(now / duration, 1) : 0;
    this.timeEl.textContent = t === null ? "t = —"
      : `t = ${now.toFixed(1)} s of ${duration === null ? "?" : duration.toFixed(1)} s`;
    fill(this.progressText,
      duration !== null && t !== null
        ? h("span", {}, `${Math.max(duration - now, 0).toFixed(1)} s remaining`) : null,
      current ? h("span", {"data-segment": index}, `segment ${segments.indexOf(current) + 1} ` +
        `of ${segments.length}: ${segmentWords(current)}`) : null,
      inStable ? badge("running", "stable phase (Table 1)") : null);
    this.progressMeter.setAttribute("aria-valuenow", String(Math.round(share * 100)));
    this.progressBar.style.width = `${share * 100}%`;
    this.descriptionEl.textContent = spec?.description || "";
  }

  /** The newest value of each channel, large; grey dashes when nothing runs. */
  showReadouts(running) {
    this.readoutsEl.classList.toggle("idle", !running);
    for (const el of this.readoutsEl.querySelectorAll("[data-readout]")) {
      const value = running ? this.buffer.last(el.dataset.readout) : null;
      el.querySelector(".reading").textContent = value === null || Number.isNaN(value)
        ? "—" : reading(value);
    }
  }

  /** Chart markers: the profile's disturbances, and faults, trips and operator actions. */
  markers() {
    const events = [...this.events.values()]
      .filter((e) => MARKED_EVENTS.includes(e.kind))
      .map((e) => ({start: e.run_time ?? (typeof e.time === "number" ? e.time : null), end: null,
                    label: e.kind, line: e.kind === "operator_action" ? "#37474f" : "#c62828"}));
    return [...disturbanceMarkers(this.spec), ...events];
  }

  lagIndicator(live, t) {
    if (!live) return indicator("Loop lag", "—", "unknown", this.ended ? "run ended" : "not connected");
    if (this.t0 === null || t === null) {
      return indicator("Loop lag", "n/a", "ok", "as fast as possible: no wall clock");
    }
    // never below 0: a sample cannot arrive before it was taken (the offset is approximate)
    const lag = Math.max(0, Date.now() / 1000 + this.clockOffset - (this.t0 + t));
    const level = lag < 0.25 ? "ok" : lag < 1 ? "warn" : "bad";
    return indicator("Loop lag", `${num(lag * 1000, 0)} ms`, level,
      "newest sample's age: loop, storage and network");
  }

  rateIndicator(live) {
    const hz = this.rate.hz;
    if (!live || hz === null) return indicator("Samples", "—", "unknown", "per second received");
    const level = this.t0 === null || hz > 800 ? "ok" : hz > 500 ? "warn" : "bad";
    return indicator("Samples", `${num(hz, 0)} /s`, level, "1000 /s in real time");
  }

  driveIndicator() {
    const status = this.benchStatus;
    if (!status) return indicator("Drives", "unknown", "unknown", "bench not reachable");
    if (status.state === "estopped") {
      return indicator("Drives", "e-stopped", "bad", status.estop_reason || "");
    }
    if (!status.worker_alive) return indicator("Drives", "worker offline", "bad", "");
    const fault = this.faults[this.faults.length - 1];
    if (fault) return indicator("Drives", "fault", "bad", fault.message);
    return indicator("Drives", "ok", "ok", `worker pid ${status.worker?.pid ?? "?"}`);
  }

  flagIndicator() {
    const flags = this.buffer.last("flags");
    if (flags === null || Number.isNaN(flags)) return indicator("Upper layer", "—", "unknown", "");
    const set = Object.entries(FLAG_TEXT).filter(([bit]) => flags & Number(bit)).map(([, t]) => t);
    return indicator("Upper layer", set.length ? set.join(", ") : "ok", set.length ? "warn" : "ok",
      "holds the last good values while flagged");
  }

  /** The chamber panel: air temperature and humidity, their set-points, state, alarms. */
  chamberIndicator() {
    const value = (name) => {
      const v = this.buffer.last(name);
      return v === null || v === undefined || Number.isNaN(v) ? null : v;
    };
    const [t, rh, tSet, rhSet, code] = CHAMBER_CHANNELS.map(value);
    const alarm = this.chamberEvent?.message || "";
    if (t === null) {
      return indicator("Chamber", alarm ? "stopped the run" : "none", alarm ? "bad" : "unknown",
        alarm || (this.state === "conditioning" ? "conditioning (see the event log)" : "no chamber"));
    }
    const state = CHAMBER_STATES[code] ?? "unknown";
    const level = state === "alarm" || state === "fault" || alarm ? "bad" : "ok";
    const el = indicator("Chamber", `${num(t, 1)} °C · ${num(rh, 0)} %`, level,
      `set ${num(tSet, 1)} °C · ${num(rhSet, 0)} %, ${state}${alarm ? `: ${alarm}` : ""}`);
    el.id = "chamber-panel";
    return el;
  }

  marginIndicators() {
    const since = (this.buffer.lastTime ?? 0) - MARGIN_SPAN_S;
    const max = (...names) => Math.max(...names.map((n) => this.buffer.maxAbs(n, since) ?? 0));
    const out = [];
    const s = this.safety;
    if (s) {
      out.push(margin("Speed vs trip limit", max("speed_l", "speed_r"), s.max_speed, "rad/s"));
      out.push(margin("Torque vs trip limit", max("torque_l", "torque_r"), s.max_torque, "N·m"));
      out.push(margin("Sync error vs trip limit", max("sync_error"), s.max_sync_error, "rad/s"));
    }
    if (this.limits?.max_sync_error) {
      out.push(margin("Sync error vs pass limit", max("sync_error"), this.limits.max_sync_error,
                      "rad/s"));
    }
    return out;
  }

  destroy() {
    this.destroyed = true;
    for (const timer of this.timers) clearTimeout(timer);
    clearTimeout(this.benchTimer);
    this.unsubscribe();
    this.stream?.close();
    this.charts.destroy();
    setEstopBench(null);
  }
}

/** A readout: fixed point with two decimals, never an exponent nor "-0.00". */
function reading(value) {
  return Math.abs(value) < 0.005 ? "0.00" : value.toFixed(2);
}

/** "0–30 s: 3.0 m/s (10.8 km/h), κ 0.033 1/m, slope 8°". */
function segmentWords(seg) {
  const parts = [];
  if (seg.speed !== null && seg.speed !== undefined) {
    parts.push(`${num(seg.speed, 1)} m/s (${num(seg.speed * 3.6, 1)} km/h)`);
  }
  if (seg.acceleration) parts.push(`accelerating ${num(seg.acceleration, 2)} m/s²`);
  if (seg.curvature) parts.push(`turn κ ${num(seg.curvature, 3)} 1/m`);
  else if (seg.steering_wheel_angle_deg) parts.push(`wheel ${num(seg.steering_wheel_angle_deg, 0)}°`);
  else parts.push("straight");
  if (seg.slope_deg) parts.push(`slope ${num(seg.slope_deg, 1)}°`);
  return `${num(seg.start, 0)}–${num(seg.end, 0)} s, ${parts.join(", ")}`;
}

/** A limit margin: the largest |value| lately against its limit, with a meter. */
function margin(label, value, limit, unit) {
  const used = limit ? value / limit : 0;
  const level = used < 0.7 ? "ok" : used < 0.9 ? "warn" : "bad";
  const el = indicator(label, `${num(value, 2)} / ${num(limit, 2)} ${unit}`, level,
    `margin ${num((1 - used) * 100, 0)} %`);
  el.append(h("div", {class: `meter ${level}`},
    h("span", {style: `width: ${Math.min(used, 1) * 100}%`})));
  return el;
}
