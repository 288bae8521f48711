"""Channel self-calibration: fit P0, gamma (and per-sensor offsets) to RSSI at known range.

Model, one reading ``k`` of sensor ``s_k`` at slant distance ``d_k``:

    r_k = P0 + o_{s_k} - 10 gamma log10(d_k) + X_k,       X_k ~ N(0, sigma^2),

with ``o_s`` per-sensor offsets (antenna, mounting, battery) and ``x_k = -10 log10 d_k``.

Global fit (no offsets): weighted least squares of ``r`` on ``[1, x]``.

With offsets, the normal equations split into the 2 x 2 block of ``(P0, gamma)`` and a
diagonal block for the offsets (each reading belongs to one sensor), so the fit is exact
and O(readings) for any number of sensors:

- sum-to-zero (``offset_prior_db`` None): the per-sensor intercepts are free (fixed
  effects); ``gamma`` comes from the within-sensor regression
  ``gamma = sum w (x - xbar_s)(r - rbar_s) / sum w (x - xbar_s)^2``, each sensor's
  intercept is ``rbar_s - gamma xbar_s``, ``P0`` is their mean over the sensors with data
  and ``o_s`` the deviations (they sum to zero). ``var(P0)`` combines the intercept
  means' variance ``sigma^2 / K^2 sum_s 1 / W_s`` and ``xbar^2 var(gamma)``.
- ridge (``offset_prior_db = tau``): ``o_s ~ N(0, tau^2)``; with ``D = Z'WZ + (sigma/tau)^2 I``
  diagonal the Schur complement ``(A - B' D^-1 B) theta = a - B' D^-1 b`` gives
  ``theta = (P0, gamma)`` and ``o = D^-1 (b - B theta)``; a sensor with few readings stays
  near the common P0.

Robustness: iteratively reweighted least squares, a few passes with Huber weights
``w = min(1, k s / |e|)`` (``k = 1.345``, ``s = 1.4826 MAD(e)``), then a few with Tukey's
biweight ``w = (1 - (e / (c s))^2)^2`` for ``|e| < c s`` (``c = 4.685``; 95 % efficient
for Gaussian data), which rejects gross outliers outright where Huber only bounds their
pull. ``sigma_db`` is the MAD scale of the readings the biweight kept. ``cov`` is the
2 x 2 covariance of ``(P0, gamma)``, ``sigma^2 (X'WX)^-1``.

Detection threshold: readings exist only above the receiver threshold, so at long range
the heard ones are biased strong and a naive fit under-estimates gamma (on the field
layout by about 0.1). With ``threshold_dbm``, readings passed as NaN with a finite
distance are unheard: *censored* (below the threshold) or lost (packets are also lost at
random, at any range). The loss rate ``p`` is the unheard fraction where the mean is more
than 3 sigma above the threshold; each unheard reading counts as censored with its
posterior probability ``(1 - p) Phi(alpha) / (p + (1 - p) Phi(alpha))``, and the fit is the censored
(Tobit) maximum likelihood, by EM: the E-step replaces each censored reading by
``E[r | r < T] = mu - sigma lambda`` with ``alpha = (T - mu) / sigma`` and
``lambda = phi(alpha) / Phi(alpha)`` and adds its variance
``sigma^2 (1 - alpha lambda - lambda^2)`` to the scale; the M-step is the fit above. The
biweights apply only where the mean is at least ``3 sigma`` above the threshold (nearer
the threshold the truncation skews the residuals and down-weighting would bias the fit). The EM
starts from a fit restricted by *distance* (a regressor, so no selection bias) to where the
mean is ``2.5 sigma`` above the threshold, which is also the answer when no censored
readings are given.

Refusals (``ValueError``): fewer than ``min_points`` readings, or a spread of
``log10 d`` (within sensors, with offsets) below ``min_log10_spread``: gamma is then not
determined by the data.

Survey calibration: RSSI between sensors at known positions (``survey_calibration``),
ranges ``sqrt(|a_i - a_j|^2 + h^2)``, offsets attributed to the transmitting sensor
``pair_i``. Sensor-to-sensor links are at ground level (``h`` 0): their channel can
differ from the vehicle's (antenna 1.5 m up), so a survey is a starting point and the
online calibrator the reference. One survey of the 20-sensor field (380 ordered links, about
365 heard; simulated with the vehicle's channel at h 0): P0 RMS error 1.2 dB and gamma 0.08
with censoring (bias -0.06 dB / -0.006, 100 runs); ignoring the unheard links biases them
by -1.6 dB / -0.13.

Online calibration (``OnlineChannelCalibrator``): live tracking gives (estimated position,
report) pairs from a channel-insensitive pipeline (linear-power WAPM, road projection,
smoothing: it uses only the RSSI order and ratios, not P0 or gamma). Position errors
bias the fit, most at short range where ``log d`` is most sensitive, and WAPM positions
lean towards the anchors; readings from sensors nearer than ``min_distance_m``
(horizontally) to the estimate can be left out. Each ``refit`` then alternates ``rounds``
times: re-localize the stored reports by maximum likelihood with the current fit
(``road_ml_fix`` on the estimate's road when a network is given, else ``ml_fix``),
refit: coordinate descent on the joint likelihood of channel and positions. Unheard
sensors of a stored report are censored readings (with ``threshold_dbm``).

Measured on the field layout (5 min driving R1 to and fro at 10 km/h, 300 reports, P0 -40,
gamma 2.7, 5 dB, h 1.5 m; positions from linear WAPM + a CV Kalman filter + road
projection, mean error 1.7 m; 12 seeds; bias / RMS error of the refit):

    positions, min_distance_m, rounds     P0 (dB)         gamma
    true positions, 0, 0                  +0.04 / 0.23    +0.004 / 0.015
    pipeline, 0, 0                        -0.23 / 0.33    +0.001 / 0.014
    pipeline, 0, 1 (the defaults)         +0.20 / 0.30    +0.018 / 0.023
    pipeline, 5, 1                        -0.18 / 0.39    -0.005 / 0.022
    pipeline, 8, 1                        -0.29 / 0.53    -0.012 / 0.030

Leaving out near sensors did not help here (the road projection already removes the
lateral part of the WAPM bias), so ``min_distance_m`` defaults to 0; a round of
re-localization removes most of the dependence on the pipeline's bias. The first fit uses
only the pipeline positions, so the result does not depend on how wrong the configured
channel was (3 dB / 0.3 in either direction alike). The
fit counts as converged when it rests on ``min_readings`` readings with a spread of
``log10 d`` of at least ``min_log10_spread``, its standard errors are below
``tol_p0_db`` / ``tol_gamma``, and two successive refits agree within those tolerances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import special

from services.tracking.localization.multilateration import ml_fix, road_ml_fix
from services.tracking.localization.projection import RoadNetwork
from services.tracking.localization.ranging import FloatArray, slant_distance
from services.tracking.localization.wapm import IntArray

__all__ = ["ChannelFit", "OnlineChannelCalibrator", "fit_channel", "survey_calibration"]

HUBER_K = 1.345
BIWEIGHT_C = 4.685
MAD_SCALE = 1.4826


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
    a11 = w.sum()
    a12 = float(np.sum(w * x))
    a22 = float(np.sum(w * x * x))
    b1 = ws
    b2 = np.bincount(sensor, weights=w * x, minlength=n_sensors)
    rb = np.asarray(np.bincount(sensor, weights=w * r, minlength=n_sensors), dtype=float)
    s11 = a11 - float(np.sum(b1 * b1 / d))
    s12 = a12 - float(np.sum(b1 * b2 / d))
    s22 = a22 - float(np.sum(b2 * b2 / d))
    v1 = float(np.sum(w * r)) - float(np.sum(b1 * rb / d))
    v2 = float(np.sum(w * x * r)) - float(np.sum(b2 * rb / d))
    det = s11 * s22 - s12 * s12
    p0 = (s22 * v1 - s12 * v2) / det
    g = (s11 * v2 - s12 * v1) / det
    offsets = (rb - b1 * p0 - b2 * g) / d
    cov = np.array([[s22, -s12], [-s12, s11]]) / det
    return float(p0), float(g), offsets, cov


def fit_channel(
    d_m: npt.ArrayLike,
    rssi_dbm: npt.ArrayLike,
    sensor_idx: npt.ArrayLike | None = None,
    n_sensors: int | None = None,
    *,
    offset_prior_db: float | None = None,
    threshold_dbm: float | None = None,
    robust: bool = True,
    passes: int = 6,
    min_points: int = 10,
    min_log10_spread: float = 0.1,
) -> ChannelFit:
    """Fit ``rssi = p0 (+ offset) - 10 gamma log10(d)`` robustly; NaN readings are ignored.

    With ``threshold_dbm``, a NaN reading at a finite distance is unheard: below the
    threshold (censored) or lost; see the module docstring.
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
    keep = np.isfinite(d_all) & np.isfinite(r_all)
    censored = np.isfinite(d_all) & np.isnan(r_all)
    ns = int(n_sensors or 0)
    ridge_scale = None if offset_prior_db is None else 1.0 / offset_prior_db**2
    sub = None if sensor_all is None else sensor_all[keep]
    args = (ns, ridge_scale, robust, passes, min_points, min_log10_spread)
    fit = _fit_once(d_all[keep], r_all[keep], sub, *args)
    if threshold_dbm is None:
        return fit
    for _ in range(3):  # distance truncation: readings heard with probability ~0.99
        p0s = fit.sensor_p0_dbm(ns) if sensor_all is not None else np.array([fit.p0_dbm])
        dmax = 10.0 ** ((p0s - threshold_dbm - 2.5 * fit.sigma_db) / (10.0 * max(fit.gamma, 0.1)))
        lim = dmax[sensor_all] if sensor_all is not None else dmax[0]
        use = keep & (d_all <= lim)
        sub = None if sensor_all is None else sensor_all[use]
        fit = _fit_once(d_all[use], r_all[use], sub, *args)
    if not np.any(censored):
        return fit
    # packets are also lost at random: estimate the loss rate where the mean is far above
    # the threshold (there, an unheard reading is a loss, never a weak one)
    p0s = fit.sensor_p0_dbm(ns) if sensor_all is not None else np.array([fit.p0_dbm])
    base = p0s[sensor_all] if sensor_all is not None else p0s[0]
    finite_d = np.isfinite(d_all)
    mean = base - 10.0 * fit.gamma * np.log10(np.where(finite_d, d_all, 1.0))
    strong = finite_d & (mean > threshold_dbm + 3.0 * fit.sigma_db)
    n_strong = int(strong.sum())
    p_loss = float(np.sum(strong & censored)) / n_strong if n_strong >= 50 else 0.0
    p_loss = min(p_loss, 0.9)
    return _fit_tobit(
        d_all, r_all, keep, censored, sensor_all, threshold_dbm, fit, *args, p_loss=p_loss
    )


def _fit_tobit(
    d: FloatArray,
    r: FloatArray,
    heard: npt.NDArray[np.bool_],
    censored: npt.NDArray[np.bool_],
    sensor: IntArray | None,
    threshold_dbm: float,
    start: ChannelFit,
    n_sensors: int,
    ridge_scale: float | None,
    robust: bool,
    passes: int,
    min_points: int,
    min_log10_spread: float,
    *,
    p_loss: float = 0.0,
) -> ChannelFit:
    """Censored (Tobit) maximum likelihood by EM; an unheard reading is censored or lost."""
    use = heard | censored
    x = -10.0 * np.log10(d[use])
    y = np.where(heard[use], r[use], 0.0)
    cen = censored[use]
    sen = None if sensor is None else sensor[use]
    p0, g, sigma = start.p0_dbm, start.gamma, start.sigma_db
    offsets = start.sensor_offsets_db
    w = np.ones(x.size)
    cov = start.cov / start.sigma_db**2
    n_par = 2 + (0 if sen is None else int(np.unique(sen).size) - 1)
    for _ in range(200):
        mu = p0 + g * x + (0.0 if offsets is None or sen is None else offsets[sen])
        alpha = (threshold_dbm - mu[cen]) / sigma
        lam = np.exp(_norm_logpdf(alpha) - _norm_logcdf(alpha))
        yc = y.copy()
        yc[cen] = mu[cen] - sigma * lam
        vc = sigma**2 * np.maximum(1.0 - alpha * lam - lam * lam, 0.0)
        # posterior probability that an unheard reading is censored rather than lost
        below = np.exp(_norm_logcdf(alpha))
        pi_c = (1.0 - p_loss) * below / np.maximum(p_loss + (1.0 - p_loss) * below, 1e-300)
        e = y - mu
        w = np.ones(x.size)
        if robust:  # robust weights only where truncation cannot skew the residuals
            bw = _robust_weights("biweight", e, sigma)
            w = np.where(cen | (mu - threshold_dbm < 3.0 * sigma), 1.0, bw)
        w[cen] = pi_c
        ridge = 0.0 if ridge_scale is None else ridge_scale * sigma**2
        p0n, gn, offsets, cov = _solve(x, yc, w, sen, n_sensors, ridge)
        mun = p0n + gn * x + (0.0 if offsets is None or sen is None else offsets[sen])
        eh = (y - mun)[~cen]
        s2 = np.sum(np.minimum(eh * eh, 9.0 * sigma**2)) + np.sum(
            pi_c * ((yc - mun)[cen] ** 2 + vc)
        )
        n_eff = float(np.sum(~cen) + np.sum(pi_c))
        sigma_n = float(np.sqrt(s2 / max(n_eff - n_par, 1.0)))
        done = abs(p0n - p0) < 1e-6 and abs(gn - g) < 1e-7 and abs(sigma_n - sigma) < 1e-6
        p0, g, sigma = float(p0n), float(gn), sigma_n
        if done:
            break
    return ChannelFit(
        p0_dbm=p0,
        gamma=g,
        sensor_offsets_db=None if offsets is None else np.asarray(offsets, dtype=float),
        sigma_db=sigma,
        cov=np.asarray(cov * sigma**2, dtype=float),
        n=int(x.size),
    )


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
    n_sensors: int,
    ridge_scale: float | None,
    robust: bool,
    passes: int,
    min_points: int,
    min_log10_spread: float,
) -> ChannelFit:
    """One robust fit of the readings given (no censoring); refuses undetermined data."""
    n = d.size
    n_par = 2 + (0 if sensor is None else int(np.unique(sensor).size) - 1)
    if n < max(min_points, n_par + 2):
        raise ValueError(f"fit_channel: too few readings ({n}) to fit {n_par} parameters")
    lg = np.log10(d)
    if sensor is None:
        spread = float(np.std(lg))
    else:
        cnt = np.bincount(sensor, minlength=n_sensors).astype(float)
        mean = np.bincount(sensor, weights=lg, minlength=n_sensors) / np.maximum(cnt, 1.0)
        spread = float(np.sqrt(np.mean((lg - mean[sensor]) ** 2)))
    if spread < min_log10_spread:
        raise ValueError(
            f"fit_channel: distances too alike to determine gamma (spread of log10 d "
            f"{spread:.3f} < {min_log10_spread})"
        )
    x = -10.0 * lg
    w = np.ones(n)
    sigma = 1.0
    p0 = g = 0.0
    offsets: FloatArray | None = None
    cov = np.eye(2)
    ridge = 0.0 if ridge_scale is None else ridge_scale
    p0, g, offsets, cov = _solve(x, r, w, sensor, n_sensors, ridge)
    for kind in ("huber", "biweight") if robust else ():
        for _ in range(passes):
            e = r - p0 - g * x - (0.0 if offsets is None else offsets[sensor])
            sigma = max(_mad(e), 1e-6)
            w_new = _robust_weights(kind, e, sigma)
            stable = float(np.max(np.abs(w_new - w))) < 1e-4
            w = w_new
            ridge = 0.0 if ridge_scale is None else ridge_scale * sigma**2
            p0, g, offsets, cov = _solve(x, r, w, sensor, n_sensors, ridge)
            if stable:
                break
    e = r - p0 - g * x - (0.0 if offsets is None else offsets[sensor])
    inliers = e[w > 0] if robust and np.count_nonzero(w > 0) > n_par else e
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


class OnlineChannelCalibrator:
    """Refits the channel from live (estimated position, report) pairs; see the module doc."""

    def __init__(
        self,
        anchors: npt.ArrayLike,
        h_m: float,
        *,
        p0_dbm: npt.ArrayLike,
        gamma: float,
        sigma_db: float = 5.0,
        network: RoadNetwork | None = None,
        threshold_dbm: float | None = -95.0,
        per_sensor: bool = False,
        offset_prior_db: float | None = None,
        min_distance_m: float = 0.0,
        rounds: int = 1,
        capacity: int = 5000,
        min_readings: int = 2000,
        min_log10_spread: float = 0.1,
        tol_p0_db: float = 0.5,
        tol_gamma: float = 0.05,
    ) -> None:
        self.anchors = np.asarray(anchors, dtype=float)
        n = self.anchors.shape[0]
        self.h_m = float(h_m)
        self.network = network
        self.threshold_dbm = threshold_dbm
        self.per_sensor = per_sensor
        self.offset_prior_db = offset_prior_db
        self.min_distance_m = float(min_distance_m)
        self.rounds = int(rounds)
        self.capacity = int(capacity)
        self.min_readings = int(min_readings)
        self.min_log10_spread = float(min_log10_spread)
        self.tol_p0_db = float(tol_p0_db)
        self.tol_gamma = float(tol_gamma)
        p0 = np.broadcast_to(np.asarray(p0_dbm, dtype=float), (n,))
        base = float(np.mean(p0))
        self._initial = ChannelFit(
            p0_dbm=base,
            gamma=float(gamma),
            sensor_offsets_db=np.asarray(p0 - base, dtype=float) if per_sensor else None,
            sigma_db=float(sigma_db),
            cov=np.diag([np.inf, np.inf]),
            n=0,
        )
        self._fit = self._initial
        self._previous: ChannelFit | None = None
        self._xy = np.empty((0, 2))
        self._rssi = np.empty((0, n))
        self._converged = False

    @property
    def fit(self) -> ChannelFit:
        """The current channel: the configured one until the first successful refit."""
        return self._fit

    @property
    def converged(self) -> bool:
        """Whether the current fit is well determined and stable (module doc)."""
        return self._converged

    @property
    def n_reports(self) -> int:
        """Number of stored reports."""
        return int(self._xy.shape[0])

    def p0_dbm(self) -> FloatArray:
        """Per-sensor P0 (n,) of the current fit."""
        return self._fit.sensor_p0_dbm(self.anchors.shape[0])

    def add(self, xy: npt.ArrayLike, rssi: npt.ArrayLike) -> None:
        """Store reports ``rssi`` (N, n) with their estimated positions ``xy`` (N, 2)."""
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        r = np.asarray(rssi, dtype=float).reshape(p.shape[0], self.anchors.shape[0])
        good = np.all(np.isfinite(p), axis=1)
        self._xy = np.concatenate([self._xy, p[good]])[-self.capacity :]
        self._rssi = np.concatenate([self._rssi, r[good]])[-self.capacity :]

    def _readings(self, xy: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        """Distances, RSSI (NaN unheard) and sensor of the readings far enough from xy."""
        horiz = slant_distance(xy, self.anchors, 0.0)
        far = horiz >= self.min_distance_m
        if self.threshold_dbm is None:
            far &= np.isfinite(self._rssi)
        d = np.sqrt(horiz[far] ** 2 + self.h_m**2)
        sensor = np.broadcast_to(np.arange(self.anchors.shape[0]), far.shape)[far]
        return d, self._rssi[far], sensor.astype(np.intp)

    def _fit_at(self, xy: FloatArray) -> ChannelFit:
        """Fit from the stored reports with the vehicles at ``xy``."""
        d, r, sensor = self._readings(xy)
        return fit_channel(
            d,
            r,
            sensor if self.per_sensor else None,
            self.anchors.shape[0] if self.per_sensor else None,
            offset_prior_db=self.offset_prior_db,
            threshold_dbm=self.threshold_dbm,
            min_points=self.min_readings,
            min_log10_spread=self.min_log10_spread,
        )

    def _relocalize(self, fit: ChannelFit) -> FloatArray:
        """Maximum-likelihood positions of the stored reports under ``fit``."""
        p0 = fit.sensor_p0_dbm(self.anchors.shape[0])
        if self.network is not None:
            road = self.network.project(self._xy).road_idx
            rf = road_ml_fix(
                self._rssi,
                self.anchors,
                p0,
                fit.gamma,
                fit.sigma_db,
                self.h_m,
                self.network,
                road_idx=road,
                x0=self._xy,
            )
            return np.where(rf.ok[:, None], rf.xy, self._xy)
        f = ml_fix(self._rssi, self.anchors, p0, fit.gamma, fit.sigma_db, self.h_m, x0=self._xy)
        return np.where((f.ok & ~f.fallback)[:, None], f.xy, self._xy)

    def refit(self) -> ChannelFit | None:
        """Refit from the stored reports; None (fit unchanged) if the data do not suffice."""
        try:
            fit = self._fit_at(self._xy)
            for _ in range(self.rounds):
                fit = self._fit_at(self._relocalize(fit))
        except ValueError:
            self._converged = False
            return None
        self._previous, self._fit = self._fit, fit
        prev = self._previous
        self._converged = bool(
            fit.n >= self.min_readings
            and fit.p0_sd_db < self.tol_p0_db
            and fit.gamma_sd < self.tol_gamma
            and prev is not None
            and prev.n > 0
            and abs(fit.p0_dbm - prev.p0_dbm) < self.tol_p0_db
            and abs(fit.gamma - prev.gamma) < self.tol_gamma
        )
        return fit
