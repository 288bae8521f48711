"""Ranging: the log-distance path-loss model, its inverse, and slant distances.

The reference study's channel: the RSSI received from a sensor at slant distance ``d``
(metres) is

    RSSI(d) = P0 - 10 gamma log10(d) + X,        X ~ N(0, sigma^2)   (log-normal shadowing)

with ``P0`` the RSSI at 1 m and ``gamma`` the path-loss exponent. The vehicle antenna is
``h`` metres above the ground-level sensors, so ``d = sqrt(rho^2 + h^2)`` with ``rho`` the
horizontal distance; ``d`` is clipped below at ``MIN_DISTANCE_M`` to keep the logarithm
finite.

Inverse (the range estimate of range-domain multilateration):

    d_hat = 10^((P0 - RSSI) / (10 gamma)),       rho_hat = sqrt(max(d_hat^2 - h^2, 0)).

``d_hat`` is the maximum-likelihood range from one reading but it is log-normal:
``ln d_hat = ln d + X ln(10) / (10 gamma)``, so it is median-unbiased, mean-biased by
``exp(s^2 / 2)`` and has a standard deviation of about ``s d`` with

    s = sigma ln(10) / (10 gamma)          (5 dB, gamma 2.7: s = 0.43, i.e. 43 % of d).

Far readings therefore carry little range information, which is why multilateration in the
range domain is fragile and the RSSI-domain likelihood (``multilateration.ml_fix``) is used.
The RSSI-domain gradient, used by every Gauss-Newton solver here, is

    d RSSI / d x = -(10 gamma / ln 10) (x - x_i) / d^2.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from shared.arrays import FloatArray

__all__ = [
    "MIN_DISTANCE_M",
    "FloatArray",
    "horizontal_range",
    "log_range_sigma",
    "range_from_rssi",
    "rssi_at",
    "slant_distance",
]

ArrayLike = npt.ArrayLike

MIN_DISTANCE_M = 0.1
DB_PER_NEPER = 10.0 / math.log(10.0)  # 10 / ln 10: d(10 log10 q) / d ln q


def rssi_at(d_m: ArrayLike, p0_dbm: ArrayLike, gamma: float) -> FloatArray:
    """Mean RSSI (dBm) at slant distance ``d_m`` under the log-distance model."""
    d = np.maximum(np.asarray(d_m, dtype=float), MIN_DISTANCE_M)
    return np.asarray(np.asarray(p0_dbm, dtype=float) - 10.0 * gamma * np.log10(d), dtype=float)


def range_from_rssi(rssi_dbm: ArrayLike, p0_dbm: ArrayLike, gamma: float) -> FloatArray:
    """Slant (3-D) range in metres from RSSI by inverting the log-distance model."""
    r = np.asarray(rssi_dbm, dtype=float)
    p0 = np.asarray(p0_dbm, dtype=float)
    return np.asarray(10.0 ** ((p0 - r) / (10.0 * gamma)), dtype=float)


def horizontal_range(
    rssi_dbm: ArrayLike, p0_dbm: ArrayLike, gamma: float, h_m: float
) -> FloatArray:
    """Horizontal range in metres: the slant range with the antenna height removed."""
    d = range_from_rssi(rssi_dbm, p0_dbm, gamma)
    return np.asarray(np.sqrt(np.maximum(d * d - h_m * h_m, 0.0)), dtype=float)


def slant_distance(xy: ArrayLike, anchors: ArrayLike, h_m: float) -> FloatArray:
    """``(..., n)`` slant distances from positions ``(..., 2)`` to anchors ``(n, 2)``."""
    p = np.asarray(xy, dtype=float)[..., None, :]
    a = np.asarray(anchors, dtype=float)
    q = np.sum((p - a) ** 2, axis=-1) + h_m * h_m
    return np.asarray(np.sqrt(q), dtype=float)


def log_range_sigma(sigma_db: float, gamma: float) -> float:
    """Standard deviation ``s`` of ``ln d_hat`` for shadowing ``sigma_db``."""
    return sigma_db / (gamma * DB_PER_NEPER)
