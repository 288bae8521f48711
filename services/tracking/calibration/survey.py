"""The survey fit: the channel from RSSI between sensors at known positions.

Sensor ``pair_j`` hears sensor ``pair_i`` at range ``sqrt(|a_i - a_j|^2 + h^2)``; offsets are
attributed to the transmitting sensor ``pair_i``, and the fit is ``fit.fit_channel``
(censored with ``threshold_dbm``). Sensor-to-sensor links are at ground level (``h`` 0),
so their channel can differ from a vehicle's: a survey is a starting point, the online
calibrator the reference.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from services.tracking.calibration.fit import ChannelFit, fit_channel

__all__ = ["survey_calibration"]


def survey_calibration(
    anchors: npt.ArrayLike,
    pair_i: npt.ArrayLike,
    pair_j: npt.ArrayLike,
    rssi: npt.ArrayLike,
    h_m: float = 0.0,
    *,
    per_sensor: bool = True,
    offset_prior_db: float | None = None,
    threshold_dbm: float | None = None,
) -> ChannelFit:
    """Fit the channel from sensor-to-sensor RSSI (``pair_j`` heard ``pair_i`` at ``rssi``)."""
    a = np.asarray(anchors, dtype=float)
    i = np.asarray(pair_i, dtype=np.intp).ravel()
    j = np.asarray(pair_j, dtype=np.intp).ravel()
    if np.any(i == j):
        raise ValueError("survey_calibration: a sensor paired with itself")
    d = np.sqrt(np.sum((a[i] - a[j]) ** 2, axis=1) + h_m * h_m)
    return fit_channel(
        d,
        rssi,
        i if per_sensor else None,
        a.shape[0] if per_sensor else None,
        offset_prior_db=offset_prior_db,
        threshold_dbm=threshold_dbm,
    )
