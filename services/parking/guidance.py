"""The guidance engine: the best free spot for a vehicle by driving distance, and holds.

It runs over the guidance graph (``services.parking.graph``). Spots are attached where they
project onto their nearest road: a spot at along-road ``s`` sits at offset ``s`` on the
forward arc and ``L - s`` on the reverse one (with ``kerb="right"``, on a two-way road only
on the arc it is on the right of; on a one-way road both kerbs are on the one arc). So spot
attachment points are the intermediate nodes of the graph, held as sorted offsets along
each arc rather than as extra graph nodes: the junction graph stays small (the generated
50,000-spot city has 900 junctions and 3,480 arcs) and the spots become per-arc lists.

Free spots. Each (arc, zone) pair with spots is a *slot*: its spots sorted by offset, and
``best_off[slot]``, the offset of its first available spot (``inf`` if none). A spot is
available when it is ``free`` and not held by another vehicle. A spot changing
availability updates the one or two slots it belongs to: O(1) when it becomes the new
first, a forward scan of its slot when the first one goes.

A query. The vehicle's position is matched to a start arc ``a`` and offset ``s``
(``RoadGraph.locate``). The best spot is then the smaller of

- the first available spot ahead on ``a`` (offset ``>= s``): cost ``off - s``;
- over all slots ``k`` (or a zone's): ``(L_a - s) + T[a, arc_k] + best_off[k]``, with ``T``
  the cost to the start of an arc (``D[a, c] - L_c``, or ``loop[a]`` for ``c = a``): one
  vectorised gather, add and argmin over the slots (5,104 in the 50,000-spot city), then
  the route from the predecessor row.

A vehicle that already holds a spot keeps it (and the hold is refreshed) unless another
spot is cheaper by more than ``keep_margin_m``; its own held spot counts as available for
it only. The chosen spot is held for ``hold_ms``; holds expire (a heap of expiry times,
processed on every call with its ``now_ms``), are released on request, and end when their
spot stops being free. ETA is distance over ``speed_mps``. ``distance_m`` is the distance
driven, ``cost_m`` what was minimised (distance plus U-turn penalties), both recomputed in
float64 along the chosen route.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from services.parking.deadlines import pop_due
from services.parking.graph import GuidanceConfig, RoadGraph, Start
from services.parking.occupancy import SpotChange, SpotState
from shared.arrays import FloatArray, IntArray

if TYPE_CHECKING:
    from shared.contracts import TrackEstimate
    from shared.site import Site

# GuidanceConfig and RoadGraph are what an engine is built from: named here for its callers
__all__ = [
    "Guidance",
    "GuidanceConfig",
    "GuidanceEngine",
    "Hold",
    "RoadGraph",
    "SpotSite",
    "heading_from_velocity",
]


@dataclass(frozen=True, slots=True)
class SpotSite:
    """A spot for guidance: id, zone, sensor and position in the local frame."""

    spot: str
    zone: str
    sensor: str
    x_m: float
    y_m: float


@dataclass(frozen=True, slots=True)
class Hold:
    """A spot held for a vehicle until ``expires_ms``."""

    vehicle: str
    spot: str
    expires_ms: int


@dataclass(frozen=True)
class Guidance:
    """The answer to a guidance query: the spot, the route to it, distance, ETA, hold."""

    vehicle: str
    spot: str
    zone: str
    sensor: str
    spot_x_m: float
    spot_y_m: float
    distance_m: float  # driven
    cost_m: float  # driven plus turn penalties: what the choice minimised
    eta_s: float
    route_xy: FloatArray  # (k, 2): from the vehicle's point on the road to the spot's
    roads: tuple[str, ...]  # the roads driven, in order
    hold: Hold | None


def heading_from_velocity(vx_mps: float, vy_mps: float, min_speed_mps: float) -> float | None:
    """Heading in degrees clockwise from north, or None when slower than ``min_speed_mps``."""
    if math.hypot(vx_mps, vy_mps) < min_speed_mps:
        return None
    return math.degrees(math.atan2(vx_mps, vy_mps)) % 360.0


class GuidanceEngine:
    """Free-spot guidance over a road graph: spot availability, holds and queries."""

    def __init__(
        self,
        graph: RoadGraph,
        spots: Sequence[SpotSite],
        states: Mapping[str, SpotState] | None = None,
    ) -> None:
        self.graph = graph
        self.config = cfg = graph.config
        n = len(spots)
        self.spot_ids = [s.spot for s in spots]
        self.spot_zone = [s.zone for s in spots]
        self.spot_sensor = [s.sensor for s in spots]
        self.spot_xy: FloatArray = np.array([[s.x_m, s.y_m] for s in spots], dtype=float)
        self.spot_xy = self.spot_xy.reshape(n, 2)
        self._index = {s: i for i, s in enumerate(self.spot_ids)}
        if len(self._index) != n:
            raise ValueError("GuidanceEngine: duplicate spot id")
        zones = sorted(set(self.spot_zone))
        zone_index = {z: i for i, z in enumerate(zones)}
        zone_of = np.array([zone_index[z] for z in self.spot_zone], dtype=np.intp) if n else None

        # attachment: nearest road, along-road offset and kerb side
        net = graph.network
        proj = net.project(self.spot_xy) if n else None
        ent_arc: list[int] = []
        ent_off: list[float] = []
        ent_spot: list[int] = []
        if proj is not None:
            rel = self.spot_xy - proj.xy
            left = proj.tangent[:, 0] * rel[:, 1] - proj.tangent[:, 1] * rel[:, 0]
            for k in range(n):
                r = int(proj.road_idx[k])
                s = float(proj.along_m[k])
                length = float(net.lengths_m[r])
                rev = int(graph.road_rev_arc[r])
                any_side = cfg.kerb == "any" or rev < 0
                if any_side or left[k] <= 0.0:
                    ent_arc.append(int(graph.road_fwd_arc[r]))
                    ent_off.append(s)
                    ent_spot.append(k)
                if rev >= 0 and (any_side or left[k] >= 0.0):
                    ent_arc.append(rev)
                    ent_off.append(length - s)
                    ent_spot.append(k)
        e_arc = np.array(ent_arc, dtype=np.intp)
        e_off = np.array(ent_off, dtype=float)
        e_spot = np.array(ent_spot, dtype=np.intp)
        e_zone = zone_of[e_spot] if zone_of is not None else np.zeros(0, dtype=np.intp)

        # per arc, sorted by offset: for the spots ahead of the vehicle on its own arc
        order = np.lexsort((e_spot, e_off, e_arc))
        self._a_off: list[float] = e_off[order].tolist()
        self._a_spot: list[int] = e_spot[order].tolist()
        self._a_ptr: list[int] = np.searchsorted(e_arc[order], np.arange(graph.n_arcs + 1)).tolist()

        # slots: (arc, zone) groups, entries sorted by offset
        order = np.lexsort((e_spot, e_off, e_zone, e_arc))
        s_arc, s_zone = e_arc[order], e_zone[order]
        new = np.ones(order.size, dtype=bool)
        new[1:] = (s_arc[1:] != s_arc[:-1]) | (s_zone[1:] != s_zone[:-1])
        lo = np.flatnonzero(new)
        self._s_off: list[float] = e_off[order].tolist()
        self._s_spot: list[int] = e_spot[order].tolist()
        self._slot_lo: list[int] = lo.tolist()
        self._slot_hi: list[int] = [*lo[1:].tolist(), int(order.size)]
        n_slots = len(self._slot_lo)
        self.slot_arc: IntArray = s_arc[lo]
        self._slot_arc_list: list[int] = self.slot_arc.tolist()
        self._slot_len = graph.arc_len[self.slot_arc]
        self._slot_best: list[int] = list(self._slot_hi)  # entry index of the first available
        self.slot_best_off: FloatArray = np.full(n_slots, np.inf)
        self._slot_key: FloatArray = np.full(n_slots, np.inf)  # best_off - L(arc)
        slot_of_entry = np.repeat(np.arange(n_slots), np.diff([*self._slot_lo, order.size]))
        self._spot_entries: list[list[tuple[int, int]]] = [[] for _ in range(n)]
        for j, (k, sl) in enumerate(zip(self._s_spot, slot_of_entry.tolist(), strict=True)):
            self._spot_entries[k].append((sl, j))
        self._arc_slot_lo = np.searchsorted(self.slot_arc, np.arange(graph.n_arcs + 1)).tolist()
        self.zone_slots: dict[str, IntArray] = {
            z: np.flatnonzero(s_zone[lo] == zi).astype(np.intp) for zi, z in enumerate(zones)
        }

        self._free = [False] * n
        self._avail = [False] * n
        self._holder: list[str | None] = [None] * n
        self._holds: dict[str, Hold] = {}
        self._expiry: list[tuple[int, str, int]] = []  # (expires_ms, vehicle, spot index)
        if states is not None:
            for spot, st in states.items():
                self.set_free(spot, st == SpotState.FREE)

    @classmethod
    def from_site(
        cls,
        site: Site,
        config: GuidanceConfig | None = None,
        states: Mapping[str, SpotState] | None = None,
        graph: RoadGraph | None = None,
    ) -> GuidanceEngine:
        """An engine for a loaded site (every spot unavailable unless ``states`` says free)."""
        graph = graph or RoadGraph.from_site(site, config)
        spots = [SpotSite(s.spot, s.zone, s.id, s.x_m, s.y_m) for s in site.sensors]
        return cls(graph, spots, states)

    # -- availability --------------------------------------------------------------------

    def _set_avail(self, k: int, avail: bool) -> None:
        """Update the slots of spot ``k`` for a change of its availability."""
        if self._avail[k] == avail:
            return
        self._avail[k] = avail
        for sl, j in self._spot_entries[k]:
            best = self._slot_best[sl]
            if avail:
                if j < best:
                    self._set_best(sl, j)
            elif j == best:
                hi = self._slot_hi[sl]
                j += 1
                while j < hi and not self._avail[self._s_spot[j]]:
                    j += 1
                self._set_best(sl, j)

    def _set_best(self, sl: int, j: int) -> None:
        self._slot_best[sl] = j
        off = self._s_off[j] if j < self._slot_hi[sl] else math.inf
        self.slot_best_off[sl] = off
        self._slot_key[sl] = off - self._slot_len[sl]

    def _refresh(self, k: int) -> None:
        self._set_avail(k, self._free[k] and self._holder[k] is None)

    def set_free(self, spot: str, free: bool) -> list[Hold]:
        """Tell the engine whether a spot is free; holds on a spot no longer free end."""
        k = self._index[spot]
        self._free[k] = free
        ended: list[Hold] = []
        holder = self._holder[k]
        if not free and holder is not None:
            ended.append(self._holds.pop(holder))
            self._holder[k] = None
        self._refresh(k)
        return ended

    def apply(self, change: SpotChange) -> list[Hold]:
        """Follow a spot change event; the holds it ended."""
        return self.set_free(change.spot, change.new == SpotState.FREE)

    def apply_many(self, changes: Iterable[SpotChange]) -> list[Hold]:
        """Follow change events in order; the holds they ended."""
        out: list[Hold] = []
        for c in changes:
            out.extend(self.apply(c))
        return out

    def is_available(self, spot: str, vehicle: str | None = None) -> bool:
        """Free and not held by another vehicle than ``vehicle``."""
        k = self._index[spot]
        return self._free[k] and self._holder[k] in (None, vehicle)

    def available_count(self) -> int:
        """Spots free and not held."""
        return sum(self._avail)

    # -- holds ---------------------------------------------------------------------------

    def hold_of(self, vehicle: str) -> Hold | None:
        """The hold a vehicle has, if any."""
        return self._holds.get(vehicle)

    def holds(self) -> list[Hold]:
        """Every current hold."""
        return list(self._holds.values())

    def _place(self, vehicle: str, k: int, now_ms: int) -> Hold:
        old = self._holds.get(vehicle)
        if old is not None and self._index[old.spot] != k:
            self.release(vehicle)
        hold = Hold(vehicle, self.spot_ids[k], now_ms + self.config.hold_ms)
        self._holds[vehicle] = hold
        self._holder[k] = vehicle
        heapq.heappush(self._expiry, (hold.expires_ms, vehicle, k))
        self._refresh(k)
        return hold

    def release(self, vehicle: str) -> Hold | None:
        """Release a vehicle's hold; the hold released, if there was one."""
        hold = self._holds.pop(vehicle, None)
        if hold is not None:
            k = self._index[hold.spot]
            self._holder[k] = None
            self._refresh(k)
        return hold

    def expire(self, now_ms: int) -> list[Hold]:
        """End the holds whose time is up (``expires_ms <= now_ms``)."""
        out: list[Hold] = []
        for expires, vehicle, k in pop_due(self._expiry, now_ms):
            hold = self._holds.get(vehicle)
            if hold is not None and hold.expires_ms == expires and self._index[hold.spot] == k:
                released = self.release(vehicle)
                if released is not None:
                    out.append(released)
        return out

    # -- queries -------------------------------------------------------------------------

    def _best_from(self, st: Start, zone: str | None) -> tuple[float, int, int, float, bool]:
        """(cost, spot, arc, offset, ahead) of the best available spot from a start."""
        g = self.graph
        a, s = st.arc, st.offset_m
        best: tuple[float, int, int, float, bool] = (math.inf, -1, -1, 0.0, True)
        # ahead on the start arc
        lo, hi = self._a_ptr[a], self._a_ptr[a + 1]
        j = bisect.bisect_left(self._a_off, s - 1e-9, lo, hi)
        while j < hi:
            k = self._a_spot[j]
            if self._avail[k] and (zone is None or self.spot_zone[k] == zone):
                best = (max(self._a_off[j] - s, 0.0), k, a, self._a_off[j], True)
                break
            j += 1
        # over the network
        d_row, _, loop, _ = g.row(a)
        rem = float(g.arc_len[a]) - s
        if zone is None:
            cost = d_row[self.slot_arc] + self._slot_key
            sl_lo, sl_hi = self._arc_slot_lo[a], self._arc_slot_lo[a + 1]
            if sl_hi > sl_lo:
                cost[sl_lo:sl_hi] = loop + self.slot_best_off[sl_lo:sl_hi]
            if cost.size == 0:
                return best
            i = int(np.argmin(cost))
            slot, c = i, float(cost[i])
        else:
            sub = self.zone_slots.get(zone)
            if sub is None or sub.size == 0:
                return best
            arcs = self.slot_arc[sub]
            cost = d_row[arcs] + self._slot_key[sub]
            own = arcs == a
            if own.any():
                cost[own] = loop + self.slot_best_off[sub[own]]
            i = int(np.argmin(cost))
            slot, c = int(sub[i]), float(cost[i])
        total = rem + c
        if total < best[0]:
            j = self._slot_best[slot]
            best = (total, self._s_spot[j], self._slot_arc_list[slot], self._s_off[j], False)
        return best

    def _cost_to(self, st: Start, k: int) -> tuple[float, int, int, float, bool]:
        """(cost, spot, arc, offset, ahead) of driving from a start to spot ``k``."""
        g = self.graph
        a, s = st.arc, st.offset_m
        d_row, _, loop, _ = g.row(a)
        rem = float(g.arc_len[a]) - s
        best: tuple[float, int, int, float, bool] = (math.inf, k, -1, 0.0, True)
        for sl, j in self._spot_entries[k]:
            arc, off = self._slot_arc_list[sl], self._s_off[j]
            if arc == a and off >= s - 1e-9:
                cand = (max(off - s, 0.0), k, arc, off, True)
            elif arc == a:
                cand = (rem + loop + off, k, arc, off, False)
            else:
                cand = (rem + float(d_row[arc]) - float(g.arc_len[arc]) + off, k, arc, off, False)
            if cand[0] < best[0]:
                best = cand
        return best

    def _route(self, st: Start, arc: int, off: float, ahead: bool) -> tuple[FloatArray, list[int]]:
        """Polyline and arcs from a start to offset ``off`` on ``arc``."""
        g = self.graph
        a, s = st.arc, st.offset_m
        if ahead:
            return g.arc_slice(a, s, off), [a]
        _, pred, _, loop_pred = g.row(a)
        path = [*g.arc_path(a, loop_pred, pred), a] if arc == a else g.arc_path(a, arc, pred)
        pieces = [g.arc_slice(a, s, float(g.arc_len[a]))]
        pieces.extend(g.arc_xy[b][1:] for b in path[1:-1])
        pieces.append(g.arc_slice(arc, 0.0, off)[1:])
        return np.concatenate(pieces), path

    def guide(
        self,
        vehicle: str,
        x_m: float,
        y_m: float,
        heading_deg: float | None,
        now_ms: int,
        *,
        zone: str | None = None,
        hold: bool = True,
    ) -> Guidance | None:
        """The best available spot for a vehicle (in ``zone`` if given), held for it."""
        self.expire(now_ms)
        g = self.graph
        starts = g.locate(x_m, y_m, heading_deg)
        best: tuple[float, int, int, float, bool] = (math.inf, -1, -1, 0.0, True)
        best_start = starts[0]
        for st in starts:
            cand = self._best_from(st, zone)
            if cand[0] < best[0]:
                best, best_start = cand, st
        own = self._holds.get(vehicle)
        k_own = -1 if own is None else self._index[own.spot]
        if k_own >= 0 and (zone is None or self.spot_zone[k_own] == zone):
            # its own held spot is not among the available ones: keep it unless beaten
            k = k_own
            mine = min(((self._cost_to(st, k), st) for st in starts), key=lambda t: t[0][0])
            if mine[0][0] <= best[0] + self.config.keep_margin_m:
                best, best_start = mine
        cost, k, arc, off, ahead = best
        if not math.isfinite(cost) or k < 0:
            return None
        route, path = self._route(best_start, arc, off, ahead)
        # exact driven distance and cost (the matrices hold float32)
        cost = distance = max(off - best_start.offset_m, 0.0)
        if not ahead:
            lens = g.arc_len
            distance = float(lens[path[0]]) - best_start.offset_m + off
            distance += float(sum(lens[b] for b in path[1:-1]))
            u_turns = sum(int(g.arc_rev[a]) == b for a, b in itertools.pairwise(path))
            cost = distance + u_turns * (self.config.u_turn_penalty_m or 0.0)
        roads: list[str] = []
        for b in path:
            rid = g.road_ids[int(g.arc_road[b])]
            if not roads or roads[-1] != rid:
                roads.append(rid)
        placed = self._place(vehicle, k, now_ms) if hold else None
        route.setflags(write=False)
        return Guidance(
            vehicle=vehicle,
            spot=self.spot_ids[k],
            zone=self.spot_zone[k],
            sensor=self.spot_sensor[k],
            spot_x_m=float(self.spot_xy[k, 0]),
            spot_y_m=float(self.spot_xy[k, 1]),
            distance_m=distance,
            cost_m=cost,
            eta_s=distance / self.config.speed_mps,
            route_xy=route,
            roads=tuple(roads),
            hold=placed,
        )

    def guide_estimate(
        self,
        estimate: TrackEstimate,
        now_ms: int,
        *,
        zone: str | None = None,
        hold: bool = True,
    ) -> Guidance | None:
        """Guidance for a vehicle's track estimate (position and velocity)."""
        heading = heading_from_velocity(estimate.vx_mps, estimate.vy_mps, self.config.min_speed_mps)
        return self.guide(
            estimate.vehicle, estimate.x_m, estimate.y_m, heading, now_ms, zone=zone, hold=hold
        )
