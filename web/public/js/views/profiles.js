// Profiles: the presets and the stored profiles; open one in the editor or run it.

import {api, session} from "../api.js";
import {fill, h, num, when} from "../dom.js";
import {setEstopBench} from "../estop.js";

export function render(main) {
  setEstopBench(null);
  const presetsEl = h("div", {id: "presets"}, h("p", {class: "muted"}, "Loading…"));
  const storedEl = h("div", {id: "stored-profiles"});
  const message = h("p", {class: "error", role: "alert"});
  main.append(
    h("div", {class: "row"}, h("h1", {}, "Profiles"), h("span", {class: "spacer"}),
      session.can("operator")
        ? h("a", {class: "button primary", href: "#/profiles/new?preset=straight"}, "New profile")
        : null),
    message,
    h("h2", {}, "Presets"), presetsEl,
    h("h2", {}, "Stored profiles"), storedEl);
  load().catch((error) => { message.textContent = error.message; });

  async function load() {
    const [presets, profiles] = await Promise.all([api("GET", "/presets"), api("GET", "/profiles")]);
    fill(presetsEl, h("div", {class: "panel"}, h("table", {},
      h("tr", {}, h("th", {}, "Preset"), h("th", {}, "What"), h("th", {class: "num"}, "Duration (s)"),
        h("th", {})),
      presets.map((p) => h("tr", {"data-preset": p.name},
        h("td", {}, h("strong", {}, p.name)), h("td", {}, p.description),
        h("td", {class: "num"}, num(p.duration, 1)),
        h("td", {}, h("a", {class: "button", href: `#/profiles/new?preset=${p.name}`},
          session.can("operator") ? "Edit a copy" : "View"),
        session.can("operator") ? h("button", {type: "button",
          onclick: () => run({preset: p.name})}, "Run") : null))))));
    const own = profiles.filter((p) => !p.name.startsWith("preset:"));
    fill(storedEl, own.length ? h("div", {class: "panel"}, h("table", {},
      h("tr", {}, h("th", {}, "Profile"), h("th", {}, "Description"), h("th", {}, "Versions"),
        h("th", {}, "Latest"), h("th", {})),
      own.map((p) => h("tr", {"data-profile": p.id},
        h("td", {}, h("a", {href: `#/profiles/${p.id}`}, p.name)), h("td", {}, p.description),
        h("td", {}, p.versions.join(", ")),
        h("td", {}, `v${p.latest.version}, ${when(p.latest.created_at)}` +
          (p.latest.created_by ? ` by ${p.latest.created_by}` : "")),
        h("td", {}, h("a", {class: "button", href: `#/profiles/${p.id}`}, "Edit"),
          session.can("operator") ? h("button", {type: "button",
            onclick: () => run({profile_id: p.id})}, "Run") : null)))))
      : h("p", {class: "muted"}, "None yet: edit a copy of a preset and save it."));
  }

  async function run(body) {
    try {
      const created = await api("POST", "/runs", {body});
      location.hash = `#/runs/${created.id}/live`;
    } catch (error) {
      message.textContent = `Could not queue the run: ${error.message}`;
    }
  }
}
