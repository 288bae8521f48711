"""The roads near each fix, found in one compiled pass over a grid of cells.

``RoadIndex`` files every segment of a ``RoadNetwork`` under each square cell (of
``cell_m``) that its bounding box overlaps. ``within(xy, radius_m)`` then visits, for each
point, the cells that the square around its disc overlaps and keeps, for each road with a
segment within ``radius_m``, that road's nearest segment and the foot on it: the same foot,
along-road coordinate and distance as ``RoadNetwork.project_onto`` (ties go to the lower
segment index, as there). The nearest of a point's roads is ``RoadNetwork.project``'s
answer whenever it lies within the radius.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.tracking.localization.kernels import LN10, Network, _fix_one, _point_at, _work, jit
from shared.arrays import FloatArray, IntArray
from shared.roads import RoadNetwork

__all__ = ["NearRoads", "RoadIndex", "RoadsFix"]


# the cells: origin x, y, cell size, cells along x and y, and each cell's segments (CSR)
Grid = tuple[float, float, float, int, int, IntArray, IntArray]


@dataclass(frozen=True)
class NearRoads:
    """``(point, road)`` pairs, by point then road: the road's nearest segment, the foot
    on it, its along-road coordinate and its distance to the point."""

    point: IntArray
    road: IntArray
    segment: IntArray
    along_m: FloatArray
    xy: FloatArray
    distance_m: FloatArray

    def nearest(self, n: int) -> IntArray:
        """For each of ``n`` points, the row of its nearest road (-1 if none)."""
        out = np.full(n, -1, dtype=np.intp)
        order = np.lexsort((self.segment, self.distance_m, self.point))
        first = np.ones(order.size, dtype=bool)
        first[1:] = self.point[order][1:] != self.point[order][:-1]
        out[self.point[order][first]] = order[first]
        return out


@jit
def _within(
    px: FloatArray,
    py: FloatArray,
    radius: float,
    grid: Grid,
    seg_a: FloatArray,
    seg_b: FloatArray,
    seg_len: FloatArray,
    seg_road: IntArray,
    seg_s0: FloatArray,
    n_roads: int,
) -> tuple[IntArray, IntArray, IntArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Every (point, road) pair within ``radius``: its nearest segment, foot and distance."""
    n = px.shape[0]
    best_d2 = np.full(n_roads, np.inf)
    best_seg = np.full(n_roads, -1, dtype=np.intp)
    best_u = np.zeros(n_roads)
    touched = np.empty(n_roads, dtype=np.intp)
    counts = np.zeros(n, dtype=np.intp)
    rows_pt = []
    rows_sg = []
    rows_u = []
    rows_d2 = []
    rows_rd = []
    for p in range(n):
        count = _scan(
            px[p], py[p], radius, grid, seg_a, seg_b, seg_len, seg_road, best_d2, best_seg,
            best_u, touched,
        )  # fmt: skip
        for t in range(count):
            rd = touched[t]
            rows_pt.append(p)
            rows_rd.append(rd)
            rows_sg.append(best_seg[rd])
            rows_u.append(best_u[rd])
            rows_d2.append(best_d2[rd])
        counts[p] = count
        _reset(best_d2, best_seg, touched, count)
    pt = np.array(rows_pt, dtype=np.intp) if rows_pt else np.zeros(0, dtype=np.intp)
    rdo = np.array(rows_rd, dtype=np.intp) if rows_rd else np.zeros(0, dtype=np.intp)
    sg = np.array(rows_sg, dtype=np.intp) if rows_sg else np.zeros(0, dtype=np.intp)
    u = np.array(rows_u) if rows_u else np.zeros(0)
    d2 = np.array(rows_d2) if rows_d2 else np.zeros(0)
    along = seg_s0[sg] + u * seg_len[sg]
    fx = seg_a[sg, 0] + u * (seg_b[sg, 0] - seg_a[sg, 0])
    fy = seg_a[sg, 1] + u * (seg_b[sg, 1] - seg_a[sg, 1])
    return pt, rdo, sg, along, fx, fy, np.sqrt(d2)


@jit
def _scan(
    x: float,
    y: float,
    radius: float,
    grid: Grid,
    seg_a: FloatArray,
    seg_b: FloatArray,
    seg_len: FloatArray,
    seg_road: IntArray,
    best_d2: FloatArray,
    best_seg: IntArray,
    best_u: FloatArray,
    touched: IntArray,
) -> int:
    """The roads with a segment within ``radius`` of ``(x, y)``: their count, the roads in
    ``touched[:count]`` (ascending), each one's nearest segment, foot fraction and squared
    distance in ``best_*`` (reset them with ``_reset`` after use)."""
    x0, y0, cell_m, nx, ny, cell_start, cell_seg = grid
    n_touched = 0
    if not (math.isfinite(x) and math.isfinite(y)):
        return 0
    r2 = radius * radius
    i_lo = max(math.floor((x - radius - x0) / cell_m), 0)
    i_hi = min(math.floor((x + radius - x0) / cell_m), nx - 1)
    j_lo = max(math.floor((y - radius - y0) / cell_m), 0)
    j_hi = min(math.floor((y + radius - y0) / cell_m), ny - 1)
    for i in range(i_lo, i_hi + 1):
        for j in range(j_lo, j_hi + 1):
            c = i * ny + j
            for k in range(cell_start[c], cell_start[c + 1]):
                sg = cell_seg[k]
                ax = seg_a[sg, 0]
                ay = seg_a[sg, 1]
                abx = seg_b[sg, 0] - ax
                aby = seg_b[sg, 1] - ay
                u = ((x - ax) * abx + (y - ay) * aby) / (seg_len[sg] * seg_len[sg])
                u = min(max(u, 0.0), 1.0)
                dx = x - (ax + u * abx)
                dy = y - (ay + u * aby)
                d2 = dx * dx + dy * dy
                if d2 > r2:
                    continue
                rd = seg_road[sg]
                if best_seg[rd] < 0:
                    touched[n_touched] = rd
                    n_touched += 1
                if d2 < best_d2[rd] or (d2 == best_d2[rd] and sg < best_seg[rd]):
                    best_d2[rd] = d2
                    best_seg[rd] = sg
                    best_u[rd] = u
    touched[:n_touched] = np.sort(touched[:n_touched])
    return n_touched


@jit
def _reset(best_d2: FloatArray, best_seg: IntArray, touched: IntArray, count: int) -> None:
    """Forget the roads ``_scan`` found."""
    for t in range(count):
        best_d2[touched[t]] = np.inf
        best_seg[touched[t]] = -1


@jit
def _locate_on_roads(
    ax: FloatArray,
    ay: FloatArray,
    r0: FloatArray,
    w: FloatArray,
    xy: FloatArray,
    ok: npt.NDArray[np.bool_],
    snap_m: float,
    candidate_m: float,
    grid: Grid,
    seg_road: IntArray,
    net: Network,
    offsets: FloatArray,
    step_m: float,
    refine: int,
    refine_margin: float,
    gamma: float,
    h2: float,
    iters: int,
) -> tuple[
    IntArray,
    IntArray,
    FloatArray,
    FloatArray,
    IntArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
]:
    """Per fix: the nearest road within ``max(snap_m, candidate_m)`` (road, segment, along,
    distance; road -1 if none), and for an ``ok`` fix within ``snap_m`` of it the
    road-constrained fix over the roads within ``candidate_m`` (the nearest if none is):
    road (-1 if none), along, cost, curvature, point and tangent."""
    lengths, _, _, seg_a, seg_b, seg_s0, seg_len, _ = net
    n = xy.shape[0]
    n_roads = lengths.shape[0]
    k1 = 5.0 * gamma / LN10
    radius = max(snap_m, candidate_m)
    p_road = np.full(n, -1, dtype=np.intp)
    p_seg = np.full(n, -1, dtype=np.intp)
    p_along = np.zeros(n)
    p_dist = np.full(n, np.inf)
    f_road = np.full(n, -1, dtype=np.intp)
    f_along = np.zeros(n)
    f_cost = np.full(n, np.inf)
    f_info = np.zeros(n)
    f_xy = np.zeros((n, 2))
    f_t = np.zeros((n, 2))
    best_d2 = np.full(n_roads, np.inf)
    best_seg = np.full(n_roads, -1, dtype=np.intp)
    best_u = np.zeros(n_roads)
    touched = np.empty(n_roads, dtype=np.intp)
    roads = np.empty(n_roads, dtype=np.intp)
    starts = np.empty(n_roads)
    work = _work(ax.shape[0], offsets.shape[0], n_roads)
    c2 = candidate_m * candidate_m
    for j in range(n):
        count = _scan(
            xy[j, 0], xy[j, 1], radius, grid, seg_a, seg_b, seg_len, seg_road, best_d2,
            best_seg, best_u, touched,
        )  # fmt: skip
        if count == 0:
            continue
        near = touched[0]
        for t in range(1, count):
            rd = touched[t]
            if best_d2[rd] < best_d2[near] or (
                best_d2[rd] == best_d2[near] and best_seg[rd] < best_seg[near]
            ):
                near = rd
        sg = best_seg[near]
        p_road[j] = near
        p_seg[j] = sg
        p_along[j] = seg_s0[sg] + best_u[near] * seg_len[sg]
        p_dist[j] = math.sqrt(best_d2[near])
        if ok[j] and p_dist[j] <= snap_m:
            m = 0
            for t in range(count):
                rd = touched[t]
                if best_d2[rd] <= c2:
                    roads[m] = rd
                    starts[m] = seg_s0[best_seg[rd]] + best_u[rd] * seg_len[best_seg[rd]]
                    m += 1
            if m == 0:
                roads[0] = near
                starts[0] = p_along[j]
                m = 1
            rd, sv, c, info = _fix_one(
                ax, ay, r0, w, j, roads, starts, m, offsets, step_m, refine, refine_margin,
                net, k1, h2, iters, work,
            )  # fmt: skip
            f_road[j], f_along[j], f_cost[j], f_info[j] = rd, sv, c, info
            if rd >= 0:
                _point_at(net, rd, sv, f_xy[j], f_t[j])
        _reset(best_d2, best_seg, touched, count)
    return p_road, p_seg, p_along, p_dist, f_road, f_along, f_cost, f_info, f_xy, f_t


@dataclass(frozen=True)
class RoadsFix:
    """Per fix, the nearest road's projection (``road`` -1: none within the radius) and the
    road-constrained fix (``fix_road`` -1: not near a road, or none found)."""

    road: IntArray
    segment: IntArray
    along_m: FloatArray
    distance_m: FloatArray
    fix_road: IntArray
    fix_along_m: FloatArray
    fix_cost: FloatArray
    fix_info: FloatArray
    fix_xy: FloatArray
    fix_tangent: FloatArray


class RoadIndex:
    """Segments of ``network`` filed by square cells of ``cell_m`` (module doc)."""

    def __init__(self, network: RoadNetwork, cell_m: float = 25.0) -> None:
        if not cell_m > 0:
            raise ValueError(f"cell_m must be positive, got {cell_m}")
        self.network = network
        self.cell_m = float(cell_m)
        lo = np.minimum(network.seg_a, network.seg_b)
        hi = np.maximum(network.seg_a, network.seg_b)
        self.x0, self.y0 = (float(v) for v in lo.min(axis=0))
        c_lo = np.floor((lo - [self.x0, self.y0]) / self.cell_m).astype(np.intp)
        c_hi = np.floor((hi - [self.x0, self.y0]) / self.cell_m).astype(np.intp)
        self.nx, self.ny = (int(v) + 1 for v in c_hi.max(axis=0))
        # one (cell, segment) entry per cell of each segment's bounding box
        span = c_hi - c_lo + 1
        per_seg = span[:, 0] * span[:, 1]
        seg = np.repeat(np.arange(network.n_segments, dtype=np.intp), per_seg)
        k = np.arange(seg.size) - np.repeat(np.cumsum(per_seg) - per_seg, per_seg)
        ci = c_lo[seg, 0] + k // span[seg, 1]
        cj = c_lo[seg, 1] + k % span[seg, 1]
        cell = ci * self.ny + cj
        order = np.lexsort((seg, cell))
        self.cell_seg: IntArray = seg[order]
        counts = np.bincount(cell, minlength=self.nx * self.ny)
        self.cell_start: IntArray = np.concatenate([[0], np.cumsum(counts)]).astype(np.intp)

    def within(self, xy: FloatArray, radius_m: float) -> NearRoads:
        """Every road within ``radius_m`` of each point ``(N, 2)``, with its foot (module doc)."""
        from services.tracking.localization.kernels import read_only as ro

        q = np.asarray(xy, dtype=float).reshape(-1, 2)
        net = self.network
        pt, rd, sg, along, fx, fy, dist = _within(
            np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]), float(radius_m),
            self.grid, ro(net.seg_a), ro(net.seg_b), ro(net.seg_len), ro(net.seg_road),
            ro(net.seg_s0), net.n_roads,
        )  # fmt: skip
        return NearRoads(pt, rd, sg, along, np.column_stack([fx, fy]), dist)

    @property
    def grid(self) -> Grid:
        """The cells as the kernels take them (``Grid``)."""
        return (
            self.x0, self.y0, self.cell_m, self.nx, self.ny, self.cell_start, self.cell_seg
        )  # fmt: skip

    def locate_on_roads(
        self,
        heard: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
        xy: FloatArray,
        ok: npt.NDArray[np.bool_],
        *,
        snap_m: float,
        candidate_m: float,
        gamma: float,
        h_m: float,
        window_m: float,
        step_m: float,
        iters: int,
        refine: int = 3,
        refine_margin: float = 25.0,
    ) -> RoadsFix:
        """For fixes ``xy`` of the reports ``heard`` (the kernels' ``ax, ay, r0, w``): the
        nearest road and, where a fix is ``ok`` and within ``snap_m`` of a road, the
        road-constrained maximum likelihood (``multilateration.road_ml_fix``) over the
        roads within ``candidate_m``."""
        from services.tracking.localization.kernels import network_arrays, read_only

        ax, ay, r0, w = heard
        out = _locate_on_roads(
            ax, ay, r0, w, np.ascontiguousarray(xy, dtype=float), np.ascontiguousarray(ok),
            float(snap_m), float(candidate_m), self.grid, read_only(self.network.seg_road),
            network_arrays(self.network), np.arange(-window_m, window_m + 0.5 * step_m, step_m),
            float(step_m), int(refine), float(refine_margin), float(gamma), float(h_m) ** 2,
            int(iters),
        )  # fmt: skip
        return RoadsFix(*out)
