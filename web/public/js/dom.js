// Small DOM and formatting helpers shared by the views (widgets are in widgets.js).

/** An element: h("button", {class: "primary", onclick: fn}, "Save"). */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on") && typeof value === "function") {
      el.addEventListener(key.slice(2), value);
    } else if (key === "dataset") {
      Object.assign(el.dataset, value);
    } else if (key === "style") {
      el.style.cssText = value; // CSSOM: the CSP (style-src 'self') refuses style attributes
    } else if (key === "value") {
      el.value = value;
    } else if (key === "checked") {
      el.checked = Boolean(value);
    } else {
      el.setAttribute(key, value === true ? "" : String(value));
    }
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children.flat(Infinity)) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

/** Replace the children of el. */
export function fill(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

/** A number with a fixed count of digits, "—" for null, undefined or NaN. */
export function num(value, digits = 3) {
  if (value === null || value === undefined || Number.isNaN(value)) return "—";
  if (typeof value !== "number") return String(value);
  if (value !== 0 && (Math.abs(value) >= 1e6 || Math.abs(value) < 1e-3)) {
    return value.toExponential(Math.max(digits - 1, 1));
  }
  return value.toFixed(digits);
}

/** A server timestamp as local date and time. */
export function when(iso) {
  if (!iso) return "—";
  const date = new Date(iso.endsWith("Z") || iso.includes("+") ? iso : `${iso}Z`);
  return date.toLocaleString(undefined, {dateStyle: "short", timeStyle: "medium"});
}

/** Seconds between two server timestamps, or until now. */
export function seconds(startIso, endIso) {
  if (!startIso) return null;
  const parse = (iso) => Date.parse(iso.endsWith("Z") || iso.includes("+") ? iso : `${iso}Z`);
  const end = endIso ? parse(endIso) : Date.now();
  return (end - parse(startIso)) / 1000;
}

/** The query parameters of the hash route (#/path?a=1). */
export function hashQuery() {
  const hash = location.hash;
  const at = hash.indexOf("?");
  return new URLSearchParams(at < 0 ? "" : hash.slice(at + 1));
}

/** Binary search: the first index i with array[i] >= value (array sorted ascending). */
export function lowerBound(array, value, hi = array.length) {
  let lo = 0;
  while (lo < hi) {
    const mid = (lo + hi) >>> 1;
    if (array[mid] < value) lo = mid + 1; else hi = mid;
  }
  return lo;
}
