"""The guidance graph: the directed road graph of a site, its arc-to-arc costs, and where
a vehicle enters it.

The road graph. Road end points closer than ``node_snap_m`` are one junction. Every road
gives a directed *arc* per direction it may be driven (one for a one-way road, in its
digitised direction; two otherwise), with its polyline, length ``L`` and along-arc
coordinate ``0 .. L``. The road geometry (lengths, segments, projection) is
``shared.roads.RoadNetwork``, which tracking uses too.

Turns. Routing runs on the *line graph*: its nodes are arcs, with an edge ``a -> b``
when ``head(a) = tail(b)``, of weight ``L_b``. The reverse of the arc just driven (a
U-turn at the junction) is allowed only at a dead end (no other way out), unless
``u_turn_penalty_m`` is set, which allows it everywhere at that extra cost. A U-turn in the
middle of a road is never proposed: the vehicle goes on in the direction it is driving.

Precomputation. ``D[a, b]``, the cost from the end of arc ``a`` to the end of arc ``b``,
is computed for all pairs by Dijkstra (``scipy.sparse.csgraph``, in chunks of sources, kept
as float32 with the predecessor matrix), when there are at most ``apsp_max_arcs`` arcs;
on larger networks each source row is computed on demand (one Dijkstra, a fraction of a
millisecond) and cached (LRU). Then the cost from the end of ``a`` to the *start* of ``c``
is ``D[a, c] - L_c`` (Dijkstra reached ``c`` through a legal turn into it), and for
``c = a`` (driving round the block to a spot behind) it is
``loop[a] = min over turns e -> a of D[a, e] + penalty(e, a)``.

Matching. The vehicle's position is matched to a road: among the roads within
``match_radius_m`` (a spatial hash of the segments in cells of that size lists, per cell,
every segment that close to it: a dictionary look-up and a few exact projections), those
within ``match_slack_m`` of the nearest, the one minimising
``distance + heading_weight_m * (1 - cos)``, ``cos`` the alignment of its heading (clockwise
from north) with a direction the road may be driven; that gives the start arc and offset
(no heading, or too slow to have one: every direction of the nearest road is tried; a
point farther than ``match_radius_m`` from every road takes the nearest road).
"""

from __future__ import annotations

import bisect
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from shared.arrays import FloatArray, IntArray
from shared.roads import RoadNetwork

if TYPE_CHECKING:
    from shared.site import Site

__all__ = ["GuidanceConfig", "Kerb", "RoadGraph", "RoadSpec", "Start"]

Float32Array = npt.NDArray[np.float32]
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
class Start:
    """Where a vehicle enters the graph: an arc, its offset along it, the matched point."""

    arc: int
    offset_m: float
    x_m: float
    y_m: float
    off_road_m: float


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
