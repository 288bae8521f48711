"""The batch channel fit: P0, gamma (and per-sensor offsets) from RSSI at known range.

Model, one reading ``k`` of sensor ``s_k`` at slant distance ``d_k``:

    r_k = P0 + o_{s_k} - 10 gamma log10(d_k) + X_k,       X_k ~ N(0, sigma^2),

with ``o_s`` per-sensor offsets and ``x_k = -10 log10 d_k``.

Global fit (no offsets): weighted least squares of ``r`` on ``[1, x]``. With offsets the
normal equations split into the 2 x 2 block of ``(P0, gamma)`` and a diagonal block for
the offsets, so the fit is exact and O(readings):

- sum-to-zero (``offset_prior_db`` None): ``gamma = sum w (x - xbar_s)(r - rbar_s) /
  sum w (x - xbar_s)^2``, intercepts ``rbar_s - gamma xbar_s``, ``P0`` their mean and
  ``o_s`` the deviations; ``var(P0) = sigma^2 / K^2 sum_s 1 / W_s + xbar^2 var(gamma)``;
- ridge (``offset_prior_db = tau``, ``o_s ~ N(0, tau^2)``): with ``D = Z'WZ + (sigma/tau)^2 I``
  diagonal, ``(A - B' D^-1 B) theta = a - B' D^-1 b`` gives ``theta = (P0, gamma)`` and
  ``o = D^-1 (b - B theta)``.

Robustness: iteratively reweighted least squares, Huber weights ``min(1, k s / |e|)``
(``k = 1.345``, ``s = 1.4826 MAD(e)``) then Tukey's biweight ``(1 - (e / (c s))^2)^2`` for
``|e| < c s`` (``c = 4.685``). ``sigma_db`` is the MAD scale of the readings kept; ``cov`` is
``sigma^2 (X'WX)^-1`` of ``(P0, gamma)``.

Detection threshold (``threshold_dbm``, one value or one per reading): a NaN reading at a
finite distance is unheard, either censored (below ``T``) or lost at random with rate
``p`` (the unheard share where the mean is 3 sigma above ``T``); it is censored with
probability ``pi = (1 - p) Phi(alpha) / (p + (1 - p) Phi(alpha))``. The fit is the
censored (Tobit) maximum likelihood, the fixed point of an EM whose E-step replaces a
censored reading by ``E[r | r < T] = mu - sigma lambda``, ``alpha = (T - mu) / sigma``,
``lambda = phi(alpha) / Phi(alpha)``, adding ``sigma^2 (1 - alpha lambda - lambda^2)`` to
the scale. Biweights and the clipping of squared residuals at ``9 sigma^2`` apply only
where the mean is at least 3 sigma above ``T`` (nearer, truncation skews the residuals);
that set is frozen after ``FREEZE_STRONG_AFTER`` iterations. The start is a fit
restricted by distance to where the mean is 2.5 sigma above ``T``.

Tobit solver: Newton steps reach the EM's fixed point faster. For the mean, the weighted
least squares above with each censored reading weighted ``pi delta``,
``delta = lambda (alpha + lambda)``, at the working response ``mu - sigma lambda / delta``;
for the scale, ``s^2 (n_heard - n_par + sum pi alpha lambda) = sum e^2`` solved at the new
mean, with a secant (Steffensen) step. It stops when P0 and sigma move less than
``tol_db`` and gamma less than a tenth of it; the result and ``cov`` are those of the EM
step from there.

Refusals (``ValueError``): fewer than ``min_points`` readings, or a spread of ``log10 d``
(within sensors, with offsets) below ``min_log10_spread``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import special

from shared.arrays import FloatArray, IntArray

__all__ = ["RELOCALIZE_TOL_DB", "TOBIT_TOL_DB", "ChannelFit", "fit_channel"]

HUBER_K = 1.345
BIWEIGHT_C = 4.685
MAD_SCALE = 1.4826
SQRT_2PI = float(np.sqrt(2.0 * np.pi))
FREEZE_STRONG_AFTER = 3  # Tobit iterations after which the biweighted readings are fixed
TOBIT_TOL_DB = 1e-4  # the Tobit fit stops when P0, sigma move less (dB), gamma a tenth
RELOCALIZE_TOL_DB = 1e-2  # ... and for a fit that only re-localizes reports


@dataclass(frozen=True)
class ChannelFit:
    """A fitted channel: ``r = p0 + offset_s - 10 gamma log10(d)``; ``cov`` of (p0, gamma)."""

    p0_dbm: float
    gamma: float
    sensor_offsets_db: FloatArray | None
    sigma_db: float
    cov: FloatArray
    n: int

    def sensor_p0_dbm(self, n_sensors: int | None = None) -> FloatArray:
        """Per-sensor P0 (n,): the common P0 plus each sensor's offset."""
        if self.sensor_offsets_db is not None:
            return np.asarray(self.p0_dbm + self.sensor_offsets_db, dtype=float)
        if n_sensors is None:
            raise ValueError("sensor_p0_dbm: a fit without offsets needs n_sensors")
        return np.full(n_sensors, self.p0_dbm)

    @property
    def p0_sd_db(self) -> float:
        """Standard error of ``p0_dbm``."""
        return float(np.sqrt(self.cov[0, 0]))

    @property
    def gamma_sd(self) -> float:
        """Standard error of ``gamma``."""
        return float(np.sqrt(self.cov[1, 1]))


def _robust_weights(kind: str, e: FloatArray, sigma: float) -> FloatArray:
    """Huber (``k = 1.345``) or Tukey biweight (``c = 4.685``) weights of residuals ``e``."""
    z = np.abs(e) / sigma
    if kind == "huber":
        return np.asarray(np.minimum(1.0, HUBER_K / np.maximum(z, 1e-12)))
    return np.asarray(np.where(z < BIWEIGHT_C, (1.0 - (z / BIWEIGHT_C) ** 2) ** 2, 0.0))


def _mad(e: FloatArray) -> float:
    """Robust scale: 1.4826 times the median absolute deviation."""
    return float(MAD_SCALE * np.median(np.abs(e - np.median(e))))


def _solve(
    x: FloatArray,
    r: FloatArray,
    w: FloatArray,
    sensor: IntArray | None,
    n_sensors: int,
    ridge: float,
) -> tuple[float, float, FloatArray | None, FloatArray]:
    """One weighted solve: (p0, gamma_x, offsets, unscaled 2x2 covariance) with r = p0 + g x."""
    if sensor is None:
        sw = w.sum()
        xm = float(np.sum(w * x) / sw)
        rm = float(np.sum(w * r) / sw)
        sxx = float(np.sum(w * (x - xm) ** 2))
        g = float(np.sum(w * (x - xm) * (r - rm)) / sxx)
        p0 = rm - g * xm
        var_g = 1.0 / sxx
        cov = np.array([[1.0 / sw + xm * xm * var_g, -xm * var_g], [-xm * var_g, var_g]])
        return p0, g, None, cov
    ws = np.bincount(sensor, weights=w, minlength=n_sensors)
    has = ws > 0
    safe = np.where(has, ws, 1.0)
    if ridge <= 0:
        xb = np.bincount(sensor, weights=w * x, minlength=n_sensors) / safe
        rb = np.bincount(sensor, weights=w * r, minlength=n_sensors) / safe
        xt = x - xb[sensor]
        sxx = float(np.sum(w * xt * xt))
        g = float(np.sum(w * xt * (r - rb[sensor])) / sxx)
        icpt = rb - g * xb
        k = int(has.sum())
        p0 = float(icpt[has].mean())
        offsets = np.where(has, icpt - p0, 0.0)
        xbb = float(xb[has].mean())
        var_g = 1.0 / sxx
        var_p0 = float(np.sum(1.0 / ws[has])) / k**2 + xbb * xbb * var_g
        cov = np.array([[var_p0, -xbb * var_g], [-xbb * var_g, var_g]])
        return p0, g, offsets, cov
    d = ws + ridge
    wx, wr = w * x, w * r  # each product once (the same sums as written out)
    a11 = w.sum()
    a12 = float(np.sum(wx))
    a22 = float(np.sum(wx * x))
    b1 = ws
    b2 = np.bincount(sensor, weights=wx, minlength=n_sensors)
    rb = np.asarray(np.bincount(sensor, weights=wr, minlength=n_sensors), dtype=float)
    s11 = a11 - float(np.sum(b1 * b1 / d))
    s12 = a12 - float(np.sum(b1 * b2 / d))
    s22 = a22 - float(np.sum(b2 * b2 / d))
    v1 = float(np.sum(wr)) - float(np.sum(b1 * rb / d))
    v2 = float(np.sum(wx * r)) - float(np.sum(b2 * rb / d))
    det = s11 * s22 - s12 * s12
    p0 = (s22 * v1 - s12 * v2) / det
    g = (s11 * v2 - s12 * v1) / det
    offsets = (rb - b1 * p0 - b2 * g) / d
    cov = np.array([[s22, -s12], [-s12, s11]]) / det
    return float(p0), float(g), offsets, cov


@dataclass(frozen=True)
class _FitOptions:
    """What every fit of one ``fit_channel`` call shares."""

    n_sensors: int
    ridge_scale: float | None  # the sensor offsets' ridge per unit of residual variance
    robust: bool
    passes: int
    min_points: int
    min_log10_spread: float

    def ridge(self, sigma: float) -> float:
        """The ridge on the sensor offsets at a residual scale ``sigma`` (0: no prior)."""
        return 0.0 if self.ridge_scale is None else self.ridge_scale * sigma**2


def fit_channel(
    d_m: npt.ArrayLike,
    rssi_dbm: npt.ArrayLike,
    sensor_idx: npt.ArrayLike | None = None,
    n_sensors: int | None = None,
    *,
    offset_prior_db: float | None = None,
    threshold_dbm: float | npt.ArrayLike | None = None,
    robust: bool = True,
    passes: int = 6,
    min_points: int = 10,
    min_log10_spread: float = 0.1,
    tol_db: float = TOBIT_TOL_DB,
) -> ChannelFit:
    """Fit ``rssi = p0 (+ offset) - 10 gamma log10(d)`` robustly; NaN readings are ignored.

    With ``threshold_dbm``, a NaN reading at a finite distance is unheard: below the
    threshold (censored) or lost; see the module docstring. The threshold is one for all
    readings or one per reading (a report truncated to its strongest readings censors its
    unheard sensors at its weakest reading). ``tol_db``: the censored fit stops when P0 and
    sigma move less than that (dB) and gamma less than a tenth of it in an iteration.
    """
    d_all = np.asarray(d_m, dtype=float).ravel()
    r_all = np.asarray(rssi_dbm, dtype=float).ravel()
    if d_all.shape != r_all.shape:
        raise ValueError("fit_channel: d_m and rssi_dbm differ in size")
    sensor_all: IntArray | None = None
    if sensor_idx is not None:
        sensor_all = np.asarray(sensor_idx, dtype=np.intp).ravel()
        if sensor_all.shape != d_all.shape:
            raise ValueError("fit_channel: sensor_idx differs in size")
        if sensor_all.size and sensor_all.min() < 0:
            raise ValueError("fit_channel: negative sensor index")
        top = int(sensor_all.max()) + 1 if sensor_all.size else 0
        n_sensors = top if n_sensors is None else n_sensors
        if top > n_sensors:
            raise ValueError("fit_channel: sensor index >= n_sensors")
    if np.any(np.isfinite(d_all) & (d_all <= 0)):
        raise ValueError("fit_channel: distances must be positive")
    thr: FloatArray | None = None
    if threshold_dbm is not None:
        t = np.asarray(threshold_dbm, dtype=float).ravel()
        if t.size not in (1, d_all.size):
            raise ValueError("fit_channel: threshold_dbm is one value or one per reading")
        thr = np.broadcast_to(t, d_all.shape) if t.size == 1 else t
    keep = np.isfinite(d_all) & np.isfinite(r_all)
    censored = np.isfinite(d_all) & np.isnan(r_all)
    ns = int(n_sensors or 0)
    ridge_scale = None if offset_prior_db is None else 1.0 / offset_prior_db**2
    sub = None if sensor_all is None else sensor_all[keep]
    opt = _FitOptions(ns, ridge_scale, robust, passes, min_points, min_log10_spread)
    fit = _fit_once(d_all[keep], r_all[keep], sub, opt)
    if thr is None:
        return fit
    for _ in range(3):  # distance truncation: readings heard with probability ~0.99
        p0s = fit.sensor_p0_dbm(ns) if sensor_all is not None else np.array([fit.p0_dbm])
        base = p0s[sensor_all] if sensor_all is not None else p0s[0]
        lim = 10.0 ** ((base - thr - 2.5 * fit.sigma_db) / (10.0 * max(fit.gamma, 0.1)))
        use = keep & (d_all <= lim)
        sub = None if sensor_all is None else sensor_all[use]
        fit = _fit_once(d_all[use], r_all[use], sub, opt)
    if not np.any(censored):
        return fit
    # packets are also lost at random: estimate the loss rate where the mean is far above
    # the threshold (there, an unheard reading is a loss, never a weak one)
    p0s = fit.sensor_p0_dbm(ns) if sensor_all is not None else np.array([fit.p0_dbm])
    base = p0s[sensor_all] if sensor_all is not None else p0s[0]
    finite_d = np.isfinite(d_all)
    mean = base - 10.0 * fit.gamma * np.log10(np.where(finite_d, d_all, 1.0))
    strong = finite_d & (mean > thr + 3.0 * fit.sigma_db)
    n_strong = int(strong.sum())
    p_loss = float(np.sum(strong & censored)) / n_strong if n_strong >= 50 else 0.0
    p_loss = min(p_loss, 0.9)
    return _fit_tobit(
        d_all, r_all, keep, censored, sensor_all, thr, fit, opt, p_loss=p_loss, tol_db=tol_db
    )


def _fit_tobit(
    d: FloatArray,
    r: FloatArray,
    heard: npt.NDArray[np.bool_],
    censored: npt.NDArray[np.bool_],
    sensor: IntArray | None,
    threshold_dbm: FloatArray,
    start: ChannelFit,
    opt: _FitOptions,
    *,
    p_loss: float = 0.0,
    tol_db: float = TOBIT_TOL_DB,
) -> ChannelFit:
    """Censored (Tobit) maximum likelihood; an unheard reading is censored or lost.

    The fixed point is the EM's (module doc), reached by Newton steps ("Tobit solver");
    the result is the EM step from it.
    """
    order = np.concatenate([np.flatnonzero(heard), np.flatnonzero(censored)])
    nh = int(np.count_nonzero(heard))  # heard readings first, then the censored ones
    x = -10.0 * np.log10(d[order])
    y_h = r[order[:nh]]
    thr = np.asarray(threshold_dbm, dtype=float)[order]
    thr_h, thr_c = thr[:nh], thr[nh:]
    sen = None if sensor is None else sensor[order]
    n_par = 2 + (0 if sen is None else _n_distinct(sen) - 1)
    w = np.ones(x.size)
    z = np.empty(x.size)
    z[:nh] = y_h

    def mean(p0: float, g: float, offsets: FloatArray | None) -> FloatArray:
        """Mean RSSI of every reading."""
        return np.asarray(p0 + g * x + (0.0 if offsets is None or sen is None else offsets[sen]))

    def unheard(mu_c: FloatArray, sigma: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """alpha, lambda and P(censored | unheard) of the censored readings."""
        alpha = thr_c - mu_c
        alpha /= sigma
        below = np.asarray(special.ndtr(alpha), dtype=float)
        tiny = below < 1e-280
        lam = alpha * alpha
        lam *= -0.5
        np.exp(lam, out=lam)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam /= below
        lam /= SQRT_2PI
        if np.any(tiny):  # far into the lower tail: through the logarithms
            lam[tiny] = np.exp(_norm_logpdf(alpha[tiny]) - _norm_logcdf(alpha[tiny]))
        if p_loss <= 0.0:
            return alpha, lam, np.ones(alpha.size)
        pi_c = (1.0 - p_loss) * below / np.maximum(p_loss + (1.0 - p_loss) * below, 1e-300)
        return alpha, lam, pi_c

    def heard_weights(mu_h: FloatArray, sigma: float, strong: npt.NDArray[np.bool_]) -> None:
        """Biweights of the heard readings where truncation cannot skew the residuals."""
        w[:nh] = 1.0
        if opt.robust:
            sel = np.flatnonzero(strong)
            w[sel] = _robust_weights("biweight", y_h[sel] - mu_h[sel], sigma)

    p0, g, sigma = start.p0_dbm, start.gamma, start.sigma_db
    offsets = start.sensor_offsets_db
    mu = mean(p0, g, offsets)
    frozen: npt.NDArray[np.bool_] | None = None
    prev: tuple[float, float] | None = None
    for it in range(200):
        # readings whose mean is 3 sigma above the threshold: biweighted, e^2 clipped; the
        # set is fixed after a few iterations (a weight flipping at the cut could cycle)
        strong = frozen if frozen is not None else mu[:nh] - thr_h >= 3.0 * sigma
        if it == FREEZE_STRONG_AFTER:
            frozen = strong
        alpha, lam, pi_c = unheard(mu[nh:], sigma)
        heard_weights(mu[:nh], sigma, strong)
        # the mean, a Newton step: censored readings weigh pi_c delta (the Tobit curvature)
        # with the working response mu - sigma lambda / delta (the EM's score)
        delta = np.clip(lam * (alpha + lam), 1e-10, 1.0)
        w[nh:] = pi_c * delta
        z[nh:] = mu[nh:] - sigma * lam / delta
        p0n, gn, offn, _ = _solve(x, z, w, sen, opt.n_sensors, opt.ridge(sigma))
        mun = mean(p0n, gn, offn)
        # the scale: at the EM's fixed point (mean unchanged) its update reads
        # s^2 (n_heard - n_par + sum pi_c alpha lambda) = sum e^2 (e^2 clipped at 9 s^2
        # where strong); solved at the new mean, it converges much faster than the EM
        # update, which carries the missing information
        e2 = (y_h - mun[:nh]) ** 2
        e2[strong] = np.minimum(e2[strong], 9.0 * sigma**2)
        sh = float(np.sum(e2))
        dof = nh - n_par + float(np.sum(pi_c * alpha * lam))
        if dof > 0.5 * max(nh - n_par, 1.0):
            sigma_n = float(np.sqrt(sh / dof))
        else:  # far-above-threshold unheard readings dominate: the plain EM update
            yc = mu[nh:] - sigma * lam
            vc = sigma**2 * np.maximum(1.0 - alpha * lam - lam * lam, 0.0)
            s2 = sh + float(np.sum(pi_c * ((yc - mun[nh:]) ** 2 + vc)))
            sigma_n = float(np.sqrt(s2 / max(nh + float(np.sum(pi_c)) - n_par, 1.0)))
        done = (
            abs(p0n - p0) < tol_db and abs(gn - g) < 0.1 * tol_db and abs(sigma_n - sigma) < tol_db
        )
        # the scale map converges linearly: a secant (Steffensen) step on s - G(s)
        jump = sigma_n
        if prev is not None and it > FREEZE_STRONG_AFTER and not done:
            ds = sigma - prev[0]
            if ds != 0.0:
                slope = (sigma_n - prev[1]) / ds
                if 0.0 < slope < 0.95:
                    jump = sigma + (sigma_n - sigma) / (1.0 - slope)
        prev = (sigma, sigma_n)
        p0, g, sigma, offsets, mu = float(p0n), float(gn), jump, offn, mun
        if done:
            break
    # the EM step from the fixed point: its estimate and (unscaled) covariance
    strong = frozen if frozen is not None else mu[:nh] - thr_h >= 3.0 * sigma
    alpha, lam, pi_c = unheard(mu[nh:], sigma)
    heard_weights(mu[:nh], sigma, strong)
    w[nh:] = pi_c
    z[nh:] = mu[nh:] - sigma * lam
    p0n, gn, offsets, cov = _solve(x, z, w, sen, opt.n_sensors, opt.ridge(sigma))
    return ChannelFit(
        p0_dbm=float(p0n),
        gamma=float(gn),
        sensor_offsets_db=None if offsets is None else np.asarray(offsets, dtype=float),
        sigma_db=sigma,
        cov=np.asarray(cov * sigma**2, dtype=float),
        n=int(x.size),
    )


def _n_distinct(sensor: IntArray) -> int:
    """Number of distinct sensors among the readings (O(readings), no sort)."""
    return int(np.count_nonzero(np.bincount(sensor))) if sensor.size else 0


def _norm_logpdf(z: FloatArray) -> FloatArray:
    """Log density of the standard normal."""
    return np.asarray(-0.5 * z * z - 0.5 * np.log(2.0 * np.pi))


def _norm_logcdf(z: FloatArray) -> FloatArray:
    """Log distribution function of the standard normal, accurate in the tail."""
    return np.asarray(special.log_ndtr(z))


def _fit_once(
    d: FloatArray,
    r: FloatArray,
    sensor: IntArray | None,
    opt: _FitOptions,
) -> ChannelFit:
    """One robust fit of the readings given (no censoring); refuses undetermined data."""
    n = d.size
    n_par = 2 + (0 if sensor is None else _n_distinct(sensor) - 1)
    if n < max(opt.min_points, n_par + 2):
        raise ValueError(f"fit_channel: too few readings ({n}) to fit {n_par} parameters")
    lg = np.log10(d)
    if sensor is None:
        spread = float(np.std(lg))
    else:
        cnt = np.bincount(sensor, minlength=opt.n_sensors).astype(float)
        mean = np.bincount(sensor, weights=lg, minlength=opt.n_sensors) / np.maximum(cnt, 1.0)
        spread = float(np.sqrt(np.mean((lg - mean[sensor]) ** 2)))
    if spread < opt.min_log10_spread:
        raise ValueError(
            f"fit_channel: distances too alike to determine gamma (spread of log10 d "
            f"{spread:.3f} < {opt.min_log10_spread})"
        )
    x = -10.0 * lg
    w = np.ones(n)
    sigma = 1.0
    p0 = g = 0.0
    offsets: FloatArray | None = None
    cov = np.eye(2)
    p0, g, offsets, cov = _solve(x, r, w, sensor, opt.n_sensors, opt.ridge(sigma))
    for kind in ("huber", "biweight") if opt.robust else ():
        for _ in range(opt.passes):
            e = r - p0 - g * x - (0.0 if offsets is None else offsets[sensor])
            sigma = max(_mad(e), 1e-6)
            w_new = _robust_weights(kind, e, sigma)
            stable = float(np.max(np.abs(w_new - w))) < 1e-4
            w = w_new
            p0, g, offsets, cov = _solve(x, r, w, sensor, opt.n_sensors, opt.ridge(sigma))
            if stable:
                break
    e = r - p0 - g * x - (0.0 if offsets is None else offsets[sensor])
    inliers = e[w > 0] if opt.robust and np.count_nonzero(w > 0) > n_par else e
    sigma = max(_mad(inliers), 1e-6)
    dof = max(n - n_par, 1)
    sigma_out = sigma * np.sqrt(n / dof)
    return ChannelFit(
        p0_dbm=float(p0),
        gamma=float(g),
        sensor_offsets_db=None if offsets is None else np.asarray(offsets, dtype=float),
        sigma_db=float(sigma_out),
        cov=np.asarray(cov * sigma_out**2, dtype=float),
        n=int(n),
    )
