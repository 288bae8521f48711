// Guidance panel: per zone the free count and the arrow, live from the WebSocket.
// When the feed drops it reconnects with backoff and says plainly that its data is stale.
import { api, wsUrl } from "./api.js";
import { fmtAge, fmtTime, h } from "./geo.js";
import { LiveSocket } from "./live.js";

const $ = (id) => document.getElementById(id);
const STORE = "parkwise.panel";
const ARROWS = {
  left: "M10 50 L45 15 V35 H90 V65 H45 V85 Z",
  right: "M90 50 L55 15 V35 H10 V65 H55 V85 Z",
  straight: "M50 8 L85 45 H63 V92 H37 V45 H15 Z",
};

function config() {
  const params = new URLSearchParams(location.search);
  let saved = {};
  try {
    saved = JSON.parse(localStorage.getItem(STORE) ?? "{}");
  } catch {
    /* unreadable: ask again */
  }
  const panel = params.get("panel") ?? saved.panel;
  const key = params.get("key") ?? (panel === saved.panel ? saved.key : undefined);
  if (panel && key) {
    localStorage.setItem(STORE, JSON.stringify({ panel, key }));
    if (params.has("key")) history.replaceState(null, "", `?panel=${encodeURIComponent(panel)}`);
  }
  return { panel, key };
}

function setup(error, panel) {
  $("setup").hidden = false;
  $("panel-id").value = panel ?? "";
  $("setup-error").textContent = error ?? "";
}

$("setup").addEventListener("submit", (event) => {
  event.preventDefault();
  const panel = $("panel-id").value.trim();
  const key = $("panel-key").value.trim();
  localStorage.setItem(STORE, JSON.stringify({ panel, key }));
  location.replace(`?panel=${encodeURIComponent(panel)}`);
});

function arrow(direction) {
  const svg = document.createElementNS("http://www.w3.org/2000/svg", "svg");
  svg.setAttribute("viewBox", "0 0 100 100");
  svg.setAttribute("aria-label", direction);
  const path = document.createElementNS("http://www.w3.org/2000/svg", "path");
  path.setAttribute("d", ARROWS[direction] ?? ARROWS.straight);
  svg.append(path);
  return svg;
}

function render(state, names) {
  $("panel-name").textContent = state.name || state.panel;
  document.title = `Parkwise · ${state.name || state.panel}`;
  $("lines").replaceChildren(
    ...state.lines.map((line) => {
      const count =
        line.status === "full"
          ? ["FULL"]
          : [String(line.free), line.status === "almostFull" ? h("small", {}, "ALMOST FULL") : null];
      return h(
        "div",
        { class: "line", dataset: { zone: line.zone, status: line.status, free: line.free } },
        h("div", { class: "arrow" }, arrow(line.arrow)),
        h("div", { class: "zone" }, line.zone, names[line.zone] ? h("small", {}, names[line.zone]) : null),
        h("div", { class: "count" }, ...count),
      );
    }),
  );
}

async function main() {
  const { panel, key } = config();
  if (!panel || !key) return setup("", panel);
  const names = {};
  let state = null; // the last panel frame
  let aliveMs = 0; // when the server last proved the data current (any frame on a live feed)
  let link = { state: "connecting" };

  async function loadNames() {
    try {
      for (const z of await api("/zones", { key })) names[z.zone] = z.name;
      if (state) render(state, names);
    } catch {
      /* names are a nicety: the ids are shown meanwhile */
    }
  }

  const live = new LiveSocket({
    url: () => wsUrl({ key }),
    maxDelayMs: 15_000,
    onStatus(s) {
      link = { ...s, since: Date.now() };
      if (s.state === "refused") {
        live.stop();
        localStorage.removeItem(STORE);
        setup("This key was refused: check the panel id and key.", panel);
      }
      if (s.state === "live" && s.hello.subject !== panel) {
        live.stop();
        setup(`This key belongs to panel ${s.hello.subject}, not ${panel}.`, panel);
      }
      if (s.state === "live" && !Object.keys(names).length) loadNames();
      paint();
    },
    onFrame(f) {
      if (live.live) aliveMs = Date.now();
      if (f.type === "panel" && f.data.panel === panel) {
        state = f.data;
        render(state, names);
      }
      paint();
    },
  });
  live.start();

  function paint() {
    const now = Date.now();
    const fresh = live.live && state !== null;
    document.body.classList.toggle("stale", !fresh);
    document.body.dataset.link = link.state;
    const banner = $("banner");
    if (fresh) {
      banner.hidden = true;
      $("age").textContent = `live · ${fmtTime(now)}`;
      return;
    }
    banner.hidden = false;
    if (state === null) {
      banner.textContent = link.state === "reconnecting" ? "NO DATA — reconnecting" : "Connecting…";
      $("age").textContent = "";
    } else {
      const age = fmtAge(now - aliveMs);
      banner.textContent = `STALE — reconnecting · data ${age} old`;
      $("age").textContent = `data as of ${fmtTime(aliveMs)}`;
    }
  }
  setInterval(paint, 1000);
  paint();
}

main();
