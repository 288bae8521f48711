"""Weighted Average Power Method (WAPM): the fix is a weighted mean of anchor positions.

For a report heard from the anchor set ``H`` (positions ``a_i``, RSSI ``r_i`` in dBm):

    x_hat = sum_{i in H} alpha_i a_i,        sum_{i in H} alpha_i = 1.

Weights:

- ``"linear"``: alpha_i proportional to the received power in mW, ``10^(r_i / 10)``
  (computed as ``10^((r_i - max r) / 10)`` for range). Power falls as ``d^-gamma``, so the
  nearest two or three anchors dominate and the fix stays between them.
- ``"study"``: the reference study's literal ``alpha_n = RSSI_n / sum_i RSSI_i`` with RSSI
  in dBm. All RSSI are negative numbers of similar size (-50 .. -95), so the weights are
  nearly uniform and the fix collapses to the centroid of the heard anchors: about 24 m
  of error over all heard sensors on the field layout (TRACKING.md). Kept for comparison;
  it only makes sense restricted to the strongest few (``k``).

``strongest_k`` keeps the ``k`` strongest readings of each report (NaN elsewhere).

Covariance. WAPM has no likelihood; its error is mostly a bias towards the anchors. The
covariance given here is (1) the shadowing noise propagated through the weights (delta
method, independent ``N(0, sigma^2)`` on each ``r_i``) plus (2) an isotropic floor that
stands for the bias:

    d x_hat / d r_i = beta_i (a_i - x_hat),
        beta_i = alpha_i ln(10) / 10          (linear),
        beta_i = 1 / sum_j r_j                (study),
    C = sigma^2 sum_i beta_i^2 (a_i - x_hat)(a_i - x_hat)' + floor^2 I.

With the defaults (``sigma_db`` 5, ``floor_m`` 2.0) the linear fix of vehicles on the
field layout's road has a mean normalised estimation error squared of 2.0, its nominal
value (``tests/tracking/test_localization_wapm.py``). Off the sensor strip it is not
consistent: a weighted mean of anchors never leaves their convex hull, and that bias
grows with the distance to the hull (NEES about 90 over the whole 84 x 78 m site). The
study weights' bias is larger than any floor: their covariance is not consistent, by
design of the method, not of this code.

Reports with no heard anchor have ``ok`` False and NaN ``xy``/``cov``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, overload

import numpy as np
import numpy.typing as npt

from services.tracking.localization.sparse import Readings
from shared.arrays import BoolArray, FloatArray, IntArray

__all__ = [
    "BoolArray",
    "Fixes",
    "IntArray",
    "WapmWeights",
    "linear_wapm_xy",
    "strongest_k",
    "wapm_fix",
]

WapmWeights = Literal["linear", "study"]

_LN10_10 = math.log(10.0) / 10.0


@dataclass(frozen=True)
class Fixes:
    """A batch of position fixes: ``xy`` (N, 2), ``cov`` (N, 2, 2), ``ok``, ``n_used`` (N,).

    ``fallback`` (N,) is True where a method could not produce its own fix and returned a
    WAPM fix instead (see ``multilateration.ml_fix``); all False for WAPM itself.
    """

    xy: FloatArray
    cov: FloatArray
    ok: BoolArray
    n_used: IntArray
    fallback: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self) -> None:
        n = self.xy.shape[0]
        if self.xy.shape != (n, 2) or self.cov.shape != (n, 2, 2):
            raise ValueError(f"Fixes: bad shapes xy {self.xy.shape}, cov {self.cov.shape}")
        if self.ok.shape != (n,) or self.n_used.shape != (n,):
            raise ValueError("Fixes: ok and n_used must be (N,)")
        if self.fallback.size == 0 and n:
            object.__setattr__(self, "fallback", np.zeros(n, dtype=bool))
        if self.fallback.shape != (n,):
            raise ValueError("Fixes: fallback must be (N,)")

    def __len__(self) -> int:
        return int(self.xy.shape[0])


def _as_batch(rssi: npt.ArrayLike, anchors: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Validate ``rssi`` (N, n), a single row promoted, against anchors (n, 2)."""
    r = np.asarray(rssi, dtype=float)
    a = np.asarray(anchors, dtype=float)
    if r.ndim == 1:
        r = r[None, :]
    if r.ndim != 2 or a.ndim != 2 or a.shape[1] != 2 or r.shape[1] != a.shape[0]:
        raise ValueError(f"rssi (N, n) and anchors (n, 2) expected, got {r.shape}, {a.shape}")
    return r, a


@overload
def strongest_k(rssi: Readings, k: int) -> Readings: ...
@overload
def strongest_k(rssi: npt.ArrayLike, k: int) -> FloatArray: ...
def strongest_k(rssi: npt.ArrayLike | Readings, k: int) -> FloatArray | Readings:
    """Copy of ``rssi`` (N, n) keeping only the ``k`` strongest heard readings per row."""
    if isinstance(rssi, Readings):
        return rssi.strongest(k)
    r = np.array(rssi, dtype=float, ndmin=2)
    if k < 1:
        raise ValueError("strongest_k: k must be >= 1")
    if k >= r.shape[1]:
        return r
    key = np.where(np.isfinite(r), r, -np.inf)
    drop = np.argpartition(-key, k - 1, axis=1)[:, k:]
    np.put_along_axis(r, drop, np.nan, axis=1)
    return r


def linear_wapm_xy(rssi: FloatArray, anchors: FloatArray, k: int | None = None) -> FloatArray:
    """Linear-power WAPM positions only (N, 2), NaN where nothing was heard; no checks."""
    r = rssi if k is None else strongest_k(rssi, k)
    top = np.nanmax(np.where(np.isfinite(r), r, -np.inf), axis=1, keepdims=True)
    raw = np.exp((r - top) * _LN10_10)
    raw[~np.isfinite(raw)] = 0.0
    total = raw.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray((raw @ anchors) / total)


def _weights(
    r: FloatArray, heard: npt.NDArray[np.bool_], weights: WapmWeights
) -> tuple[FloatArray, FloatArray]:
    """WAPM weights ``alpha`` of each reading and ``beta = d alpha / d rssi`` scale, (N, n)."""
    if weights == "linear":
        top = np.max(np.where(heard, r, -np.inf), axis=1, keepdims=True)
        top = np.where(np.isfinite(top), top, 0.0)
        raw = np.exp(np.where(heard, r - top, -np.inf) * _LN10_10)
        total = raw.sum(axis=1, keepdims=True)
        alpha = raw / np.where(total > 0, total, 1.0)
        return alpha, alpha * _LN10_10
    if weights == "study":
        rz = np.where(heard, r, 0.0)
        total = rz.sum(axis=1, keepdims=True)
        safe = np.where(total != 0, total, 1.0)
        return rz / safe, np.where(heard, 1.0 / safe, 0.0)
    raise ValueError(f"wapm_fix: unknown weights {weights!r}")


def _covariance(b2: FloatArray, dx: FloatArray, dy: FloatArray, floor_m: float) -> FloatArray:
    """First-order covariance of the weighted average, with a floor, (N, 2, 2)."""
    cov = np.empty((b2.shape[0], 2, 2))
    cov[:, 0, 0] = np.einsum("ni,ni,ni->n", b2, dx, dx) + floor_m**2
    cov[:, 1, 1] = np.einsum("ni,ni,ni->n", b2, dy, dy) + floor_m**2
    cov[:, 0, 1] = cov[:, 1, 0] = np.einsum("ni,ni,ni->n", b2, dx, dy)
    return cov


def wapm_fix(
    rssi: npt.ArrayLike | Readings,
    anchors: npt.ArrayLike,
    weights: WapmWeights = "linear",
    k: int | None = None,
    *,
    sigma_db: float = 5.0,
    floor_m: float = 2.0,
) -> Fixes:
    """WAPM fixes of a batch ``rssi`` (N, n) over anchors (n, 2), optionally strongest-k."""
    if isinstance(rssi, Readings):
        return _wapm_sparse(rssi, anchors, weights, k, sigma_db, floor_m)
    r, a = _as_batch(rssi, anchors)
    if k is not None:
        r = strongest_k(r, k)
    heard = np.isfinite(r)
    n_used = heard.sum(axis=1).astype(np.intp)
    ok = n_used > 0
    alpha, beta = _weights(r, heard, weights)
    xy = alpha @ a
    dx = a[None, :, 0] - xy[:, 0, None]
    dy = a[None, :, 1] - xy[:, 1, None]
    cov = _covariance(sigma_db**2 * beta * beta, dx, dy, floor_m)
    xy[~ok] = np.nan
    cov[~ok] = np.nan
    return Fixes(xy=xy, cov=cov, ok=ok, n_used=n_used)


def _wapm_sparse(
    rd: Readings,
    anchors: npt.ArrayLike,
    weights: WapmWeights,
    k: int | None,
    sigma_db: float,
    floor_m: float,
) -> Fixes:
    """``wapm_fix`` on sparse readings: the same weights over each report's heard slots."""
    a = np.asarray(anchors, dtype=float)
    if a.shape != (rd.n_sensors, 2):
        raise ValueError(f"anchors ({rd.n_sensors}, 2) expected, got {a.shape}")
    if k is not None:
        rd = rd.strongest(k)
    heard = rd.heard
    r = rd.rssi
    n_used = heard.sum(axis=1).astype(np.intp)
    ok = n_used > 0
    alpha, beta = _weights(r, heard, weights)
    g = rd.gather(a)  # (N, K, 2)
    xy = np.einsum("nk,nkd->nd", alpha, g)
    dx = np.where(heard, g[..., 0] - xy[:, 0, None], 0.0)
    dy = np.where(heard, g[..., 1] - xy[:, 1, None], 0.0)
    cov = _covariance(sigma_db**2 * beta * beta, dx, dy, floor_m)
    xy[~ok] = np.nan
    cov[~ok] = np.nan
    return Fixes(xy=xy, cov=cov, ok=ok, n_used=n_used)
