"""The road network of a site: roads as polylines, and projection of positions onto them.

A road is a polyline of vertices ``v_0 .. v_k`` in the local metric frame; segment ``j``
runs from ``a = v_j`` to ``b = v_{j+1}`` with length ``L_j``, unit tangent
``t_j = (b - a) / L_j`` and along-road start ``s_j = L_0 + .. + L_{j-1}``. The projection
of a point ``q`` onto a segment is

    u = clip((q - a) . (b - a) / L_j^2, 0, 1),     p = a + u (b - a),     s = s_j + u L_j,

and onto the network the one with the smallest ``|q - p|`` (ties: lowest segment index).

Nearest-segment search. Small networks (at most ``BRUTE_FORCE_SEGMENTS`` segments) are
searched exhaustively, ``(N, S)`` at once. Larger ones (a generated city has thousands of
segments) use a ``scipy.spatial.cKDTree`` over samples placed along every segment at most
``sample_m`` apart. With ``d0`` the distance to the nearest sample, the nearest segment is
at most ``d0`` away and has a sample within ``d0 + sample_m / 2``: all segments owning a
sample in that ball are candidates, and the exact projection picks among them. The ``k``
nearest samples are tried first; a point whose ``k``-th sample is still inside the ball
falls back to a ball query, so the result is exact, not approximate.

The reference study's projection line (slides, eq. 11-15): for the line through
``(x0, y0)``, ``(x1, y1)`` with slope ``m = (y1 - y0) / (x1 - x0)``, ``b = y0 - m x0``,
``a1 = -m``, ``a2 = 1``,

    (x_p, y_p) = (x, y) + (b - a1 x - a2 y) / (a1^2 + a2^2) (a1, a2).

``project_on_line`` evaluates it with the line equation multiplied through by
``x1 - x0`` (``a1 = y0 - y1``, ``a2 = x1 - x0``, ``b = a1 x0 + a2 y0``): the same point,
and defined for vertical lines too. It is the orthogonal projection onto the infinite
line, so it equals the segment projection for points whose foot falls inside the segment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from shared.arrays import FloatArray, IntArray, StrArray

if TYPE_CHECKING:
    from shared.site import Site

__all__ = ["BRUTE_FORCE_SEGMENTS", "Projection", "RoadNetwork", "project_on_line"]


BRUTE_FORCE_SEGMENTS = 64


@dataclass(frozen=True)
class Projection:
    """Points projected onto the network; road ids are ``network.ids[road_idx]``."""

    road_idx: IntArray  # (N,) index into network.ids
    along_m: FloatArray  # (N,) distance from the road's first vertex along the road
    xy: FloatArray  # (N, 2) projected point
    distance_m: FloatArray  # (N,) distance from the input point to the projected point
    tangent: FloatArray  # (N, 2) unit tangent of the road (direction of increasing along_m)
    segment: IntArray  # (N,) global segment index


def project_on_line(xy: npt.ArrayLike, p0: npt.ArrayLike, p1: npt.ArrayLike) -> FloatArray:
    """The study's projection-line formula (eq. 11-15): feet on the line through p0, p1."""
    q = np.asarray(xy, dtype=float)
    x0, y0 = (float(v) for v in np.asarray(p0, dtype=float))
    x1, y1 = (float(v) for v in np.asarray(p1, dtype=float))
    a1, a2 = y0 - y1, x1 - x0
    if a1 == 0.0 and a2 == 0.0:
        raise ValueError("project_on_line: p0 and p1 coincide")
    b = a1 * x0 + a2 * y0
    k = (b - a1 * q[..., 0] - a2 * q[..., 1]) / (a1 * a1 + a2 * a2)
    return np.stack([q[..., 0] + k * a1, q[..., 1] + k * a2], axis=-1)


def _as_points(xy: npt.ArrayLike) -> FloatArray:
    """Validate an ``(N, 2)`` array of points."""
    q = np.asarray(xy, dtype=float)
    if q.ndim != 2 or q.shape[1] != 2:
        raise ValueError(f"expected points of shape (N, 2), got {q.shape}")
    return q


class RoadNetwork:
    """Roads as polylines with vectorized nearest-segment projection."""

    def __init__(
        self, roads: Sequence[tuple[str, npt.ArrayLike]], *, sample_m: float = 5.0
    ) -> None:
        if not roads:
            raise ValueError("RoadNetwork: no roads")
        if sample_m <= 0:
            raise ValueError("RoadNetwork: sample_m must be positive")
        ids: list[str] = []
        a_list: list[FloatArray] = []
        b_list: list[FloatArray] = []
        road_of: list[IntArray] = []
        s0_list: list[FloatArray] = []
        lengths: list[float] = []
        first: list[int] = []
        count: list[int] = []
        n_seg = 0
        for r, (road_id, verts) in enumerate(roads):
            v = np.asarray(verts, dtype=float)
            if v.ndim != 2 or v.shape[0] < 2 or v.shape[1] != 2 or not np.all(np.isfinite(v)):
                raise ValueError(f"RoadNetwork: road {road_id!r}: need finite (k >= 2, 2) vertices")
            seg_len = np.linalg.norm(np.diff(v, axis=0), axis=1)
            if np.any(seg_len <= 1e-9):
                raise ValueError(f"RoadNetwork: road {road_id!r}: repeated vertex")
            ids.append(str(road_id))
            a_list.append(v[:-1])
            b_list.append(v[1:])
            road_of.append(np.full(len(seg_len), r, dtype=np.intp))
            s0_list.append(np.concatenate([[0.0], np.cumsum(seg_len)[:-1]]))
            lengths.append(float(seg_len.sum()))
            first.append(n_seg)
            count.append(len(seg_len))
            n_seg += len(seg_len)
        if len(set(ids)) != len(ids):
            raise ValueError("RoadNetwork: duplicate road id")
        self.ids: StrArray = np.array(ids, dtype=np.str_)
        self.lengths_m: FloatArray = np.array(lengths)
        self.seg_a: FloatArray = np.concatenate(a_list)
        self.seg_b: FloatArray = np.concatenate(b_list)
        self.seg_road: IntArray = np.concatenate(road_of)
        self.seg_s0: FloatArray = np.concatenate(s0_list)
        d = self.seg_b - self.seg_a
        self.seg_len: FloatArray = np.linalg.norm(d, axis=1)
        self.seg_tangent: FloatArray = d / self.seg_len[:, None]
        self.road_first_seg: IntArray = np.array(first, dtype=np.intp)
        self.road_n_seg: IntArray = np.array(count, dtype=np.intp)
        self.sample_m = float(sample_m)
        for arr in (
            self.lengths_m,
            self.seg_a,
            self.seg_b,
            self.seg_road,
            self.seg_s0,
            self.seg_len,
            self.seg_tangent,
            self.road_first_seg,
            self.road_n_seg,
        ):
            arr.setflags(write=False)

    @classmethod
    def from_site(cls, site: Site, *, sample_m: float = 5.0) -> RoadNetwork:
        """The network of a loaded site's roads."""
        return cls([(r.id, r.xy) for r in site.roads], sample_m=sample_m)

    @property
    def n_roads(self) -> int:
        """Number of roads."""
        return len(self.ids)

    @property
    def n_segments(self) -> int:
        """Number of segments over all roads."""
        return len(self.seg_len)

    def index_of(self, road_id: str) -> int:
        """Index of a road id; ``KeyError`` if unknown."""
        hits = np.flatnonzero(self.ids == road_id)
        if hits.size == 0:
            raise KeyError(road_id)
        return int(hits[0])

    # -- nearest segment -------------------------------------------------------------------

    def _foot(self, q: FloatArray, seg: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Foot points ``p``, fractions ``u`` and squared distances of q (..., 2) on seg (...)."""
        a = self.seg_a[seg]
        ab = self.seg_b[seg] - a
        u = np.einsum("...k,...k->...", q - a, ab) / (self.seg_len[seg] ** 2)
        u = np.clip(u, 0.0, 1.0)
        p = a + u[..., None] * ab
        d2 = np.sum((q - p) ** 2, axis=-1)
        return p, u, d2

    def _result(self, q: FloatArray, seg: IntArray) -> Projection:
        """The projection of points ``q`` onto the given segments."""
        p, u, d2 = self._foot(q, seg)
        return Projection(
            road_idx=self.seg_road[seg],
            along_m=self.seg_s0[seg] + u * self.seg_len[seg],
            xy=p,
            distance_m=np.sqrt(d2),
            tangent=self.seg_tangent[seg],
            segment=seg,
        )

    @cached_property
    def _samples(self) -> tuple[Any, IntArray, float]:
        """KD-tree over points along every segment, their segment, and the max spacing."""
        n_per = np.maximum(np.ceil(self.seg_len / self.sample_m).astype(np.intp), 1)
        seg = np.repeat(np.arange(self.n_segments, dtype=np.intp), n_per + 1)
        start = np.repeat(np.cumsum(n_per + 1) - (n_per + 1), n_per + 1)
        u = (np.arange(seg.size) - start) / n_per[seg]
        pts = self.seg_a[seg] + u[:, None] * (self.seg_b[seg] - self.seg_a[seg])
        spacing = float(np.max(self.seg_len / n_per))
        return cKDTree(pts), seg, spacing

    def _best_of_pairs(self, q: FloatArray, point: IntArray, seg: IntArray, n: int) -> IntArray:
        """For (point, segment) candidate pairs, the nearest segment of each point."""
        _, _, d2 = self._foot(q[point], seg)
        order = np.lexsort((seg, d2, point))
        point_sorted = point[order]
        first = np.ones(point_sorted.size, dtype=bool)
        first[1:] = point_sorted[1:] != point_sorted[:-1]
        best = np.full(n, -1, dtype=np.intp)
        best[point_sorted[first]] = seg[order][first]
        return best

    def _nearest_segment(self, q: FloatArray, brute: bool | None = None) -> IntArray:
        """Index of the nearest segment of each point (exhaustive or KD-tree search)."""
        n = q.shape[0]
        if n == 0:
            return np.zeros(0, dtype=np.intp)
        if brute is None:
            brute = self.n_segments <= BRUTE_FORCE_SEGMENTS
        if brute:
            best = np.empty(n, dtype=np.intp)
            all_seg = np.arange(self.n_segments, dtype=np.intp)
            chunk = max(1, 2_000_000 // self.n_segments)
            for lo in range(0, n, chunk):
                qq = q[lo : lo + chunk, None, :]
                _, _, d2 = self._foot(qq, all_seg[None, :])
                best[lo : lo + chunk] = np.argmin(d2, axis=1)
            return best
        tree, sample_seg, spacing = self._samples
        k = int(min(16, tree.n))
        dist, idx = tree.query(q, k=k)
        dist = np.asarray(dist, dtype=float).reshape(n, k)
        idx = np.asarray(idx, dtype=np.intp).reshape(n, k)
        radius = dist[:, 0] + 0.5 * spacing + 1e-9
        point = np.repeat(np.arange(n, dtype=np.intp), k)
        cand = sample_seg[idx.ravel()]
        best = self._best_of_pairs(q, point, cand, n)
        unsure = np.flatnonzero((dist[:, -1] <= radius) & (k < tree.n))
        if unsure.size:
            lists = tree.query_ball_point(q[unsure], r=radius[unsure])
            sizes = np.array([len(x) for x in lists], dtype=np.intp)
            pts = np.repeat(np.arange(unsure.size, dtype=np.intp), sizes)
            segs = sample_seg[np.concatenate([np.asarray(x, dtype=np.intp) for x in lists])]
            best[unsure] = self._best_of_pairs(q[unsure], pts, segs, unsure.size)
        return best

    def project(self, xy: npt.ArrayLike, *, brute: bool | None = None) -> Projection:
        """Project points ``(N, 2)`` onto the nearest segment of any road."""
        q = _as_points(xy)
        return self._result(q, self._nearest_segment(q, brute))

    @cached_property
    def _road_table(self) -> IntArray:
        """``(n_roads, max_segments)`` segment indices per road, padded with the last one."""
        width = int(self.road_n_seg.max())
        j = np.minimum(np.arange(width)[None, :], self.road_n_seg[:, None] - 1)
        table: IntArray = self.road_first_seg[:, None] + j
        return table

    def project_onto(self, road_idx: npt.ArrayLike, xy: npt.ArrayLike) -> Projection:
        """Project points ``(N, 2)`` onto the given road (one index, or one per point)."""
        q = _as_points(xy)
        r = np.broadcast_to(np.asarray(road_idx, dtype=np.intp), (q.shape[0],))
        if r.size and (r.min() < 0 or r.max() >= self.n_roads):
            raise IndexError("project_onto: road index out of range")
        segs = self._road_table[r]
        _, _, d2 = self._foot(q[:, None, :], segs)
        best = segs[np.arange(q.shape[0]), np.argmin(d2, axis=1)]
        return self._result(q, best.astype(np.intp))

    def roads_near(
        self, xy: npt.ArrayLike, radius_m: float, *, brute: bool | None = None
    ) -> tuple[IntArray, IntArray]:
        """``(point_idx, road_idx)`` pairs of every road within ``radius_m`` of each point."""
        q = _as_points(xy)
        n = q.shape[0]
        if brute is None:
            brute = self.n_segments <= BRUTE_FORCE_SEGMENTS
        if brute:
            point = np.repeat(np.arange(n, dtype=np.intp), self.n_segments)
            seg = np.tile(np.arange(self.n_segments, dtype=np.intp), n)
        else:
            tree, sample_seg, spacing = self._samples
            lists = tree.query_ball_point(q, r=radius_m + 0.5 * spacing + 1e-9)
            sizes = np.array([len(x) for x in lists], dtype=np.intp)
            point = np.repeat(np.arange(n, dtype=np.intp), sizes)
            if sizes.sum() == 0:
                return point, point.copy()
            seg = sample_seg[np.concatenate([np.asarray(x, dtype=np.intp) for x in lists])]
        _, _, d2 = self._foot(q[point], seg)
        keep = d2 <= radius_m * radius_m
        key = np.unique(point[keep] * self.n_roads + self.seg_road[seg[keep]])
        return (key // self.n_roads).astype(np.intp), (key % self.n_roads).astype(np.intp)

    # -- along-road coordinates ------------------------------------------------------------

    def segment_at(self, road_idx: npt.ArrayLike, along_m: npt.ArrayLike) -> IntArray:
        """Global segment index at ``along_m`` (clipped) on a road; a vertex starts its segment."""
        r, s = np.broadcast_arrays(
            np.asarray(road_idx, dtype=np.intp), np.asarray(along_m, dtype=float)
        )
        s = np.clip(s, 0.0, self.lengths_m[r])
        first = self.road_first_seg[r]
        last = first + self.road_n_seg[r] - 1
        seg = np.searchsorted(self._global_seg_s0, self._global_s0[r] + s, side="right") - 1
        return np.asarray(np.clip(seg, first, last), dtype=np.intp)

    def point_at(
        self, road_idx: npt.ArrayLike, along_m: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Point ``(..., 2)`` and unit tangent at ``along_m`` (clipped to the road) on a road."""
        r, s = np.broadcast_arrays(
            np.asarray(road_idx, dtype=np.intp), np.asarray(along_m, dtype=float)
        )
        s = np.clip(s, 0.0, self.lengths_m[r])
        seg = self.segment_at(r, s)
        u = np.clip((s - self.seg_s0[seg]) / self.seg_len[seg], 0.0, 1.0)
        p = self.seg_a[seg] + u[..., None] * (self.seg_b[seg] - self.seg_a[seg])
        return p, self.seg_tangent[seg]

    @cached_property
    def _global_s0(self) -> FloatArray:
        """Start of each road on a coordinate that concatenates all roads."""
        return np.concatenate([[0.0], np.cumsum(self.lengths_m)[:-1]])

    @cached_property
    def _global_seg_s0(self) -> FloatArray:
        """Start of each segment on the concatenated coordinate."""
        return np.asarray(self._global_s0[self.seg_road] + self.seg_s0, dtype=float)
