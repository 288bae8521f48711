"""Speed of the batched IMM engine against the filterpy reference, per vehicle-step.

Both run the same synthetic traffic (``make_turning_scenario``): vehicles on coordinated-turn
trajectories whose turn rate switches between straight stretches and left and right turns,
measured every step with a per-measurement ``R``. One vehicle-step is one ``predict`` and one
``update`` of one vehicle (IMM CV/CT, default ``IMMParams``). The batched engine's time is
the best of a few repeats after a warm-up; the reference is timed on fewer steps at large
``N`` (it costs a few hundred microseconds per vehicle-step), at every ``N``. The batched
engine is timed twice: with the tracks in one contiguous range of slots (it then works in
place on views) and scattered over the slots in random order (it gathers and scatters).
Both implementations then run the same steps from the same start, and the largest
difference of their position estimates is reported.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from rich.console import Console
from rich.table import Table

from services.console import phase
from services.tracking.filters.imm import BatchedIMM
from services.tracking.filters.models import IMMParams, ct_transition_batch
from services.tracking.filters.reference import ReferenceBank
from shared.arrays import FloatArray

__all__ = ["TurningScenario", "make_turning_scenario", "run"]


@dataclass(frozen=True)
class TurningScenario:
    """Synthetic measurements of ``n`` turning vehicles over ``steps`` steps."""

    x0: FloatArray  # (n, 5) initial estimates
    P0: FloatArray  # (n, 5, 5)
    dt: FloatArray  # (steps, n), s
    z: FloatArray  # (steps, n, 2), m
    R: FloatArray  # (steps, n, 2, 2), m^2
    measured: npt.NDArray[np.bool_]  # (steps, n)
    truth: FloatArray  # (steps, n, 5) true state after each step


def make_turning_scenario(
    n: int,
    steps: int,
    seed: int = 0,
    *,
    p_miss: float = 0.0,
    p_zero_dt: float = 0.0,
    dt_range: tuple[float, float] = (0.5, 1.5),
) -> TurningScenario:
    """Vehicles at 3-12 m/s whose turn rate switches among 0 and +-0.05..0.4 rad/s."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(3.0, 12.0, n)
    heading = rng.uniform(-np.pi, np.pi, n)
    x = np.column_stack(
        [
            rng.uniform(-200.0, 200.0, n),
            speed * np.cos(heading),
            rng.uniform(-200.0, 200.0, n),
            speed * np.sin(heading),
            np.zeros(n),
        ]
    )
    dt = rng.uniform(dt_range[0], dt_range[1], (steps, n))
    dt[rng.random((steps, n)) < p_zero_dt] = 0.0
    rates = np.array([0.0, 0.0, 0.05, -0.05, 0.15, -0.15, 0.4, -0.4])
    switch = rng.random((steps, n)) < 0.08
    new_rate = rates[rng.integers(0, rates.shape[0], (steps, n))]
    sig = rng.uniform(0.5, 3.0, (steps, n, 2))
    ang = rng.uniform(0.0, np.pi, (steps, n))
    rot = np.stack([np.cos(ang), -np.sin(ang), np.sin(ang), np.cos(ang)], axis=-1)
    rot = rot.reshape(steps, n, 2, 2)
    R = np.einsum("snia,sna,snja->snij", rot, sig**2, rot)
    noise = np.einsum("snia,sna->sni", rot, sig * rng.standard_normal((steps, n, 2)))
    start = x.copy()
    truth = np.empty((steps, n, 5))
    for s in range(steps):
        x[:, 4] = np.where(switch[s], new_rate[s], x[:, 4])
        x = ct_transition_batch(x, dt[s])
        truth[s] = x
    z = truth[:, :, [0, 2]] + noise
    measured = rng.random((steps, n)) >= p_miss
    x0 = np.zeros((n, 5))
    x0[:, 0] = start[:, 0] + rng.normal(0.0, 2.0, n)
    x0[:, 2] = start[:, 2] + rng.normal(0.0, 2.0, n)
    P0 = np.zeros((n, 5, 5))
    P0[:, 0, 0] = P0[:, 2, 2] = 4.0
    P0[:, 1, 1] = P0[:, 3, 3] = 100.0
    P0[:, 4, 4] = 0.3**2
    return TurningScenario(x0, P0, dt, z, R, measured, truth)


def _time_batched(
    params: IMMParams, sc: TurningScenario, steps: int, repeats: int, scattered: bool = False
) -> float:
    """Best seconds per step of the batched engine over ``steps`` steps.

    ``scattered``: the tracks sit in a random permutation of the slots (gather/scatter path).
    """
    n = sc.x0.shape[0]
    eng = BatchedIMM(params, capacity=n)
    idx = eng.allocate(n)
    if scattered:
        idx = np.random.default_rng(0).permutation(idx)
    eng.initiate(idx, sc.x0, sc.P0)
    for s in range(min(3, steps)):  # warm-up
        eng.predict(idx, sc.dt[s])
        eng.update(idx, sc.z[s], sc.R[s])
    best = float("inf")
    for _ in range(repeats):
        eng.initiate(idx, sc.x0, sc.P0)
        t0 = time.perf_counter()
        for s in range(steps):
            eng.predict(idx, sc.dt[s])
            eng.update(idx, sc.z[s], sc.R[s])
        best = min(best, time.perf_counter() - t0)
    return best / steps


def _time_reference(params: IMMParams, sc: TurningScenario, steps: int) -> tuple[float, FloatArray]:
    """Seconds per step of the reference bank, and its final combined states ``(n, 5)``."""
    n = sc.x0.shape[0]
    warm = ReferenceBank(params, capacity=1)
    wi = warm.allocate(1)
    warm.initiate(wi, sc.x0[:1], sc.P0[:1])
    warm.predict(wi, sc.dt[0, :1])
    warm.update(wi, sc.z[0, :1], sc.R[0, :1])
    bank = ReferenceBank(params, capacity=n)
    idx = bank.allocate(n)
    bank.initiate(idx, sc.x0, sc.P0)
    t0 = time.perf_counter()
    for s in range(steps):
        bank.predict(idx, sc.dt[s])
        bank.update(idx, sc.z[s], sc.R[s])
    elapsed = time.perf_counter() - t0
    return elapsed / steps, bank.estimate(idx)[0]


def _batched_states(params: IMMParams, sc: TurningScenario, steps: int) -> FloatArray:
    eng = BatchedIMM(params, capacity=sc.x0.shape[0])
    idx = eng.allocate(sc.x0.shape[0])
    eng.initiate(idx, sc.x0, sc.P0)
    for s in range(steps):
        eng.predict(idx, sc.dt[s])
        eng.update(idx, sc.z[s], sc.R[s])
    return eng.estimate(idx)[0]


def run(
    sizes: Sequence[int] = (1, 100, 1000, 10000),
    steps: int = 20,
    console: Console | None = None,
    *,
    repeats: int = 5,
    reference_budget: int = 10000,
    reference_max_steps: int = 200,
    seed: int = 2026,
) -> dict[str, float]:
    """Time both implementations at each ``N``; ``us_per_step_10000`` and friends returned.

    ``steps`` timed steps per repeat for the batched engine (best of ``repeats``); the
    reference runs ``reference_budget // N`` steps (1 to ``reference_max_steps``).
    """
    params = IMMParams()
    out: dict[str, float] = {}
    rows: list[tuple[int, float, float, float, float, int, float]] = []
    max_dx = 0.0
    max_dstate = 0.0
    with phase("IMM engine and filterpy reference, by N", total=len(sizes)) as advance:
        for n in sizes:
            ref_steps = max(1, min(reference_max_steps, reference_budget // n))
            sc = make_turning_scenario(n, max(steps, ref_steps), seed=seed + n)
            t_b = _time_batched(params, sc, steps, repeats)
            t_g = _time_batched(params, sc, steps, repeats, scattered=True)
            t_r, x_ref = _time_reference(params, sc, ref_steps)
            x_b = _batched_states(params, sc, ref_steps)
            dx = float(np.max(np.abs(x_b[:, [0, 2]] - x_ref[:, [0, 2]])))
            max_dx = max(max_dx, dx)
            max_dstate = max(max_dstate, float(np.max(np.abs(x_b - x_ref))))
            us_b = t_b / n * 1e6
            us_g = t_g / n * 1e6
            us_r = t_r / n * 1e6
            ratio = us_r / us_b
            rows.append((n, us_r, us_b, us_g, ratio, ref_steps, dx))
            out[f"batched_us_per_step_{n}"] = us_b
            out[f"batched_scattered_us_per_step_{n}"] = us_g
            out[f"reference_us_per_step_{n}"] = us_r
            out[f"ratio_{n}"] = ratio
            out[f"reference_steps_{n}"] = float(ref_steps)
            out[f"max_abs_dx_m_{n}"] = dx
            advance()
    head = 10000 if 10000 in sizes else max(sizes)
    out["us_per_step_10000"] = out[f"batched_us_per_step_{head}"]
    out["ratio_vs_filterpy_10000"] = out[f"ratio_{head}"]
    out["max_abs_dx_m"] = max_dx
    out["max_abs_dstate"] = max_dstate
    out["headline_n"] = float(head)
    out["batched_steps"] = float(steps)
    if console is not None:
        table = Table(title="IMM CV/CT, microseconds per vehicle-step (predict + update)")
        table.add_column("N", justify="right")
        table.add_column("filterpy us/step", justify="right")
        table.add_column("batched us/step", justify="right")
        table.add_column("scattered us/step", justify="right")
        table.add_column("ratio", justify="right")
        table.add_column("ref. steps", justify="right")
        table.add_column("max |dx| m", justify="right")
        for n, us_r, us_b, us_g, ratio, rs, dx in rows:
            table.add_row(
                f"{n}",
                f"{us_r:.1f}",
                f"{us_b:.3f}",
                f"{us_g:.3f}",
                f"{ratio:.0f}x",
                f"{rs}",
                f"{dx:.1e}",
            )
        console.print(table)
    return out
