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
from services.tracking.localization.wapm import Fixes, WapmWeights, strongest_k, wapm_fix
from shared.arrays import FloatArray

__all__ = ["MLLocator", "RangeMultilaterationLocator", "StrongestKLocator", "WAPMLocator"]


@dataclass(frozen=True)
class _AnchorLocator:
    """One fix per report from the anchors' readings, its covariance scaled by
    ``var_scale``."""

    anchors: FloatArray
    var_scale: float

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        return FixBatch.unconstrained(self._fix(rssi, channel), self.var_scale)

    def _fix(self, rssi: Rssi, channel: ChannelParams) -> Fixes:
        raise NotImplementedError


@dataclass(frozen=True)
class MLLocator(_AnchorLocator):
    """Maximum likelihood in the RSSI domain (batched Levenberg-Marquardt)."""

    def _fix(self, rssi: Rssi, channel: ChannelParams) -> Fixes:
        ch = channel
        return ml_fix(rssi, self.anchors, ch.p0_dbm, ch.gamma, ch.sigma_db, ch.h_m)


@dataclass(frozen=True)
class WAPMLocator(_AnchorLocator):
    """The Weighted Average Power Method, with linear-power or the study's dBm weights."""

    weights: WapmWeights = "linear"

    def _fix(self, rssi: Rssi, channel: ChannelParams) -> Fixes:
        return wapm_fix(rssi, self.anchors, weights=self.weights)


@dataclass(frozen=True)
class RangeMultilaterationLocator(_AnchorLocator):
    """The reference study's range-domain weighted multilateration."""

    def _fix(self, rssi: Rssi, channel: ChannelParams) -> Fixes:
        ch = channel
        dense = rssi.dense() if isinstance(rssi, Readings) else np.asarray(rssi, dtype=float)
        return range_multilateration(dense, self.anchors, ch.p0_dbm, ch.gamma, ch.sigma_db, ch.h_m)


@dataclass(frozen=True)
class StrongestKLocator:
    """Another locator on each report's ``k`` strongest readings only."""

    inner: Locator
    k: int

    def locate(self, rssi: Rssi, channel: ChannelParams) -> FixBatch:
        return self.inner.locate(strongest_k(rssi, self.k), channel)
