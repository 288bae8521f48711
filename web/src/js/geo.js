// Small geometry and formatting helpers shared by the pages.

// 95 % confidence radius of a 2-D position: sqrt(chi2(2 dof, 0.95) * largest eigenvalue).
export function confidenceRadius(cov) {
  const [[a, b], [, c]] = cov;
  const largest = (a + c) / 2 + Math.hypot((a - c) / 2, b);
  return Math.sqrt(5.991 * Math.max(largest, 0));
}

const R = 6_371_008.8;
const rad = (d) => (d * Math.PI) / 180;

// [lat, lon] points to metres east/north of an origin (fine over a site or a city).
function toLocal(origin) {
  const kx = R * Math.cos(rad(origin[0]));
  return ([lat, lon]) => [rad(lon - origin[1]) * kx, rad(lat - origin[0]) * R];
}

export function distanceM(p, q) {
  const [x, y] = toLocal(p)(q);
  return Math.hypot(x, y);
}

// How far is left to drive along a route ([lat, lon] points) from a position near it.
export function remainingAlong(route, position) {
  if (route.length < 2) return route.length ? distanceM(position, route[0]) : 0;
  const local = toLocal(position);
  const pts = route.map(local);
  const lengths = pts.slice(1).map((p, i) => Math.hypot(p[0] - pts[i][0], p[1] - pts[i][1]));
  let best = { d: Infinity, rest: 0 };
  let after = lengths.reduce((s, l) => s + l, 0);
  for (let i = 0; i < lengths.length; i++) {
    const [ax, ay] = pts[i];
    const [bx, by] = pts[i + 1];
    const len = lengths[i];
    after -= len;
    const t = len > 0 ? Math.min(1, Math.max(0, -(ax * (bx - ax) + ay * (by - ay)) / len ** 2)) : 0;
    const d = Math.hypot(ax + t * (bx - ax), ay + t * (by - ay));
    if (d < best.d) best = { d, rest: (1 - t) * len + after };
  }
  return best.rest + best.d;
}

export function fmtDistance(m) {
  if (!Number.isFinite(m)) return "–";
  return m < 1000 ? `${Math.round(m)} m` : `${(m / 1000).toFixed(1)} km`;
}

export function fmtDuration(s) {
  if (!Number.isFinite(s)) return "–";
  if (s < 60) return `${Math.max(0, Math.round(s))} s`;
  const min = Math.round(s / 60);
  return min < 60 ? `${min} min` : `${Math.floor(min / 60)} h ${min % 60} min`;
}

export function fmtAge(ms) {
  return fmtDuration(Math.max(0, ms) / 1000);
}

export function fmtTime(ms) {
  return ms ? new Date(ms).toLocaleTimeString([], { hour12: false }) : "–";
}

export function fmtDateTime(ms) {
  return ms ? new Date(ms).toLocaleString([], { hour12: false }) : "–";
}

// An element from a tag, attributes and children (text or nodes): no HTML strings.
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else el.setAttribute(k, v === true ? "" : v);
  }
  el.append(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
  return el;
}
