// Results: the run list with filters and metrics; pick runs to overlay.

import {api, onConnection} from "../api.js";
import {fill, h, hashQuery, num, seconds, when} from "../dom.js";
import {setEstopBench} from "../estop.js";
import {RUN_STATES} from "../states.js";
import {verdictBadge} from "../verdict.js";
import {badge} from "../widgets.js";

const STATES = ["", ...RUN_STATES]; // "": any state
const PAGE = 50;

export function render(main) {
  setEstopBench(null);
  const query = hashQuery();
  const selected = new Set();
  const state = h("select", {id: "filter-state", "aria-label": "State"},
    STATES.map((s) => h("option", {value: s, selected: s === (query.get("state") || "")},
      s || "any state")));
  const bench = h("select", {id: "filter-bench", "aria-label": "Bench"}, h("option", {value: ""}, "any bench"));
  const profile = h("input", {id: "filter-profile", "aria-label": "Profile name", placeholder: "profile name contains",
                              value: query.get("profile") || ""});
  const passed = h("select", {id: "filter-verdict", "aria-label": "Verdict"},
    [["", "any verdict"], ["pass", "pass"], ["fail", "fail"], ["not judged", "not judged"]]
      .map(([v, t]) => h("option", {value: v, selected: v === (query.get("verdict") || "")}, t)));
  const campaign = h("input", {id: "filter-campaign", type: "number", min: 1,
                               "aria-label": "Campaign id",
                               placeholder: "campaign id", value: query.get("campaign") || ""});
  const overlayButton = h("button", {type: "button", class: "primary", id: "overlay",
    disabled: true, onclick: () => {
      location.hash = `#/overlay?runs=${[...selected].sort((a, b) => a - b).join(",")}`;
    }}, "Overlay selected");
  const table = h("tbody");
  const info = h("span", {class: "muted", id: "results-info"});
  const pager = h("span", {class: "row"});
  let offset = 0;

  main.append(h("h1", {}, "Results"),
    h("div", {class: "panel row"}, state, bench, profile, passed, campaign,
      h("button", {type: "button", onclick: () => { offset = 0; refresh(); }}, "Filter"),
      h("span", {class: "spacer"}), overlayButton),
    h("div", {class: "panel"},
      h("table", {id: "runs"}, h("thead", {}, h("tr", {},
        h("th", {}, ""), h("th", {}, "Run"), h("th", {}, "Profile"), h("th", {}, "Bench"),
        h("th", {}, "State"), h("th", {}, "Verdict"), h("th", {}, "Queued"),
        h("th", {class: "num"}, "Duration (s)"), h("th", {class: "num"}, "Sync max (rad/s)"),
        h("th", {class: "num"}, "Speed err L/R (%)"), h("th", {class: "num"}, "Torque err L/R (%)"),
        h("th", {class: "num"}, "Response max (ms)"))), table),
      h("div", {class: "row"}, info, h("span", {class: "spacer"}), pager)));

  for (const input of [state, bench, passed]) input.addEventListener("change", () => {
    offset = 0;
    refresh();
  });
  profile.addEventListener("input", () => refresh());
  campaign.addEventListener("change", () => { offset = 0; refresh(); });

  api("GET", "/benches").then((benches) => {
    for (const b of benches) {
      bench.append(h("option", {value: b.name, selected: b.name === query.get("bench")}, b.name));
    }
  }).catch(() => {});

  async function refresh() {
    let page;
    try {
      page = await api("GET", "/runs", {query: {
        state: state.value || null, bench: bench.value || null, verdict: passed.value || null,
        campaign_id: campaign.value || null, limit: PAGE, offset}});
    } catch (error) {
      fill(info, h("span", {class: "error"}, `Could not load the runs: ${error.message}`));
      return;
    }
    const text = profile.value.trim().toLowerCase();
    const runs = page.items.filter((r) => !text || r.profile_name.toLowerCase().includes(text));
    fill(table, runs.map((run) => row(run, selected, () => {
      overlayButton.disabled = selected.size < 2;
      overlayButton.textContent = `Overlay selected (${selected.size})`;
    })));
    info.textContent = `${page.total} runs; showing ${offset + 1}–${offset + page.items.length}` +
      (runs.length !== page.items.length ? ` (${runs.length} after the filters)` : "");
    fill(pager,
      h("button", {type: "button", disabled: offset === 0,
        onclick: () => { offset = Math.max(0, offset - PAGE); refresh(); }}, "Newer"),
      h("button", {type: "button", disabled: offset + PAGE >= page.total,
        onclick: () => { offset += PAGE; refresh(); }}, "Older"));
  }

  const unsubscribe = onConnection((online) => { if (online) refresh(); });
  refresh();
  return unsubscribe;
}

function row(run, selected, changed) {
  const m = run.metrics || {};
  const check = h("input", {type: "checkbox", "data-run": run.id, checked: selected.has(run.id),
    "aria-label": `Select run ${run.id} for the overlay`,
    onchange: (event) => {
      if (event.target.checked) selected.add(run.id); else selected.delete(run.id);
      event.target.closest("tr").classList.toggle("selected", event.target.checked);
      changed();
    }});
  const pair = (v) => (v ? `${num(v.left, 2)} / ${num(v.right, 2)}` : "—");
  return h("tr", {"data-run": run.id, class: selected.has(run.id) ? "selected" : ""},
    h("td", {}, check),
    h("td", {}, h("a", {href: `#/runs/${run.id}`}, String(run.id))),
    h("td", {}, `${run.profile_name} v${run.profile_version}`),
    h("td", {}, run.bench),
    h("td", {}, badge(run.state)),
    h("td", {}, run.verdict || ["completed", "aborted", "failed", "interrupted"].includes(
      run.state) ? verdictBadge(run.verdict) : "—"),
    h("td", {}, when(run.created_at)),
    h("td", {class: "num"}, num(m.simulated_time_s ?? seconds(run.started_at, run.finished_at), 1)),
    h("td", {class: "num"}, num(m.sync_deviation_max, 3)),
    h("td", {class: "num"}, pair(m.speed_error_pct)),
    h("td", {class: "num"}, pair(m.torque_error_pct)),
    h("td", {class: "num"}, num(m.response_time_ms?.max, 1)));
}
