// The console's shell: hash routes, the header (user, e-stop), the connection banner.

import {connection, onConnection, session, signOut, whenSignedOut} from "./api.js";
import {fill, h} from "./dom.js";
import {benchesKnown, installEstop} from "./estop.js";
import {installLatch, refreshLatch} from "./latch.js";
import {CHANGING_STATES} from "./states.js";
import * as benches from "./views/benches.js";
import * as editor from "./views/editor.js";
import * as overlay from "./views/overlay.js";
import * as profiles from "./views/profiles.js";
import * as results from "./views/results.js";
import * as run from "./views/run.js";
import * as runLive from "./views/runlive.js";
import * as signin from "./views/signin.js";
import {markUnknown} from "./widgets.js";

// [pattern, view, nav item]; a view's render(main, params) returns a cleanup function.
const ROUTES = [
  [/^#\/signin$/, signin, null],
  [/^#\/benches$/, benches, "benches"],
  [/^#\/profiles$/, profiles, "profiles"],
  [/^#\/profiles\/new$/, editor, "profiles"],
  [/^#\/profiles\/(\d+)$/, editor, "profiles"],
  [/^#\/results$/, results, "results"],
  [/^#\/overlay$/, overlay, "results"],
  [/^#\/runs\/(\d+)\/live$/, runLive, "benches"],
  [/^#\/runs\/(\d+)$/, run, "results"],
];

const main = document.getElementById("main");
let cleanup = null;

function route() {
  const hash = location.hash.split("?")[0] || "#/benches";
  if (!session.token && hash !== "#/signin") {
    location.replace(`#/signin?next=${encodeURIComponent(location.hash || "#/benches")}`);
    return;
  }
  if (cleanup) {
    try { cleanup(); } catch (error) { console.error(error); }
    cleanup = null;
  }
  const found = ROUTES.find(([pattern]) => pattern.test(hash));
  if (!found) {
    location.replace("#/benches");
    return;
  }
  const [pattern, view, nav] = found;
  const params = hash.match(pattern).slice(1);
  showHeader(nav);
  if (session.token) refreshLatch();
  main.replaceChildren();
  try {
    cleanup = view.render(main, ...params) || null;
  } catch (error) {
    console.error(error);
    fill(main, h("p", {class: "error"}, `This page failed: ${error.message}`));
  }
}

function showHeader(active) {
  const signedIn = Boolean(session.token);
  document.getElementById("nav").hidden = !signedIn;
  for (const link of document.querySelectorAll("#nav a")) {
    link.classList.toggle("active", link.dataset.nav === active);
  }
  const user = session.user;
  fill(document.getElementById("user"), signedIn && user
    ? [`${user.name} (${user.role})`, h("button", {type: "button", onclick: signOut}, "Sign out")]
    : []);
}

function showConnection() {
  const banner = document.getElementById("connection");
  banner.hidden = connection.online;
  if (connection.online) return;
  const lost = connection.lostAt ? new Date(connection.lostAt).toLocaleTimeString() : "";
  const next = connection.nextRetryAt
    ? Math.max(0, Math.round((connection.nextRetryAt - Date.now()) / 1000)) : 0;
  banner.textContent = `Connection to the server lost at ${lost}. Retrying in ${next} s ` +
    `(attempt ${connection.attempt + 1}). States shown are unknown until it is back.`;
}

// While the server is unreachable, states that can change are shown as unknown (the views
// fetch them again when it is back).
function markStatesUnknown() {
  markUnknown([...main.querySelectorAll(".badge[data-state]")]
    .filter((el) => CHANGING_STATES.includes(el.dataset.state)));
}

onConnection(showConnection);
onConnection((online) => { if (!online) markStatesUnknown(); });
setInterval(() => { if (!connection.online) showConnection(); }, 1000);
whenSignedOut(() => {
  if (!location.hash.startsWith("#/signin")) {
    location.replace(`#/signin?next=${encodeURIComponent(location.hash)}`);
  }
});
window.addEventListener("hashchange", route);
installEstop(document.getElementById("estop"), document.getElementById("estop-status"));
installLatch(document.getElementById("latch"), benchesKnown);
route();
