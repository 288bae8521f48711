"""Free spaces ahead: the place's profile plus its recent deviation, carried forward and faded.

For a place, an origin ``o`` (the slot of its last usable count, at most ``max_age_slots``
before now) and a target ``tau = o + s`` (``s`` slots ahead), the forecast is

    y(tau) = P(tau) + c1 * d(o) + c2 * dbar(o) + c3 * (P(tau) - P0(o)) + c0

with ``P0(o)`` the profile of the origin's slot (``services.forecast.profile``), ``P(tau)``
the profile of the target as built at the start of the current day, ``d(o) = u(o) - P0(o)``
the deviation of the usable count ``u`` from its profile, and ``dbar(o)`` the mean deviation
over the last ``trend_slots`` slots (2 h) that had a usable count. The coefficients
``c = (c1, c2, c3, c0)`` belong to a place, a step ``s`` and a local time-of-day block of
the origin (``blocks``: six of four hours). They are fitted by least absolute deviations
(iteratively reweighted least squares) on every ``origin_stride``-th origin of the history
that has a usable count, against the targets valid in hindsight (``FaultReport.valid``), so
faults are neither inputs nor targets. ``c1 = 1, c3 = -1`` and the rest zero is persistence,
``c = 0`` the profile alone: the fit learns, for each hour and each horizon, how much of a
deviation lasts and how far to trust the profile's change.

The 80 % interval adds to the forecast the 10 % and 90 % quantiles of the fit's residuals in
the same group. Everything is clipped to ``[0, capacity]``, with ``lo <= pred <= hi``.

A count that is missing or flagged at the origin is replaced by the last usable one up to
``max_age_slots`` (2 h) old, forecast ``age + k`` slots ahead of it. A place without one
(its feed is down, stuck or faulty) is forecast by its profile ``P(tau)``, with the interval
of the profile's own residuals (per place and block of the target), which is wider. A group
with fewer than ``min_samples`` training pairs takes the place's fit over all blocks, a place
with too few the fit of every place together in units of capacity; a place never seen
usable has half its capacity as its profile.

``Forecaster`` is the online form: built from a history, fed one slot at a time (``update``:
fault flags, profile and deviations move on with every slot, the profile tables are rebuilt
at each local midnight), asked at any time for the forecasts from its last slot
(``forecast``). The coefficients are those of the last fit (``replace_model`` swaps in a
newer one). It is never given a count after its last slot, so a forecast cannot depend on
one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from services.forecast.data import CarparkData, ForecastDataError
from services.forecast.faults import FaultMonitor, FaultRules, detect_faults
from services.forecast.profile import ProfileConfig, ProfileTracker, profile_series
from services.forecast.timeline import LocalClock, Region

__all__ = ["Forecast", "ForecastModel", "Forecaster", "ModelConfig", "fit"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

N_FEATURES = 4  # d, dbar, P(tau) - P0(o), 1


@dataclass(frozen=True)
class ModelConfig:
    """The model's settings (see the module docstring)."""

    profile: ProfileConfig = field(default_factory=ProfileConfig)
    faults: FaultRules = field(default_factory=FaultRules)
    blocks: int = 6
    trend_slots: int = 8
    max_age_slots: int = 8
    coverage: float = 0.8
    min_samples: int = 200
    lad_iterations: int = 5
    origin_stride: int = 2
    train_days: int | None = None


@dataclass(frozen=True, eq=False)
class ForecastModel:
    """A fitted model: coefficients and residual quantiles per place, step and block."""

    config: ModelConfig
    region: Region
    place_ids: tuple[str, ...]
    capacity: FloatArray
    step_s: int
    coef: FloatArray  # (P, steps, blocks, N_FEATURES), step s at index s - 1
    q_lo: FloatArray  # (P, steps, blocks)
    q_hi: FloatArray
    profile_lo: FloatArray  # (P, blocks), by the target's block
    profile_hi: FloatArray
    fitted_until: np.datetime64

    @property
    def steps(self) -> int:
        return int(self.coef.shape[1])

    def block_of(self, tod: IntArray, slots_per_day: int) -> IntArray:
        return (np.asarray(tod) * self.config.blocks) // slots_per_day


def design(dev: FloatArray, dev_mean: FloatArray, profile_change: FloatArray) -> FloatArray:
    """The regressors ``(d, dbar, P(tau) - P0(o), 1)`` stacked on a last axis."""
    return np.stack([dev, dev_mean, profile_change, np.ones_like(dev)], axis=-1)


def _trend(dev: FloatArray, window: int) -> FloatArray:
    """The mean of the usable deviations over the last ``window`` slots, at each slot."""
    n = dev.shape[0]
    total = np.zeros_like(dev)
    count = np.zeros_like(dev)
    for lag in range(window):
        shifted = np.full_like(dev, np.nan)
        shifted[lag:] = dev[: n - lag]
        ok = np.isfinite(shifted)
        total += np.where(ok, shifted, 0.0)
        count += ok
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _lad(
    X: FloatArray, y: FloatArray, mask: BoolArray, iterations: int, floor: FloatArray
) -> FloatArray:
    """Least absolute deviations of ``y ~ X`` for each column group: ``X`` is ``(n, g, k)``,
    ``y`` and ``mask`` ``(n, g)``; returns ``(g, k)``. ``floor`` bounds the weights."""
    Xg = np.ascontiguousarray(np.where(mask[..., None], X, 0.0).transpose(1, 0, 2))  # (g, n, k)
    yg = np.ascontiguousarray(np.where(mask, y, 0.0).T)  # (g, n)
    mg = np.ascontiguousarray(mask.T).astype(float)
    w = mg
    ridge = 1e-6 * np.eye(X.shape[-1])
    coef = np.zeros((Xg.shape[0], Xg.shape[2]))
    floor_g = np.broadcast_to(np.asarray(floor, dtype=float), (Xg.shape[0],))[:, None]
    for _ in range(iterations):
        Xw = Xg * w[..., None]
        gram = Xw.transpose(0, 2, 1) @ Xg + ridge
        rhs = (Xw.transpose(0, 2, 1) @ yg[..., None])[..., 0]
        coef = np.linalg.solve(gram, rhs[..., None])[..., 0]
        resid = yg - (Xg @ coef[..., None])[..., 0]
        w = mg / np.maximum(np.abs(resid), floor_g)
    return coef


def _quantiles(values: FloatArray, levels: tuple[float, float]) -> tuple[float, float]:
    lo, hi = np.quantile(values, levels)
    return float(min(lo, 0.0)), float(max(hi, 0.0))


def fit(
    data: CarparkData,
    config: ModelConfig | None = None,
    region: Region | None = None,
    steps: int = 16,
) -> ForecastModel:
    """The model fitted on every slot of ``data``, for 1 .. ``steps`` slots ahead of an
    origin (a forecast ``k`` slots ahead from a count ``a`` slots old needs ``k + a``)."""
    config = config or ModelConfig()
    region = region or Region()
    clock = LocalClock(region, data.step_s)
    if not 1 <= steps <= clock.slots_per_day:
        raise ValueError(f"steps must be 1 .. {clock.slots_per_day}")
    if data.n_slots < 2 * clock.slots_per_day:
        raise ForecastDataError("at least two days of history are needed to fit")
    report = detect_faults(data, region, config.faults)
    usable = np.where(report.usable, data.free, np.nan)
    target = np.where(report.valid, data.free, np.nan)
    day, tod = clock.locate_slots(data.slots)
    p0, p1 = profile_series(usable, day, tod, clock, data.capacity, config.profile)
    dev = usable - p0
    dev_mean = _trend(dev, config.trend_slots)
    block = (tod * config.blocks) // clock.slots_per_day
    cap = data.capacity
    n_places, n_blocks = data.n_places, config.blocks
    levels = ((1 - config.coverage) / 2, (1 + config.coverage) / 2)

    coef = np.zeros((n_places, steps, n_blocks, N_FEATURES))
    q_lo = np.zeros((n_places, steps, n_blocks))
    q_hi = np.zeros((n_places, steps, n_blocks))
    first = (
        0 if config.train_days is None else data.n_slots - config.train_days * clock.slots_per_day
    )
    for s in range(1, steps + 1):
        o = np.arange(max(first, 0), data.n_slots - s, config.origin_stride)
        tau = o + s
        ahead = (day[tau] - day[o])[:, None]
        pt = np.where(ahead == 0, p0[tau], np.where(ahead == 1, p1[tau], np.nan))
        X = design(dev[o], dev_mean[o], pt - p0[o])
        y = target[tau] - pt
        ok = np.isfinite(X).all(axis=-1) & np.isfinite(y)
        blk = block[o]
        c_s, lo_s, hi_s = _fit_step(X, y, ok, blk, pt, target[tau], cap, config, levels)
        coef[:, s - 1], q_lo[:, s - 1], q_hi[:, s - 1] = c_s, lo_s, hi_s

    profile_lo, profile_hi = _profile_quantiles(target - p0, block, cap, config, levels)
    return ForecastModel(
        config=config,
        region=region,
        place_ids=data.place_ids,
        capacity=cap.copy(),
        step_s=data.step_s,
        coef=coef,
        q_lo=q_lo,
        q_hi=q_hi,
        profile_lo=profile_lo,
        profile_hi=profile_hi,
        fitted_until=data.slots[-1] + np.timedelta64(data.step_s, "s"),
    )


def _fit_step(
    X: FloatArray,
    y: FloatArray,
    ok: BoolArray,
    blk: IntArray,
    pt: FloatArray,
    truth: FloatArray,
    cap: FloatArray,
    config: ModelConfig,
    levels: tuple[float, float],
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Coefficients and residual quantiles of one step: ``(P, blocks, ...)``."""
    n_places, n_blocks = X.shape[1], config.blocks
    iters, need = config.lad_iterations, config.min_samples
    # every place together, in units of capacity: the last resort
    scale = np.stack([cap, cap, cap, np.ones_like(cap)], axis=-1)  # (P, k)
    thin = slice(None, None, 4)
    pooled = _lad(
        (X[thin] / scale).reshape(-1, 1, N_FEATURES),
        (y[thin] / cap).reshape(-1, 1),
        ok[thin].reshape(-1, 1),
        iters,
        np.array([0.005]),
    )[0]
    pooled_coef = np.broadcast_to(pooled, (n_places, N_FEATURES)) * np.stack(
        [np.ones_like(cap)] * 3 + [cap], axis=-1
    )
    floor = np.maximum(1.0, 0.005 * cap)
    place_coef = _lad(X, y, ok, iters, floor)
    place_coef = np.where((ok.sum(axis=0) >= need)[:, None], place_coef, pooled_coef)

    coef = np.empty((n_places, n_blocks, N_FEATURES))
    for b in range(n_blocks):
        rows = blk == b
        Xb, yb, okb = X[rows], y[rows], ok[rows]
        fitted = _lad(Xb, yb, okb, iters, floor)
        coef[:, b] = np.where((okb.sum(axis=0) >= need)[:, None], fitted, place_coef)

    c_rows = coef[:, blk].transpose(1, 0, 2)  # (n, P, k)
    pred = np.clip(pt + np.einsum("npk,npk->np", np.where(ok[..., None], X, 0.0), c_rows), 0, cap)
    resid = truth - pred
    pooled_q = _quantiles((resid / cap)[ok], levels) if ok.any() else (-0.2, 0.2)
    q_lo = np.empty((n_places, n_blocks))
    q_hi = np.empty((n_places, n_blocks))
    for p in range(n_places):
        place_ok = ok[:, p]
        place_q = (
            _quantiles(resid[place_ok, p], levels)
            if place_ok.sum() >= need
            else (pooled_q[0] * cap[p], pooled_q[1] * cap[p])
        )
        for b in range(n_blocks):
            m = place_ok & (blk == b)
            q_lo[p, b], q_hi[p, b] = _quantiles(resid[m, p], levels) if m.sum() >= need else place_q
    return coef, q_lo, q_hi


def _profile_quantiles(
    resid: FloatArray,
    block: IntArray,
    cap: FloatArray,
    config: ModelConfig,
    levels: tuple[float, float],
) -> tuple[FloatArray, FloatArray]:
    """Quantiles of ``count - P0`` per place and block (the feed-down interval)."""
    n_places, n_blocks = resid.shape[1], config.blocks
    ok = np.isfinite(resid)
    pooled = _quantiles((resid / cap)[ok], levels) if ok.any() else (-0.5, 0.5)
    lo = np.empty((n_places, n_blocks))
    hi = np.empty((n_places, n_blocks))
    for p in range(n_places):
        for b in range(n_blocks):
            m = ok[:, p] & (block == b)
            if m.sum() >= config.min_samples:
                lo[p, b], hi[p, b] = _quantiles(resid[m, p], levels)
            else:
                lo[p, b], hi[p, b] = pooled[0] * cap[p], pooled[1] * cap[p]
    return lo, hi


@dataclass(frozen=True, eq=False)
class Forecast:
    """Forecasts from one origin: ``(horizons, places)`` arrays; ``basis`` is 0 where the
    count at the origin was usable, 1 where an older one (up to ``max_age_slots``) was used,
    2 where the profile alone was."""

    origin: np.datetime64
    horizons_min: tuple[int, ...]
    pred: FloatArray
    lo: FloatArray
    hi: FloatArray
    basis: IntArray


class Forecaster:
    """The model online: built from a history, pushed one slot at a time."""

    def __init__(self, model: ForecastModel, history: CarparkData) -> None:
        if history.place_ids != model.place_ids or history.step_s != model.step_s:
            raise ForecastDataError("the history's places or step differ from the model's")
        self.model = model
        config = model.config
        self.clock = LocalClock(model.region, model.step_s)
        self.capacity = model.capacity
        self._night = config.faults.night_hours
        self.monitor, flags = FaultMonitor.resume(history, model.region, config.faults)
        usable = np.where(flags == 0, history.free, np.nan)
        day, tod = self.clock.locate_slots(history.slots)
        lookback = 7 * (config.profile.days + 4)
        first = int(np.searchsorted(day, day[-1] - lookback))
        self.tracker = ProfileTracker(config.profile, self.clock, model.capacity)
        size = config.trend_slots + config.max_age_slots
        self._u = np.full((size, history.n_places), np.nan)
        self._p0 = np.full((size, history.n_places), np.nan)
        self._tod = np.zeros(size, dtype=np.int64)
        for i in range(first, history.n_slots):
            p0, _ = self.tracker.push(usable[i], int(day[i]), int(tod[i]))
            if i >= history.n_slots - size:
                self._keep(usable[i], p0, int(tod[i]))
        self.slot = history.slots[-1]

    def _keep(self, usable: FloatArray, p0: FloatArray, tod: int) -> None:
        """The last slots' usable counts, profiles and times of day, oldest first."""
        self._u[:-1] = self._u[1:]
        self._p0[:-1] = self._p0[1:]
        self._tod[:-1] = self._tod[1:]
        self._u[-1], self._p0[-1], self._tod[-1] = usable, p0, tod

    def replace_model(self, model: ForecastModel) -> None:
        """Forecast with a newer fit of the same places and settings from now on."""
        same = model.place_ids == self.model.place_ids and model.config == self.model.config
        if not same or model.fitted_until > self.slot + np.timedelta64(model.step_s, "s"):
            raise ValueError("the model is not a fit of these places, or saw later slots")
        self.model = model

    def update(self, slot: np.datetime64, free: FloatArray) -> None:
        """The counts of the next slot (``slot`` must follow the last one)."""
        expected = self.slot + np.timedelta64(self.model.step_s, "s")
        if slot.astype("datetime64[s]") != expected:
            raise ForecastDataError(f"slot {slot} does not follow {self.slot}")
        day, tod = self.clock.locate(np.array([expected.astype(np.int64)]))
        per_h = 3600 // self.model.step_s
        night = self._night[0] * per_h <= int(tod[0]) < self._night[1] * per_h
        flags = self.monitor.step(np.asarray(free, dtype=float), night)
        usable = np.where(flags == 0, free, np.nan)
        p0, _ = self.tracker.push(usable, int(day[0]), int(tod[0]))
        self._keep(usable, p0, int(tod[0]))
        self.slot = expected

    def forecast(self, horizons_min: Sequence[int]) -> Forecast:
        """Forecasts for each horizon (minutes, a multiple of the step) from the last slot."""
        model, config = self.model, self.model.config
        step_min = model.step_s // 60
        ks = np.array([int(h) // step_min for h in horizons_min], dtype=np.int64)
        if any(h <= 0 or h % step_min for h in horizons_min):
            raise ValueError(f"horizons must be positive multiples of {step_min} min")
        if ks.max() + config.max_age_slots > model.steps:
            raise ValueError(
                f"the model reaches {(model.steps - config.max_age_slots) * step_min} min ahead"
            )
        n_places = len(self.capacity)
        spd = self.clock.slots_per_day
        origin_s = int(self.slot.astype(np.int64))
        t_day, t_tod = self.clock.locate(origin_s + ks * model.step_s)
        classes = self.clock.day_classes(t_day)
        pt = self.tracker.today[classes, t_tod]  # (H, P)

        size = len(self._u)
        recent = np.isfinite(self._u[size - 1 - config.max_age_slots :])
        has = recent.any(axis=0)
        last = np.where(has, size - 1 - np.argmax(recent[::-1], axis=0), size - 1)
        age = size - 1 - last
        dev = self._u - self._p0
        cols = np.arange(n_places)
        window = last[None, :] - np.arange(config.trend_slots)[:, None]
        around = dev[window, cols[None, :]]
        ok = np.isfinite(around)
        with np.errstate(invalid="ignore", divide="ignore"):
            dev_mean = np.where(ok.any(axis=0), np.where(ok, around, 0).sum(0) / ok.sum(0), np.nan)
        dev0 = dev[last, cols]
        p0_o = self._p0[last, cols]
        X = design(np.broadcast_to(dev0, pt.shape), np.broadcast_to(dev_mean, pt.shape), pt - p0_o)
        block_o = model.block_of(self._tod[last], spd)  # (P,)
        s_idx = ks[:, None] + age[None, :] - 1  # (H, P)
        c = model.coef[cols[None, :], s_idx, block_o[None, :]]  # (H, P, k)
        cap = self.capacity
        live = np.broadcast_to(has, pt.shape)
        raw = pt + np.einsum("hpk,hpk->hp", np.where(live[..., None], X, 0.0), c)
        pred = np.clip(np.where(live, raw, pt), 0, cap)
        block_t = model.block_of(t_tod, spd)  # (H,)
        lo_q = np.where(
            live, model.q_lo[cols[None, :], s_idx, block_o[None, :]], model.profile_lo[:, block_t].T
        )
        hi_q = np.where(
            live, model.q_hi[cols[None, :], s_idx, block_o[None, :]], model.profile_hi[:, block_t].T
        )
        lo = np.minimum(np.clip(pred + lo_q, 0, cap), pred)
        hi = np.maximum(np.clip(pred + hi_q, 0, cap), pred)
        basis = np.where(has, np.where(age == 0, 0, 1), 2)
        return Forecast(
            origin=self.slot,
            horizons_min=tuple(int(h) for h in horizons_min),
            pred=pred,
            lo=lo,
            hi=hi,
            basis=np.broadcast_to(basis, pt.shape).copy(),
        )
