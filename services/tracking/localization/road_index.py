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

from services.tracking.localization.kernels import jit
from shared.arrays import FloatArray, IntArray
from shared.roads import RoadNetwork

__all__ = ["NearRoads", "RoadIndex"]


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
    x0: float,
    y0: float,
    cell_m: float,
    nx: int,
    ny: int,
    cell_start: IntArray,
    cell_seg: IntArray,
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
    cap = max(16, 4 * n)
    o_pt = np.empty(cap, dtype=np.intp)
    o_rd = np.empty(cap, dtype=np.intp)
    o_sg = np.empty(cap, dtype=np.intp)
    o_u = np.empty(cap)
    o_d2 = np.empty(cap)
    count = 0
    r2 = radius * radius
    for p in range(n):
        x = px[p]
        y = py[p]
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        i_lo = max(math.floor((x - radius - x0) / cell_m), 0)
        i_hi = min(math.floor((x + radius - x0) / cell_m), nx - 1)
        j_lo = max(math.floor((y - radius - y0) / cell_m), 0)
        j_hi = min(math.floor((y + radius - y0) / cell_m), ny - 1)
        n_touched = 0
        for i in range(i_lo, i_hi + 1):
            for j in range(j_lo, j_hi + 1):
                c = i * ny + j
                for k in range(cell_start[c], cell_start[c + 1]):
                    s = cell_seg[k]
                    ax = seg_a[s, 0]
                    ay = seg_a[s, 1]
                    abx = seg_b[s, 0] - ax
                    aby = seg_b[s, 1] - ay
                    u = ((x - ax) * abx + (y - ay) * aby) / (seg_len[s] * seg_len[s])
                    u = min(max(u, 0.0), 1.0)
                    dx = x - (ax + u * abx)
                    dy = y - (ay + u * aby)
                    d2 = dx * dx + dy * dy
                    if d2 > r2:
                        continue
                    rd = seg_road[s]
                    if best_seg[rd] < 0:
                        touched[n_touched] = rd
                        n_touched += 1
                    if d2 < best_d2[rd] or (d2 == best_d2[rd] and s < best_seg[rd]):
                        best_d2[rd] = d2
                        best_seg[rd] = s
                        best_u[rd] = u
        if count + n_touched > cap:
            cap = 2 * (count + n_touched)
            o_pt = np.concatenate((o_pt[:count], np.empty(cap - count, dtype=np.intp)))
            o_rd = np.concatenate((o_rd[:count], np.empty(cap - count, dtype=np.intp)))
            o_sg = np.concatenate((o_sg[:count], np.empty(cap - count, dtype=np.intp)))
            o_u = np.concatenate((o_u[:count], np.empty(cap - count)))
            o_d2 = np.concatenate((o_d2[:count], np.empty(cap - count)))
        roads = np.sort(touched[:n_touched])
        for t in range(n_touched):
            rd = roads[t]
            o_pt[count] = p
            o_rd[count] = rd
            o_sg[count] = best_seg[rd]
            o_u[count] = best_u[rd]
            o_d2[count] = best_d2[rd]
            count += 1
            best_d2[rd] = np.inf
            best_seg[rd] = -1
    sg = o_sg[:count]
    u = o_u[:count]
    along = seg_s0[sg] + u * seg_len[sg]
    fx = seg_a[sg, 0] + u * (seg_b[sg, 0] - seg_a[sg, 0])
    fy = seg_a[sg, 1] + u * (seg_b[sg, 1] - seg_a[sg, 1])
    return o_pt[:count], o_rd[:count], sg, along, fx, fy, np.sqrt(o_d2[:count])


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
        q = np.asarray(xy, dtype=float).reshape(-1, 2)
        net = self.network
        pt, rd, sg, along, fx, fy, dist = _within(
            np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]), float(radius_m),
            self.x0, self.y0, self.cell_m, self.nx, self.ny, self.cell_start, self.cell_seg,
            net.seg_a, net.seg_b, net.seg_len, net.seg_road, net.seg_s0, net.n_roads,
        )  # fmt: skip
        return NearRoads(pt, rd, sg, along, np.column_stack([fx, fy]), dist)
