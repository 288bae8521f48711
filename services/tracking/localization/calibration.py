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
posterior probability ``pi = (1 - p) Phi(alpha) / (p + (1 - p) Phi(alpha))``, and the fit
is the censored (Tobit) maximum likelihood, as the fixed point of an EM: the E-step
replaces each censored reading by ``E[r | r < T] = mu - sigma lambda`` with
``alpha = (T - mu) / sigma`` and ``lambda = phi(alpha) / Phi(alpha)`` and adds its variance
``sigma^2 (1 - alpha lambda - lambda^2)`` to the scale; the M-step is the fit above. The
biweights, and the clipping of squared residuals at ``9 sigma^2`` in the scale, apply only
where the mean is at least ``3 sigma`` above the threshold: nearer, the truncation skews
the residuals (a heard reading far out is heard *because* its residual is large), and
down-weighting or clipping them would bias the fit (clipping them everywhere, as this
module once did, biased sigma low and with it P0 and gamma: -0.27 dB / -0.017 at 89 %
unheard, against the exact maximum likelihood). That set of readings is fixed after
``FREEZE_STRONG_AFTER`` iterations (a reading flipping in and out could make a 2-cycle).
The iterations start from a fit restricted by *distance* (a regressor, so no selection
bias) to where the mean is ``2.5 sigma`` above the threshold, which is also the answer
when no censored readings are given. ``threshold_dbm`` may differ per reading (below).

Tobit solver: EM converges at the rate of the missing information, which is nearly all
of it for an unheard sensor far below the threshold; with many of them (a city) it ran
into its cap of 200 iterations. The same fixed point is reached by Newton steps: for the mean,
the weighted least squares above with each censored reading weighted ``pi delta``,
``delta = lambda (alpha + lambda)`` (the curvature of ``log Phi(alpha)``), at the working
response ``mu - sigma lambda / delta`` (so that its score is the EM's); for the scale, the
EM update at a fixed mean, ``s^2 (n_heard - n_par + sum pi alpha lambda) = sum e^2``,
solved for ``s`` at the new mean, with a secant (Steffensen) step on the remaining linear
convergence. It stops when P0 and sigma move less than ``TOBIT_TOL_DB`` (1e-4 dB) and
gamma less than a tenth of that, far below their standard errors (``RELOCALIZE_TOL_DB``,
1e-2 dB, for a fit that only re-localizes the reports); the result and its ``cov`` are
those of the EM step from there. About 10-20 iterations however many readings.

Truncated reports: a report carrying only its ``K`` strongest readings (base-station
firmware; 32 in the simulator) says of each unheard sensor only that it was below the
weakest reading reported, often far above the threshold in a dense city. Censoring those
at the threshold biased the fit grossly (P0 -17.6 dB, gamma 4.4 on the 2,000-sensor grid);
each such report is censored at its weakest reading instead (``OnlineChannelCalibrator``,
``max_readings``: the likelihood of the ``K`` largest of the report's readings is
exactly that).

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

Storage and reach (a city has thousands of sensors, a report hears a few dozen): the
calibrator keeps the last ``capacity`` reports as their heard readings (``Readings``),
and a fit uses, per report, only the sensors that could have been heard there: those
whose mean RSSI under the channel the refit starts from is at most ``censor_sigmas``
(2.5) sigma below the report's censoring level, within ``max_censor_radius_m`` (400 m:
about that reach for the field channel at -95 dBm, 390 m; it bounds the work when a
fit's gamma comes out low), or all sensors within a fixed ``censor_radius_m``; they are
found with a k-d tree over the anchors (built once). Before the first successful refit
the reach comes from a quick fit of the heard readings, not from the configured channel
(3 dB / 0.3 off, it can make the reach several times too wide). Further out an unheard
reading carries almost no information (``Phi(2.5) = 0.994`` of them would be unheard
anyway) and a heard one is rare. The cut-off is by position, not by reading, so heard
readings beyond it are left out too: keeping them while dropping the unheard ones there
biases the fit (-0.5 dB / -0.03 at 2.5 sigma on the grid). With the threshold a fixed
one, that distance truncation is unbiased for any cut-off (measured within 0.02 dB);
with truncated reports the level itself is a reading and the cut-off leaves a small bias
(+0.05 dB / +0.003 at 2.5 sigma, +0.02 / +0.001 at 3; the grid, true positions). On the
field site every sensor is within reach of every report, so the fit is the dense one.
Work per refit is O(readings within reach), whatever the sensor count: on the
2,000-sensor grid (reports of 32 readings, about 180 readings per report within reach),
a refit of 2,000 stored reports takes about 0.7 s and of 5,000 2-4 s (densely: minutes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy import special
from scipy.spatial import cKDTree

from services.tracking.localization.multilateration import ml_fix, road_ml_fix
from services.tracking.localization.ranging import FloatArray
from services.tracking.localization.sparse import Readings
from services.tracking.localization.wapm import IntArray
from shared.roads import RoadNetwork

__all__ = ["ChannelFit", "OnlineChannelCalibrator", "fit_channel", "survey_calibration"]

HUBER_K = 1.345
BIWEIGHT_C = 4.685
MAD_SCALE = 1.4826
SQRT_2PI = float(np.sqrt(2.0 * np.pi))
CENSOR_SIGMAS = 2.5
MAX_CENSOR_RADIUS_M = 400.0
MIN_RADIUS_GAMMA = 1.5  # the radius of a (wrongly) flat channel stays bounded
AUTO_TRUNCATION_SHARE = 0.1
FREEZE_STRONG_AFTER = 3  # Tobit iterations after which the biweighted readings are fixed
PAIR_SLACK_M = 10.0  # unheard pairs are searched this much beyond reach, for re-use
TOBIT_TOL_DB = 1e-4  # the Tobit fit stops when P0, sigma move less (dB), gamma a tenth
RELOCALIZE_TOL_DB = 1e-2  # ... and for the fit that only re-localizes the reports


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
    args = (ns, ridge_scale, robust, passes, min_points, min_log10_spread)
    fit = _fit_once(d_all[keep], r_all[keep], sub, *args)
    if thr is None:
        return fit
    for _ in range(3):  # distance truncation: readings heard with probability ~0.99
        p0s = fit.sensor_p0_dbm(ns) if sensor_all is not None else np.array([fit.p0_dbm])
        base = p0s[sensor_all] if sensor_all is not None else p0s[0]
        lim = 10.0 ** ((base - thr - 2.5 * fit.sigma_db) / (10.0 * max(fit.gamma, 0.1)))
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
    strong = finite_d & (mean > thr + 3.0 * fit.sigma_db)
    n_strong = int(strong.sum())
    p_loss = float(np.sum(strong & censored)) / n_strong if n_strong >= 50 else 0.0
    p_loss = min(p_loss, 0.9)
    return _fit_tobit(
        d_all, r_all, keep, censored, sensor_all, thr, fit, *args, p_loss=p_loss, tol_db=tol_db
    )


def _fit_tobit(
    d: FloatArray,
    r: FloatArray,
    heard: npt.NDArray[np.bool_],
    censored: npt.NDArray[np.bool_],
    sensor: IntArray | None,
    threshold_dbm: FloatArray,
    start: ChannelFit,
    n_sensors: int,
    ridge_scale: float | None,
    robust: bool,
    passes: int,
    min_points: int,
    min_log10_spread: float,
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
        if robust:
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
        ridge = 0.0 if ridge_scale is None else ridge_scale * sigma**2
        p0n, gn, offn, _ = _solve(x, z, w, sen, n_sensors, ridge)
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
    ridge = 0.0 if ridge_scale is None else ridge_scale * sigma**2
    p0n, gn, offsets, cov = _solve(x, z, w, sen, n_sensors, ridge)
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
    n_sensors: int,
    ridge_scale: float | None,
    robust: bool,
    passes: int,
    min_points: int,
    min_log10_spread: float,
) -> ChannelFit:
    """One robust fit of the readings given (no censoring); refuses undetermined data."""
    n = d.size
    n_par = 2 + (0 if sensor is None else _n_distinct(sensor) - 1)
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


_Pairs = tuple[IntArray, IntArray]  # (report, sensor) index pairs


class OnlineChannelCalibrator:
    """Refits the channel from live (estimated position, report) pairs; see the module doc.

    Reports are stored as their heard readings (``Readings``), the last ``capacity`` of
    them. ``censor_radius_m``, ``censor_sigmas`` and ``max_censor_radius_m`` say which
    unheard sensors a fit counts as censored (module doc, "Storage and reach");
    ``max_readings`` is the size at which reports are truncated to their strongest
    readings, ``"auto"`` to detect it, None for reports never truncated ("Truncated
    reports").
    """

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
        censor_radius_m: float | None = None,
        censor_sigmas: float = CENSOR_SIGMAS,
        max_censor_radius_m: float = MAX_CENSOR_RADIUS_M,
        max_readings: int | Literal["auto"] | None = "auto",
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
        self.censor_radius_m = censor_radius_m
        self.censor_sigmas = float(censor_sigmas)
        self.max_censor_radius_m = float(max_censor_radius_m)
        self.max_readings = max_readings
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
        self._stored = Readings.concat([], n)
        self._tree = cKDTree(self.anchors.reshape(-1, 2))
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

    @property
    def stored(self) -> Readings:
        """The stored reports' readings (oldest first), aligned with ``positions``."""
        return self._stored

    @property
    def positions(self) -> FloatArray:
        """The stored reports' estimated positions (N, 2)."""
        return self._xy.copy()

    def p0_dbm(self) -> FloatArray:
        """Per-sensor P0 (n,) of the current fit."""
        return self._fit.sensor_p0_dbm(self.anchors.shape[0])

    def add(self, xy: npt.ArrayLike, readings: Readings | npt.ArrayLike) -> None:
        """Store reports (``Readings``, or dense ``(N, n)`` RSSI with NaN where unheard) with
        their estimated positions ``xy`` (N, 2); only the last ``capacity`` are kept."""
        n = self.anchors.shape[0]
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        if isinstance(readings, Readings):
            rd = readings
            if rd.n_sensors != n:
                raise ValueError(f"add: readings of {rd.n_sensors} sensors, the site has {n}")
        else:
            rd = Readings.from_dense(np.asarray(readings, dtype=float).reshape(p.shape[0], n))
        if len(rd) != p.shape[0]:
            raise ValueError(f"add: {p.shape[0]} positions for {len(rd)} reports")
        good = np.flatnonzero(np.all(np.isfinite(p), axis=1))
        xy_all = np.concatenate([self._xy, p[good]])
        stored = Readings.concat([self._stored, rd.take(good)])
        if len(stored) > self.capacity:
            keep = np.arange(len(stored) - self.capacity, len(stored))
            stored, xy_all = stored.take(keep), xy_all[keep]
        self._xy, self._stored = xy_all, stored.trimmed()

    def truncation(self) -> int | None:
        """The report size ``K`` at which reports are truncated to their strongest readings.

        ``max_readings`` if given; with ``"auto"``, the largest number of readings in a
        stored report when at least ``AUTO_TRUNCATION_SHARE`` of the reports (and 20) have
        exactly that many and it is below the sensor count: a natural count distribution
        does not pile up at its maximum, a firmware limit does. None: not truncated.
        """
        if self.max_readings is None:
            return None
        if self.max_readings != "auto":
            return int(self.max_readings)
        counts = np.count_nonzero(self._stored.heard, axis=1)
        if counts.size == 0:
            return None
        k = int(counts.max())
        at = int(np.count_nonzero(counts == k))
        if k >= self.anchors.shape[0] or at < max(20.0, AUTO_TRUNCATION_SHARE * counts.size):
            return None
        return k

    def censor_levels(self) -> FloatArray:
        """Per stored report, the level its unheard sensors are censored at (dBm).

        The detection threshold; for a report truncated to its ``K`` strongest readings
        (``truncation``), its weakest reading if higher: every unheard sensor was below it.
        """
        n_rep = self.n_reports
        if self.threshold_dbm is None:
            return np.full(n_rep, -np.inf)
        level = np.full(n_rep, float(self.threshold_dbm))
        k = self.truncation()
        if k is not None and n_rep:
            heard = self._stored.heard
            full = np.count_nonzero(heard, axis=1) >= k
            weakest = np.min(np.where(heard, self._stored.rssi, np.inf), axis=1)
            level = np.where(full, np.maximum(level, weakest), level)
        return level

    def censor_radii(self, fit: ChannelFit | None = None) -> FloatArray:
        """Per stored report, the horizontal radius (m) beyond which a fit uses no reading.

        ``censor_radius_m`` if set; else the reach (``_inside``) of the strongest sensor
        under ``fit`` (the current one by default). Without a threshold: unbounded.
        """
        n_rep = self.n_reports
        if self.threshold_dbm is None:
            return np.full(n_rep, np.inf)
        if self.censor_radius_m is not None:
            return np.full(n_rep, float(self.censor_radius_m))
        f = self._fit if fit is None else fit
        top = float(np.max(f.sensor_p0_dbm(self.anchors.shape[0]), initial=-np.inf))
        d = self._reach(top - self.censor_levels(), f)
        horiz = np.sqrt(np.maximum(d * d - self.h_m**2, 0.0))
        return np.asarray(np.minimum(horiz, self.max_censor_radius_m), dtype=float)

    def _reach(self, p0_over_level: FloatArray, fit: ChannelFit) -> FloatArray:
        """Slant distance at which the mean falls ``censor_sigmas`` sigma below the level."""
        margin = p0_over_level + self.censor_sigmas * max(fit.sigma_db, 1.0)
        return np.asarray(10.0 ** (margin / (10.0 * max(fit.gamma, MIN_RADIUS_GAMMA))))

    def _inside(
        self, row: IntArray, col: IntArray, horiz: FloatArray, levels: FloatArray, fit: ChannelFit
    ) -> npt.NDArray[np.bool_]:
        """Which (report, sensor) pairs a fit uses: where the sensor could have been heard.

        The mean RSSI of the sensor under ``fit`` at most ``censor_sigmas`` sigma below the
        report's censoring level, within ``max_censor_radius_m`` (or within a fixed
        ``censor_radius_m``): a function of the position and the level, never of the pair's
        own reading, so leaving the rest out biases nothing, or next to nothing where the
        level is a reading (truncated reports; module doc, "Storage and reach").
        """
        if self.censor_radius_m is not None:
            return np.asarray(horiz <= self.censor_radius_m)
        p0 = fit.sensor_p0_dbm(self.anchors.shape[0])
        reach = self._reach(p0[col] - levels[row], fit)
        d2 = horiz * horiz + self.h_m**2
        return np.asarray((d2 <= reach * reach) & (horiz <= self.max_censor_radius_m))

    def _readings(
        self, xy: FloatArray, levels: FloatArray, fit: ChannelFit, unheard: _Pairs | None = None
    ) -> tuple[FloatArray, FloatArray, IntArray, FloatArray]:
        """Distance, RSSI (NaN unheard), sensor and censoring level of each reading used.

        Heard readings and (with a threshold) unheard sensors where they could have been
        heard (``_inside``), none nearer than ``min_distance_m``; without a threshold every
        heard reading. ``unheard``: candidate unheard pairs (``_unheard_within``) if known.
        Work is O(readings within reach), whatever the number of sensors.
        """
        row, col, val = self._stored.flat()
        horiz = np.sqrt(np.sum((xy[row] - self.anchors[col]) ** 2, axis=1))
        keep = horiz >= self.min_distance_m
        if self.threshold_dbm is not None:
            keep &= self._inside(row, col, horiz, levels, fit)
        row, col, val, horiz = row[keep], col[keep], val[keep], horiz[keep]
        if self.threshold_dbm is not None and xy.shape[0]:
            if unheard is None:
                every = np.arange(xy.shape[0], dtype=np.intp)
                unheard = self._unheard_within(every, xy, self.censor_radii(fit))
            c_row, c_col = unheard
            c_horiz = np.sqrt(np.sum((xy[c_row] - self.anchors[c_col]) ** 2, axis=1))
            use = (c_horiz >= self.min_distance_m) & self._inside(
                c_row, c_col, c_horiz, levels, fit
            )
            row = np.concatenate([row, c_row[use]])
            col = np.concatenate([col, c_col[use]])
            val = np.concatenate([val, np.full(int(use.sum()), np.nan)])
            horiz = np.concatenate([horiz, c_horiz[use]])
        d = np.sqrt(horiz**2 + self.h_m**2)
        return d, val, col.astype(np.intp), levels[row]

    def _unheard_within(self, rows: IntArray, xy: FloatArray, radii: FloatArray) -> _Pairs:
        """(report, sensor) pairs, unheard, within ``radii`` of the reports ``rows`` at ``xy``."""
        n = self.anchors.shape[0]
        local, col, _ = self._within(xy, radii)
        row = rows[local]
        h_row, h_col, _ = self._stored.flat()
        heard_key = np.sort(h_row.astype(np.int64) * n + h_col)
        key = row.astype(np.int64) * n + col
        if heard_key.size:
            at = np.minimum(np.searchsorted(heard_key, key), heard_key.size - 1)
            fresh = heard_key[at] != key
        else:
            fresh = np.ones(key.size, dtype=bool)
        return row[fresh], col[fresh]

    def _within(self, xy: FloatArray, radii: FloatArray) -> tuple[IntArray, IntArray, FloatArray]:
        """(report, sensor, horizontal distance) of the pairs within the report's radius."""
        n = self.anchors.shape[0]
        top = float(np.max(radii, initial=0.0))
        lo = np.minimum(self.anchors.min(axis=0), xy.min(axis=0))
        hi = np.maximum(self.anchors.max(axis=0), xy.max(axis=0))
        if top >= float(np.hypot(*(hi - lo))):  # every sensor within reach: all pairs
            row = np.repeat(np.arange(xy.shape[0], dtype=np.intp), n)
            col = np.tile(np.arange(n, dtype=np.intp), xy.shape[0])
        else:  # reports grouped by radius (within 25 %), one k-d tree query per group
            order = np.argsort(radii, kind="stable")
            r_sorted = radii[order]
            rows, cols = [], []
            lo_at = 0
            while lo_at < order.size:
                hi_at = int(np.searchsorted(r_sorted, 1.25 * r_sorted[lo_at], side="right"))
                grp = order[lo_at:hi_at]
                tree = cKDTree(xy[grp])
                pairs = tree.sparse_distance_matrix(
                    self._tree, float(r_sorted[hi_at - 1]), output_type="ndarray"
                )
                rows.append(grp[pairs["i"]])
                cols.append(pairs["j"].astype(np.intp))
                lo_at = hi_at
            row = np.concatenate(rows).astype(np.intp)
            col = np.concatenate(cols)
        horiz = np.sqrt(np.sum((xy[row] - self.anchors[col]) ** 2, axis=1))
        inside = horiz <= radii[row]
        return row[inside], col[inside], horiz[inside]

    def _fit_at(
        self,
        xy: FloatArray,
        levels: FloatArray,
        fit: ChannelFit,
        unheard: _Pairs | None = None,
        tol_db: float = TOBIT_TOL_DB,
    ) -> ChannelFit:
        """Fit from the stored reports with the vehicles at ``xy`` (reach under ``fit``)."""
        d, r, sensor, thr = self._readings(xy, levels, fit, unheard)
        return fit_channel(
            d,
            r,
            sensor if self.per_sensor else None,
            self.anchors.shape[0] if self.per_sensor else None,
            offset_prior_db=self.offset_prior_db,
            threshold_dbm=None if self.threshold_dbm is None else thr,
            min_points=self.min_readings,
            min_log10_spread=self.min_log10_spread,
            tol_db=tol_db,
        )

    def _relocalize(self, fit: ChannelFit) -> FloatArray:
        """Maximum-likelihood positions of the stored reports under ``fit``."""
        p0 = fit.sensor_p0_dbm(self.anchors.shape[0])
        if self.network is not None:
            road = self.network.project(self._xy).road_idx
            rf = road_ml_fix(
                self._stored,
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
        f = ml_fix(self._stored, self.anchors, p0, fit.gamma, fit.sigma_db, self.h_m, x0=self._xy)
        return np.where((f.ok & ~f.fallback)[:, None], f.xy, self._xy)

    def _reach_fit(self, levels: FloatArray) -> ChannelFit:
        """The channel a refit's reach is computed with (``censor_radii``).

        The current fit once a refit has succeeded. Before that, not the configured channel
        (3 dB / 0.3 off, it can make the reach several times too wide) but a quick global fit
        of the heard readings alone, restricted by distance to where they are heard with
        probability ~0.99 (``fit_channel`` without unheard readings); the configured
        channel if even that fails.
        """
        if self._fit is not self._initial or self.threshold_dbm is None:
            return self._fit
        row, col, val = self._stored.flat()
        horiz = np.sqrt(np.sum((self._xy[row] - self.anchors[col]) ** 2, axis=1))
        try:
            return fit_channel(
                np.sqrt(horiz**2 + self.h_m**2),
                val,
                threshold_dbm=levels[row],
                min_log10_spread=self.min_log10_spread,
            )
        except ValueError:
            return self._fit

    def refit(self) -> ChannelFit | None:
        """Refit from the stored reports; None (fit unchanged) if the data do not suffice."""
        levels = self.censor_levels()
        reach = self._reach_fit(levels)  # the reach of the readings, fixed for the refit
        # the unheard pairs within reach, searched once with some slack (and again only
        # for the reports that re-localization moves further)
        unheard: _Pairs | None = None
        every = np.arange(self.n_reports, dtype=np.intp)
        radii = self.censor_radii(reach) + PAIR_SLACK_M
        if self.threshold_dbm is not None and self.n_reports:
            unheard = self._unheard_within(every, self._xy, radii)
        at = self._xy
        # a fit that only re-localizes the reports need not be as exact (positions move
        # by far less than a millimetre for 0.01 dB)
        tol = [RELOCALIZE_TOL_DB] * self.rounds + [TOBIT_TOL_DB]
        try:
            fit = self._fit_at(self._xy, levels, reach, unheard, tol[0])
            for k in range(self.rounds):
                xy = self._relocalize(fit)
                moved = np.flatnonzero(np.hypot(*(xy - at).T) > PAIR_SLACK_M)
                if unheard is not None and moved.size:
                    still = np.ones(self.n_reports, dtype=bool)
                    still[moved] = False
                    kept = still[unheard[0]]
                    extra = self._unheard_within(moved, xy[moved], radii[moved])
                    unheard = (
                        np.concatenate([unheard[0][kept], extra[0]]),
                        np.concatenate([unheard[1][kept], extra[1]]),
                    )
                    at = at.copy()
                    at[moved] = xy[moved]
                fit = self._fit_at(xy, levels, reach, unheard, tol[k + 1])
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
