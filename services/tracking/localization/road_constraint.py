"""The road constraint composed with a locator: projection, or maximum likelihood on the road.

``RoadProjectionLocator``: a fix within ``snap_m`` of a road is replaced by its orthogonal
projection ``p`` onto the nearest road, with along-road coordinate ``s`` and variance
``t' C t``. ``RoadMLLocator``: after the same projection, the position on the nearest
roads (within ``candidate_m`` of the fix of ``inner``) that maximises the RSSI likelihood
(``multilateration.road_ml_fix``, its grid ``+- window_m`` around the projection of that
fix and ``iters`` refining steps), its along-road variance scaled by ``var_scale``; a
report it cannot fix keeps the unconstrained fix and no road. Starting from the ML fix
rather than ``road_ml_fix``'s own WAPM start is more accurate and lets the window be
half as wide: on the 2,000-spot grid (simulator reports, 32 readings each) the mean fix
error went from 2.81 to 2.59 m and the RMS from 6.3 to 4.4 m.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import numpy.typing as npt

from services.tracking.localization.base import (
    ChannelParams,
    FixBatch,
    Locator,
    Rssi,
)
from services.tracking.localization.locators import MLLocator
from services.tracking.localization.multilateration import _compact, ml_fix, road_ml_fix
from services.tracking.localization.road_index import NearRoads, RoadIndex
from services.tracking.localization.sparse import Readings
from shared.arrays import FloatArray
from shared.roads import RoadNetwork

__all__ = ["RoadMLLocator", "RoadProjectionLocator", "warm_up"]

ROAD_MIN_SENSORS = 2  # heard readings a road-constrained fix needs (``road_ml_fix``'s)


@dataclass(frozen=True)
class _RoadLocator:
    """A road constraint on the fixes of ``inner``: its roads and how near they must be."""

    inner: Locator
    network: RoadNetwork
    snap_m: float

    @cached_property
    def index(self) -> RoadIndex:
        """The network's segments by cell, for the roads near each fix."""
        return RoadIndex(self.network)

    def _projected(
        self, rssi: Rssi, channel: ChannelParams, radius_m: float
    ) -> tuple[FixBatch, npt.NDArray[np.bool_], FloatArray, NearRoads]:
        """The fixes of ``inner`` with the road, tangent, along and its variance of their
        projection, which of them are near a road, their projections, and every road
        within ``radius_m`` (at least ``snap_m``) of each."""
        fx = self.inner.locate(rssi, channel)
        n = len(fx)
        roads = self.index.within(fx.xy, max(radius_m, self.snap_m))
        nearest = roads.nearest(n)
        found = nearest >= 0
        rows = nearest[found]
        on_road = np.zeros((n, 2))
        tangent = np.zeros((n, 2))
        along = np.zeros(n)
        distance = np.full(n, np.inf)
        seg = roads.segment[rows]
        on_road[found] = roads.xy[rows]
        tangent[found] = self.network.seg_tangent[seg]
        along[found] = roads.along_m[rows]
        distance[found] = roads.distance_m[rows]
        road_of = np.full(n, -1, dtype=np.int64)
        road_of[found] = roads.road[rows]
        far = np.flatnonzero(~found & np.all(np.isfinite(fx.xy), axis=1))
        if far.size:  # no road within the radius: the nearest one, however far
            proj = self.network.project(fx.xy[far])
            on_road[far], tangent[far], along[far] = proj.xy, proj.tangent, proj.along_m
            distance[far], road_of[far] = proj.distance_m, proj.road_idx
        near = fx.ok & (distance <= self.snap_m)
        road = fx.road.copy()
        road[near] = road_of[near]
        var_along = np.einsum("ki,kij,kj->k", tangent, fx.cov, tangent)
        out = replace(fx, road=road, tangent=tangent, along=along, var_along=var_along)
        return out, near, on_road, roads


@dataclass(frozen=True)
class RoadProjectionLocator(_RoadLocator):
    """Fixes of ``inner`` projected onto the nearest road within ``snap_m``."""

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        out, near, on_road, _ = self._projected(rssi, channel, self.snap_m)
        if np.any(near):
            xy = out.xy.copy()
            xy[near] = on_road[near]
            out = replace(out, xy=xy)
        return out


@dataclass(frozen=True)
class RoadMLLocator(_RoadLocator):
    """Maximum likelihood along the roads near each fix of ``inner`` (within ``snap_m``)."""

    anchors: FloatArray
    candidate_m: float
    var_scale: float
    window_m: float = 15.0
    step_m: float = 2.0
    iters: int = 4

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        fx = self.inner.locate(rssi, channel)
        n = len(fx)
        if n == 0:
            return fx
        ch = channel
        hd = _compact(rssi, self.anchors, ch.p0_dbm)
        r = self.index.locate_on_roads(
            (hd.ax, hd.ay, hd.r0, hd.w),
            fx.xy,
            fx.ok,
            snap_m=self.snap_m,
            candidate_m=self.candidate_m,
            gamma=ch.gamma,
            h_m=ch.h_m,
            window_m=self.window_m,
            step_m=self.step_m,
            iters=self.iters,
        )
        found = r.road >= 0
        tangent = np.zeros((n, 2))
        tangent[found] = self.network.seg_tangent[r.segment[found]]
        along = np.where(found, r.along_m, 0.0)
        far = np.flatnonzero(~found & np.all(np.isfinite(fx.xy), axis=1))
        if far.size:  # no road within the radius: the nearest one, however far
            proj = self.network.project(fx.xy[far])
            tangent[far], along[far] = proj.tangent, proj.along_m
        var_along = np.einsum("ki,kij,kj->k", tangent, fx.cov, tangent)
        near = fx.ok & found & (r.distance_m <= self.snap_m)
        good = near & (r.fix_road >= 0) & (hd.n_used >= ROAD_MIN_SENSORS) & (r.fix_info > 0)
        road = np.where(good, r.fix_road, np.where(near, -1, fx.road))
        xy = np.where(good[:, None], r.fix_xy, fx.xy)
        tangent = np.where(good[:, None], r.fix_tangent, tangent)
        along = np.where(good, r.fix_along_m, along)
        var_road = ch.sigma_db**2 / np.where(good, r.fix_info, 1.0) * self.var_scale
        var_along = np.where(good, var_road, var_along)
        return replace(fx, xy=xy, road=road, along=along, var_along=var_along, tangent=tangent)


def warm_up() -> None:
    """Compile, or load from the cache, every compiled kernel of the locators, with the
    argument types of a live batch (a ``RoadNetwork``'s arrays are read-only), on a tiny
    site: a service's first batch then costs what any other does."""
    network = RoadNetwork(
        [("a", [(0.0, 0.0), (20.0, 0.0), (20.0, 20.0)]), ("b", [(0.0, 6.0), (20.0, 6.0)])]
    )
    anchors = np.array([[0.0, 1.0], [5.0, -1.0], [10.0, 1.0], [15.0, -1.0], [20.0, 1.0]])
    anchors.setflags(write=False)  # as a site's sensor positions are
    p0 = np.full(len(anchors), -40.0)
    channel = ChannelParams(p0, 2.7, 5.0, 1.5)
    counts = [5, 4, 1]
    cols = [0, 1, 2, 3, 4, 4, 3, 2, 1, 0]
    values = [-50.0, -55.0, -62.0, -66.0, -70.0, -52.0, -56.0, -60.0, -68.0, -58.0]
    readings = Readings.from_flat(counts, cols, values, len(anchors))
    inner = MLLocator(anchors, 1.0)
    RoadMLLocator(inner, network, 25.0, anchors=anchors, candidate_m=25.0, var_scale=1.0).locate(
        readings, channel
    )
    RoadProjectionLocator(inner, network, 25.0).locate(readings, channel)
    road_ml_fix(readings, anchors, p0, 2.7, 5.0, 1.5, network)
    ml_fix(readings.dense(), anchors, p0, 2.7, 5.0, 1.5)
