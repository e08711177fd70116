// Profile editor: general settings, segments, disturbances, limits, control options, stable
// phase, steering, vehicle and soil. Every change is checked by the server (the preview
// endpoint validates the whole profile): its messages are shown at the field they name, and
// a valid profile is drawn (target speed, curvature, slope and heading over time).

import uPlot from "uplot";

import {ApiError, api, session} from "../api.js";
import {disturbanceMarkers, followSize, markerHooks} from "../charts.js";
import {fill, h, hashQuery} from "../dom.js";
import {setEstopBench} from "../estop.js";

const CHECK_DELAY_MS = 400;
const PREVIEW_POINTS = 400;

// Field kinds: "number", "number?" (blank = null), "int", "text", "bool", or a list of choices.
const GENERAL = [["name", "text", "Name"], ["description", "text", "Description"],
  ["duration", "number", "Duration (s)"], ["initial_speed", "number", "Initial speed (m/s)"],
  ["seed", "int", "Noise seed"]];
const SEGMENT = [["start", "number", "start (s)"], ["end", "number", "end (s)"],
  ["speed", "number?", "speed (m/s)"], ["acceleration", "number?", "accel. (m/s²)"],
  ["steering_wheel_angle_deg", "number?", "wheel (°)"], ["curvature", "number?", "κ (1/m)"],
  ["slope_deg", "number", "slope (°)"], ["heading_mode", ["fixed", "follow-yaw"], "heading"],
  ["heading_deg", "number?", "heading (°)"], ["adhesion.left", "number", "φ left (1)"],
  ["adhesion.right", "number", "φ right (1)"]];
const SIDE = ["side", ["left", "right"], "Side"];
const DISTURBANCES = {
  "torque-pulse": [SIDE, ["amplitude", "number", "Amplitude (N·m)"], ["start", "number", "Start (s)"],
                   ["duration", "number", "Duration (s)"]],
  "delay": [SIDE, ["delay", "number", "Delay (s)"], ["start", "number", "Start (s)"]],
  "sensor-bias": [SIDE, ["channel", ["speed", "torque"], "Sensor"],
                  ["value", "number", "Bias (rad/s or N·m)"], ["start", "number", "Start (s)"]],
  "adhesion-change": [SIDE, ["value", "number", "Adhesion φ (1)"], ["start", "number", "Start (s)"]],
};
const DISTURBANCE_DEFAULTS = {
  "torque-pulse": {amplitude: 500, duration: 0.5}, "delay": {delay: 0.1},
  "sensor-bias": {channel: "speed", value: 0.1}, "adhesion-change": {value: 0.5},
};
const LIMITS = [["max_sync_error", "number?", "Max sync error (rad/s)"],
  ["max_speed_error_pct", "number?", "Max speed error (%)"],
  ["max_torque_error_pct", "number?", "Max torque error (%)"],
  ["max_response_time_ms", "number?", "Max response time (ms)"]];
const CONTROL = [["cross_coupling", "bool", "Cross-coupling (Eq. 51)"],
  ["mode", ["speed", "torque"], "Lower-layer mode"], ["ccc_kp", "number", "CCC k_p (1)"],
  ["ccc_ki", "number", "CCC k_i (1/s)"], ["upper_rate_hz", "number", "Upper rate (Hz)"],
  ["lower_rate_hz", "number", "Lower rate (Hz)"],
  ["tracking_reach_time", "number", "Tracking reach time (s)"],
  ["tracking_kp", "number", "Tracking k_p (N·m per rad/s)"], ["tracking_ki", "number", "Tracking k_i (N·m per rad)"],
  ["dob_cutoff_hz", "number", "DOB cut-off (Hz)"], ["bench_inertia", "number", "J_b (kg·m²)"],
  ["max_torque", "number", "Max torque (N·m)"]];
const STEERING = [["free_travel_deg", "number", "Free travel (°)"],
  ["max_angle_deg", "number", "Max wheel angle (°)"], ["max_yaw_rate", "number", "Max yaw rate (rad/s)"]];
const VEHICLE = [["mass", "number", "Mass (kg)"], ["track_gauge", "number", "Track gauge B (m)"],
  ["sprocket_radius", "number", "Sprocket radius (m)"], ["cg_height", "number", "CG height (m)"],
  ["contact_length", "number", "Contact length L (m)"], ["track_width", "number", "Track width b (m)"],
  ["yaw_inertia", "number?", "Yaw inertia (kg·m², blank: box)"],
  ["drag_coefficient", "number", "Drag coefficient (1)"], ["frontal_area", "number", "Frontal area (m²)"],
  ["air_density", "number", "Air density (kg/m³)"], ["track_mass", "number", "Track mass (kg)"],
  ["rotating_inertia", "number", "Rotating inertia (kg·m²)"]];
const SOIL = [["name", "text", "Soil name"], ["k_c", "number", "k_c (N/m^(n+1))"], ["k_phi", "number", "k_φ (N/m^(n+2))"],
  ["n", "number", "n (1)"], ["E1", "number", "E1 (1)"], ["E2", "number", "E2 (1)"]];

export function render(main, profileIdText) {
  setEstopBench(null);
  const editor = new Editor(main, profileIdText ? Number(profileIdText) : null);
  return () => editor.destroy();
}

/** Read a path ("segments.1.adhesion.left") of an object. */
function getPath(object, path) {
  return path.split(".").reduce((node, key) => (node === null || node === undefined ? node : node[key]), object);
}

function setPath(object, path, value) {
  const keys = path.split(".");
  const last = keys.pop();
  const node = keys.reduce((n, key) => n[key], object);
  node[last] = value;
}

/** An input's text as the spec value: numbers parsed; what does not parse is sent as typed
 * (the server then says why it is not a number). */
function parse(kind, text) {
  const trimmed = text.trim();
  if (kind === "text") return text;
  if (trimmed === "") return kind === "number?" ? null : "";
  const value = Number(trimmed);
  return Number.isFinite(value) && /^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$/.test(trimmed)
    ? value : trimmed;
}

class Editor {
  constructor(main, profileId) {
    this.profileId = profileId;
    this.readOnly = !session.can("operator");
    this.checkTimer = null;
    this.ticket = 0;
    this.preview = [];
    this.form = h("form", {class: "panel", id: "profile-form", novalidate: true,
                           onsubmit: (e) => e.preventDefault()});
    this.status = h("div", {id: "editor-status", role: "status"});
    this.general = h("div", {id: "general-errors"});
    this.chartsEl = h("div", {id: "preview-charts"});
    this.title = h("h1", {}, "Profile");
    this.actions = h("div", {class: "row"});
    main.append(h("div", {class: "row"}, this.title, h("span", {class: "spacer"}), this.actions),
      h("div", {class: "editor"},
        h("div", {}, this.general, this.form),
        h("div", {class: "preview panel"}, h("h2", {}, "Preview"), this.status, this.chartsEl)));
    this.load().catch((error) => fill(this.general, h("p", {class: "errors-box"}, error.message)));
  }

  async load() {
    if (this.profileId) {
      const profile = await api("GET", `/profiles/${this.profileId}`);
      const wanted = Number(hashQuery().get("version")) || profile.latest.version;
      const version = wanted === profile.latest.version ? profile.latest
        : await api("GET", `/profiles/${this.profileId}/versions/${wanted}`);
      this.profile = profile;
      this.version = version.version;
      this.spec = structuredClone(version.spec);
      fill(this.title, `${profile.name} (version ${version.version} of ${profile.versions.length})`);
    } else {
      const name = hashQuery().get("preset") || "straight";
      const preset = (await api("GET", "/presets")).find((p) => p.name === name);
      if (!preset) throw new Error(`no preset named ${name}`);
      this.spec = structuredClone(preset.spec);
      this.spec.name = `${name} copy`;
      fill(this.title, `New profile (from the preset ${name})`);
    }
    this.renderActions();
    this.renderForm();
    this.check();
  }

  renderActions() {
    if (this.readOnly) {
      fill(this.actions, h("span", {class: "muted"}, "Read only (viewer role)."));
      return;
    }
    fill(this.actions,
      h("button", {type: "button", id: "save", class: "primary", onclick: () => this.save(false)},
        this.profileId ? "Save new version" : "Save profile"),
      this.profileId ? h("button", {type: "button", id: "save-copy",
        onclick: () => this.save(false, true)}, "Save as new profile") : null,
      h("button", {type: "button", id: "save-run", onclick: () => this.save(true)}, "Save and run"));
  }

  // --- the form ------------------------------------------------------------------------------

  renderForm() {
    const s = this.spec;
    this.hints = [];
    fill(this.form,
      section("General", this.fields(GENERAL, "")),
      h("fieldset", {"data-path": "segments"},
        h("legend", {}, h("strong", {}, "Segments")),
        this.segmentsTable(),
        this.readOnly ? null : h("button", {type: "button", id: "add-segment",
          onclick: () => this.addSegment()}, "Add segment")),
      h("fieldset", {"data-path": "disturbances"}, h("legend", {}, h("strong", {}, "Disturbances")),
        (s.disturbances || []).map((d, i) => this.disturbanceCard(d, i)),
        this.readOnly ? null : h("div", {class: "row"},
          Object.keys(DISTURBANCES).map((type) => h("button", {type: "button",
            onclick: () => this.addDisturbance(type)}, `Add ${type}`)))),
      section("Pass/fail limits (blank: not checked)", this.fields(LIMITS, "limits.")),
      section("Stable phase (Table 1 window)", this.stablePhase()),
      section("Control options", this.fields(CONTROL, "control.")),
      h("details", {}, h("summary", {}, "Steering map"),
        h("div", {"data-path": "steering"}, this.fields(STEERING, "steering."))),
      h("details", {}, h("summary", {}, "Vehicle"),
        h("div", {"data-path": "vehicle"}, this.fields(VEHICLE, "vehicle."))),
      h("details", {}, h("summary", {}, "Soil"),
        h("div", {"data-path": "soil"}, this.fields(SOIL, "soil."))));
  }

  fields(list, prefix) {
    return h("div", {class: "fields"}, list.map(([key, kind, label]) =>
      h("div", {class: "field"}, h("label", {for: fieldId(prefix + key)}, label),
        this.input(prefix + key, kind), this.speedHint(prefix + key, label),
        h("div", {class: "field-error"}))));
  }

  /** Speeds in m/s also in km/h (the presets speak km/h), kept up to date as one types. */
  speedHint(path, label) {
    if (!label.includes("(m/s)")) return null;
    const hint = h("div", {class: "unit-hint small muted", "data-kmh": path});
    const show = () => {
      const value = getPath(this.spec, path);
      hint.textContent = typeof value === "number" ? `= ${(value * 3.6).toFixed(1)} km/h` : "";
    };
    show();
    this.hints.push(show);
    return hint;
  }

  /** One input bound to the spec at `path`. */
  input(path, kind) {
    const value = getPath(this.spec, path);
    const common = {id: fieldId(path), "data-path": path, disabled: this.readOnly};
    if (kind === "bool") {
      return h("input", {...common, type: "checkbox", checked: Boolean(value),
        onchange: (e) => this.changed(path, e.target.checked)});
    }
    if (Array.isArray(kind)) {
      return h("select", {...common, onchange: (e) => this.changed(path, e.target.value)},
        kind.map((choice) => h("option", {value: choice, selected: choice === value}, choice)));
    }
    return h("input", {...common, type: "text", inputmode: kind === "text" ? "text" : "decimal",
      value: value === null || value === undefined ? "" : String(value),
      oninput: (e) => this.changed(path, parse(kind, e.target.value))});
  }

  /** One form per segment (a table of eleven columns is unreadable on a narrow screen). */
  segmentsTable() {
    return h("div", {class: "segments", id: "segments"},
      this.spec.segments.map((_, i) => h("div", {class: "card segment", "data-path": `segments.${i}`},
        h("div", {class: "row"}, h("strong", {}, `Segment ${i + 1}`), h("span", {class: "spacer"}),
          this.readOnly || this.spec.segments.length < 2 ? null : h("button", {
            type: "button", "aria-label": `Remove segment ${i + 1}`,
            onclick: () => this.removeSegment(i)}, "Remove")),
        this.fields(SEGMENT, `segments.${i}.`),
        h("div", {class: "field-error"}))));
  }

  disturbanceCard(disturbance, i) {
    const fields = DISTURBANCES[disturbance.type] || [];
    return h("div", {class: "card", "data-path": `disturbances.${i}`},
      h("div", {class: "row"},
        h("select", {id: fieldId(`disturbances.${i}.type`), "data-path": `disturbances.${i}.type`,
          disabled: this.readOnly, onchange: (e) => this.retype(i, e.target.value)},
          Object.keys(DISTURBANCES).map((t) => h("option", {value: t, selected: t === disturbance.type}, t))),
        h("span", {class: "spacer"}),
        this.readOnly ? null : h("button", {type: "button", onclick: () => this.removeDisturbance(i)},
          "Remove")),
      this.fields(fields, `disturbances.${i}.`),
      h("div", {class: "field-error"}));
  }

  stablePhase() {
    const window = this.spec.stable_phase;
    const toggle = h("input", {type: "checkbox", id: "stable-last", checked: window === null,
      disabled: this.readOnly, onchange: (e) => {
        const last = this.spec.segments[this.spec.segments.length - 1];
        this.spec.stable_phase = e.target.checked ? null : {start: last.start, end: last.end};
        this.renderForm();
        this.scheduleCheck();
      }});
    return h("div", {"data-path": "stable_phase"},
      h("label", {}, toggle, " the last segment"),
      window === null ? null : this.fields([["start", "number", "Start (s)"],
                                            ["end", "number", "End (s)"]], "stable_phase."),
      h("div", {class: "field-error"}));
  }

  changed(path, value) {
    setPath(this.spec, path, value);
    for (const show of this.hints) show();
    this.scheduleCheck();
  }

  addSegment() {
    const segments = this.spec.segments;
    const last = segments[segments.length - 1];
    const end = typeof last.end === "number" ? last.end : this.spec.duration;
    segments.push({...structuredClone(last), start: end, end: end + 10,
                   acceleration: null, speed: last.speed ?? 5});
    this.spec.duration = end + 10;
    this.renderForm();
    this.scheduleCheck();
  }

  removeSegment(i) {
    this.spec.segments.splice(i, 1);
    this.renderForm();
    this.scheduleCheck();
  }

  addDisturbance(type) {
    this.spec.disturbances = [...(this.spec.disturbances || []),
      {type, side: "left", start: 0, ...DISTURBANCE_DEFAULTS[type]}];
    this.renderForm();
    this.scheduleCheck();
  }

  retype(i, type) {
    const old = this.spec.disturbances[i];
    this.spec.disturbances[i] = {type, side: old.side, start: old.start, ...DISTURBANCE_DEFAULTS[type]};
    this.renderForm();
    this.scheduleCheck();
  }

  removeDisturbance(i) {
    this.spec.disturbances.splice(i, 1);
    this.renderForm();
    this.scheduleCheck();
  }

  // --- server checks -------------------------------------------------------------------------

  scheduleCheck() {
    clearTimeout(this.checkTimer);
    fill(this.status, h("span", {class: "muted"}, "Checking…"));
    this.checkTimer = setTimeout(() => this.check(), CHECK_DELAY_MS);
  }

  /** Validate and preview the profile as it stands; returns true if the server accepts it. */
  async check() {
    clearTimeout(this.checkTimer);
    const ticket = ++this.ticket;
    try {
      const preview = await api("POST", "/profiles/preview",
                                {body: {spec: this.spec, points: PREVIEW_POINTS}});
      if (ticket !== this.ticket) return true;
      this.showErrors([]);
      this.chartsEl.classList.remove("stale");
      fill(this.status, h("span", {class: "badge ok", id: "profile-valid"}, "valid"),
        ` duration ${preview.time[preview.time.length - 1]} s`);
      this.drawPreview(preview);
      return true;
    } catch (error) {
      if (ticket !== this.ticket) return false;
      this.showError(error);
      return false;
    }
  }

  showError(error) {
    this.chartsEl.classList.add("stale"); // the preview is of the last valid profile
    if (error instanceof ApiError && error.errors.length) {
      this.showErrors(error.errors);
      fill(this.status, h("span", {class: "badge fail", id: "profile-invalid"},
        `${error.errors.length} problem${error.errors.length > 1 ? "s" : ""}`),
        " shown at the fields");
    } else {
      fill(this.status, h("span", {class: "error"}, error.message));
    }
  }

  /** Put each {loc, msg} at its field (or the nearest enclosing part of the form). */
  showErrors(errors) {
    for (const el of this.form.querySelectorAll(".invalid")) {
      el.classList.remove("invalid");
      el.removeAttribute("aria-invalid");
    }
    for (const el of this.form.querySelectorAll(".field-error")) el.textContent = "";
    const general = [];
    const placed = errors.map((error) => {
      const loc = [...(error.loc || [])];
      if (loc[0] === "body") loc.shift();
      if (loc[0] === "spec") loc.shift();
      return {error, loc, target: this.targetFor(loc.map(String))};
    });
    const fields = placed.map((p) => p.target).filter((t) => t?.matches("input, select"));
    for (const {error, loc, target} of placed) {
      if (!target) {
        general.push(`${loc.join(".") || "profile"}: ${error.msg}`);
        continue;
      }
      // a section's echo of its field's error ("Tuple should have at least 1 item") goes
      if (!target.matches("input, select") && fields.some((f) => target.contains(f))) continue;
      target.classList.add("invalid");
      target.setAttribute("aria-invalid", "true");
      const box = errorBox(target);
      box.textContent = box.textContent ? `${box.textContent}; ${error.msg}` : error.msg;
      box.dataset.for = target.dataset.path;
    }
    fill(this.general, general.length
      ? h("div", {class: "errors-box", id: "profile-errors"}, general.map((g) => h("div", {}, g)))
      : null);
  }

  targetFor(parts) {
    for (let n = parts.length; n > 0; n -= 1) {
      const found = this.form.querySelector(`[data-path="${CSS.escape(parts.slice(0, n).join("."))}"]`);
      if (found) return found;
    }
    return null;
  }

  drawPreview(preview) {
    const deg = (values) => values.map((v) => (v * 180) / Math.PI);
    const groups = [
      ["Target speed (m/s)", [["speed", preview.speed, "#1565c0"]]],
      ["Curvature (1/m, + left)", [["curvature", preview.curvature, "#6a1b9a"]]],
      ["Slope and heading (°)", [["slope", deg(preview.slope), "#2e7d32"],
                                 ["heading", deg(preview.heading), "#ef6c00"]]],
    ];
    if (this.preview.length) {
      groups.forEach(([, series], i) => this.preview[i].chart.setData(
        [preview.time, ...series.map(([, values]) => values)]));
      return;
    }
    this.preview = groups.map(([title, series]) => {
      const el = h("div", {class: "chart", "data-chart": `preview-${series[0][0]}`}, h("h3", {}, title));
      this.chartsEl.append(el);
      const chart = new uPlot({
        width: Math.max(200, el.clientWidth - 10), height: 150,
        scales: {x: {time: false}, y: {range: paddedRange}}, cursor: {sync: {key: "preview"}},
        axes: [{label: "t (s)", size: 36}, {size: 56}],
        series: [{label: "t (s)"}, ...series.map(([label, , stroke]) =>
          ({label, stroke, width: 1, points: {show: false}}))],
        hooks: markerHooks(() => disturbanceMarkers(this.spec)), // as edited, redrawn with it
      }, [preview.time, ...series.map(([, values]) => values)], el);
      return {chart, el};
    });
    this.observer = followSize(this.preview);
  }

  // --- saving --------------------------------------------------------------------------------

  async save(andRun, asNew = false) {
    let saved;
    try {
      if (this.profileId && !asNew) {
        const version = await api("POST", `/profiles/${this.profileId}/versions`,
                                  {body: {spec: this.spec}});
        saved = {id: this.profileId, version: version.version};
      } else {
        const profile = await api("POST", "/profiles",
                                  {body: {spec: this.spec, description: this.spec.description || ""}});
        saved = {id: profile.id, version: profile.latest.version};
      }
    } catch (error) {
      this.showError(error);
      return;
    }
    if (andRun) {
      try {
        const run = await api("POST", "/runs", {body: {profile_id: saved.id, version: saved.version}});
        location.hash = `#/runs/${run.id}/live`;
      } catch (error) {
        fill(this.status, h("span", {class: "error"}, `Saved, but the run was refused: ${error.message}`));
      }
      return;
    }
    location.hash = `#/profiles/${saved.id}?version=${saved.version}`;
    if (this.profileId === saved.id) {
      fill(this.status, h("span", {class: "badge ok"}, `saved as version ${saved.version}`));
    }
  }

  destroy() {
    clearTimeout(this.checkTimer);
    this.observer?.disconnect();
    for (const {chart} of this.preview) chart.destroy();
  }
}

/** A y range around the data; a constant (a straight profile's curvature) gets a band. */
function paddedRange(u, min, max) {
  if (min === null || max === null) return [0, 1];
  const pad = max - min > 1e-12 ? (max - min) * 0.08 : Math.max(Math.abs(max) * 0.1, 0.01);
  return [min - pad, max + pad];
}

function section(title, ...content) {
  return h("fieldset", {}, h("legend", {}, h("strong", {}, title)), content);
}

function fieldId(path) {
  return `f-${path.replaceAll(".", "-")}`;
}

/** The error line of a field, row or section (created if it has none). */
function errorBox(target) {
  const holder = target.matches("input, select") ? target.parentElement : target;
  let box = [...holder.children].find((c) => c.classList.contains("field-error"));
  if (!box) {
    box = h("div", {class: "field-error"});
    holder.append(box);
  }
  return box;
}
