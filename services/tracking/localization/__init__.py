"""Localization: RSSI ranging, position fixes and the road-constrained fix, and the locators
that compose them (the road network itself is ``shared.roads``).

NumPy and SciPy, with the inner loops of the maximum-likelihood fixes compiled
(``kernels``, numba). A batch of N reports is ``rssi (N, n_sensors)`` in dBm with NaN where a
sensor was not heard; anchors are ``(n_sensors, 2)`` in the site's local metric frame.

- ``ranging``: log-distance path loss and its inverse;
- ``wapm``: the Weighted Average Power Method and the ``Fixes`` batch type;
- ``multilateration``: RSSI-domain maximum likelihood (batched Levenberg-Marquardt), the
  study's range-domain multilateration, and road-constrained maximum likelihood;
- ``base``: the ``Locator`` protocol, ``FixBatch`` and ``ChannelParams``;
- ``locators``: ML, WAPM (both weightings), range multilateration, strongest-k;
- ``road_constraint``: road projection and road-constrained ML composed with a locator;
- ``road_index``: the roads near each fix, from a grid of cells over the segments;
- ``kernels``: the compiled loops (one report at a time, no NumPy call per operation).

Channel calibration is ``services.tracking.calibration``.
"""

from services.tracking.localization.base import ChannelParams, FixBatch, Locator
from services.tracking.localization.locators import (
    MLLocator,
    RangeMultilaterationLocator,
    StrongestKLocator,
    WAPMLocator,
)
from services.tracking.localization.multilateration import (
    RoadFixes,
    ml_cost,
    ml_fix,
    range_multilateration,
    road_ml_fix,
)
from services.tracking.localization.ranging import (
    horizontal_range,
    range_from_rssi,
    rssi_at,
    slant_distance,
)
from services.tracking.localization.road_constraint import RoadMLLocator, RoadProjectionLocator
from services.tracking.localization.wapm import Fixes, strongest_k, wapm_fix

__all__ = [
    "ChannelParams",
    "FixBatch",
    "Fixes",
    "Locator",
    "MLLocator",
    "RangeMultilaterationLocator",
    "RoadFixes",
    "RoadMLLocator",
    "RoadProjectionLocator",
    "StrongestKLocator",
    "WAPMLocator",
    "horizontal_range",
    "ml_cost",
    "ml_fix",
    "range_from_rssi",
    "range_multilateration",
    "road_ml_fix",
    "rssi_at",
    "slant_distance",
    "strongest_k",
    "wapm_fix",
]
