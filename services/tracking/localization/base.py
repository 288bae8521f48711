"""The Locator role: a batch of reports' readings in, position fixes (maybe on a road) out.

A ``Locator`` is pure: ``locate(rssi, channel)`` reads the channel it is given (per-sensor
``P0``, ``gamma``, shadowing ``sigma`` and antenna height ``h``, in ``ChannelParams``) and
returns a ``FixBatch``. Unconstrained locators leave ``road`` at -1; the road locators
(``road_constraint``) wrap one and fill in the road, the along-road coordinate ``s`` and
its variance ``t' C t`` (``t`` the road's unit tangent, ``C`` the fix covariance).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from services.tracking.localization.sparse import Readings
from services.tracking.localization.wapm import Fixes
from shared.arrays import FloatArray
from shared.site import Channel

__all__ = ["ChannelParams", "FixBatch", "Locator", "Rssi"]

Rssi = FloatArray | Readings  # dense (k, n_sensors) with NaN unheard, or sparse


@dataclass(frozen=True)
class ChannelParams:
    """The channel a locator positions with: per-sensor P0 (dBm), gamma, sigma (dB), h (m)."""

    p0_dbm: FloatArray
    gamma: float
    sigma_db: float
    h_m: float

    @classmethod
    def of(cls, channel: Channel, p0_dbm: FloatArray) -> ChannelParams:
        """From a site channel (shadowing floored at 1 dB) and the per-sensor P0."""
        return cls(p0_dbm, channel.gamma, max(channel.shadowing_db, 1.0), channel.antenna_height_m)


@dataclass(frozen=True)
class FixBatch:
    """Position fixes of a batch of reports, in the local frame."""

    xy: FloatArray  # (k, 2)
    cov: FloatArray  # (k, 2, 2)
    ok: npt.NDArray[np.bool_]  # (k,)
    road: npt.NDArray[np.int64]  # (k,) road index, -1 when unconstrained
    along: FloatArray  # (k,) along-road coordinate, m
    var_along: FloatArray  # (k,) along-road variance, m^2
    tangent: FloatArray  # (k, 2) unit tangent of the road at the fix

    @classmethod
    def unconstrained(cls, fixes: Fixes, var_scale: float) -> FixBatch:
        """Fixes off any road, their covariance scaled by ``var_scale``."""
        k = len(fixes)
        return cls(
            xy=np.array(fixes.xy, dtype=float),
            cov=np.array(fixes.cov, dtype=float) * var_scale,
            ok=np.array(fixes.ok, dtype=bool),
            road=np.full(k, -1, dtype=np.int64),
            along=np.zeros(k),
            var_along=np.zeros(k),
            tangent=np.zeros((k, 2)),
        )

    def __len__(self) -> int:
        return int(self.xy.shape[0])


@runtime_checkable
class Locator(Protocol):
    """Positions every report of a batch."""

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch: ...
