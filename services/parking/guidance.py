"""Guidance: the best free spot for a vehicle by driving distance, holds, and panels.

The road graph. Road end points closer than ``node_snap_m`` are one junction. Every road
gives a directed *arc* per direction it may be driven (one for a one-way road, in its
digitised direction; two otherwise), with its polyline, length ``L`` and along-arc
coordinate ``0 .. L``. Spots are attached where they project onto their nearest road: a
spot at along-road ``s`` sits at offset ``s`` on the forward arc and ``L - s`` on the
reverse one (with ``kerb="right"``, on a two-way road only on the arc it is on the right
of; on a one-way road both kerbs are on the one arc). So spot attachment points are the
intermediate nodes of the graph, held as sorted offsets along each arc rather than as
extra graph nodes: the junction graph stays small (the generated 50,000-spot city has 900
junctions and 3,480 arcs) and the spots become per-arc lists.

Turns. Routing runs on the *line graph*: its nodes are arcs, with an edge ``a -> b``
when ``head(a) = tail(b)``, of weight ``L_b``. The reverse of the arc just driven (a
U-turn at the junction) is allowed only at a dead end (no other way out), unless
``u_turn_penalty_m`` is set, which allows it everywhere at that extra cost. A U-turn in the
middle of a road is never proposed: the vehicle goes on in the direction it is driving.

Precomputation. ``D[a, b]``, the cost from the end of arc ``a`` to the end of arc ``b``,
is computed for all pairs by Dijkstra (``scipy.sparse.csgraph``, in chunks of sources, kept
as float32 with the predecessor matrix), when there are at most ``apsp_max_arcs`` arcs
(3,480 arcs: about 1.2 s and 73 MB); on larger networks each source row is computed on
demand (one Dijkstra, a fraction of a millisecond) and cached (LRU). Then the cost from
the end of ``a`` to the *start* of ``c`` is ``D[a, c] - L_c`` (Dijkstra reached ``c``
through a legal turn into it), and for ``c = a`` (driving round the block to a spot
behind) it is ``loop[a] = min over turns e -> a of D[a, e] + penalty(e, a)``.

Free spots. Each (arc, zone) pair with spots is a *slot*: its spots sorted by offset, and
``best_off[slot]``, the offset of its first available spot (``inf`` if none). A spot is
available when it is ``free`` and not held by another vehicle. A spot changing
availability updates the one or two slots it belongs to: O(1) when it becomes the new
first, a forward scan of its slot when the first one goes.

A query. The vehicle's position is matched to a road: among the roads within
``match_radius_m`` (a spatial hash of the segments in cells of that size lists, per cell,
every segment that close to it: a dictionary look-up and a few exact projections), those
within ``match_slack_m`` of the nearest, the one minimising
``distance + heading_weight_m * (1 - cos)``, ``cos`` the alignment of its heading (clockwise
from north) with a direction the road may be driven; that gives the start arc ``a`` and
offset ``s`` (no heading, or too slow to have one: every direction of the nearest road is
tried; a point farther than ``match_radius_m`` from every road takes the nearest road).
The best spot is then the smaller of

- the first available spot ahead on ``a`` (offset ``>= s``): cost ``off - s``;
- over all slots ``k`` (or a zone's): ``(L_a - s) + T[a, arc_k] + best_off[k]``, with ``T``
  the cost to the start of an arc above: one vectorised gather, add and argmin over the
  slots (5,104 in the 50,000-spot city), then the route from the predecessor row.

A vehicle that already holds a spot keeps it (and the hold is refreshed) unless another
spot is cheaper by more than ``keep_margin_m``; its own held spot counts as available for
it only. The chosen spot is held for ``hold_ms``; holds expire (a heap of expiry times,
processed on every call with its ``now_ms``), are released on request, and end when their
spot stops being free. ETA is distance over ``speed_mps``. ``distance_m`` is the distance
driven, ``cost_m`` what was minimised (distance plus U-turn penalties), both recomputed in
float64 along the chosen route.

Panels show, for each zone they list, its arrow and its free count and status from the
zone counter.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from services.parking.occupancy import SpotChange, SpotState
from services.parking.zones import ZoneCounter, ZoneStatus
from shared.roads import RoadNetwork

if TYPE_CHECKING:
    from shared.contracts import TrackEstimate
    from shared.site import Panel, Site

__all__ = [
    "Guidance",
    "GuidanceConfig",
    "GuidanceEngine",
    "Hold",
    "PanelBoard",
    "PanelDisplay",
    "PanelLine",
    "RoadGraph",
    "RoadSpec",
    "SpotSite",
    "Start",
    "heading_from_velocity",
]

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.intp]
Kerb = Literal["any", "right"]


@dataclass(frozen=True)
class GuidanceConfig:
    """Guidance settings: holds, speed, turn rules, road matching and precomputation."""

    hold_ms: int = 5 * 60_000
    speed_mps: float = 25.0 / 3.6
    u_turn_penalty_m: float | None = None
    kerb: Kerb = "any"
    keep_margin_m: float = 25.0
    match_radius_m: float = 25.0
    match_slack_m: float = 10.0
    heading_weight_m: float = 10.0
    min_speed_mps: float = 0.5
    node_snap_m: float = 0.5
    apsp_max_arcs: int = 6000
    row_cache: int = 512

    def __post_init__(self) -> None:
        if self.hold_ms < 0 or self.speed_mps <= 0:
            raise ValueError("need hold_ms >= 0 and speed_mps > 0")
        if self.u_turn_penalty_m is not None and self.u_turn_penalty_m < 0:
            raise ValueError("u_turn_penalty_m must be >= 0")
        if self.kerb not in ("any", "right"):
            raise ValueError("kerb must be 'any' or 'right'")
        if min(self.keep_margin_m, self.match_slack_m, self.heading_weight_m) < 0:
            raise ValueError("margins and weights must be >= 0")
        if self.match_radius_m <= 0 or self.node_snap_m < 0 or self.row_cache < 1:
            raise ValueError("need match_radius_m > 0, node_snap_m >= 0, row_cache >= 1")


@dataclass(frozen=True, slots=True)
class RoadSpec:
    """A road: id, polyline ``(k, 2)`` in the local frame, one-way (in digitised order)."""

    id: str
    xy: FloatArray
    oneway: bool = False


@dataclass(frozen=True, slots=True)
class SpotSite:
    """A spot for guidance: id, zone, sensor and position in the local frame."""

    spot: str
    zone: str
    sensor: str
    x_m: float
    y_m: float


@dataclass(frozen=True, slots=True)
class Start:
    """Where a vehicle enters the graph: an arc, its offset along it, the matched point."""

    arc: int
    offset_m: float
    x_m: float
    y_m: float
    off_road_m: float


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


def _snap_nodes(points: FloatArray, tol: float) -> IntArray:
    """Junction id of each point: points within ``tol`` (transitively) are one junction."""
    n = len(points)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    if tol > 0 and n > 1:
        for i, j in cKDTree(points).query_pairs(r=tol):
            ri, rj = find(int(i)), find(int(j))
            if ri != rj:
                parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(i) for i in range(n)], dtype=np.intp)
    _, ids = np.unique(roots, return_inverse=True)
    return np.asarray(ids, dtype=np.intp)


class RoadGraph:
    """The directed road graph of a site, with all-pairs (or cached) arc-to-arc costs."""

    def __init__(self, roads: Sequence[RoadSpec], config: GuidanceConfig | None = None) -> None:
        if not roads:
            raise ValueError("RoadGraph: no roads")
        self.config = cfg = config or GuidanceConfig()
        self.network = RoadNetwork([(r.id, r.xy) for r in roads])
        self.road_ids = tuple(r.id for r in roads)
        self.oneway = tuple(bool(r.oneway) for r in roads)
        n_roads = len(roads)
        lengths = self.network.lengths_m
        ends = np.array([[r.xy[0], r.xy[-1]] for r in roads], dtype=float).reshape(-1, 2)
        node = _snap_nodes(ends, cfg.node_snap_m).reshape(n_roads, 2)
        self.n_nodes = int(node.max()) + 1

        # arcs: forward ones first (arc r = road r), then the reverse of each two-way road
        two_way = [r for r in range(n_roads) if not self.oneway[r]]
        arc_road = list(range(n_roads)) + two_way
        arc_fwd = [True] * n_roads + [False] * len(two_way)
        n_arcs = len(arc_road)
        self.n_arcs = n_arcs
        self.arc_road: IntArray = np.array(arc_road, dtype=np.intp)
        self.arc_forward = np.array(arc_fwd, dtype=bool)
        self.arc_len: FloatArray = np.asarray(lengths[self.arc_road], dtype=float)
        self.arc_tail: IntArray = np.where(
            self.arc_forward, node[self.arc_road, 0], node[self.arc_road, 1]
        )
        self.arc_head: IntArray = np.where(
            self.arc_forward, node[self.arc_road, 1], node[self.arc_road, 0]
        )
        self.arc_rev: IntArray = np.full(n_arcs, -1, dtype=np.intp)
        for k, r in enumerate(two_way):
            self.arc_rev[r] = n_roads + k
            self.arc_rev[n_roads + k] = r
        self.road_fwd_arc: IntArray = np.arange(n_roads, dtype=np.intp)
        self.road_rev_arc: IntArray = self.arc_rev[:n_roads].copy()

        self.arc_xy: list[FloatArray] = []
        self.arc_cum: list[list[float]] = []
        for a in range(n_arcs):
            xy = np.asarray(roads[arc_road[a]].xy, dtype=float)
            xy = xy if arc_fwd[a] else xy[::-1]
            xy = np.ascontiguousarray(xy)
            xy.setflags(write=False)
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
            self.arc_xy.append(xy)
            self.arc_cum.append(cum.tolist())

        # line graph: a -> b when head(a) = tail(b); U-turns only at dead ends unless allowed
        out: list[list[int]] = [[] for _ in range(self.n_nodes)]
        for a in range(n_arcs):
            out[int(self.arc_tail[a])].append(a)
        src: list[int] = []
        dst: list[int] = []
        pen: list[float] = []
        for a in range(n_arcs):
            exits = out[int(self.arc_head[a])]
            rev = int(self.arc_rev[a])
            dead_end = all(b == rev for b in exits)
            for b in exits:
                if b == rev and rev >= 0:
                    if cfg.u_turn_penalty_m is not None:
                        p = cfg.u_turn_penalty_m
                    elif dead_end:
                        p = 0.0
                    else:
                        continue
                else:
                    p = 0.0
                src.append(a)
                dst.append(b)
                pen.append(p)
        self.turn_src: IntArray = np.array(src, dtype=np.intp)
        self.turn_dst: IntArray = np.array(dst, dtype=np.intp)
        self.turn_pen: FloatArray = np.array(pen, dtype=float)
        weight = self.arc_len[self.turn_dst] + self.turn_pen
        self._csgraph = csr_matrix((weight, (self.turn_src, self.turn_dst)), shape=(n_arcs, n_arcs))
        # incoming turns of each arc, for the loop costs
        order = np.argsort(self.turn_dst, kind="stable")
        self._in_src = self.turn_src[order]
        self._in_pen = self.turn_pen[order]
        self._in_ptr = np.searchsorted(self.turn_dst[order], np.arange(n_arcs + 1))

        self._rows: OrderedDict[int, tuple[FloatArray | Float32Array, IntArray, float, int]]
        self._rows = OrderedDict()
        self._dist: Float32Array = np.zeros((0, 0), dtype=np.float32)
        self._pred: IntArray = np.zeros((0, 0), dtype=np.intp)
        self._loop: FloatArray = np.zeros(0)
        self._loop_pred: IntArray = np.zeros(0, dtype=np.intp)
        self._build_buckets()
        self.precomputed = n_arcs <= cfg.apsp_max_arcs
        if self.precomputed:
            self._all_pairs()

    @classmethod
    def from_site(cls, site: Site, config: GuidanceConfig | None = None) -> RoadGraph:
        """The road graph of a loaded site."""
        return cls([RoadSpec(r.id, r.xy, r.oneway) for r in site.roads], config)

    def _all_pairs(self) -> None:
        """All-pairs Dijkstra over the line graph, in chunks of sources, stored compactly."""
        n = self.n_arcs
        pred_type = np.int16 if n < 2**15 else np.int32
        self._dist = np.empty((n, n), dtype=np.float32)
        self._pred = np.empty((n, n), dtype=pred_type)
        chunk = 256
        for lo in range(0, n, chunk):
            idx = np.arange(lo, min(n, lo + chunk))
            d, p = dijkstra(self._csgraph, directed=True, indices=idx, return_predecessors=True)
            self._dist[lo : lo + len(idx)] = d
            self._pred[lo : lo + len(idx)] = p
        # loop[a] = min over turns e -> a of D[a, e] + penalty(e -> a)
        val = self._dist[self.turn_dst, self.turn_src].astype(float) + self.turn_pen
        self._loop = np.full(n, np.inf)
        self._loop_pred = np.full(n, -1, dtype=np.intp)
        order = np.lexsort((self.turn_src, val, self.turn_dst))
        first = np.ones(order.size, dtype=bool)
        first[1:] = self.turn_dst[order][1:] != self.turn_dst[order][:-1]
        best = order[first]
        ok = np.isfinite(val[best])
        self._loop[self.turn_dst[best[ok]]] = val[best[ok]]
        self._loop_pred[self.turn_dst[best[ok]]] = self.turn_src[best[ok]]

    @property
    def nbytes(self) -> int:
        """Bytes held by the precomputed matrices (0 when computed on demand)."""
        return int(self._dist.nbytes + self._pred.nbytes) if self.precomputed else 0

    def row(self, a: int) -> tuple[FloatArray | Float32Array, IntArray, float, int]:
        """``D[a, :]``, its predecessor row, ``loop[a]`` and the arc that closes the loop."""
        if self.precomputed:
            return self._dist[a], self._pred[a], float(self._loop[a]), int(self._loop_pred[a])
        hit = self._rows.get(a)
        if hit is not None:
            self._rows.move_to_end(a)
            return hit
        d, p = dijkstra(self._csgraph, directed=True, indices=a, return_predecessors=True)
        lo, hi = int(self._in_ptr[a]), int(self._in_ptr[a + 1])
        loop, loop_pred = math.inf, -1
        for e, pe in zip(self._in_src[lo:hi].tolist(), self._in_pen[lo:hi].tolist(), strict=True):
            v = float(d[e]) + pe
            if v < loop:
                loop, loop_pred = v, e
        entry = (np.asarray(d, dtype=float), np.asarray(p, dtype=np.intp), loop, loop_pred)
        self._rows[a] = entry
        if len(self._rows) > self.config.row_cache:
            self._rows.popitem(last=False)
        return entry

    def arc_path(self, a: int, c: int, pred: IntArray) -> list[int]:
        """Arcs from ``a`` to ``c`` (both included) along the predecessor row of ``a``."""
        path = [c]
        while c != a:
            c = int(pred[c])
            if c < 0:
                raise ValueError("arc_path: target not reachable")
            path.append(c)
        path.reverse()
        return path

    def arc_slice(self, a: int, s0: float, s1: float) -> FloatArray:
        """The polyline of arc ``a`` between offsets ``s0 <= s1``."""
        xy, cum = self.arc_xy[a], self.arc_cum[a]
        s1 = max(s0, s1)
        if s0 <= 0.0 and s1 >= cum[-1]:
            return xy
        i0 = bisect.bisect_right(cum, s0)
        i1 = bisect.bisect_left(cum, s1)
        pts = [self._point_on(a, s0), *xy[i0:i1], self._point_on(a, s1)]
        return np.array(pts, dtype=float)

    def _point_on(self, a: int, s: float) -> FloatArray:
        """The point at offset ``s`` (clipped) along arc ``a``."""
        xy, cum = self.arc_xy[a], self.arc_cum[a]
        s = min(max(s, 0.0), cum[-1])
        j = min(max(bisect.bisect_right(cum, s) - 1, 0), len(cum) - 2)
        u = (s - cum[j]) / (cum[j + 1] - cum[j])
        return np.asarray(xy[j] + u * (xy[j + 1] - xy[j]), dtype=float)

    def _build_buckets(self) -> None:
        """Spatial hash: each cell lists every segment within ``match_radius_m`` of it."""
        net = self.network
        c = self._cell_m = self.config.match_radius_m
        a, b = net.seg_a, net.seg_b
        buckets: dict[tuple[int, int], list[int]] = {}
        for k in range(net.n_segments):
            # samples at most c/2 apart: the point of the segment nearest to a query point
            # within c is within c/4 of a sample, so within 1.25 c: two cells either way
            n = max(1, math.ceil(float(net.seg_len[k]) / (0.5 * c)))
            cells: set[tuple[int, int]] = set()
            for t in range(n + 1):
                px, py = a[k] + (b[k] - a[k]) * (t / n)
                cx, cy = math.floor(px / c), math.floor(py / c)
                cells.update((cx + dx, cy + dy) for dx in range(-2, 3) for dy in range(-2, 3))
            for cell in cells:
                buckets.setdefault(cell, []).append(k)
        self._buckets = buckets
        d = b - a
        self._seg = list(
            zip(
                a[:, 0].tolist(),
                a[:, 1].tolist(),
                d[:, 0].tolist(),
                d[:, 1].tolist(),
                (net.seg_len**2).tolist(),
                net.seg_road.tolist(),
                net.seg_s0.tolist(),
                net.seg_len.tolist(),
                strict=True,
            )
        )

    def _near(self, x: float, y: float) -> dict[int, tuple[float, float, float, float, int]]:
        """Per road within ``match_radius_m``: (distance, along, foot x, foot y, segment)."""
        c = self._cell_m
        r2max = self.config.match_radius_m**2
        found: dict[int, tuple[float, float, float, float, int]] = {}
        for k in self._buckets.get((math.floor(x / c), math.floor(y / c)), ()):
            ax, ay, dx, dy, l2, road, s0, seg_len = self._seg[k]
            u = ((x - ax) * dx + (y - ay) * dy) / l2
            u = 0.0 if u < 0.0 else 1.0 if u > 1.0 else u
            fx, fy = ax + u * dx, ay + u * dy
            d2 = (x - fx) ** 2 + (y - fy) ** 2
            if d2 <= r2max:
                prev = found.get(road)
                d = math.sqrt(d2)
                if prev is None or d < prev[0]:
                    found[road] = (d, s0 + u * seg_len, fx, fy, k)
        return found

    def locate(self, x_m: float, y_m: float, heading_deg: float | None) -> list[Start]:
        """Start arcs and offsets of a vehicle at ``(x_m, y_m)`` driving ``heading_deg``."""
        cfg = self.config
        x, y = float(x_m), float(y_m)
        found = self._near(x, y)
        if not found:  # far from every road: the nearest one
            p = self.network.project(np.array([[x, y]]))
            r = int(p.road_idx[0])
            found = {
                r: (
                    float(p.distance_m[0]),
                    float(p.along_m[0]),
                    float(p.xy[0, 0]),
                    float(p.xy[0, 1]),
                    int(p.segment[0]),
                )
            }
        nearest = min(v[0] for v in found.values())
        keep = sorted(r for r, v in found.items() if v[0] <= nearest + cfg.match_slack_m)
        if heading_deg is None:
            r = min(keep, key=lambda q: found[q][0])
            return self._starts(r, found[r], both=True)
        h = math.radians(heading_deg)
        hx, hy = math.sin(h), math.cos(h)
        best_r, best_score, best_cos = keep[0], math.inf, 0.0
        tangent = self.network.seg_tangent
        for r in keep:
            d, _, _, _, k = found[r]
            cos = hx * float(tangent[k, 0]) + hy * float(tangent[k, 1])
            align = cos if self.oneway[r] else abs(cos)
            score = d + cfg.heading_weight_m * (1.0 - align)
            if score < best_score:
                best_r, best_score, best_cos = r, score, cos
        forward = self.oneway[best_r] or best_cos >= 0.0
        return self._starts(best_r, found[best_r], both=False, forward=forward)

    def _starts(
        self,
        r: int,
        hit: tuple[float, float, float, float, int],
        *,
        both: bool,
        forward: bool = True,
    ) -> list[Start]:
        """The start(s) on road ``r`` from its nearest point ``hit``."""
        off, along, px, py, _ = hit
        length = float(self.network.lengths_m[r])
        out = []
        if both or forward or self.oneway[r]:
            out.append(Start(int(self.road_fwd_arc[r]), along, px, py, off))
        rev = int(self.road_rev_arc[r])
        if rev >= 0 and (both or not forward):
            out.append(Start(rev, length - along, px, py, off))
        return out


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
        heap = self._expiry
        while heap and heap[0][0] <= now_ms:
            expires, vehicle, k = heapq.heappop(heap)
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


# -- panels -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PanelLine:
    """One line of a panel: a zone, its arrow, its free spots and status."""

    zone: str
    arrow: str
    free: int
    status: ZoneStatus


@dataclass(frozen=True, slots=True)
class PanelDisplay:
    """What a panel shows."""

    panel: str
    name: str
    lines: tuple[PanelLine, ...]


class PanelBoard:
    """The site's guidance panels and which zones each shows."""

    def __init__(self, panels: Sequence[Panel]) -> None:
        self._panels = {p.id: p for p in panels}
        self._by_zone: dict[str, list[str]] = {}
        for p in panels:
            for line in p.zones:
                self._by_zone.setdefault(line.zone, []).append(p.id)

    @classmethod
    def from_site(cls, site: Site) -> PanelBoard:
        """The panels of a loaded site."""
        return cls(site.panels)

    @property
    def panel_ids(self) -> tuple[str, ...]:
        """Ids of the panels."""
        return tuple(self._panels)

    def display(self, panel: str, counter: ZoneCounter) -> PanelDisplay:
        """What a panel shows now: per zone, its arrow, free count and status."""
        p = self._panels[panel]
        lines = tuple(
            PanelLine(z.zone, z.arrow, counter.free(z.zone), counter.status(z.zone))
            for z in p.zones
        )
        return PanelDisplay(p.id, p.name, lines)

    def displays(self, counter: ZoneCounter) -> list[PanelDisplay]:
        """What every panel shows now."""
        return [self.display(pid, counter) for pid in self._panels]

    def affected(self, zones: Iterable[str]) -> list[str]:
        """Panels showing any of ``zones`` (those to refresh after their counts change)."""
        out: dict[str, None] = {}
        for z in zones:
            for pid in self._by_zone.get(z, ()):
                out[pid] = None
        return list(out)
