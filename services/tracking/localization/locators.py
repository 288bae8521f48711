"""The locators: maximum likelihood, WAPM and range multilateration behind ``Locator``.

Each wraps one fix of ``multilateration`` or ``wapm`` (the maths are there) and scales its
covariance by ``var_scale``: the Fisher (or delta-method) covariance ignores correlated
shadowing and sensor offsets. ``StrongestKLocator`` keeps each report's ``k`` strongest
readings before another locator, and whatever wraps it, sees them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.tracking.localization.base import ChannelParams, FixBatch, Locator, Rssi
from services.tracking.localization.multilateration import ml_fix, range_multilateration
from services.tracking.localization.sparse import Readings
from services.tracking.localization.wapm import WapmWeights, strongest_k, wapm_fix
from shared.arrays import FloatArray

__all__ = ["MLLocator", "RangeMultilaterationLocator", "StrongestKLocator", "WAPMLocator"]


@dataclass(frozen=True)
class MLLocator:
    """Maximum likelihood in the RSSI domain (batched Levenberg-Marquardt)."""

    anchors: FloatArray
    var_scale: float

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        ch = channel
        f = ml_fix(rssi, self.anchors, ch.p0_dbm, ch.gamma, ch.sigma_db, ch.h_m)
        return FixBatch.unconstrained(f, self.var_scale)


@dataclass(frozen=True)
class WAPMLocator:
    """The Weighted Average Power Method, with linear-power or the study's dBm weights."""

    anchors: FloatArray
    var_scale: float
    weights: WapmWeights = "linear"

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        f = wapm_fix(rssi, self.anchors, weights=self.weights)
        return FixBatch.unconstrained(f, self.var_scale)


@dataclass(frozen=True)
class RangeMultilaterationLocator:
    """The reference study's range-domain weighted multilateration."""

    anchors: FloatArray
    var_scale: float

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        ch = channel
        dense = rssi.dense() if isinstance(rssi, Readings) else np.asarray(rssi, dtype=float)
        f = range_multilateration(dense, self.anchors, ch.p0_dbm, ch.gamma, ch.sigma_db, ch.h_m)
        return FixBatch.unconstrained(f, self.var_scale)


@dataclass(frozen=True)
class StrongestKLocator:
    """Another locator on each report's ``k`` strongest readings only."""

    inner: Locator
    k: int

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        return self.inner.locate(strongest_k(rssi, self.k), channel)
