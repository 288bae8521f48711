"""Run a filter over a batch of independent Monte Carlo runs at once, and tune it.

Every run is one slot of a ``BatchedIMM``: run ``r`` is stepped through its measurements
``z[r, k]`` (positions, m) at times ``t[k]``; a NaN measurement is a missed update. The
first valid measurement of a run initiates it (position from the measurement, velocity
zero with a wide prior). Parameters are chosen by grid search on tuning runs that are
never scored; the grid's parameter sets run side by side in one bank.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from services.tracking.filters import BatchedIMM, BatchedKF1D, IMMParams, initial_state
from shared.arrays import FloatArray

__all__ = [
    "BankRun",
    "ct_grid",
    "cv_grid",
    "imm_grid",
    "kf1d_grid",
    "rmse_of",
    "run_bank",
    "run_grid",
    "run_kf1d",
    "tune",
    "tune_kf1d",
]

MAX_SLOTS = 20_000  # slots of one bank in ``run_grid``


@dataclass(frozen=True)
class BankRun:
    """Filtered positions ``(R, K, 2)``, their covariances, NIS and mode probabilities."""

    xy: FloatArray
    vel: FloatArray
    P: FloatArray  # (R, K, 2, 2)
    nis: FloatArray  # (R, K), NaN where no update
    mu: FloatArray  # (R, K, m)


def run_bank(
    params: IMMParams,
    z: FloatArray,
    t_s: FloatArray,
    R: FloatArray,
    init_speed_sigma: float = 15.0,
    init_omega_sigma: float = 0.3,
) -> BankRun:
    """Filter every run of ``z (R, K, 2)`` with covariances ``R (R, K, 2, 2)``."""
    return run_grid([params], z, t_s, R, init_speed_sigma, init_omega_sigma)[0]


def run_grid(
    grid: Sequence[IMMParams],
    z: FloatArray,
    t_s: FloatArray,
    R: FloatArray,
    init_speed_sigma: float = 15.0,
    init_omega_sigma: float = 0.3,
) -> list[BankRun]:
    """``run_bank`` of every parameter set of ``grid`` over the same runs: the sets with the
    same models are stepped together in one bank, each on its own block of slots
    (``BatchedIMM.assign``), up to ``MAX_SLOTS`` slots a bank."""
    n_runs = z.shape[0]
    per_bank = max(1, MAX_SLOTS // n_runs)
    groups: dict[tuple[str, ...], list[int]] = {}
    for i, p in enumerate(grid):
        groups.setdefault(p.models, []).append(i)
    out: dict[int, BankRun] = {}
    for members in groups.values():
        for lo in range(0, len(members), per_bank):
            part = members[lo : lo + per_bank]
            runs = _run_block(
                [grid[i] for i in part], z, t_s, R, init_speed_sigma, init_omega_sigma
            )
            out.update(zip(part, runs, strict=True))
    return [out[i] for i in range(len(grid))]


def _run_block(
    block: Sequence[IMMParams],
    z: FloatArray,
    t_s: FloatArray,
    R: FloatArray,
    init_speed_sigma: float,
    init_omega_sigma: float,
) -> list[BankRun]:
    """The runs of ``z`` once for each parameter set of ``block`` (all of the same models),
    in one bank: set ``b`` filters slots ``b R .. (b + 1) R - 1``."""
    n_sets = len(block)
    n_runs, n_steps, _ = z.shape
    valid1 = np.all(np.isfinite(z), axis=2)
    first = np.argmax(valid1, axis=1)
    if not np.all(valid1[np.arange(n_runs), first]):
        raise ValueError("every run needs at least one valid measurement")
    if np.any(first != first[0]):
        raise ValueError("runs must start on the same step")
    z = np.tile(z, (n_sets, 1, 1))
    R = np.tile(R, (n_sets, 1, 1, 1))
    valid = np.tile(valid1, (n_sets, 1))
    n = n_sets * n_runs
    bank = BatchedIMM(block[0], capacity=n)
    idx = bank.allocate(n)
    for b, params in enumerate(block[1:], start=1):
        bank.assign(idx[b * n_runs : (b + 1) * n_runs], params)
    m = len(block[0].models)
    xy = np.full((n, n_steps, 2), np.nan)
    vel = np.full((n, n_steps, 2), np.nan)
    P = np.full((n, n_steps, 2, 2), np.nan)
    nis = np.full((n, n_steps), np.nan)
    mu = np.full((n, n_steps, m), np.nan)
    # runs start together: step 0 initiates on the first measurement of each run
    start = int(first[0])
    x0, P0 = initial_state(z[:, start], R[:, start], init_speed_sigma, init_omega_sigma)
    bank.initiate(idx, x0, P0)
    last_t = t_s[start]

    def record(k: int) -> None:
        xs, Ps, mus = bank.estimate(idx)
        xy[:, k] = xs[:, [0, 2]]
        vel[:, k] = xs[:, [1, 3]]
        P[:, k] = Ps[:, [0, 2]][:, :, [0, 2]]
        mu[:, k] = mus

    record(start)
    for k in range(start + 1, n_steps):
        dt = np.full(n, t_s[k] - last_t)
        last_t = t_s[k]
        bank.predict(idx, dt)
        ok = valid[:, k]
        if np.all(ok):
            nis[:, k] = bank.update(idx, z[:, k], R[:, k])
        else:
            if np.any(ok):
                nis[ok, k] = bank.update(idx[ok], z[ok, k], R[ok, k])
            bank.skip(idx[~ok])
        record(k)
    rows = [slice(b * n_runs, (b + 1) * n_runs) for b in range(n_sets)]
    return [BankRun(xy[r], vel[r], P[r], nis[r], mu[r]) for r in rows]


def run_kf1d(
    sigma: float, s: FloatArray, t_s: FloatArray, r: FloatArray, init_speed_sigma: float = 15.0
) -> tuple[FloatArray, FloatArray]:
    """1-D KF along a road over ``s (R, K)`` with variances ``r (R, K)``; NaN = missed."""
    n_runs, n_steps = s.shape
    kf = BatchedKF1D(sigma, capacity=n_runs)
    idx = kf.allocate(n_runs)
    out = np.full((n_runs, n_steps), np.nan)
    var = np.full((n_runs, n_steps), np.nan)
    valid = np.isfinite(s)
    started = np.zeros(n_runs, dtype=bool)
    last_t = np.zeros(n_runs)
    for k in range(n_steps):
        ok = valid[:, k]
        new = ok & ~started
        if np.any(new):
            n = int(new.sum())
            x0 = np.column_stack([s[new, k], np.zeros(n)])
            P0 = np.zeros((n, 2, 2))
            P0[:, 0, 0] = r[new, k]
            P0[:, 1, 1] = init_speed_sigma**2
            kf.initiate(idx[new], x0, P0)
            started |= new
            last_t[new] = t_s[k]
        cont = started & ~new
        if np.any(cont):
            kf.predict(idx[cont], t_s[k] - last_t[cont])
            last_t[cont] = t_s[k]
            upd = cont & ok
            if np.any(upd):
                kf.update(idx[upd], s[upd, k], r[upd, k])
        if np.any(started):
            x, P = kf.estimate(idx[started])
            out[started, k] = x[:, 0]
            var[started, k] = P[:, 0, 0]
    return out, var


def rmse_of(xy: FloatArray, truth: FloatArray, skip: int = 0) -> float:
    """Root-mean-square 2-D position error over runs and steps (from step ``skip``)."""
    e2 = np.sum((xy[:, skip:] - truth[:, skip:]) ** 2, axis=-1)
    return float(np.sqrt(np.nanmean(e2)))


def tune(
    grid: Iterable[IMMParams],
    z: FloatArray,
    t_s: FloatArray,
    R: FloatArray,
    truth: FloatArray,
    skip: int = 1,
) -> tuple[IMMParams, float, int]:
    """The parameters of ``grid`` with the lowest RMSE on the (tuning) runs given."""
    best: tuple[IMMParams, float] | None = None
    grid = list(grid)
    n = len(grid)
    for params, run in zip(grid, run_grid(grid, z, t_s, R), strict=True):
        score = rmse_of(run.xy, truth, skip)
        if np.isfinite(score) and (best is None or score < best[1]):
            best = (params, score)
    if best is None:
        raise ValueError("no finite score in the grid")
    return best[0], best[1], n


def tune_kf1d(
    sigmas: Sequence[float], s: FloatArray, t_s: FloatArray, r: FloatArray, truth_s: FloatArray
) -> tuple[float, float]:
    """The 1-D KF acceleration sigma with the lowest along-road RMSE on tuning runs."""
    scores = []
    for sigma in sigmas:
        est, _ = run_kf1d(sigma, s, t_s, r)
        scores.append(float(np.sqrt(np.nanmean((est - truth_s) ** 2))))
    i = int(np.nanargmin(scores))
    return float(sigmas[i]), scores[i]


def cv_grid(
    sigmas: Sequence[float] = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0),
) -> list[IMMParams]:
    return [IMMParams.single("cv", sigma_cv_mps2=s) for s in sigmas]


def ct_grid(
    accels: Sequence[float] = (0.03, 0.1, 0.2, 0.5, 1.0),
    omegas: Sequence[float] = (0.001, 0.003, 0.01, 0.02, 0.05, 0.1),
) -> list[IMMParams]:
    return [
        IMMParams.single("ct", sigma_ct_mps2=a, sigma_omega_radps2=w)
        for a, w in itertools.product(accels, omegas)
    ]


def imm_grid(
    cv: Sequence[float] = (0.03, 0.1, 0.3),
    ct: Sequence[float] = (0.03, 0.1, 0.3, 1.0),
    omegas: Sequence[float] = (0.003, 0.01, 0.03, 0.1),
    stays: Sequence[tuple[float, float]] = ((0.95, 0.90), (0.98, 0.95), (0.99, 0.99), (0.9, 0.9)),
    turns: Sequence[Sequence[float]] = ((),),
) -> list[IMMParams]:
    """``IMMParams.with_turns`` for each combination: CV and the CT EKF, plus the fixed-rate
    pairs of each entry of ``turns``; ``stays`` are (CV, CT) probabilities of staying."""
    return [
        IMMParams.with_turns(
            tuple(rates),
            stay_cv=p,
            stay_ct=q,
            sigma_cv_mps2=a,
            sigma_ct_mps2=b,
            sigma_omega_radps2=w,
        )
        for rates, a, b, w, (p, q) in itertools.product(turns, cv, ct, omegas, stays)
    ]


def kf1d_grid() -> list[float]:
    return [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.8, 1.2, 2.0, 3.0]
