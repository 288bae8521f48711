"""The radio channel between spot sensors and a vehicle's base station, and its sampling.

The RSSI of sensor ``s`` heard by a vehicle at horizontal distance ``r`` (antenna at
height ``h`` above ground-level sensors, 3-D distance ``d = sqrt(r^2 + h^2)``) is

    RSSI_s = P0_s + o_s - 10 gamma log10(max(d, d_ref)) + X_s + F_s

- ``P0_s``: the RSSI at 1 m (the site's, or the sensor's own configured value);
- ``o_s ~ N(0, sigma_offset^2)``: a per-sensor offset (antenna, casing, installation),
  drawn once per scenario; it belongs to the transmitting sensor;
- ``X_s``: log-normal shadowing, ``N(0, sigma_shad^2)`` marginally, correlated along the
  path travelled (Gudmundson's model) as an AR(1) process in distance:
  ``X_s(k) = rho_k X_s(k-1) + sqrt(1 - rho_k^2) sigma_shad e_k``,
  ``rho_k = exp(-delta_d_k / d_corr)`` with ``delta_d_k`` the path length travelled between
  two samples; so ``corr(X(d), X(d + delta)) = exp(-delta / d_corr)``, and a stopped
  vehicle keeps its shadowing. Independent between sensors.
  Over a block of samples the recursion is evaluated in closed form,
  ``X_k = E_k (X_-1 + sum_{j<=k} w_j / E_j)`` with ``E_k = exp(-D_k / d_corr)``, ``D_k``
  the distance travelled since ``X_-1`` and ``w_j`` the innovations (chunked so that
  ``D / d_corr`` stays below 600);
- ``F_s``: fast fading, averaged over the listening window: the mean ``G`` of ``n``
  independent unit-mean power gains (Rician with factor ``K``, or Rayleigh, ``K = 0``),
  ``G = Y / (2 n (K + 1))`` with ``Y`` noncentral chi-square, ``2n`` degrees of freedom,
  noncentrality ``2 n K``; ``F = 10 log10 G - E[10 log10 G]``, centred so that ``P0``
  stays the mean RSSI at 1 m. With ``J ~ Poisson(n K)`` (the chi-square mixture),
  ``E[ln Y] = ln 2 + E[psi(n + J)]`` and ``Var[ln Y] = E[psi'(n + J)] + Var[psi(n + J)]``.

The receiver quantizes to ``resolution_db`` (0.5 dB, as base-station firmware reports),
hears only readings at or above ``threshold_dbm``; a heard reading is an outlier with
probability ``p_outlier`` (off by ``+-outlier_db * U(0.5, 1.5)``, re-quantized, dropped if
then below the threshold) and is lost with probability ``p_missing``.

Two shortcuts keep city-scale runs affordable, both with negligible effect:

- only the sensors within their cut-off range are evaluated: beyond
  ``10^((P0_s + o_s - threshold + z sqrt(sigma_shad^2 + sigma_F^2)) / (10 gamma))`` a
  reading is heard with probability below ``Q(z)`` (``z = range_sigmas = 4``: 3e-5), and a
  sensor entering the evaluated set starts from its stationary shadowing;
- fading and the receiver are drawn only for readings whose mean plus shadowing is within
  ``fading_margin_db`` (the 1 - 1e-12 quantile of ``F``) plus half a quantization step of
  the threshold; the others cannot be heard.

Sensor-to-sensor surveys (channel self-calibration) use the same model at ground level
(``h = 0``): shadowing is static and reciprocal per link, fading independent per round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree
from scipy.special import digamma, polygamma
from scipy.stats import chi2, ncx2, poisson

from shared.arrays import FloatArray, IntArray
from shared.site import Site

__all__ = [
    "Fading",
    "PathSampler",
    "RadioChannel",
    "RadioField",
    "SurveyResult",
    "survey",
]

Fading = Literal["none", "rician", "rayleigh"]

_DB = 10.0 / math.log(10.0)
_MAX_EXP = 600.0  # keep exp(D / d_corr) far from overflow
_MAX_STEP = 50.0  # a jump of more than 50 d_corr decorrelates completely anyway


@lru_cache(maxsize=64)
def _fading_moments_db(kind: str, k_linear: float, n: int) -> tuple[float, float]:
    """Mean and standard deviation of ``10 log10 G`` (see the module docstring)."""
    if kind == "none":
        return 0.0, 0.0
    lam = n * (k_linear if kind == "rician" else 0.0)
    j = np.arange(0, int(lam + 12.0 * math.sqrt(lam) + 40.0))
    w = poisson.pmf(j, lam) if lam > 0 else (j == 0).astype(float)
    w = w / w.sum()
    psi = digamma(n + j)
    mean_ln = math.log(2.0) + float(w @ psi)
    var_ln = float(w @ polygamma(1, n + j)) + float(w @ (psi - w @ psi) ** 2)
    k = k_linear if kind == "rician" else 0.0
    return _DB * (mean_ln - math.log(2.0 * n * (k + 1.0))), _DB * math.sqrt(var_ln)


@lru_cache(maxsize=64)
def _fading_tail_db(kind: str, k_linear: float, n: int) -> float:
    """The 1 - 1e-12 quantile of the centred fading ``F``, dB."""
    if kind == "none":
        return 0.0
    k = k_linear if kind == "rician" else 0.0
    y = float(chi2.isf(1e-12, 2 * n) if k == 0 else ncx2.isf(1e-12, 2 * n, 2 * n * k))
    return _DB * math.log(y / (2.0 * n * (k + 1.0))) - _fading_moments_db(kind, k_linear, n)[0]


@dataclass(frozen=True)
class RadioChannel:
    """Channel parameters; the defaults are the field channel of the reference study."""

    p0_dbm: float = -40.0
    gamma: float = 2.7
    shadowing_db: float = 5.0
    shadowing_corr_m: float = 5.0  # 0: independent from sample to sample
    offset_sigma_db: float = 2.0
    antenna_height_m: float = 1.5
    fading: Fading = "rician"
    rician_k_db: float = 10.0  # light fading
    fading_samples: int = 4  # packets averaged per listening window
    p_missing: float = 0.10
    p_outlier: float = 0.002
    outlier_db: float = 20.0
    threshold_dbm: float = -95.0
    resolution_db: float = 0.5  # 0: no quantization
    reference_m: float = 1.0  # distances are clipped below this
    range_sigmas: float = 4.0

    def __post_init__(self) -> None:
        checks = {
            "gamma": self.gamma > 0,
            "shadowing_db": self.shadowing_db >= 0,
            "shadowing_corr_m": self.shadowing_corr_m >= 0,
            "offset_sigma_db": self.offset_sigma_db >= 0,
            "antenna_height_m": self.antenna_height_m >= 0,
            "fading": self.fading in ("none", "rician", "rayleigh"),
            "fading_samples": self.fading_samples >= 1,
            "p_missing": 0 <= self.p_missing < 1,
            "p_outlier": 0 <= self.p_outlier <= 1,
            "outlier_db": self.outlier_db >= 0,
            "resolution_db": self.resolution_db >= 0,
            "reference_m": self.reference_m > 0,
            "range_sigmas": self.range_sigmas > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid channel parameter(s): {', '.join(bad)}")

    @classmethod
    def from_site(cls, site: Site, **overrides: Any) -> RadioChannel:
        """The site's configured channel, the other parameters at their defaults."""
        c = site.channel
        base = cls(
            p0_dbm=c.p0_dbm,
            gamma=c.gamma,
            shadowing_db=c.shadowing_db,
            antenna_height_m=c.antenna_height_m,
        )
        return replace(base, **overrides)

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def fading_mean_db(self) -> float:
        """``E[10 log10 G]``, the bias removed from the fading term (<= 0)."""
        return _fading_moments_db(self.fading, 10 ** (self.rician_k_db / 10), self.fading_samples)[
            0
        ]

    @property
    def fading_std_db(self) -> float:
        return _fading_moments_db(self.fading, 10 ** (self.rician_k_db / 10), self.fading_samples)[
            1
        ]

    def mean_rssi_dbm(
        self, distance_m: npt.ArrayLike, p0_dbm: npt.ArrayLike | None = None
    ) -> FloatArray:
        """``P0 - 10 gamma log10(d)``, ``d`` the 3-D distance clipped at ``reference_m``."""
        d = np.maximum(np.asarray(distance_m, dtype=float), self.reference_m)
        p0 = self.p0_dbm if p0_dbm is None else np.asarray(p0_dbm, dtype=float)
        return np.asarray(p0 - 10.0 * self.gamma * np.log10(d), dtype=float)

    def cutoff_range_m(self, p0_max_dbm: float, height_m: float | None = None) -> float:
        """Horizontal range beyond which a reading is heard with probability < Q(z)."""
        return float(self.cutoff_ranges_m(np.array([p0_max_dbm]), height_m)[0])

    def cutoff_ranges_m(self, p0_dbm: npt.ArrayLike, height_m: float | None = None) -> FloatArray:
        """``cutoff_range_m`` for each transmitter P0 (inf without a useful threshold)."""
        h = self.antenna_height_m if height_m is None else height_m
        sigma = math.hypot(self.shadowing_db, self.fading_std_db)
        margin = np.asarray(p0_dbm, dtype=float) - self.threshold_dbm + self.range_sigmas * sigma
        exponent = margin / (10.0 * self.gamma)
        with np.errstate(over="ignore"):
            d = np.where(exponent > 100, np.inf, 10.0 ** np.minimum(exponent, 100))
        return np.asarray(np.sqrt(np.maximum(d * d - h * h, 0.0)) + self.reference_m, dtype=float)

    @property
    def fading_margin_db(self) -> float:
        """Centred fading exceeded with probability below 1e-12: below the threshold by
        more than this (and half a quantization step), a reading cannot be heard."""
        return _fading_tail_db(self.fading, 10 ** (self.rician_k_db / 10), self.fading_samples)

    def fading_db(self, rng: np.random.Generator, shape: tuple[int, ...]) -> FloatArray:
        """Centred window-averaged fading, dB."""
        if self.fading == "none":
            return np.zeros(shape)
        n = self.fading_samples
        if self.fading == "rayleigh":
            g = rng.chisquare(2 * n, shape) / (2 * n)
        else:
            k = 10 ** (self.rician_k_db / 10)
            g = rng.noncentral_chisquare(2 * n, 2 * n * k, shape) / (2 * n * (k + 1.0))
        return np.asarray(_DB * np.log(g) - self.fading_mean_db, dtype=float)

    def quantize(self, rssi_dbm: FloatArray) -> FloatArray:
        if self.resolution_db <= 0:
            return rssi_dbm
        q = self.resolution_db
        return np.asarray(np.round(rssi_dbm / q) * q, dtype=float)

    def receive(self, rssi_dbm: FloatArray, rng: np.random.Generator) -> FloatArray:
        """Quantize, threshold, corrupt and lose readings: the reported RSSI, NaN if unheard.

        Random draws: one uniform per reading (outliers), one per outlier for the sign and
        one for the size, one uniform per reading (missing).
        """
        q = self.quantize(rssi_dbm)
        heard = q >= self.threshold_dbm
        u = rng.random(q.shape)
        hit = heard & (u < self.p_outlier)
        n_hit = int(hit.sum())
        if n_hit:
            sign = np.where(rng.random(n_hit) < 0.5, -1.0, 1.0)
            size = rng.uniform(0.5, 1.5, n_hit) * self.outlier_db
            q = q.copy()
            q[hit] = self.quantize(rssi_dbm[hit] + sign * size)
            heard = q >= self.threshold_dbm
        lost = rng.random(q.shape) < self.p_missing
        return np.where(heard & ~lost, q, np.nan)


@dataclass(frozen=True, eq=False)
class RadioField:
    """One scenario's draw of the channel: true per-sensor P0 (with offsets) and geometry."""

    channel: RadioChannel
    sensor_xy: FloatArray
    p0_dbm: FloatArray  # true P0 of each sensor, offset included
    offsets_db: FloatArray
    ranges_m: FloatArray  # (n,) cut-off range of each sensor
    tree: cKDTree = field(repr=False)

    @classmethod
    def draw(
        cls,
        channel: RadioChannel,
        sensor_xy: npt.ArrayLike,
        rng: np.random.Generator,
        base_p0_dbm: npt.ArrayLike | None = None,
    ) -> RadioField:
        """Draw the per-sensor offsets ``o_s ~ N(0, offset_sigma_db^2)``."""
        xy = np.asarray(sensor_xy, dtype=float).reshape(-1, 2)
        n = len(xy)
        base = (
            np.full(n, channel.p0_dbm)
            if base_p0_dbm is None
            else np.broadcast_to(np.asarray(base_p0_dbm, dtype=float), (n,))
        )
        offsets = channel.offset_sigma_db * rng.standard_normal(n)
        p0 = base + offsets
        return cls(channel, xy, p0, offsets, channel.cutoff_ranges_m(p0), cKDTree(xy))

    @classmethod
    def for_site(cls, site: Site, channel: RadioChannel, rng: np.random.Generator) -> RadioField:
        """Sensors of ``site``; a sensor's own configured P0 replaces the channel's."""
        base = np.array(
            [channel.p0_dbm if s.p0_dbm is None else s.p0_dbm for s in site.sensors], dtype=float
        )
        return cls.draw(channel, site.sensor_xy, rng, base)

    @property
    def range_m(self) -> float:
        """The largest cut-off range of any sensor."""
        return float(self.ranges_m.max()) if len(self.ranges_m) else 0.0

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_xy)

    def path_sampler(self, rng: np.random.Generator) -> PathSampler:
        return PathSampler(self, rng)


def _ar1_path(
    x_prev: FloatArray, step_m: FloatArray, e: FloatArray, sigma: float, corr_m: float
) -> FloatArray:
    """AR(1)-in-distance shadowing for ``len(step_m)`` samples (closed form, chunked)."""
    if corr_m <= 0:
        return sigma * e
    dd = np.minimum(np.maximum(step_m, 0.0) / corr_m, _MAX_STEP)
    b = sigma * np.sqrt(-np.expm1(-2.0 * dd))
    out = np.empty_like(e)
    start, n = 0, len(dd)
    while start < n:
        cum = np.cumsum(dd[start:])
        stop = start + max(1, int(np.searchsorted(cum, _MAX_EXP, side="right")))
        cum = cum[: stop - start]
        acc = np.cumsum((b[start:stop] * np.exp(cum))[:, None] * e[start:stop], axis=0)
        out[start:stop] = np.exp(-cum)[:, None] * (x_prev[None, :] + acc)
        x_prev = out[stop - 1]
        start = stop
    return out


class PathSampler:
    """RSSI along one vehicle's path; keeps the shadowing state from call to call.

    Each call takes the next block of samples, in time order. Only the sensors within
    their cut-off range of the block's points are evaluated; a sensor entering that set
    starts from its stationary distribution. (Splitting long blocks into tighter stretches
    was measured slower: the neighbour queries cost more than the elements saved.)
    """

    def __init__(self, radio: RadioField, rng: np.random.Generator) -> None:
        self.field = radio
        self._rng = rng
        self._idx = np.zeros(0, dtype=np.int64)
        self._val = np.zeros(0)
        self._last_distance: float | None = None

    def candidates(self, xy: FloatArray) -> IntArray:
        """Sorted indices of the sensors within range of any of the points ``xy``."""
        f = self.field
        if f.n_sensors == 0 or len(xy) == 0:
            return np.zeros(0, dtype=np.int64)
        if not math.isfinite(f.range_m):
            return np.arange(f.n_sensors, dtype=np.int64)
        c = xy.mean(axis=0)
        spread = float(np.sqrt(((xy - c) ** 2).sum(axis=1)).max())
        found = f.tree.query_ball_point(c, f.range_m + spread, return_sorted=True)
        idx = np.fromiter(found, dtype=np.int64, count=len(found))
        near = np.hypot(*(f.sensor_xy[idx] - c).T) <= f.ranges_m[idx] + spread
        out: IntArray = idx[near]
        return out

    def sample(self, xy: npt.ArrayLike, distance_m: npt.ArrayLike) -> tuple[IntArray, FloatArray]:
        """``(sensor indices (m,), rssi_dbm (B, m))`` for positions ``xy`` (B, 2).

        ``distance_m`` (B,) is the cumulative path length at each sample (it drives the
        shadowing correlation); unheard readings are NaN.
        """
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        dist = np.asarray(distance_m, dtype=float).reshape(-1)
        f, ch, rng = self.field, self.field.channel, self._rng
        idx = self.candidates(p)
        m, n = len(idx), len(p)
        if n == 0:
            return idx, np.zeros((0, m))
        # shadowing: carry the state of sensors seen in the previous call
        prev = np.full(m, np.nan)
        if len(self._idx) and m:
            pos = np.minimum(np.searchsorted(self._idx, idx), len(self._idx) - 1)
            keep = self._idx[pos] == idx
            prev[keep] = self._val[pos[keep]]
        fresh = np.isnan(prev)
        prev[fresh] = ch.shadowing_db * rng.standard_normal(int(fresh.sum()))
        last = dist[0] if self._last_distance is None else self._last_distance
        steps = np.diff(np.concatenate([[last], dist]))
        shadow = _ar1_path(
            prev, steps, rng.standard_normal((n, m)), ch.shadowing_db, ch.shadowing_corr_m
        )
        self._idx, self._val, self._last_distance = idx, shadow[-1].copy(), float(dist[-1])
        # path loss at the 3-D distance
        s_xy = f.sensor_xy[idx]
        dx = p[:, 0:1] - s_xy[:, 0]
        dy = p[:, 1:2] - s_xy[:, 1]
        d2 = np.maximum(dx * dx + dy * dy + ch.antenna_height_m**2, ch.reference_m**2)
        mean = f.p0_dbm[idx] - 5.0 * ch.gamma * np.log10(d2) + shadow
        # fading and reception only where a reading can reach the threshold
        reach = mean >= ch.threshold_dbm - ch.resolution_db / 2 - ch.fading_margin_db
        out = np.full((n, m), np.nan)
        k = int(np.count_nonzero(reach))
        out[reach] = ch.receive(mean[reach] + ch.fading_db(rng, (k,)), rng)
        return idx, out


@dataclass(frozen=True)
class SurveyResult:
    """RSSI of sensor-to-sensor links over ``K`` rounds: ``rssi_dbm[k, i]`` for link ``i``."""

    tx: IntArray  # (m,) transmitting sensor
    rx: IntArray  # (m,) receiving sensor
    distance_m: FloatArray  # (m,)
    rssi_dbm: FloatArray  # (K, m), NaN if unheard
    n_sensors: int

    def dense(self) -> FloatArray:
        """``(K, n, n)`` with ``[k, tx, rx]``; NaN on the diagonal and for unheard links."""
        out = np.full((self.rssi_dbm.shape[0], self.n_sensors, self.n_sensors), np.nan)
        out[:, self.tx, self.rx] = self.rssi_dbm
        return out


def survey(
    radio: RadioField, rounds: int, rng: np.random.Generator, *, height_m: float = 0.0
) -> SurveyResult:
    """Every sensor listens to every other one within range, ``rounds`` times.

    The per-sensor offset is the transmitter's; shadowing is drawn once per link and is
    the same in both directions (reciprocity, static nodes); fading, outliers and losses
    are independent per round and direction.
    """
    if rounds < 1:
        raise ValueError("rounds must be >= 1")
    ch = radio.channel
    r = ch.cutoff_range_m(float(radio.p0_dbm.max()), height_m=height_m)
    if math.isfinite(r):
        pairs = radio.tree.query_pairs(r, output_type="ndarray")
    else:
        pairs = np.column_stack(np.triu_indices(radio.n_sensors, k=1))
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    tx = np.concatenate([pairs[:, 0], pairs[:, 1]]).astype(np.int64)
    rx = np.concatenate([pairs[:, 1], pairs[:, 0]]).astype(np.int64)
    dist = np.linalg.norm(radio.sensor_xy[tx] - radio.sensor_xy[rx], axis=1)
    link_shadow = ch.shadowing_db * rng.standard_normal(len(pairs))
    shadow = np.concatenate([link_shadow, link_shadow])
    d3 = np.sqrt(dist**2 + height_m**2)
    mean = ch.mean_rssi_dbm(d3, radio.p0_dbm[tx]) + shadow
    raw = mean[None, :] + ch.fading_db(rng, (rounds, len(tx)))
    return SurveyResult(tx, rx, dist, ch.receive(raw, rng), radio.n_sensors)
