// The site plan on a Leaflet map: zones, roads, panels and spots from the plan GeoJSON,
// with no tiles (the offline default) or over a tile layer when the site has a tile URL.
import * as L from "leaflet";
import { confidenceRadius, fmtTime } from "./geo.js";

export const SPOT_STYLE = {
  free: { color: "#14532d", fillColor: "#22c55e" },
  occupied: { color: "#7f1d1d", fillColor: "#ef4444" },
  unknown: { color: "#4b5563", fillColor: "#9ca3af" },
  closed: { color: "#f59e0b", fillColor: "#1f2937" },
};

export function planMap(element, { plan, tileUrl, zoomControl = true }) {
  const map = L.map(element, {
    zoomControl,
    maxZoom: 22,
    zoomSnap: 0.25,
    attributionControl: Boolean(tileUrl),
  });
  if (tileUrl) {
    L.tileLayer(tileUrl, { maxZoom: 22, maxNativeZoom: 19, attribution: "Map tiles" }).addTo(map);
    element.classList.add("with-tiles");
  }
  const features = plan.features ?? [];
  const of = (kind) => features.filter((f) => f.properties?.kind === kind);
  const zones = L.geoJSON(of("zone"), {
    style: { color: "#60a5fa", weight: 1, fillColor: "#3b82f6", fillOpacity: 0.06, dashArray: "4 4" },
    interactive: false,
  }).addTo(map);
  const roads = L.geoJSON(of("road"), {
    style: { color: "#cbd5e1", weight: 14, opacity: 0.9, lineCap: "round" },
    interactive: false,
  }).addTo(map);
  L.geoJSON(of("road"), {
    style: { color: "#ffffff", weight: 1.5, dashArray: "6 8" },
    interactive: false,
  }).addTo(map);
  const panels = new Map();
  for (const f of of("panel")) {
    const [lon, lat] = f.geometry.coordinates;
    const marker = L.marker([lat, lon], {
      icon: L.divIcon({ className: "panel-icon", html: "P", iconSize: [18, 18] }),
      keyboard: false,
    }).addTo(map);
    marker.bindTooltip(f.properties.name ?? f.properties.id, { direction: "top" });
    panels.set(f.properties.id, marker);
  }
  const sensors = of("sensor");
  const renderer = sensors.length > 2000 ? L.canvas() : L.svg();
  const spots = new Map();
  for (const f of sensors) {
    const [lon, lat] = f.geometry.coordinates;
    const p = f.properties;
    const layer = L.circle([lat, lon], {
      radius: 1.6,
      weight: 1.5,
      fillOpacity: 0.9,
      renderer,
      className: `spot spot-${p.spot}`,
      ...SPOT_STYLE.unknown,
    }).addTo(map);
    layer.spot = { spot: p.spot, zone: p.zone, sensor: p.id, status: "unknown", ts_ms: null };
    setSpot(layer, layer.spot);
    spots.set(p.spot, layer);
  }
  const bounds = L.featureGroup([zones, roads]).getBounds();
  const fit = () => (bounds.isValid() ? map.fitBounds(bounds, { padding: [16, 16] }) : map.setView([0, 0], 2));
  fit();
  // the whole plan stays in view as the layout settles, until the user moves the map
  let touched = false;
  for (const event of ["pointerdown", "wheel", "keydown"]) {
    element.addEventListener(event, () => (touched = true), { once: true, passive: true });
  }
  new ResizeObserver(() => {
    map.invalidateSize();
    if (!touched) fit();
  }).observe(element);
  return { map, spots, panels, bounds };
}

// Colour a spot by its status (a SpotState or a SpotOut).
export function setSpot(layer, state) {
  if (!layer) return;
  Object.assign(layer.spot, { status: state.status, ts_ms: state.ts_ms ?? layer.spot.ts_ms });
  layer.setStyle(SPOT_STYLE[state.status] ?? SPOT_STYLE.unknown);
  const el = layer.getElement?.();
  if (el) el.dataset.status = state.status;
}

// A vehicle: heading arrow, 95 % uncertainty circle and, optionally, its recent trail.
export class VehicleLayer {
  constructor(map, { label, trail = 0, own = false } = {}) {
    this.map = map;
    this.maxTrail = trail;
    this.points = [];
    this.circle = L.circle([0, 0], {
      radius: 1,
      color: own ? "#2563eb" : "#7c3aed",
      weight: 1,
      fillOpacity: 0.15,
      interactive: false,
    });
    this.line = trail
      ? L.polyline([], { color: own ? "#2563eb" : "#7c3aed", weight: 3, opacity: 0.55, interactive: false })
      : null;
    this.arrow = L.marker([0, 0], {
      icon: L.divIcon({
        className: `vehicle-icon${own ? " own" : ""}`,
        html: '<svg viewBox="-12 -12 24 24" aria-hidden="true"><path d="M0 -10 L8 9 L0 5 L-8 9 Z"/></svg>',
        iconSize: [26, 26],
      }),
      interactive: false,
      keyboard: false,
      zIndexOffset: 1000,
    });
    if (label) this.arrow.bindTooltip(label, { permanent: true, direction: "right", offset: [12, 0], className: "vehicle-label" });
    this.added = false;
  }

  update(track) {
    const at = [track.lat, track.lon];
    this.track = track;
    this.radius = track.confidence_radius_m ?? confidenceRadius(track.cov_xy_m2);
    this.circle.setLatLng(at).setRadius(this.radius);
    this.arrow.setLatLng(at);
    if (this.line) {
      this.points.push(at);
      if (this.points.length > this.maxTrail) this.points.shift();
      this.line.setLatLngs(this.points);
    }
    if (!this.added) {
      this.circle.addTo(this.map);
      this.line?.addTo(this.map);
      this.arrow.addTo(this.map);
      this.added = true;
    }
    const el = this.arrow.getElement();
    if (el) {
      const svg = el.firstElementChild;
      svg.style.transform = `rotate(${track.heading_deg}deg)`;
      el.dataset.status = track.status;
      el.title = `${track.vehicle} · ${fmtTime(track.ts_ms)}`;
    }
  }

  seed(trail) {
    // [ts_ms, lat, lon] oldest first, as GET /vehicles gives it
    if (!this.line) return;
    this.points = trail.slice(-this.maxTrail).map(([, lat, lon]) => [lat, lon]);
    this.line.setLatLngs(this.points);
  }

  remove() {
    this.circle.remove();
    this.line?.remove();
    this.arrow.remove();
    this.added = false;
  }
}
