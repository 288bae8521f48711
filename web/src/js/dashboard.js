// Operator dashboard: spots by status, live vehicles, sensor health, refusals, occupancy
// over time, and closing and reopening spots with the audit trail.
import * as L from "leaflet";
import uPlot from "uplot";
import { api, Credential, loadSite, wsUrl } from "./api.js";
import { fmtAge, fmtTime, h } from "./geo.js";
import { LiveSocket, showLinkState } from "./live.js";
import { planMap, setSpot, SPOT_STYLE, VehicleLayer } from "./plan.js";

const $ = (id) => document.getElementById(id);
const credential = new Credential("operator", sessionStorage);
const VEHICLE_GONE_MS = 60_000;
const CHART_POINTS = 4000;
const CHART_ZONES = 12;
const CHART_MIN_WINDOW_S = 30; // the time axis spans at least this long
const CHART_KEEP_S = 24 * 3600;
const COLOURS = ["#60a5fa", "#f472b6", "#34d399", "#fbbf24", "#a78bfa", "#f87171", "#22d3ee", "#a3e635"];
const STATUS_TEXT = { spacesAvailable: "spaces available", almostFull: "almost full", full: "FULL" };
const TREND = { increasing: "↑", decreasing: "↓", stable: "→" };

function showLogin(error = "") {
  $("app").hidden = true;
  $("login").hidden = false;
  $("login-error").textContent = error;
  $("username").focus();
}

$("login").addEventListener("submit", async (event) => {
  event.preventDefault();
  $("login-error").textContent = "";
  try {
    const out = await api("/auth/token", {
      method: "POST",
      form: { username: $("username").value.trim(), password: $("password").value },
    });
    $("password").value = "";
    start(credential.save(out));
  } catch (err) {
    $("login-error").textContent = err.status === 401 ? "Wrong user or password." : err.message;
  }
});

function rows(table, head, body, empty) {
  const tr = (cells, tag) => h("tr", {}, cells.map((c) => h(tag, typeof c === "object" && c?.cls ? { class: c.cls } : {}, c?.text ?? c)));
  table.replaceChildren(
    h("thead", {}, tr(head, "th")),
    h("tbody", {}, body.length ? body.map((r) => tr(r, "td")) : h("tr", {}, h("td", { colspan: head.length, class: "muted" }, empty))),
  );
}

// Occupancy per zone over time, from the zone frames; kept on this device across reloads.
function occupancyChart(element, zones, storeKey) {
  const shown = zones.slice(0, CHART_ZONES);
  const data = [[], ...shown.map(() => [])];
  try {
    const kept = JSON.parse(localStorage.getItem(storeKey) ?? "null");
    if (kept?.zones?.join() === shown.map((z) => z.zone).join()) {
      const since = Date.now() / 1000 - CHART_KEEP_S;
      kept.data[0].forEach((t, i) => t > since && data.forEach((d, k) => d.push(kept.data[k][i])));
    }
  } catch {
    /* nothing kept */
  }
  const size = () => ({ width: Math.max(300, element.clientWidth), height: 190 });
  const axis = { stroke: "#94a3b8", grid: { stroke: "#1e293b" }, ticks: { stroke: "#334155" } };
  const plot = new uPlot(
    {
      ...size(),
      series: [
        {},
        ...shown.map((z, i) => ({
          label: z.name ? `${z.zone} ${z.name}` : z.zone,
          stroke: COLOURS[i % COLOURS.length],
          width: 2,
          paths: uPlot.paths.stepped({ align: 1 }),
          value: (u, v) => (v === null || v === undefined ? "–" : `${v.toFixed(0)} %`),
        })),
      ],
      scales: {
        x: { time: true, range: (u, min, max) => [Math.min(min, max - CHART_MIN_WINDOW_S), max] },
        y: { range: [0, 100] },
      },
      axes: [axis, { ...axis, size: 60, values: (u, ticks) => ticks.map((t) => `${t} %`) }],
      legend: { live: false },
      cursor: { drag: { x: false, y: false } },
    },
    data,
    element,
  );
  new ResizeObserver(() => plot.setSize(size())).observe(element);
  return {
    add(tMs, occupancy) {
      data[0].push(tMs / 1000);
      shown.forEach((z, i) => data[i + 1].push(occupancy[z.zone] ?? null));
      if (data[0].length > CHART_POINTS) data.forEach((d) => d.shift());
      plot.setData(data);
      try {
        localStorage.setItem(storeKey, JSON.stringify({ zones: shown.map((z) => z.zone), data }));
      } catch {
        /* storage full or off: the chart goes on without it */
      }
      element.dataset.points = data[0].length;
    },
  };
}

async function start(cred) {
  $("login").hidden = true;
  $("app").hidden = false;
  $("who").textContent = cred.subject;
  const auth = { token: cred.token };
  let live = null;
  const signOut = (reason) => {
    live?.stop();
    credential.clear();
    showLogin(reason);
  };
  const call = (path, options = {}) =>
    api(path, { ...auth, ...options }).catch((err) => {
      if (err.status === 401) signOut("Your session has ended: sign in again.");
      throw err;
    });
  $("logout").onclick = () => signOut("");

  const { site, plan } = await loadSite(auth).catch((err) => {
    signOut(err.status === 401 ? "Sign in again." : err.message);
    throw err;
  });
  $("site-name").textContent = site.name;
  const { map, spots, panels } = planMap($("map"), { plan, tileUrl: site.tile_url });
  legend().addTo(map);

  // --- zones, header counts and the chart -------------------------------------------
  const zoneNames = Object.fromEntries(
    plan.features.filter((f) => f.properties?.kind === "zone").map((f) => [f.properties.id, f.properties.name]),
  );
  const zones = new Map();
  const chart = occupancyChart(
    $("chart"),
    Object.keys(zoneNames).map((zone) => ({ zone, name: zoneNames[zone] })),
    `parkwise.occupancy.${site.site}`,
  );
  const sample = () => {
    const occ = {};
    for (const [id, z] of zones) occ[id] = 100 * z.occupancy;
    chart.add(Date.now(), occ);
  };
  let siteState = site;

  function renderZones() {
    $("zones").replaceChildren(
      ...[...zones.values()].map((z) =>
        h(
          "div",
          { class: "zone-card", dataset: { zone: z.zone, status: z.status } },
          h("div", { class: "name" }, `${z.zone} · ${zoneNames[z.zone] ?? ""}`),
          h("div", {}, h("span", { class: "big" }, String(z.free)), ` / ${z.total} free `, TREND[z.trend] ?? ""),
          h("div", { class: "muted" }, `${STATUS_TEXT[z.status] ?? z.status} · ${z.occupied} occupied · ${z.unknown} unknown · ${z.closed} closed`),
        ),
      ),
    );
    renderCounts();
  }

  function renderCounts() {
    let free = 0;
    let total = 0;
    let closed = 0;
    for (const z of zones.values()) {
      free += z.free;
      total += z.total;
      closed += z.closed;
    }
    const item = (label, value) => h("span", {}, h("b", {}, String(value)), ` ${label}`);
    $("counts").replaceChildren(
      item(`/ ${total} free`, free),
      item("closed", closed),
      item("vehicles", vehicles.size),
      item("held", siteState.holds ?? 0),
    );
  }

  function onZone(z) {
    zones.set(z.zone, z);
    renderZones();
    sample();
  }

  // --- vehicles ----------------------------------------------------------------------
  const vehicles = new Map();
  function onTrack(t) {
    let v = vehicles.get(t.vehicle);
    if (!v) {
      v = new VehicleLayer(map, { label: t.vehicle, trail: 60 });
      vehicles.set(t.vehicle, v);
      renderCounts();
    }
    v.seen = Date.now();
    v.update(t);
  }

  // --- spots: status, and close / reopen from the map -----------------------------------
  let openSpot = null;
  for (const layer of spots.values()) {
    layer.bindPopup(() => spotPopup(layer), { minWidth: 240 });
    layer.on("popupopen", () => (openSpot = layer));
    layer.on("popupclose", () => (openSpot = null));
  }

  function spotPopup(layer) {
    const s = layer.spot;
    const closing = s.status !== "closed";
    const reason = h("input", { name: "reason", placeholder: closing ? "why (required)" : "why (optional)", maxlength: 500, required: closing });
    const result = h("p", { class: "result" });
    const button = h("button", { class: closing ? "danger" : "", dataset: { action: closing ? "close" : "reopen" } }, closing ? "Close spot" : "Reopen spot");
    const form = h(
      "form",
      {
        class: "spot-pop",
        dataset: { spot: s.spot },
        onsubmit: async (event) => {
          event.preventDefault();
          button.disabled = true;
          try {
            const out = await call(`/spots/${encodeURIComponent(s.spot)}/${button.dataset.action}`, {
              method: "POST",
              json: { reason: reason.value.trim() },
            });
            setSpot(layer, out);
            layer.setPopupContent(spotPopup(layer));
            loadAudit();
          } catch (err) {
            result.textContent = err.message;
            result.className = "result error";
            button.disabled = false;
          }
        },
      },
      h("div", {}, h("b", {}, `Spot ${s.spot}`), ` · ${s.zone} · sensor ${s.sensor}`),
      h("div", {}, "Status ", h("span", { class: "status" }, s.status), s.ts_ms ? ` since ${fmtTime(s.ts_ms)}` : ""),
      h("label", {}, "Reason", reason),
      h("div", { class: "buttons" }, button),
      result,
    );
    return form;
  }

  function onSpot(s) {
    const layer = spots.get(s.spot);
    const before = layer?.spot.status;
    setSpot(layer, s);
    if (layer && openSpot === layer && before !== s.status) layer.setPopupContent(spotPopup(layer));
  }

  // --- sensors, refusals, audit --------------------------------------------------------
  async function loadSensors() {
    const all = await call("/sensors");
    const silent = all.filter((s) => s.silent).length;
    const low = all.filter((s) => s.low_battery).length;
    $("sensor-summary").textContent = `${all.length} sensors · ${silent} silent · ${low} low battery`;
    const bad = all.filter((s) => s.silent || s.low_battery).sort((a, b) => b.silent - a.silent);
    rows(
      $("sensors"),
      ["sensor", "spot", "battery", "last heard", "state"],
      bad.slice(0, 12).map((s) => [
        s.sensor,
        s.spot,
        { text: s.battery_v === null ? "–" : `${s.battery_v.toFixed(2)} V`, cls: "num" },
        s.last_seen_ms ? `${fmtAge(Date.now() - s.last_seen_ms)} ago` : "never",
        h("span", {}, s.silent ? h("span", { class: "flag silent" }, "silent") : null, s.low_battery ? h("span", { class: "flag battery" }, "low battery") : null),
      ]),
      "Every sensor is reporting with a good battery.",
    );
  }

  let rejects = null;
  function renderRejects() {
    const r = rejects;
    $("reject-summary").textContent = `${r.refused} refused · ${r.accepted_rssi + r.accepted_occupancy} accepted since ${fmtTime(r.since_ms)}`;
    rows(
      $("rejects"),
      ["kind", "reason", "count"],
      [...r.by_reason].sort((a, b) => b.count - a.count).map((c) => [c.kind, c.reason, { text: String(c.count), cls: "num" }]),
      "Nothing refused.",
    );
    rows(
      $("rejects-recent"),
      ["time", "reason", "source", "detail"],
      r.recent.slice(0, 6).map((x) => [fmtTime(x.gateway_ms), `${x.kind}/${x.reason}`, x.source ?? "–", x.detail]),
      "No recent refusal.",
    );
  }
  async function loadRejects() {
    rejects = await call("/rejects");
    rejects.recent.sort((a, b) => b.gateway_ms - a.gateway_ms);
    renderRejects();
  }
  function onReject(x) {
    if (!rejects) return;
    const c = rejects.by_reason.find((c) => c.kind === x.kind && c.reason === x.reason);
    if (c) c.count += 1;
    else rejects.by_reason.push({ kind: x.kind, reason: x.reason, count: 1 });
    rejects.refused += 1;
    rejects.recent.unshift(x);
    rejects.recent.length = Math.min(rejects.recent.length, 50);
    renderRejects();
  }

  async function loadAudit() {
    const items = await call("/audit?limit=50");
    rows(
      $("audit"),
      ["time", "who", "action", "spot", "reason", "result"],
      items.map((a) => [fmtTime(a.ts_ms), a.actor, a.action, a.target, a.reason || "–", a.result]),
      "No operator action yet.",
    );
  }

  async function refreshSite() {
    siteState = (await call("/sites"))[0];
    renderCounts();
  }

  function onPanel(p) {
    const marker = panels.get(p.panel);
    const arrows = { left: "←", right: "→", straight: "↑" };
    marker?.setTooltipContent(`${p.name || p.panel}: ${p.lines.map((l) => `${l.zone} ${arrows[l.arrow]} ${l.free}`).join(" · ")}`);
  }

  // --- the first state, then the live feed -----------------------------------------------
  const guarded = (fn) => () => fn().catch(() => {});
  await Promise.all([
    call("/spots").then((items) => items.forEach((s) => setSpot(spots.get(s.spot), s))),
    call("/zones").then((items) => items.forEach((z) => zones.set(z.zone, z))),
    call("/vehicles").then((items) =>
      items.forEach((v) => {
        onTrack(v);
        vehicles.get(v.vehicle).seed(v.trail);
      }),
    ),
    loadSensors(),
    loadRejects(),
    loadAudit(),
  ]).catch(() => {});
  renderZones();
  sample();

  live = new LiveSocket({
    url: () => wsUrl({ token: cred.token }),
    onStatus(s) {
      showLinkState($("link"), s.state, "offline · reconnecting");
      if (s.state === "refused") signOut("Your session has ended: sign in again.");
    },
    onFrame(f) {
      if (f.type === "tracks") f.data.forEach(onTrack);
      else if (f.type === "spot") onSpot(f.data);
      else if (f.type === "zone") onZone(f.data);
      else if (f.type === "reject") onReject(f.data);
      else if (f.type === "panel") onPanel(f.data);
    },
  });
  live.subscribe("all");
  live.start();

  setInterval(guarded(loadSensors), 15_000);
  setInterval(guarded(loadRejects), 30_000);
  setInterval(guarded(loadAudit), 30_000);
  setInterval(guarded(refreshSite), 10_000);
  setInterval(() => {
    if (zones.size) sample();
    for (const [id, v] of vehicles) {
      if (Date.now() - v.seen > VEHICLE_GONE_MS) {
        v.remove();
        vehicles.delete(id);
        renderCounts();
      }
    }
  }, 5_000);
  document.body.dataset.ready = "1";
}

function legend() {
  const control = L.control({ position: "bottomleft" });
  control.onAdd = () =>
    h(
      "div",
      { class: "legend" },
      ...Object.entries(SPOT_STYLE).map(([name, s]) =>
        h("div", {}, h("i", { style: `background:${s.fillColor};border-color:${s.color}` }), name),
      ),
      h("div", {}, h("i", { style: "background:#7c3aed;border-color:#fff" }), "vehicle (95 % circle, trail)"),
    );
  return control;
}

const saved = credential.load();
if (saved) start(saved);
else showLogin();
