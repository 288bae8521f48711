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
Converged reports leave the working set, so more iterations cost only the slow ones.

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
each candidate road (the grid is evaluated in float32: it only places the basins); of a
report's basins, the ``refine`` lowest (3) within ``refine_margin`` (25 dB^2) of its
lowest are refined (on the 2,000-spot grid's simulated reports, refining lowered a
basin's grid cost by 0.45 dB^2 on average and 8.7 at most), each by a 1-D
Levenberg-Marquardt (Newton curvature when positive) with
``dm_i/ds = J_i t`` (``t`` the segment tangent) within ``+- step_m`` of the grid point,
that bracket split at the polyline's vertices: the cost has a kink at a vertex and each
adjacent segment can hold its own minimum, so each piece is solved on its own segment and
the lowest cost wins.
The along-road variance is the inverse 1-D Fisher information

    var(s) = sigma^2 / sum_i (J_i t)^2.

The road is given per report (``road_idx``, e.g. the tracker's current road), or as
explicit ``(report, road)`` candidate pairs, or else every road within ``candidate_m`` of
the start is a candidate (the nearest road if none is); the lowest cost wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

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


BLOCK_ELEMENTS = 12000  # work arrays per block: small enough to stay in cache
GRID_BLOCK_ELEMENTS = 60000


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
    heard = rd.heard.T
    col = np.maximum(rd.idx.T, 0)
    return _Heard(
        ax=np.ascontiguousarray(np.where(heard, a[col, 0], 0.0)),
        ay=np.ascontiguousarray(np.where(heard, a[col, 1], 0.0)),
        r0=np.ascontiguousarray(np.where(heard, rd.rssi.T - p[col], 0.0)),
        w=np.ascontiguousarray(heard, dtype=float),
        n_used=heard.sum(axis=0).astype(np.intp),
    )


def _blocks(n: int, width: int, elements: int = BLOCK_ELEMENTS) -> list[slice]:
    """Row slices of about ``elements`` work-array entries each."""
    size = max(1, elements // max(width, 1))
    return [slice(lo, min(lo + size, n)) for lo in range(0, n, size)]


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


class _Workspace:
    """Preallocated ``(M, B)`` work arrays for ``_normal``: no allocation per iteration."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self.dx, self.dy, self.q, self.e, self.c, self.t = (np.empty(shape) for _ in range(6))


def _normal(
    hd: _Heard, x: FloatArray, y: FloatArray, gamma: float, h2: float, ws: _Workspace | None = None
) -> FloatArray:
    """``(9, N)``: ``C``, ``J'J`` (11, 12, 22), ``J'e`` (1, 2), Newton Hessian/2 (11, 12, 22)."""
    if ws is None or ws.shape != hd.ax.shape:
        ws = _Workspace(hd.ax.shape)
    k1 = 5.0 * gamma / LN10
    dx, dy, q, e, c, t = ws.dx, ws.dy, ws.q, ws.e, ws.c, ws.t
    np.subtract(x, hd.ax, out=dx)
    np.subtract(y, hd.ay, out=dy)
    np.multiply(dx, dx, out=q)
    np.multiply(dy, dy, out=t)
    q += t
    q += h2
    np.log(q, out=e)
    e *= k1
    e += hd.r0
    e *= hd.w
    np.divide(hd.w, q, out=c)
    c *= -2.0 * k1
    dx *= c  # now d m / dx
    dy *= c  # now d m / dy
    out = np.empty((9, x.shape[0]))
    s = "ij,ij->j"
    np.einsum(s, e, e, out=out[0])
    np.einsum(s, dx, dx, out=out[1])
    np.einsum(s, dx, dy, out=out[2])
    np.einsum(s, dy, dy, out=out[3])
    np.einsum(s, dx, e, out=out[4])
    np.einsum(s, dy, e, out=out[5])
    sc = np.einsum(s, e, c)
    np.multiply(e, dx, out=t)
    out[6] = out[1] - sc - np.einsum(s, t, dx) / k1
    out[7] = out[2] - np.einsum(s, t, dy) / k1
    np.multiply(e, dy, out=t)
    out[8] = out[3] - sc - np.einsum(s, t, dy) / k1
    return out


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


def _lm_block(
    hd: _Heard, x: FloatArray, y: FloatArray, gamma: float, h2: float, iters: int, tol_m: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """LM on one block of reports from ``(x, y)``; converged rows leave the working set."""
    x, y = x.copy(), y.copy()
    ws = _Workspace(hd.ax.shape)
    nrm_all = _normal(hd, x, y, gamma, h2, ws)
    lam_all = np.full(x.shape, 1e-3)
    act = np.arange(x.size)
    sub, xs, ys, nrm, lam = hd, x, y, nrm_all, lam_all
    for _ in range(iters):
        cost, a11, a12, a22, g1, g2, n11, n12, n22 = nrm
        newton = (n11 > 0) & (n11 * n22 - n12 * n12 > 0)
        b11 = np.where(newton, n11, a11)
        b12 = np.where(newton, n12, a12)
        b22 = np.where(newton, n22, a22)
        eps = 1e-9 * (b11 + b22) + 1e-300
        b11 = b11 * (1.0 + lam) + eps
        b22 = b22 * (1.0 + lam) + eps
        det = b11 * b22 - b12 * b12
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = (b22 * g1 - b12 * g2) / det
            sy = (b11 * g2 - b12 * g1) / det
        xt = xs + sx
        yt = ys + sy
        trial = _normal(sub, xt, yt, gamma, h2, ws)
        better = trial[0] < cost
        xs = np.where(better, xt, xs)
        ys = np.where(better, yt, ys)
        nrm = np.where(better, trial, nrm)
        lam = np.where(better, lam / 3.0, np.minimum(lam * 10.0, 1e12))
        moving = (sx * sx + sy * sy > tol_m * tol_m) & (lam < 1e12)
        n_moving = int(np.count_nonzero(moving))
        if n_moving == 0 or 2 * n_moving < act.size:
            x[act], y[act], nrm_all[:, act], lam_all[act] = xs, ys, nrm, lam
            if n_moving == 0:
                break
            keep = np.flatnonzero(moving)
            act = act[keep]
            sub = sub.take(keep)
            ws = _Workspace(sub.ax.shape)
            xs, ys, nrm, lam = xs[keep], ys[keep], nrm[:, keep], lam[keep]
    else:
        x[act], y[act], nrm_all[:, act], lam_all[act] = xs, ys, nrm, lam
    return x, y, nrm_all


def _start_xy(hd: _Heard, k: int) -> FloatArray:
    """Linear-power WAPM of the ``k`` strongest readings relative to P0 (0 if none heard)."""
    key = np.where(hd.w > 0, hd.r0, -np.inf)
    ax, ay = hd.ax, hd.ay
    if 0 < k < key.shape[0]:
        idx = np.argpartition(-key, k - 1, axis=0)[:k]
        key = np.take_along_axis(key, idx, axis=0)
        ax = np.take_along_axis(ax, idx, axis=0)
        ay = np.take_along_axis(ay, idx, axis=0)
    top = key.max(axis=0, initial=-np.inf)
    with np.errstate(invalid="ignore"):
        wts = np.exp((key - np.where(np.isfinite(top), top, 0.0)) * (LN10 / 10.0))
    total = wts.sum(axis=0)
    safe = np.where(total > 0, total, 1.0)
    return np.column_stack([(wts * ax).sum(axis=0) / safe, (wts * ay).sum(axis=0) / safe])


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
    x, y = p[:, 0].copy(), p[:, 1].copy()
    cost, a11, a12, a22 = (np.zeros(n) for _ in range(4))
    h2 = h_m * h_m
    for blk in _blocks(n, hd.ax.shape[0]):
        xb, yb, nb = _lm_block(hd.take(blk), x[blk], y[blk], gamma, h2, iters, tol_m)
        x[blk], y[blk] = xb, yb
        cost[blk], a11[blk], a12[blk], a22[blk] = nb[0], nb[1], nb[2], nb[3]
    det = a11 * a22 - a12 * a12
    well = (
        (hd.n_used >= max(min_sensors, 1))
        & np.isfinite(det)
        & (det > 1e-12 * (a11 + a22) ** 2)
        & np.isfinite(x)
        & np.isfinite(y)
    )
    safe = np.where(well, det, 1.0)
    scale = np.full(n, sigma_db**2)
    if inflate:
        dof = np.maximum(hd.n_used - 2, 1)
        scale = scale * np.maximum(1.0, cost / (dof * sigma_db**2))
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0] = scale * a22 / safe
    cov[:, 1, 1] = scale * a11 / safe
    cov[:, 0, 1] = cov[:, 1, 0] = -scale * a12 / safe
    xy = np.column_stack([x, y])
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


def _road_grid(
    hd: _Heard,
    net: RoadNetwork,
    road: IntArray,
    s0: FloatArray,
    gamma: float,
    h2: float,
    offsets: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The two lowest grid local minima per report-road row (the second equals the first
    if alone) and their grid costs (``inf`` for a missing second).

    The grid only finds the basins (the refinement is in float64): it is evaluated in
    float32, each row's points and anchors relative to its grid centre, as
    ``C / k1^2 = sum_i w_i (ln q_i + r0_i / k1)^2`` with every ``q_i`` of a row from one
    small matrix product.
    """
    lengths = net.lengths_m[road][:, None]
    grid = np.clip(s0[:, None] + offsets[None, :], 0.0, lengths)
    pts, _ = net.point_at(road[:, None], grid)
    k1 = 5.0 * gamma / LN10
    f32 = np.float32
    centre = pts[:, offsets.size // 2, :]
    px = pts[..., 0] - centre[:, 0, None]
    py = pts[..., 1] - centre[:, 1, None]
    ax = (hd.ax - centre[None, :, 0]).T
    ay = (hd.ay - centre[None, :, 1]).T
    # q = |p - a|^2 + h^2 = [ax, ay, |a|^2 + h^2] . [-2 px, -2 py, 1] + |p|^2: one matmul
    lhs = np.stack([ax, ay, ax * ax + ay * ay + h2], axis=2).astype(f32)  # (n, M, 3)
    rhs = np.stack([-2.0 * px, -2.0 * py, np.ones_like(px)], axis=1).astype(f32)  # (n, 3, G)
    pp = (px * px + py * py).astype(f32)[:, None, :]
    rk = (hd.r0 / k1).T.astype(f32)[:, :, None]
    w = hd.w.T.astype(f32)[:, :, None]
    n = road.size
    cost = np.empty((n, offsets.size), dtype=f32)
    tiny = f32(1e-6)
    for blk in _blocks(n, hd.ax.shape[0] * offsets.size, GRID_BLOCK_ELEMENTS):
        q = np.matmul(lhs[blk], rhs[blk])
        q += pp[blk]
        np.maximum(q, tiny, out=q)  # rounding, with no antenna height
        np.log(q, out=q)
        q += rk[blk]
        q *= w[blk]
        cost[blk] = np.einsum("imj,imj->ij", q, q)
    inf = f32(np.inf)
    padded = np.pad(cost, ((0, 0), (1, 1)), constant_values=inf)
    local = np.where((cost <= padded[:, :-2]) & (cost <= padded[:, 2:]), cost, inf)
    ranked = (
        np.argpartition(local, 1, axis=1)[:, :2] if offsets.size > 1 else np.zeros((n, 2), np.intp)
    )
    rows = np.arange(n)
    c1 = local[rows, ranked[:, 0]]
    c2 = local[rows, ranked[:, 1]]
    swap = c2 < c1
    i1 = np.where(swap, ranked[:, 1], ranked[:, 0])
    i2 = np.where(swap, ranked[:, 0], ranked[:, 1])
    c1, c2 = np.minimum(c1, c2), np.maximum(c1, c2)
    two = np.isfinite(c2)
    best = grid[rows, i1]
    second = np.where(two, grid[rows, i2], best)
    k2 = k1 * k1
    return best, second, c1.astype(float) * k2, np.where(two, c2, np.inf).astype(float) * k2


def _road_refine(
    hd: _Heard,
    net: RoadNetwork,
    seg: IntArray,
    s: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    gamma: float,
    h2: float,
    iters: int,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """1-D Levenberg-Marquardt over ``s`` in ``[lo, hi]``, a bracket within one segment.

    On the segment's line ``q_i = (s - c_i)^2 + b_i``, ``c_i`` the along-road coordinate
    of anchor ``i``'s foot and ``b_i`` its squared distance to the line plus ``h^2``, both
    computed once; then ``de_i/ds = 2 k1 (s - c_i) / q_i`` and
    ``d2e_i/ds2 = 2 k1 (b_i - (s - c_i)^2) / q_i^2``.
    """
    a = net.seg_a[seg]
    t = net.seg_tangent[seg]
    k1 = 5.0 * gamma / LN10
    k2 = 2.0 * k1
    rx = hd.ax - a[:, 0]
    ry = hd.ay - a[:, 1]
    c = rx * t[:, 0]
    c += ry * t[:, 1]
    b = rx * rx
    b += ry * ry
    b -= c * c
    np.maximum(b, 0.0, out=b)
    b += h2
    c += net.seg_s0[seg]
    w, r0 = hd.w, hd.r0
    d, dd, q, e, g, u = (np.empty_like(c) for _ in range(6))
    s2 = "ij,ij->j"

    def evaluate(sv: FloatArray) -> FloatArray:
        """Cost, gradient and Gauss-Newton and Newton curvatures (halved) at ``sv``."""
        np.subtract(sv, c, out=d)
        np.multiply(d, d, out=dd)
        np.add(dd, b, out=q)
        np.log(q, out=e)
        np.multiply(e, k1, out=e)
        np.add(e, r0, out=e)
        np.multiply(e, w, out=e)
        np.divide(w, q, out=u)
        np.multiply(d, u, out=g)
        np.multiply(g, k2, out=g)  # de/ds
        np.subtract(b, dd, out=dd)
        np.multiply(dd, u, out=dd)
        np.multiply(dd, u, out=dd)
        np.multiply(dd, k2, out=dd)  # d2e/ds2
        out = np.empty((4, sv.shape[0]))
        np.einsum(s2, e, e, out=out[0])
        np.einsum(s2, g, e, out=out[1])
        np.negative(out[1], out=out[1])  # the gradient of the model, dm/ds = -de/ds
        np.einsum(s2, g, g, out=out[2])
        out[3] = out[2] + np.einsum(s2, e, dd)
        return out

    s = np.clip(s, lo, hi)
    cur = evaluate(s)
    lam = np.full(seg.size, 1e-3)
    for _ in range(iters):
        cost, ge, gg, hn = cur
        curv = np.where(hn > 0, hn, gg)
        step = ge / (curv * (1.0 + lam) + 1e-300)
        st = np.clip(s + step, lo, hi)
        trial = evaluate(st)
        better = trial[0] < cost
        moved = np.where(better, np.abs(st - s), 0.0)
        s = np.where(better, st, s)
        cur = np.where(better, trial, cur)
        lam = np.where(better, lam / 3.0, np.minimum(lam * 10.0, 1e12))
        if np.all((moved < 1e-9) & ((lam >= 1e12) | (np.abs(step) < 1e-9) | better)):
            break
    return s, cur[0], cur[2]


def _segment_brackets(
    net: RoadNetwork, road: IntArray, s: FloatArray, step_m: float
) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
    """Split ``[s - step, s + step]`` at the road's vertices: (row, segment, lo, hi)."""
    length = net.lengths_m[road]
    lo = np.maximum(s - step_m, 0.0)
    hi = np.minimum(s + step_m, length)
    first = net.road_first_seg[road]
    last = first + net.road_n_seg[road] - 1
    seg_lo = net.segment_at(road, lo)
    seg_hi = np.maximum(seg_lo, net.segment_at(road, hi))
    seg_hi = np.where(
        (seg_hi > first) & (net.seg_s0[seg_hi] >= hi) & (seg_hi > seg_lo), seg_hi - 1, seg_hi
    )
    count = seg_hi - seg_lo + 1
    row = np.repeat(np.arange(road.size, dtype=np.intp), count)
    start = np.repeat(np.cumsum(count) - count, count)
    seg = (seg_lo[row] + np.arange(row.size) - start).astype(np.intp)
    seg = np.minimum(seg, last[row])
    b_lo = np.maximum(lo[row], net.seg_s0[seg])
    b_hi = np.minimum(hi[row], net.seg_s0[seg] + net.seg_len[seg])
    return row, seg, b_lo, b_hi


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
    if road_idx is None:
        if candidates is None:
            pt, rd = network.roads_near(p, candidate_m)
        else:
            pt = np.asarray(candidates[0], dtype=np.intp)
            rd = np.asarray(candidates[1], dtype=np.intp)
        missing = np.setdiff1d(np.arange(n, dtype=np.intp), pt)
        if missing.size:
            pt = np.concatenate([pt, missing])
            rd = np.concatenate([rd, network.project(p[missing]).road_idx])
    else:
        pt = np.arange(n, dtype=np.intp)
        rd = np.broadcast_to(np.asarray(road_idx, dtype=np.intp), (n,)).copy()
    s0 = network.project_onto(rd, p[pt]).along_m
    sub = hd.take(pt)
    h2 = h_m * h_m
    offsets = np.arange(-window_m, window_m + 0.5 * step_m, step_m)
    s1, s2, c1, c2 = _road_grid(sub, network, rd, s0, gamma, h2, offsets)
    # refine the lowest grid minima of each report (two per road, at most ``refine``
    # over its roads), each bracket split at the vertices (the cost has a kink there and
    # each segment may hold its own minimum); keep the lowest cost per report
    pt = np.concatenate([pt, pt])
    rd = np.concatenate([rd, rd])
    s12 = np.concatenate([s1, s2])
    c12 = np.concatenate([c1, c2])
    order = np.lexsort((c12, pt))
    first = np.ones(order.size, dtype=bool)
    first[1:] = pt[order][1:] != pt[order][:-1]
    start_of = np.maximum.accumulate(np.where(first, np.arange(order.size), 0))
    rank = np.arange(order.size) - start_of
    best = np.empty(order.size)
    best[order] = c12[order][start_of]
    near = c12 <= best + refine_margin
    keep = order[(rank < max(refine, 1)) & ((rank == 0) | (np.isfinite(c12) & near)[order])]
    pt, rd, s12 = pt[keep], rd[keep], s12[keep]
    row, seg, lo, hi = _segment_brackets(network, rd, s12, step_m)
    s_start = s12[row]
    pt, rd = pt[row], rd[row]
    sub = hd.take(pt)
    s = np.empty(pt.size)
    cost = np.empty(pt.size)
    info = np.empty(pt.size)
    for blk in _blocks(pt.size, sub.ax.shape[0]):
        s[blk], cost[blk], info[blk] = _road_refine(
            sub.take(blk), network, seg[blk], s_start[blk], lo[blk], hi[blk], gamma, h2, iters
        )
    order = np.lexsort((rd, cost, pt))
    first = np.ones(order.size, dtype=bool)
    first[1:] = pt[order][1:] != pt[order][:-1]
    pick = order[first]
    road = rd[pick]
    along = s[pick]
    xy, tangent = network.point_at(road, along)
    fisher = info[pick]
    ok = (hd.n_used >= max(min_sensors, 1)) & (fisher > 0)
    var = np.where(ok, sigma_db**2 / np.where(fisher > 0, fisher, 1.0), np.inf)
    return RoadFixes(
        road_idx=road.astype(np.intp),
        along_m=along,
        xy=xy,
        tangent=tangent,
        var_along=var,
        cost=cost[pick],
        ok=ok,
        n_used=hd.n_used,
    )
