// The 3D view (viser, on its own port): show a run in it and open it in a new tab.

import {api} from "./api.js";
import {fill, h} from "./dom.js";

/** Show the run in the 3D view and open it; a #view3d-link on the page gets the address. */
export async function openView3d(runId) {
  const tab = window.open("", "trackbench-3d"); // now, inside the click: not a blocked pop-up
  try {
    const view = await api("POST", "/console/view3d", {body: {run_id: runId}});
    const url = `${location.protocol}//${location.hostname}:${view.port}/`;
    const link = document.getElementById("view3d-link");
    if (link) fill(link, h("a", {href: url, target: "trackbench-3d"}, `3D view: ${url}`));
    if (tab) tab.location.href = url;
    return url;
  } catch (error) {
    tab?.close();
    alert(`The 3D view could not show run ${runId}: ${error.message}`);
    return null;
  }
}
