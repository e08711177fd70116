// Widgets shared by the views: state badges, the confirmation dialog, status indicators.

import {h} from "./dom.js";

/** A state badge: <span class="badge running">running</span>. */
export function badge(state, text) {
  return h("span", {class: `badge ${state}`, "data-state": state}, text ?? state);
}

export function passBadge(passed) {
  if (passed === true) return badge("pass", "pass");
  if (passed === false) return badge("fail", "fail");
  return badge("unknown", "—");
}

/** Ask the operator to confirm (the page's <dialog>); resolves to true or false. */
export function confirmDialog(text, okLabel = "Confirm") {
  const dialog = document.getElementById("confirm");
  document.getElementById("confirm-text").textContent = text;
  document.getElementById("confirm-ok").textContent = okLabel;
  return new Promise((resolve) => {
    dialog.addEventListener("close", () => resolve(dialog.returnValue === "ok"), {once: true});
    dialog.returnValue = "cancel";
    dialog.showModal();
  });
}

/** An indicator of the status strip: label, value, level (ok, warn, bad, unknown), detail. */
export function indicator(label, value, level, detail) {
  return h("div", {class: `indicator ${level}`, "data-indicator": label},
    h("span", {class: "label"}, label), h("span", {class: "value"}, value),
    detail ? h("div", {class: "small muted"}, detail) : null);
}

/** Badges whose state cannot be known now (the server is unreachable) say "unknown". */
export function markUnknown(badges) {
  for (const el of badges) {
    el.className = "badge unknown";
    el.dataset.state = "unknown";
    el.textContent = "unknown";
  }
}
