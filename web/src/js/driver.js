// Driver: pair with a vehicle, see it live on the site plan, be guided to a free spot.
import * as L from "leaflet";
import { api, Credential, loadSite, wsUrl } from "./api.js";
import { fmtAge, fmtDistance, fmtDuration, fmtTime, remainingAlong } from "./geo.js";
import { LiveSocket, showLinkState } from "./live.js";
import { planMap, setSpot, VehicleLayer } from "./plan.js";

const $ = (id) => document.getElementById(id);
const credential = new Credential("driver");
const REFRESH_MS = 10_000; // guidance is asked again this often: fresh route, hold kept

function showPair(error = "") {
  const params = new URLSearchParams(location.search);
  $("drive").hidden = true;
  $("pair").hidden = false;
  $("vehicle").value ||= params.get("vehicle") ?? "";
  $("code").value ||= params.get("code") ?? "";
  $("pair-error").textContent = error;
  ($("vehicle").value ? $("code") : $("vehicle")).focus();
}

$("pair").addEventListener("submit", async (event) => {
  event.preventDefault();
  const vehicle = $("vehicle").value.trim();
  const code = $("code").value.trim();
  $("pair-error").textContent = "";
  try {
    const out = await api("/auth/pair", { method: "POST", json: { vehicle, code } });
    credential.save(out);
    history.replaceState(null, "", location.pathname);
    location.reload();
  } catch (err) {
    $("pair-error").textContent =
      err.status === 401 ? "Wrong pairing code for this vehicle." : err.message;
  }
});

async function start(cred) {
  const auth = { token: cred.token };
  const vehicle = cred.subject;
  const path = `/vehicles/${encodeURIComponent(vehicle)}/guidance`;
  $("pair").hidden = true;
  $("drive").hidden = false;
  $("vehicle-id").textContent = vehicle;
  const say = (text) => ($("message").textContent = text);
  let live = null;

  let site, plan;
  try {
    ({ site, plan } = await loadSite(auth));
  } catch (err) {
    if (err.status === 401 || err.status === 403) {
      credential.clear();
      return showPair("Please pair again.");
    }
    say(`${err.message}. Retrying…`);
    setTimeout(() => start(cred), 5000);
    return;
  }
  const { map, spots } = planMap($("map"), { plan, tileUrl: site.tile_url, zoomControl: false });
  const zoneNames = Object.fromEntries(
    plan.features.filter((f) => f.properties?.kind === "zone").map((f) => [f.properties.id, f.properties.name]),
  );
  const me = new VehicleLayer(map, { own: true, trail: 30 });
  const route = L.polyline([], { color: "#3b82f6", weight: 7, opacity: 0.9, className: "route" });
  const target = L.circle([0, 0], { radius: 3.5, color: "#60a5fa", weight: 4, fill: false, className: "target-spot" });
  target.bindTooltip("", { permanent: true, direction: "top", offset: [0, -8] });
  let track = null; // the latest estimate of our vehicle
  let guidance = null; // the current answer: spot, route, distance, ETA, hold
  let wanted = false; // the driver asked for a spot and has not parked yet
  let asking = false;
  let again = null;
  let retry = null;
  let follow = true;

  map.on("dragstart", () => {
    follow = false;
    $("recenter").hidden = false;
  });
  $("recenter").addEventListener("click", () => {
    follow = true;
    $("recenter").hidden = true;
    if (track) map.panTo([track.lat, track.lon]);
  });

  async function refreshSpots() {
    try {
      for (const s of await api("/spots", auth)) setSpot(spots.get(s.spot), s);
    } catch {
      /* the live feed keeps the guided zone current; the rest waits for the next try */
    }
  }

  live = new LiveSocket({
    url: () => wsUrl({ token: cred.token }),
    onStatus(s) {
      showLinkState($("link"), s.state, "offline · retrying");
      if (s.state === "refused") unpaired("This phone is no longer paired.");
      if (s.state === "live") refreshSpots();
    },
    onFrame(f) {
      if (f.type === "tracks") f.data.filter((t) => t.vehicle === vehicle).forEach(onTrack);
      else if (f.type === "spot") onSpot(f.data);
    },
  });
  live.start();

  function onTrack(t) {
    const first = track === null;
    track = t;
    me.update(t);
    Object.assign($("map").dataset, { lat: t.lat, lon: t.lon, ts: t.ts_ms, radius: me.radius.toFixed(2) });
    $("speed").textContent = (t.speed_mps * 3.6).toFixed(0);
    $("accuracy").textContent = `± ${Math.round(me.radius)} m`;
    $("find").disabled = asking || wanted;
    if (first && !wanted) say("");
    const at = L.latLng(t.lat, t.lon);
    if (follow && !map.getBounds().pad(-0.15).contains(at)) map.panTo(at);
    if (guidance) showDistance();
  }

  function onSpot(s) {
    setSpot(spots.get(s.spot), s);
    if (wanted && guidance && s.spot === guidance.spot && s.status !== "free") {
      ask(`Spot ${s.spot} is no longer free`);
    }
  }

  function showDistance() {
    const g = guidance;
    const left = track ? Math.min(g.distance_m, remainingAlong(g.route, [track.lat, track.lon])) : g.distance_m;
    const speed = g.eta_s > 0 ? g.distance_m / g.eta_s : 0;
    $("guide-dist").textContent = fmtDistance(left);
    $("guide-eta").textContent = speed > 0 ? fmtDuration(left / speed) : "–";
    if (left < 8) say(`You have arrived at ${g.spot}. Tap “I have parked” once you are in.`);
  }

  function showGuidance(g, reason) {
    const moved = guidance?.spot !== g.spot;
    if (guidance && guidance.zone !== g.zone) live.unsubscribe("zone", guidance.zone);
    live.subscribe("zone", g.zone); // its spot frames tell us if our spot is taken
    guidance = g;
    route.setLatLngs(g.route).addTo(map);
    target.setLatLng([g.spot_lat, g.spot_lon]).addTo(map).setTooltipContent(g.spot);
    $("map").dataset.guidedSpot = g.spot;
    $("guide").hidden = false;
    $("guide-spot").textContent = g.spot;
    $("guide-zone").textContent = zoneNames[g.zone] ?? g.zone;
    $("guide-hold").textContent = g.hold_expires_ms ? `Held for you until ${fmtTime(g.hold_expires_ms)}` : "";
    showDistance();
    if (moved) {
      say(reason ? `${reason}: go to ${g.spot} instead.` : `Drive to spot ${g.spot}.`);
      const way = L.latLngBounds([...g.route, [g.spot_lat, g.spot_lon]]).pad(0.2);
      if (follow && !map.getBounds().contains(way)) map.fitBounds(way, { maxZoom: map.getZoom() });
    }
  }

  function clearGuidance() {
    if (guidance) live.unsubscribe("zone", guidance.zone);
    guidance = null;
    route.remove();
    target.remove();
    delete $("map").dataset.guidedSpot;
    $("guide").hidden = true;
  }

  // ask for the best free spot (again); `reason` says why the spot changes, if it does
  async function ask(reason) {
    clearTimeout(retry);
    if (asking) {
      again = reason ?? ""; // asked while a request is out: ask again once it is back
      return;
    }
    asking = true;
    wanted = true;
    $("find").hidden = true;
    $("parked").hidden = false;
    if (reason) say(`${reason}: finding you another…`);
    try {
      const answer = await api(path, { ...auth, method: "POST" });
      if (!wanted) {
        // parked while the request was out: the hold it placed goes too
        await api(path, { ...auth, method: "DELETE" }).catch(() => {});
        return;
      }
      showGuidance(answer, reason);
      retry = setTimeout(() => ask(), REFRESH_MS);
    } catch (err) {
      if (err.status === 401) return unpaired("Please pair again.");
      if (!wanted) return;
      clearGuidance();
      if (err.status === 409) say("No free spot right now. Looking again shortly…");
      else if (err.status === 404) say("Waiting for your car's position…");
      else say(`${err.message}. Trying again…`);
      if (wanted) retry = setTimeout(() => ask(), REFRESH_MS);
    } finally {
      asking = false;
      if (again !== null && wanted) {
        const why = again;
        again = null;
        ask(why || undefined);
      }
    }
  }

  $("find").addEventListener("click", () => ask());
  $("parked").addEventListener("click", async () => {
    clearTimeout(retry);
    wanted = false;
    again = null;
    const spot = guidance?.spot;
    clearGuidance();
    $("parked").hidden = true;
    $("find").hidden = false;
    $("find").disabled = !track;
    try {
      await api(path, { ...auth, method: "DELETE" });
      say(spot ? `Parked at ${spot}. The hold is released: have a good day.` : "Hold released.");
    } catch (err) {
      say(`Could not release the hold: ${err.message}`);
    }
  });
  $("unpair").addEventListener("click", async () => {
    if (wanted) await api(path, { ...auth, method: "DELETE" }).catch(() => {});
    unpaired("");
  });

  function unpaired(reason) {
    wanted = false;
    live?.stop();
    clearTimeout(retry);
    credential.clear();
    $("vehicle").value = vehicle;
    showPair(reason);
  }

  setInterval(() => {
    if (track) $("fix-age").textContent = Date.now() - track.ts_ms < 3000 ? "live" : `${fmtAge(Date.now() - track.ts_ms)} ago`;
  }, 1000);
  setInterval(refreshSpots, 30_000);
  say("Waiting for your car's position…");
}

const wantedVehicle = new URLSearchParams(location.search).get("vehicle");
const saved = credential.load();
if (saved && (!wantedVehicle || wantedVehicle === saved.subject)) start(saved);
else showPair();
