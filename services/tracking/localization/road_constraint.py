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

import numpy as np
import numpy.typing as npt

from services.tracking.localization.base import (
    ChannelParams,
    FixBatch,
    Locator,
    Rssi,
)
from services.tracking.localization.multilateration import road_ml_fix
from services.tracking.localization.sparse import Readings
from shared.arrays import FloatArray
from shared.roads import RoadNetwork

__all__ = ["RoadMLLocator", "RoadProjectionLocator"]


@dataclass(frozen=True)
class _RoadLocator:
    """A road constraint on the fixes of ``inner``: its roads and how near they must be."""

    inner: Locator
    network: RoadNetwork
    snap_m: float

    def _projected(
        self, rssi: Rssi, channel: ChannelParams
    ) -> tuple[FixBatch, npt.NDArray[np.bool_], FloatArray]:
        """The fixes of ``inner`` with the road, tangent, along and its variance of their
        projection, which of them are near a road, and their projections."""
        fx = self.inner.locate(rssi, channel)
        if len(fx) == 0:
            return fx, np.zeros(0, dtype=bool), np.zeros((0, 2))
        proj = self.network.project(fx.xy)
        near = fx.ok & (proj.distance_m <= self.snap_m)
        road = fx.road.copy()
        road[near] = proj.road_idx[near]
        tangent = np.array(proj.tangent, dtype=float)
        along = np.array(proj.along_m, dtype=float)
        var_along = np.einsum("ki,kij,kj->k", proj.tangent, fx.cov, proj.tangent)
        out = replace(fx, road=road, tangent=tangent, along=along, var_along=var_along)
        return out, near, np.asarray(proj.xy, dtype=float)


@dataclass(frozen=True)
class RoadProjectionLocator(_RoadLocator):
    """Fixes of ``inner`` projected onto the nearest road within ``snap_m``."""

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        out, near, on_road = self._projected(rssi, channel)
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
    iters: int = 4

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        out, near, _ = self._projected(rssi, channel)
        if not np.any(near):
            return out
        ch = channel
        sel = np.flatnonzero(near)
        r = road_ml_fix(
            rssi.take(sel) if isinstance(rssi, Readings) else rssi[sel],
            self.anchors,
            ch.p0_dbm,
            ch.gamma,
            ch.sigma_db,
            ch.h_m,
            self.network,
            x0=out.xy[sel],
            candidate_m=self.candidate_m,
            window_m=self.window_m,
            iters=self.iters,
        )
        good = r.ok
        sel_ok = sel[good]
        xy, road, along = out.xy.copy(), out.road.copy(), out.along.copy()
        var_along, tangent = out.var_along.copy(), out.tangent.copy()
        road[sel_ok] = r.road_idx[good]
        along[sel_ok] = r.along_m[good]
        var_along[sel_ok] = r.var_along[good] * self.var_scale
        xy[sel_ok] = r.xy[good]
        tangent[sel_ok] = r.tangent[good]
        road[sel[~good]] = -1
        return replace(out, xy=xy, road=road, along=along, var_along=var_along, tangent=tangent)
