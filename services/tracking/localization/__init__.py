"""Localization: RSSI ranging, position fixes, the road-constrained fix and channel calibration
(the road network itself is ``shared.roads``).

Pure numpy/scipy. A batch of N reports is ``rssi (N, n_sensors)`` in dBm with NaN where a
sensor was not heard; anchors are ``(n_sensors, 2)`` in the site's local metric frame.

- ``ranging``: log-distance path loss and its inverse;
- ``wapm``: the Weighted Average Power Method and the ``Fixes`` batch type;
- ``multilateration``: RSSI-domain maximum likelihood (batched Levenberg-Marquardt), the
  study's range-domain multilateration, and road-constrained maximum likelihood;
- ``calibration``: fitting P0 / gamma / per-sensor offsets, survey and online.
"""

from services.tracking.localization.calibration import (
    ChannelFit,
    OnlineChannelCalibrator,
    fit_channel,
    survey_calibration,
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
from services.tracking.localization.wapm import Fixes, strongest_k, wapm_fix

__all__ = [
    "ChannelFit",
    "Fixes",
    "OnlineChannelCalibrator",
    "RoadFixes",
    "fit_channel",
    "horizontal_range",
    "ml_cost",
    "ml_fix",
    "range_from_rssi",
    "range_multilateration",
    "road_ml_fix",
    "rssi_at",
    "slant_distance",
    "strongest_k",
    "survey_calibration",
    "wapm_fix",
]
