// Verdicts and measurements (see docs/test-runs.md): a run's verdict is pass, fail or not judged,
// always shown with the word as well as the colour.

import {h, num} from "./dom.js";

const QUANTITIES = {
  sync_deviation_max: "Sync deviation, max",
  speed_accuracy_fs: "Speed accuracy",
  torque_accuracy_fs: "Torque accuracy",
  speed_error_table1: "Speed error (Table 1)",
  torque_error_table1: "Torque error (Table 1)",
  response_time_max: "Response time, max",
};

/** "torque_accuracy_fs.left" → "Torque accuracy, left". */
export function measurementTitle(name) {
  const [quantity, side] = name.split(".");
  const title = QUANTITIES[quantity] || quantity;
  return side ? `${title}, ${side}` : title;
}

function limitWords(m) {
  if (m.low !== null && m.high !== null) return `${num(m.low, 3)} … ${num(m.high, 3)} ${m.unit}`;
  if (m.high !== null) return `≤ ${num(m.high, 3)} ${m.unit}`;
  if (m.low !== null) return `≥ ${num(m.low, 3)} ${m.unit}`;
  return "—";
}

/** A failed measurement in words: "Torque accuracy, left: 3.1 % FS > 2.5 % FS". */
export function failureWords(m) {
  const above = m.high !== null && m.value > m.high;
  const limit = above ? `> ${num(m.high, 3)}` : `< ${num(m.low, 3)}`;
  return `${measurementTitle(m.name)}: ${num(m.value, 3)} ${m.unit} ${limit} ${m.unit}`;
}

const CLASSES = {pass: "pass", fail: "fail", "not judged": "unknown"};

export function verdictBadge(verdict) {
  const word = verdict || "not judged";
  return h("span", {class: `badge ${CLASSES[word] || "unknown"}`, "data-verdict": word}, word);
}

/** The verdict, large, with the failures in words (id "verdict"). */
export function verdictBanner(run) {
  const word = run.verdict || "not judged";
  const failed = (run.measurements || []).filter((m) => m.outcome === "fail");
  return h("div", {class: `verdict-banner ${CLASSES[word] || "unknown"}`, id: "verdict",
                   "data-verdict": word},
    h("div", {class: "verdict-word"}, `Verdict: ${word.toUpperCase()}`),
    failed.length ? h("ul", {}, failed.map((m) => h("li", {}, failureWords(m)))) : null,
    run.state && run.state !== "completed" && run.verdict
      ? h("p", {class: "small"}, `The run ended ${run.state}: judged on what it reached.`) : null);
}

/** Each measurement with its limits and outcome (rows carry data-metric = the title). */
export function measurementsTable(measurements) {
  return h("table", {id: "measurements"},
    h("tr", {}, h("th", {}, "Measurement"), h("th", {class: "num"}, "Value"), h("th", {}, ""),
      h("th", {}, "Limits"), h("th", {}, "Outcome")),
    measurements.map((m) => h("tr", {class: m.outcome === "fail" ? "metric-fail" : "",
                                      "data-metric": measurementTitle(m.name)},
      h("td", {title: m.name}, measurementTitle(m.name)), h("td", {class: "num"}, num(m.value, 3)),
      h("td", {}, m.unit), h("td", {}, limitWords(m)),
      h("td", {}, verdictBadge(m.outcome), m.reason ? h("span", {class: "muted small"},
        ` ${m.reason}`) : null))));
}
