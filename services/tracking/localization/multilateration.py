"""Multilateration: maximum-likelihood fixes in the RSSI domain, and the study's baseline.

RSSI-domain maximum likelihood (``ml_fix``). With the log-distance channel (``ranging``)
and i.i.d. Gaussian shadowing, the log-likelihood of a position ``x`` given the readings
``r_i`` of the heard anchors ``H`` is, up to a constant, ``-C(x) / (2 sigma^2)`` with

    C(x) = sum_{i in H} e_i(x)^2,     e_i(x) = r_i - m_i(x),
    m_i(x) = P0_i - 5 gamma log10(|x - a_i|^2 + h^2).

It is minimised by Levenberg-Marquardt, vectorized over the reports of a batch: with the
Jacobian ``J_i = d m_i / d x = -(10 gamma / ln 10) (x - a_i) / d_i^2`` (a row per heard
anchor),

    A = J' J,   g = J' e,   (A + lambda diag(A) + eps tr(A) I) delta = g,

a step is kept where it lowers ``C`` (``lambda /= 3``) and refused otherwise
(``lambda *= 10``); every 2 x 2 system is solved in closed form. The start is the
linear-power WAPM fix of the ``k_start`` readings strongest relative to their sensor's
P0. The covariance is the inverse Fisher information at the solution,

    P = sigma^2 (J' J)^-1,

optionally inflated by the reduced chi-square ``max(1, C / ((m - 2) sigma^2))`` when the
channel is doubtful. Reports with fewer than ``min_sensors`` (default 3) heard anchors,
or whose ``J' J`` is singular at the solution, get the WAPM fix of their readings instead,
flagged in ``Fixes.fallback`` (or ``ok`` False with ``fallback="none"``).

Convergence: with 5 dB shadowing the residuals are large and Gauss-Newton converges only
linearly, so where the Newton Hessian ``J'J - sum_i e_i d^2 m_i / dx^2`` is positive
definite it replaces ``J'J`` in the step (the covariance stays the Fisher one). With the
default 8 iterations about 8 % of field fixes are still more than 1 mm from the converged
optimum (p99 3 m); their mean error is no worse (early stopping leans on the WAPM start).
Each report stops once converged, so more iterations cost only the slow ones. The loops
over reports and readings are compiled (``kernels``).

Measured along R1 (P0 -40 dBm, gamma 2.7, 5 dB, h 1.5 m, 20,000 fixes; mean / RMS
error): linear WAPM 3.41 / 4.34 m; study WAPM over all heard 27.3 / 31.1 m; ML 3.02 /
3.89 m; ML projected on the road 1.66 / 2.23 m; ``road_ml_fix`` 1.49 / 1.92 m; range
multilateration 7.6 m (uniform weights) and 3.4 m (inverse variance). NEES of ``ml_fix``:
mean 3.4 and median 1.5 at 5 dB (the tail is heavier than chi-square), mean 2.0 at 1 dB;
the 1-D NEES of ``road_ml_fix`` is 1.1.

The study's range-domain multilateration (``range_multilateration``): ranges from the
inverted channel, ``rho_i = horizontal_range(r_i)``, then

    x_hat = argmin_x sum_i w_i (|x - a_i| - rho_i)^2,

solved per report by ``scipy.optimize.least_squares`` (the comparison baseline; slow).
``w_i`` is 1 for heard anchors (the study's 1/0 weights) or, with
``weights="inverse_variance"``, ``1 / var(rho_i)`` with the delta-method range spread
``sd(rho_i) = s d_i^2 / rho_i``, ``s = sigma ln 10 / (10 gamma)``. Its covariance is the
sandwich ``(J'WJ)^-1 J'W S W J (J'WJ)^-1`` with ``S = diag(var rho_i)``.

Road-constrained maximum likelihood (``road_ml_fix``), the study's projection line
generalised to a network: the same ``C`` minimised over the along-road coordinate ``s``
of a road, ``x = p(s)`` (``RoadNetwork.point_at``). A grid of ``step_m`` over a window of
``+- window_m`` around the projection of the start point finds the two lowest basins of
each candidate road; of a report's basins, the ``refine`` lowest (3) within
``refine_margin`` (25 dB^2) of its lowest are refined (on the 2,000-spot grid's
simulated reports, refining lowered a basin's grid cost by 0.45 dB^2 on average and 8.7
at most), each by a 1-D Levenberg-Marquardt (Newton curvature when positive) with
``dm_i/ds = J_i t`` (``t`` the segment tangent) within ``+- step_m`` of the grid point,
that bracket split at the polyline's vertices: the cost has a kink at a vertex and each
adjacent segment can hold its own minimum, so each piece is solved on its own segment and
the lowest cost wins.
The along-road variance is the inverse 1-D Fisher information

    var(s) = sigma^2 / sum_i (J_i t)^2.

The road is given per report (``road_idx``, e.g. the tracker's current road), or as
explicit ``(report, road)`` candidate pairs (with, in ``along0``, the projection of the
start on each pair's road when the caller has it), or else every road within ``candidate_m`` of
the start is a candidate (the nearest road if none is); the lowest cost wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from services.tracking.localization import kernels
from services.tracking.localization.ranging import (
    horizontal_range,
    log_range_sigma,
)
from services.tracking.localization.sparse import Readings
from services.tracking.localization.wapm import (
    Fixes,
    wapm_fix,
)
from shared.arrays import BoolArray, FloatArray, IntArray
from shared.roads import RoadNetwork

__all__ = [
    "RoadFixes",
    "ml_cost",
    "ml_fix",
    "range_multilateration",
    "road_ml_fix",
]

Fallback = Literal["wapm", "none"]
LN10 = math.log(10.0)


@dataclass(frozen=True)
class _Heard:
    """A batch compacted to its heard readings, padded to the widest row (weight 0).

    Arrays are ``(M, N)``: heard-reading slot first, so reductions run over rows.
    """

    ax: FloatArray  # (M, N) anchor x
    ay: FloatArray  # (M, N) anchor y
    r0: FloatArray  # (M, N) rssi - P0, 0 where padded
    w: FloatArray  # (M, N) 1 heard, 0 padded
    n_used: IntArray  # (N,)

    def take(self, rows: IntArray | slice) -> _Heard:
        """The same readings for a subset of reports."""
        return _Heard(
            self.ax[:, rows],
            self.ay[:, rows],
            self.r0[:, rows],
            self.w[:, rows],
            self.n_used[rows],
        )


def _compact(rssi: npt.ArrayLike | Readings, anchors: npt.ArrayLike, p0: npt.ArrayLike) -> _Heard:
    """Compact a batch to its heard readings (``_Heard``), validating shapes."""
    if isinstance(rssi, Readings):
        return _from_readings(rssi, anchors, p0)
    r = np.asarray(rssi, dtype=float)
    if r.ndim == 1:
        r = r[None, :]
    a = np.asarray(anchors, dtype=float)
    if r.ndim != 2 or a.shape != (r.shape[1], 2):
        raise ValueError(f"rssi (N, n) and anchors (n, 2) expected, got {r.shape}, {a.shape}")
    p = np.broadcast_to(np.asarray(p0, dtype=float), (r.shape[1],))
    heard = np.isfinite(r)
    n_used = heard.sum(axis=1).astype(np.intp)
    width = int(n_used.max()) if r.shape[0] else 0
    if width < 0.75 * r.shape[1]:
        idx = np.argsort(~heard, axis=1, kind="stable")[:, :width].T
        mask = np.take_along_axis(heard.T, idx, axis=0)
        r0 = np.take_along_axis(r.T, idx, axis=0) - p[idx]
        ax, ay = a[idx, 0], a[idx, 1]
    else:
        mask = heard.T
        r0 = r.T - p[:, None]
        ax = np.broadcast_to(a[:, 0, None], mask.shape)
        ay = np.broadcast_to(a[:, 1, None], mask.shape)
    return _Heard(
        ax=np.ascontiguousarray(ax),
        ay=np.ascontiguousarray(ay),
        r0=np.ascontiguousarray(np.where(mask, r0, 0.0)),
        w=np.ascontiguousarray(mask, dtype=float),
        n_used=n_used,
    )


def _from_readings(rd: Readings, anchors: npt.ArrayLike, p0: npt.ArrayLike) -> _Heard:
    """``_Heard`` straight from sparse readings: O(readings), whatever the sensor count."""
    a = np.asarray(anchors, dtype=float)
    if a.shape != (rd.n_sensors, 2):
        raise ValueError(f"anchors ({rd.n_sensors}, 2) expected, got {a.shape}")
    p = np.broadcast_to(np.asarray(p0, dtype=float), (rd.n_sensors,))
    ax, ay, r0, w, n_used = kernels.compact(
        np.ascontiguousarray(rd.idx, dtype=np.intp),
        np.ascontiguousarray(rd.rssi, dtype=float),
        kernels.read_only(a),
        kernels.read_only(p),
    )
    return _Heard(ax=ax, ay=ay, r0=r0, w=w, n_used=n_used)


def _terms(
    hd: _Heard, x: FloatArray, y: FloatArray, gamma: float, h2: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Residuals ``e``, Jacobian ``d m / d (x, y)`` and ``c = -2 k1 w / q``, all ``(M, N)``."""
    k1 = 5.0 * gamma / LN10
    dx = x - hd.ax
    dy = y - hd.ay
    q = dx * dx
    q += dy * dy
    q += h2
    e = np.log(q)
    e *= k1
    e += hd.r0
    e *= hd.w
    c = hd.w / q
    c *= -2.0 * k1
    dx *= c
    dy *= c
    return e, dx, dy, c


def ml_cost(
    xy: npt.ArrayLike,
    rssi: npt.ArrayLike,
    anchors: npt.ArrayLike,
    p0: npt.ArrayLike,
    gamma: float,
    h_m: float,
) -> FloatArray:
    """RSSI-domain cost ``C(x)`` (dB^2) of positions ``(N, 2)`` for their reports."""
    hd = _compact(rssi, anchors, p0)
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    e = _terms(hd, p[:, 0].copy(), p[:, 1].copy(), gamma, h_m * h_m)[0]
    return np.asarray(np.einsum("ij,ij->j", e, e))


def _start_xy(hd: _Heard, k: int) -> FloatArray:
    """Linear-power WAPM of the ``k`` strongest readings relative to P0 (0 if none heard)."""
    return np.asarray(kernels.wapm_start(hd.ax, hd.ay, hd.r0, hd.w, k))


def ml_fix(
    rssi: npt.ArrayLike | Readings,
    anchors: npt.ArrayLike,
    p0: npt.ArrayLike,
    gamma: float,
    sigma_db: float,
    h_m: float,
    x0: npt.ArrayLike | None = None,
    iters: int = 8,
    *,
    tol_m: float = 1e-4,
    k_start: int = 4,
    min_sensors: int = 3,
    inflate: bool = False,
    fallback: Fallback = "wapm",
) -> Fixes:
    """Maximum-likelihood fixes (batched Levenberg-Marquardt) with Fisher covariances."""
    hd = _compact(rssi, anchors, p0)
    n = hd.n_used.shape[0]
    hd_cols = np.asarray(anchors).shape[0]
    p = _start_xy(hd, k_start) if x0 is None else np.array(x0, dtype=float).reshape(n, 2)
    x, y = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    xy, cov, well = kernels.lm_fix(
        hd.ax, hd.ay, hd.r0, hd.w, x, y, float(gamma), h_m * h_m, int(iters), float(tol_m),
        hd.n_used, int(min_sensors), float(sigma_db) ** 2, bool(inflate),
    )  # fmt: skip
    ok = well.copy()
    fell_back = np.zeros(n, dtype=bool)
    bad = ~well
    if np.any(bad):
        if fallback == "wapm":
            rows = np.flatnonzero(bad)
            sub = (
                rssi.take(rows)
                if isinstance(rssi, Readings)
                else np.asarray(rssi, dtype=float).reshape(n, hd_cols)[rows]
            )
            start = wapm_fix(sub, anchors)
            xy[bad] = start.xy
            cov[bad] = start.cov
            ok[bad] = start.ok
            fell_back[bad] = start.ok
        else:
            xy[bad] = np.nan
            cov[bad] = np.nan
    return Fixes(xy=xy, cov=cov, ok=ok, n_used=hd.n_used, fallback=fell_back)


def range_multilateration(
    rssi: npt.ArrayLike,
    anchors: npt.ArrayLike,
    p0: npt.ArrayLike,
    gamma: float,
    sigma_db: float,
    h_m: float,
    x0: npt.ArrayLike | None = None,
    *,
    weights: Literal["uniform", "inverse_variance"] = "uniform",
    min_sensors: int = 3,
) -> Fixes:
    """The study's weighted range-domain multilateration, one least_squares per report."""
    r = np.asarray(rssi, dtype=float)
    r = r[None, :] if r.ndim == 1 else r
    a = np.asarray(anchors, dtype=float)
    p = np.broadcast_to(np.asarray(p0, dtype=float), (a.shape[0],))
    n = r.shape[0]
    start = wapm_fix(r, a, "linear", 4)
    init = start.xy if x0 is None else np.asarray(x0, dtype=float).reshape(n, 2)
    s = log_range_sigma(sigma_db, gamma)
    xy = np.full((n, 2), np.nan)
    cov = np.full((n, 2, 2), np.nan)
    ok = np.zeros(n, dtype=bool)
    n_used = np.isfinite(r).sum(axis=1).astype(np.intp)
    for k in range(n):
        heard = np.isfinite(r[k])
        if n_used[k] < min_sensors or not np.all(np.isfinite(init[k])):
            continue
        ai = a[heard]
        rho = horizontal_range(r[k, heard], p[heard], gamma, h_m)
        d = np.sqrt(rho * rho + h_m * h_m)
        var = (s * d * d / np.maximum(rho, 0.5)) ** 2
        w = 1.0 / var if weights == "inverse_variance" else np.ones_like(rho)
        sw = np.sqrt(w)

        def fun(
            v: FloatArray, ai: FloatArray = ai, rho: FloatArray = rho, sw: FloatArray = sw
        ) -> FloatArray:
            """Weighted range residuals of one report."""
            return np.asarray(sw * (np.hypot(v[0] - ai[:, 0], v[1] - ai[:, 1]) - rho))

        sol = least_squares(fun, init[k], method="lm")
        v = sol.x
        u = v[None, :] - ai
        jac = u / np.maximum(np.linalg.norm(u, axis=1), 1e-9)[:, None]
        bread = jac.T @ (w[:, None] * jac)
        meat = jac.T @ ((w * w * var)[:, None] * jac)
        try:
            binv = np.linalg.inv(bread)
        except np.linalg.LinAlgError:
            continue
        xy[k] = v
        cov[k] = binv @ meat @ binv
        ok[k] = bool(sol.success)
    return Fixes(xy=xy, cov=cov, ok=ok, n_used=n_used)


@dataclass(frozen=True)
class RoadFixes:
    """Road-constrained fixes: the road, the along-road coordinate and its variance."""

    road_idx: IntArray  # (N,)
    along_m: FloatArray  # (N,)
    xy: FloatArray  # (N, 2) point on the road
    tangent: FloatArray  # (N, 2) unit road tangent at the point
    var_along: FloatArray  # (N,) m^2, inverse 1-D Fisher information
    cost: FloatArray  # (N,) RSSI-domain cost C at the solution, dB^2
    ok: BoolArray  # (N,)
    n_used: IntArray  # (N,)

    @property
    def cov(self) -> FloatArray:
        """Rank-one 2-D covariance ``var_along t t'`` (N, 2, 2)."""
        t = self.tangent
        return np.asarray(self.var_along[:, None, None] * t[:, :, None] * t[:, None, :])

    def __len__(self) -> int:
        return int(self.along_m.shape[0])


def road_ml_fix(
    rssi: npt.ArrayLike | Readings,
    anchors: npt.ArrayLike,
    p0: npt.ArrayLike,
    gamma: float,
    sigma_db: float,
    h_m: float,
    network: RoadNetwork,
    road_idx: npt.ArrayLike | None = None,
    x0: npt.ArrayLike | None = None,
    *,
    candidates: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    along0: npt.ArrayLike | None = None,
    candidate_m: float = 10.0,
    window_m: float = 30.0,
    step_m: float = 1.0,
    iters: int = 10,
    k_start: int = 4,
    min_sensors: int = 2,
    refine: int = 3,
    refine_margin: float = 25.0,
) -> RoadFixes:
    """Maximum-likelihood fixes constrained to a road: along-road coordinate and variance."""
    hd = _compact(rssi, anchors, p0)
    n = hd.n_used.shape[0]
    if x0 is None:
        start = wapm_fix(rssi, anchors, "linear", k_start)
        p = np.where(start.ok[:, None], start.xy, 0.0)
    else:
        p = np.asarray(x0, dtype=float).reshape(n, 2)
    s0: FloatArray | None = None
    if road_idx is None:
        if candidates is None:
            pt, rd = network.roads_near(p, candidate_m)
        else:
            pt = np.asarray(candidates[0], dtype=np.intp)
            rd = np.asarray(candidates[1], dtype=np.intp)
            if along0 is not None:
                s0 = np.asarray(along0, dtype=float)
        missing = np.flatnonzero(np.bincount(pt, minlength=n) == 0)
        if missing.size:
            pt = np.concatenate([pt, missing])
            rd = np.concatenate([rd, network.project(p[missing]).road_idx])
            s0 = None
    else:
        pt = np.arange(n, dtype=np.intp)
        rd = np.broadcast_to(np.asarray(road_idx, dtype=np.intp), (n,)).copy()
    if s0 is None:
        s0 = network.project_onto(rd, p[pt]).along_m
    # each report's candidate rows together, in their order
    order = np.argsort(pt, kind="stable")
    row_start = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(pt, minlength=n), out=row_start[1:])
    net = network
    road, along, cost, fisher, xy, tangent = kernels.road_fix(
        hd.ax, hd.ay, hd.r0, hd.w, row_start, np.ascontiguousarray(rd[order]),
        np.ascontiguousarray(s0[order]), np.arange(-window_m, window_m + 0.5 * step_m, step_m),
        float(step_m), int(refine), float(refine_margin), kernels.network_arrays(net),
        float(gamma), h_m * h_m, int(iters),
    )  # fmt: skip
    ok = (hd.n_used >= max(min_sensors, 1)) & (fisher > 0)
    var = np.where(ok, sigma_db**2 / np.where(fisher > 0, fisher, 1.0), np.inf)
    return RoadFixes(
        road_idx=road,
        along_m=along,
        xy=xy,
        tangent=tangent,
        var_along=var,
        cost=cost,
        ok=ok,
        n_used=hd.n_used,
    )
