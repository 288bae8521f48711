"""Accuracy benchmark: Monte Carlo tables of every positioning and tracking pipeline.

a. The reference study's simulation: position measurements with ``sigma_z`` = 10 m noise
   per axis at T = 1 s on an urban trajectory (100 m straights at 10 m/s joined by
   90-degree turns at 10 deg/s); RMSE of the raw measurements, KF-CV, EKF-CT and the IMM,
   each filter's parameters chosen by grid search on tuning runs that are never scored;
   and a shadowing sweep on RSSI fixes from kerbside sensors along the same trajectory.
b. The field experiment on ``uab-campus``: driving R1 at 10 and 20 km/h through the field
   channel (P0 -40 dBm, gamma 2.7, 5 dB shadowing correlated over 5 m, 2 dB per-sensor
   offsets, 10 % missing readings, -95 dBm threshold, fast fading, rare outliers, 1 Hz);
   mean absolute error and RMSE of each pipeline, run through the production ``Tracker``.
c. The same with the configured channel off from the true one by 3 dB in P0 and 0.3 in
   gamma, with and without self-calibration (online, from live reports; and from a
   sensor-to-sensor survey).
d. Consistency of the IMM: NEES and NIS against their chi-square bounds; OSPA of the
   tracker on a multi-vehicle scenario.

Everything is seeded; tuning and scored runs use disjoint seeds.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
from rich.console import Console
from rich.table import Table
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from bench import filterbank as fb
from field.simulator.channel import RadioChannel, RadioField, survey
from field.simulator.scenario import (
    Scenario,
    Vehicle,
    random_scenario,
    simulate,
    simulate_arrays,
)
from field.simulator.trajectory import drive_along_road, urban_trajectory
from services.tracking.calibration import survey_calibration
from services.tracking.calibration.scheduler import channel_from_fit, make_calibrator
from services.tracking.config import TrackerConfig, channel_insensitive_config
from services.tracking.filters import IMMParams
from services.tracking.localization import ml_fix
from services.tracking.tracker import Tracker
from shared.arrays import FloatArray
from shared.contracts import GroundTruth, RssiReading, RssiReport
from shared.roads import RoadNetwork
from shared.site import Channel, Site, load_site

__all__ = ["run"]

SITES = Path(__file__).resolve().parents[1] / "deploy" / "sites"
START_MS = 1_765_533_600_000


# -- (a) the study's simulation -----------------------------------------------------------


def _urban(runs: int, seed: int, sigma_z: float = 10.0, legs: int = 6) -> tuple[FloatArray, ...]:
    traj = urban_trajectory(legs)
    t = np.arange(0.0, traj.duration_s + 1e-9, 1.0)
    truth = np.broadcast_to(traj.sample(t).xy, (runs, len(t), 2)).copy()
    rng = np.random.default_rng(seed)
    z = truth + rng.normal(0.0, sigma_z, truth.shape)
    R = np.broadcast_to(np.eye(2) * sigma_z**2, (runs, len(t), 2, 2)).copy()
    return z, t, R, truth


def _known_turn_kf(
    z: FloatArray, t_s: FloatArray, omega: FloatArray, sigma_z: float, q: float = 0.05
) -> FloatArray:
    """A linear KF that is told the true turn rate of every step: the mode-matched bound.

    State ``[x vx y vy]``, the exact coordinated-turn transition for the known ``omega``
    (the CV one where it is 0), a small white-acceleration noise ``q``. No CV/CT IMM can do
    better than a filter that knows the manoeuvres; it shows what the data allow.
    """
    n_runs, n_steps, _ = z.shape
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    R = np.eye(2) * sigma_z**2
    x = np.zeros((n_runs, 4))
    x[:, 0], x[:, 2] = z[:, 0, 0], z[:, 0, 1]
    P = np.tile(np.diag([sigma_z**2, 225.0, sigma_z**2, 225.0]), (n_runs, 1, 1))
    out = np.zeros((n_runs, n_steps, 2))
    out[:, 0] = z[:, 0]
    for k in range(1, n_steps):
        T, w = t_s[k] - t_s[k - 1], omega[k - 1]
        if abs(w) < 1e-9:
            F = np.array([[1, T, 0, 0], [0, 1, 0, 0], [0, 0, 1, T], [0, 0, 0, 1.0]])
        else:
            sn, cs = np.sin(w * T), np.cos(w * T)
            F = np.array(
                [
                    [1, sn / w, 0, -(1 - cs) / w],
                    [0, cs, 0, -sn],
                    [0, (1 - cs) / w, 1, sn / w],
                    [0, sn, 0, cs],
                ]
            )
        G = np.array([[T * T / 2, 0], [T, 0], [0, T * T / 2], [0, T]])
        x = x @ F.T
        P = F @ P @ F.T + q * q * (G @ G.T)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        x = x + np.einsum("rij,rj->ri", K, z[:, k] - x @ H.T)
        IKH = np.eye(4) - K @ H
        P = IKH @ P @ np.transpose(IKH, (0, 2, 1)) + K @ R @ np.transpose(K, (0, 2, 1))
        out[:, k] = x[:, [0, 2]]
    return out


def _kerbside(traj_xy: FloatArray, spacing_m: float = 10.0, offset_m: float = 5.0) -> FloatArray:
    """Sensors every ``spacing_m`` along a path, ``offset_m`` either side."""
    seg = np.diff(traj_xy, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    at = np.arange(0.0, s[-1], spacing_m)
    x = np.interp(at, s, traj_xy[:, 0])
    y = np.interp(at, s, traj_xy[:, 1])
    tx = np.gradient(x)
    ty = np.gradient(y)
    n = np.column_stack([-ty, tx]) / np.hypot(tx, ty)[:, None]
    p = np.column_stack([x, y])
    return np.concatenate([p + offset_m * n, p - offset_m * n])


def _sweep_data(runs: int, seed: int, shadowing_db: float) -> tuple[FloatArray, ...]:
    """ML fixes (and their covariances) of RSSI along the urban trajectory."""
    traj = urban_trajectory(6)
    t = np.arange(0.0, traj.duration_s + 1e-9, 1.0)
    st = traj.sample(t)
    dense = traj.sample(np.linspace(0.0, traj.duration_s, 2000)).xy
    anchors = _kerbside(dense)
    channel = RadioChannel(shadowing_db=shadowing_db)
    z = np.full((runs, len(t), 2), np.nan)
    R = np.zeros((runs, len(t), 2, 2))
    p0 = np.full(len(anchors), channel.p0_dbm)
    for r in range(runs):
        rng = np.random.default_rng([seed, r])
        radio = RadioField.draw(channel, anchors, rng)
        idx, block = radio.path_sampler(rng).sample(st.xy, st.distance_m)
        rssi = np.full((len(t), len(anchors)), np.nan)
        rssi[:, idx] = block
        f = ml_fix(
            rssi, anchors, p0, channel.gamma, max(shadowing_db, 1.0), channel.antenna_height_m
        )
        z[r] = np.where(f.ok[:, None], f.xy, np.nan)
        R[r] = f.cov * 4.0 + np.eye(2) * 0.25
    z[:, 0] = np.where(np.isnan(z[:, 0]), st.xy[0], z[:, 0])
    truth = np.broadcast_to(st.xy, (runs, len(t), 2)).copy()
    return z, t, R, truth


def _nees(run: fb.BankRun, truth: FloatArray) -> FloatArray:
    e = run.xy - truth
    Pinv = np.linalg.inv(run.P)
    return np.asarray(np.einsum("rki,rkij,rkj->rk", e, Pinv, e))


IMM_TWO = "IMM (CV + CT)"
# fixed-rate CT pairs the IMM may add (deg/s): urban corners are taken at about 5-30 deg/s
TURN_SETS: tuple[tuple[float, ...], ...] = ((), (6.0,), (12.0,), (24.0,), (6.0, 12.0, 24.0))


def section_a(runs: int, seed: int, out: Path, console: Console) -> dict[str, Any]:
    tune_runs = max(30, runs // 3)
    zt, t, Rt, truth_t = _urban(tune_runs, seed + 1)
    zs, ts, Rs, truth_s = _urban(runs, seed + 2)
    raw = fb.rmse_of(zs, truth_s, 1)
    grids = {
        "KF-CV": fb.cv_grid(),
        "EKF-CT": fb.ct_grid(),
        IMM_TWO: fb.imm_grid(),
        # the turn rates are chosen with the rest: none, one pair, or the ladder
        "IMM": fb.imm_grid(
            cv=(0.05, 0.1, 0.3),
            ct=(0.05, 0.3, 1.0),
            omegas=(0.03, 0.1),
            stays=((0.95, 0.9), (0.9, 0.9), (0.8, 0.8), (0.7, 0.7)),
            turns=TURN_SETS,
        ),
    }
    rows: dict[str, dict[str, Any]] = {"raw": {"rmse": raw, "params": "-"}}
    runs_out: dict[str, fb.BankRun] = {}
    for name, grid in grids.items():
        params, tuned, n = fb.tune(grid, zt, t, Rt, truth_t)
        res = fb.run_bank(params, zs, ts, Rs)
        runs_out[name] = res
        rows[name] = {
            "rmse": fb.rmse_of(res.xy, truth_s, 1),
            "tuning_rmse": tuned,
            "grid": n,
            "params": _describe(params),
        }
    best_single = min(rows["KF-CV"]["rmse"], rows["EKF-CT"]["rmse"])
    imm = rows["IMM"]["rmse"]
    # what limits the IMM: can the data tell the modes apart?
    traj = urban_trajectory(6)
    omega = traj.sample(ts).omega_radps
    turning = np.abs(omega) > 1e-6
    known = fb.rmse_of(_known_turn_kf(zs, ts, omega, 10.0), truth_s, 1)
    modes: dict[str, float] = {"known_turn_rmse": known}
    for key, name in (("two", IMM_TWO), ("imm", "IMM")):
        mu_ct = 1.0 - runs_out[name].mu[:, :, 0]  # the CT family: all but CV
        modes[f"{key}_mu_ct_turns"] = float(mu_ct[:, turning].mean())
        modes[f"{key}_mu_ct_straights"] = float(mu_ct[:, ~turning].mean())
        e2 = np.sum((runs_out[name].xy - truth_s) ** 2, axis=-1)[:, 1:]
        modes[f"{key}_rmse_turns"] = float(np.sqrt(e2[:, turning[1:]].mean()))
        modes[f"{key}_rmse_straights"] = float(np.sqrt(e2[:, ~turning[1:]].mean()))
    table = Table(
        title=f"(a) study simulation: sigma_z 10 m per axis, {runs} scored runs, "
        f"{tune_runs} tuning runs"
    )
    for col in ("filter", "RMSE m", "/ raw", "parameters (chosen on tuning runs)"):
        table.add_column(col)
    for name, row in rows.items():
        table.add_row(name, f"{row['rmse']:.2f}", f"{row['rmse'] / raw:.3f}", row["params"])
    console.print(table)
    console.print(
        f"on turns / on straights: RMSE {IMM_TWO} {modes['two_rmse_turns']:.2f} / "
        f"{modes['two_rmse_straights']:.2f} m, IMM {modes['imm_rmse_turns']:.2f} / "
        f"{modes['imm_rmse_straights']:.2f} m; mode probability of CT (the CT EKF and any "
        f"fixed-rate pairs) {IMM_TWO} {modes['two_mu_ct_turns']:.2f} / "
        f"{modes['two_mu_ct_straights']:.2f}, IMM {modes['imm_mu_ct_turns']:.2f} / "
        f"{modes['imm_mu_ct_straights']:.2f}; a KF told the true turn rate: "
        f"{known:.2f} m ({known / raw:.3f} of raw)"
    )
    # shadowing sweep
    sweep: dict[str, list[float]] = {k: [] for k in ("raw", "KF-CV", "EKF-CT", IMM_TWO)}
    sigmas = [2.0, 4.0, 6.0, 8.0, 10.0]
    sweep_runs = max(20, runs // 2)
    small = {
        "KF-CV": fb.cv_grid((0.1, 0.3, 1.0, 2.0)),
        "EKF-CT": fb.ct_grid((0.1, 0.5, 1.0), (0.01, 0.05, 0.1)),
        IMM_TWO: fb.imm_grid((0.1, 0.3), (0.3, 1.0), (0.03, 0.1), ((0.9, 0.9), (0.95, 0.9))),
    }
    for sd in sigmas:
        zt2, t2, Rt2, tr2 = _sweep_data(max(15, sweep_runs // 3), seed + 10 + int(sd), sd)
        zs2, ts2, Rs2, trs2 = _sweep_data(sweep_runs, seed + 100 + int(sd), sd)
        sweep["raw"].append(fb.rmse_of(zs2, trs2, 1))
        for name, grid in small.items():
            params, _, _ = fb.tune(grid, zt2, t2, Rt2, tr2)
            sweep[name].append(fb.rmse_of(fb.run_bank(params, zs2, ts2, Rs2).xy, trs2, 1))
    table = Table(title=f"(a) shadowing sweep: ML fixes from kerbside sensors, {sweep_runs} runs")
    table.add_column("shadowing dB")
    for name in sweep:
        table.add_column(f"{name} RMSE m")
    for i, sd in enumerate(sigmas):
        table.add_row(f"{sd:.0f}", *(f"{sweep[n][i]:.2f}" for n in sweep))
    console.print(table)
    _plot_a(out, zs, truth_s, runs_out, sweep, sigmas)
    return {
        "modes": modes,
        "rows": rows,
        "raw": raw,
        "imm_over_raw": imm / raw,
        "imm_over_best_single": imm / best_single,
        "sweep": sweep,
        "sigmas": sigmas,
        "runs": runs,
        "tune_runs": tune_runs,
        "imm_run": runs_out["IMM"],
        "truth": truth_s,
    }


def _describe(p: IMMParams) -> str:
    if p.models == ("cv",):
        return f"sigma_u {p.sigma_cv_mps2:g} m/s2"
    if p.models == ("ct",):
        return f"sigma_a {p.sigma_ct_mps2:g} m/s2, sigma_w {p.sigma_omega_radps2:g} rad/s2"
    M = p.transition
    rates = [m[4:] for m in p.models if m.startswith("ct@+")]
    turns = f"; fixed turns +-{', +-'.join(rates)} deg/s" if rates else ""
    return (
        f"CV {p.sigma_cv_mps2:g}; CT {p.sigma_ct_mps2:g}, {p.sigma_omega_radps2:g}{turns}; "
        f"stay CV {M[0, 0]:.2f}, CT {M[1, 1]:.2f}"
    )


def _plot_a(
    out: Path,
    z: FloatArray,
    truth: FloatArray,
    res: dict[str, fb.BankRun],
    sweep: dict[str, list[float]],
    sigmas: Sequence[float],
) -> None:
    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    ax[0].plot(truth[0, :, 0], truth[0, :, 1], "k-", lw=2, label="truth")
    ax[0].plot(z[0, :, 0], z[0, :, 1], ".", color="0.6", label="measurements")
    for name, r in res.items():
        ax[0].plot(r.xy[0, :, 0], r.xy[0, :, 1], "-", label=name)
    ax[0].set_aspect("equal")
    ax[0].set_title("one run")
    ax[0].legend(fontsize=8)
    e_raw = np.sqrt(np.mean(np.sum((z - truth) ** 2, -1), 0))
    ax[1].plot(e_raw, color="0.6", label="raw")
    for name, r in res.items():
        ax[1].plot(np.sqrt(np.mean(np.sum((r.xy - truth) ** 2, -1), 0)), label=name)
    ax[1].set_xlabel("step (s)")
    ax[1].set_ylabel("RMSE over runs (m)")
    ax[1].legend(fontsize=8)
    for name, vals in sweep.items():
        ax[2].plot(sigmas, vals, "o-", label=name)
    ax[2].set_xlabel("shadowing sigma (dB)")
    ax[2].set_ylabel("RMSE (m)")
    ax[2].set_title("shadowing sweep")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sim_study.png", dpi=110)
    plt.close(fig)


# -- (b), (c) the field experiment ------------------------------------------------------


@dataclass
class FieldData:
    """Monte Carlo drives of R1: RSSI ``(R, T, n)``, truth ``(R, T, 2)``, true per-sensor P0."""

    rssi: FloatArray
    t_ms: npt.NDArray[np.int64]
    truth: FloatArray
    p0_true: FloatArray
    seeds: list[int]
    speed_kmh: float
    # the reports built for a site's sensors and a range of runs, built once: a grid search
    # tracks the same drives with every configuration
    _built: dict[tuple[object, ...], list[list[RssiReport]]] = dataclass_field(
        default_factory=dict, repr=False, compare=False
    )

    def reports(
        self,
        site: Site,
        first: int = 0,
        stop: int | None = None,
        *,
        prefix: str = "run",
        t0_ms: int = 0,
    ) -> list[list[RssiReport]]:
        """Per step, the reports of runs ``first:stop`` (run ``r`` is vehicle ``{prefix}-r``)."""
        ids = tuple(s.id for s in site.sensors)
        stop = len(self.seeds) if stop is None else stop
        key = (ids, first, stop, prefix, t0_ms)
        if key not in self._built:
            self._built[key] = self._build(ids, first, stop, prefix, t0_ms)
        return self._built[key]

    def _build(
        self, ids: Sequence[str], first: int, stop: int, prefix: str, t0_ms: int
    ) -> list[list[RssiReport]]:
        steps: list[list[RssiReport]] = []
        for k, t in enumerate(self.t_ms):
            step = []
            for r in range(first, stop):
                row = self.rssi[r, k]
                heard = np.flatnonzero(np.isfinite(row))
                step.append(
                    RssiReport.model_construct(
                        v=1,
                        station=f"obu-{prefix}-{r}",
                        vehicle=f"{prefix}-{r}",
                        seq=k,
                        ts_ms=START_MS + t0_ms + int(t),
                        readings=tuple(
                            RssiReading.model_construct(sensor=ids[j], rssi_dbm=float(row[j]))
                            for j in heard.tolist()
                        ),
                    )
                )
            steps.append(step)
        return steps


def field_data(
    site: Site,
    speed_kmh: float,
    seeds: Sequence[int],
    channel: RadioChannel | None = None,
    vehicle: int = 0,
) -> FieldData:
    traj = drive_along_road(site, "R1", speed_kmh / 3.6)
    sims = [
        simulate_arrays(site, traj, channel or RadioChannel(), seed=s, vehicle=vehicle)
        for s in seeds
    ]
    T = min(len(s.t_s) for s in sims)
    return FieldData(
        rssi=np.stack([s.rssi_dbm[:T] for s in sims]),
        t_ms=np.asarray(sims[0].t_ms[:T], dtype=np.int64) - int(sims[0].t_ms[0]),
        truth=np.stack([s.truth_xy[:T] for s in sims]),
        p0_true=np.stack([s.p0_dbm for s in sims]),
        seeds=list(seeds),
        speed_kmh=speed_kmh,
    )


def track_field(
    site: Site,
    cfg: TrackerConfig,
    data: FieldData,
    channels: Sequence[tuple[Channel, FloatArray]] | None = None,
) -> FloatArray:
    """Positions ``(R, T, 2)`` of the production tracker (NaN where it gave none).

    Each run is a drive through its own draw of the channel, so the runs never share a
    self-calibration: a calibrated channel comes per run in ``channels``.
    """
    cfg = replace(cfg, self_calibrate=False)
    R, T = data.truth.shape[:2]
    xy = np.full((R, T, 2), np.nan)
    if channels is None:
        tracker = Tracker(site, cfg)
        for k, step in enumerate(data.reports(site)):
            for est in tracker.step(step):
                xy[int(est.vehicle.rsplit("-", 1)[1]), k] = (est.x_m, est.y_m)
        return xy
    for r in range(R):
        tracker = Tracker(site, cfg)
        tracker.set_channel(*channels[r])
        for k, step in enumerate(data.reports(site, r, r + 1)):
            for est in tracker.step(step):
                xy[r, k] = (est.x_m, est.y_m)
    return xy


def _errors(xy: FloatArray, truth: FloatArray) -> tuple[float, float, float]:
    e = np.hypot(xy[..., 0] - truth[..., 0], xy[..., 1] - truth[..., 1])
    ok = np.isfinite(e)
    return float(e[ok].mean()), float(np.sqrt(np.mean(e[ok] ** 2))), float(ok.mean())


PIPELINES: list[tuple[str, dict[str, Any]]] = [
    (
        "multilateration (range domain, study)",
        {"positioning": "multilat", "road": "none", "motion": "raw"},
    ),
    ("multilateration (ML, RSSI domain)", {"positioning": "ml", "road": "none", "motion": "raw"}),
    ("WAPM (study weights, dBm)", {"positioning": "wapm-study", "road": "none", "motion": "raw"}),
    ("WAPM (linear power)", {"positioning": "wapm", "road": "none", "motion": "raw"}),
    ("WAPM (linear) + projection", {"positioning": "wapm", "road": "project", "motion": "raw"}),
    (
        "WAPM (linear) + projection + 1-D KF",
        {"positioning": "wapm", "road": "project", "motion": "kf1d"},
    ),
    ("ML + projection", {"positioning": "ml", "road": "project", "motion": "raw"}),
    ("ML + projection + 1-D KF", {"positioning": "ml", "road": "project", "motion": "kf1d"}),
    ("road-constrained ML", {"positioning": "ml", "road": "road-ml", "motion": "raw"}),
    (
        "road-constrained ML + 1-D KF",
        {"positioning": "ml", "road": "road-ml", "motion": "kf1d"},
    ),
    ("2-D IMM on ML fixes", {"positioning": "ml", "road": "none", "motion": "imm"}),
    (
        "2-D IMM on road-constrained ML fixes",
        {"positioning": "ml", "road": "road-ml", "motion": "imm"},
    ),
]
ROAD_KF_PIPELINE = "road-constrained ML + 1-D KF"
BEST_PIPELINE = "road-ML + 1-D KF + online self-calibration (the default)"


def _tune_field(site: Site, base: TrackerConfig, tuning: Sequence[FieldData]) -> TrackerConfig:
    """Grid search of the filter's noise and the fix-variance inflation on tuning drives."""
    if base.motion == "raw":
        return base
    if base.motion == "kf1d":
        grid = [
            replace(base, sigma_1d_mps2=s, fix_var_scale=f)
            for s, f in itertools.product((0.05, 0.1, 0.2, 0.5, 1.0), (2.0, 4.0, 8.0, 16.0, 32.0))
        ]
    else:
        grid = [
            replace(
                base,
                fix_var_scale=f,
                imm=IMMParams(sigma_cv_mps2=s, sigma_ct_mps2=1.0, sigma_omega_radps2=0.1),
            )
            for s, f in itertools.product((0.1, 0.3, 1.0), (2.0, 8.0, 32.0))
        ]
    best: tuple[float, TrackerConfig] | None = None
    for cfg in grid:
        score = sum(_errors(track_field(site, cfg, d), d.truth)[0] for d in tuning)
        if best is None or score < best[0]:
            best = (score, cfg)
    assert best is not None
    return best[1]


def _survey_channels(
    site: Site, data: FieldData, true_channel: RadioChannel, rounds: int = 10
) -> list[tuple[Channel, FloatArray]]:
    """Per run, P0, gamma and per-sensor offsets from a sensor-to-sensor survey of its field."""
    out = []
    for s in data.seeds:
        traj = drive_along_road(site, "R1", data.speed_kmh / 3.6)
        radio = Scenario(site, (Vehicle(0, traj),), true_channel, seed=s).draw_field()
        sv = survey(radio, rounds, np.random.default_rng([s, 77]))
        heard = np.isfinite(sv.rssi_dbm)
        _, link = np.nonzero(heard)
        fit = survey_calibration(
            site.sensor_xy,
            sv.tx[link],
            sv.rx[link],
            sv.rssi_dbm[heard],
            0.0,
            per_sensor=True,
            offset_prior_db=2.0,
        )
        out.append(channel_from_fit(site, fit))
    return out


def _online_channels(
    site: Site, data: FieldData, true_channel: RadioChannel, drives: int = 8
) -> tuple[list[tuple[Channel, FloatArray]], dict[str, float]]:
    """Per scored run, calibrate from ``drives`` earlier drives through the same field."""
    net = RoadNetwork.from_site(site)
    warm = [
        field_data(site, data.speed_kmh, data.seeds, true_channel, vehicle=v)
        for v in range(1, drives + 1)
    ]
    tracked = [track_field(site, channel_insensitive_config(), w) for w in warm]
    out: list[tuple[Channel, FloatArray]] = []
    p0_err: list[float] = []
    gamma_err: list[float] = []
    for r in range(len(data.seeds)):
        cal = make_calibrator(site, net)
        for w, xy in zip(warm, tracked, strict=True):
            cal.add(xy[r], w.rssi[r])
        fit = cal.refit() or cal.fit
        p0_err.append(fit.p0_dbm - true_channel.p0_dbm)
        gamma_err.append(fit.gamma - true_channel.gamma)
        out.append(channel_from_fit(site, fit))
    return out, {
        "p0_bias_db": float(np.mean(p0_err)),
        "p0_rms_db": float(np.sqrt(np.mean(np.square(p0_err)))),
        "gamma_bias": float(np.mean(gamma_err)),
        "gamma_rms": float(np.sqrt(np.mean(np.square(gamma_err)))),
    }


def section_bc(site: Site, runs: int, seed: int, out: Path, console: Console) -> dict[str, Any]:
    speeds = (10.0, 20.0)
    tune_n = max(10, runs // 4)
    true_ch = RadioChannel()
    tuning = [field_data(site, v, range(seed + 5000, seed + 5000 + tune_n)) for v in speeds]
    scored = [field_data(site, v, range(seed + 9000, seed + 9000 + runs)) for v in speeds]
    results: dict[str, dict[float, tuple[float, float, float]]] = {}
    errs_for_plot: dict[str, dict[float, FloatArray]] = {}
    chosen: dict[str, TrackerConfig] = {}
    for name, kw in PIPELINES:
        cfg = _tune_field(site, TrackerConfig(**kw), tuning)
        chosen[name] = cfg
        results[name] = {}
        errs_for_plot[name] = {}
        for d in scored:
            xy = track_field(site, cfg, d)
            results[name][d.speed_kmh] = _errors(xy, d.truth)
            errs_for_plot[name][d.speed_kmh] = np.hypot(*(xy - d.truth).reshape(-1, 2).T)
    road_kf_cfg = chosen[ROAD_KF_PIPELINE]
    # survey calibration of per-sensor P0 on the true channel (no mismatch)
    name = "road-ML + 1-D KF + sensor-survey calibration"
    results[name] = {}
    for d in scored:
        chans = _survey_channels(site, d, true_ch)
        results[name][d.speed_kmh] = _errors(track_field(site, road_kf_cfg, d, chans), d.truth)
    name = "road-ML + 1-D KF + online self-calibration (the default)"
    results[name] = {}
    for d in scored:
        chans, _ = _online_channels(site, d, true_ch)
        results[name][d.speed_kmh] = _errors(track_field(site, road_kf_cfg, d, chans), d.truth)
    table = Table(
        title=f"(b) field experiment, uab-campus R1: {runs} scored drives per speed, "
        f"{tune_n} tuning drives"
    )
    for col in (
        "pipeline",
        "10 km/h mean m",
        "10 km/h RMSE m",
        "20 km/h mean m",
        "20 km/h RMSE m",
        "coverage",
    ):
        table.add_column(col)
    for name, by in results.items():
        table.add_row(
            name,
            *(f"{by[v][i]:.2f}" for v in speeds for i in (0, 1)),
            f"{min(by[v][2] for v in speeds):.3f}",
        )
    console.print(table)
    # (c) channel mismatch
    wrong = site.channel.model_copy(
        update={"p0_dbm": site.channel.p0_dbm + 3.0, "gamma": site.channel.gamma + 0.3}
    )
    wrong_site = site.with_channel(wrong)
    mismatch: dict[str, dict[float, tuple[float, float, float]]] = {
        "road-ML + 1-D KF, no calibration": {},
        "road-ML + 1-D KF + online self-calibration (the default)": {},
        "road-ML + 1-D KF + sensor-survey calibration": {},
        "WAPM (linear) + projection + 1-D KF": {},
    }
    cal_stats: dict[float, dict[str, float]] = {}
    for d in scored:
        m = mismatch
        m["road-ML + 1-D KF, no calibration"][d.speed_kmh] = _errors(
            track_field(wrong_site, road_kf_cfg, d), d.truth
        )
        chans, stats = _online_channels(wrong_site, d, true_ch)
        cal_stats[d.speed_kmh] = stats
        m["road-ML + 1-D KF + online self-calibration (the default)"][d.speed_kmh] = _errors(
            track_field(wrong_site, road_kf_cfg, d, chans), d.truth
        )
        chans = _survey_channels(wrong_site, d, true_ch)
        m["road-ML + 1-D KF + sensor-survey calibration"][d.speed_kmh] = _errors(
            track_field(wrong_site, road_kf_cfg, d, chans), d.truth
        )
        m["WAPM (linear) + projection + 1-D KF"][d.speed_kmh] = _errors(
            track_field(wrong_site, chosen["WAPM (linear) + projection + 1-D KF"], d), d.truth
        )
    table = Table(title="(c) configured channel off by +3 dB in P0 and +0.3 in gamma")
    for col in ("pipeline", "10 km/h mean m", "10 km/h RMSE m", "20 km/h mean m", "20 km/h RMSE m"):
        table.add_column(col)
    for name, by in mismatch.items():
        table.add_row(name, *(f"{by[v][i]:.2f}" for v in speeds for i in (0, 1)))
    console.print(table)
    for v, st in cal_stats.items():
        console.print(
            f"online calibration at {v:.0f} km/h: P0 bias {st['p0_bias_db']:+.2f} dB "
            f"(RMS {st['p0_rms_db']:.2f}), gamma bias {st['gamma_bias']:+.3f} "
            f"(RMS {st['gamma_rms']:.3f})"
        )
    _plot_bc(out, errs_for_plot, results, mismatch, speeds)
    return {
        "field": results,
        "mismatch": mismatch,
        "calibration": cal_stats,
        "chosen": {k: _cfg_text(c) for k, c in chosen.items()},
        "runs": runs,
        "tune_runs": tune_n,
        "speeds": speeds,
    }


def _cfg_text(c: TrackerConfig) -> str:
    if c.motion == "kf1d":
        return f"sigma_1d {c.sigma_1d_mps2:g} m/s2, fix variance x{c.fix_var_scale:g}"
    if c.motion == "imm":
        return f"sigma_cv {c.imm.sigma_cv_mps2:g} m/s2, fix variance x{c.fix_var_scale:g}"
    return "-"


def _plot_bc(
    out: Path,
    errs: dict[str, dict[float, FloatArray]],
    results: dict[str, dict[float, tuple[float, float, float]]],
    mismatch: dict[str, dict[float, tuple[float, float, float]]],
    speeds: Sequence[float],
) -> None:
    fig, ax = plt.subplots(1, 3, figsize=(18, 5.5))
    for i, v in enumerate(speeds):
        for name, by in errs.items():
            e = np.sort(by[v][np.isfinite(by[v])])
            if "study weights" in name or "range domain" in name:
                continue
            ax[i].plot(e, np.linspace(0, 1, len(e)), label=name)
        ax[i].set_xlim(0, 10)
        ax[i].set_xlabel("position error (m)")
        ax[i].set_ylabel("fraction of estimates")
        ax[i].set_title(f"uab-campus R1 at {v:.0f} km/h")
        ax[i].grid(alpha=0.3)
    ax[0].legend(fontsize=7, loc="lower right")
    names = list(mismatch)
    w = 0.35
    for j, v in enumerate(speeds):
        ax[2].bar(
            np.arange(len(names)) + j * w,
            [mismatch[n][v][0] for n in names],
            w,
            label=f"{v:.0f} km/h",
        )
    ax[2].set_xticks(
        np.arange(len(names)) + w / 2,
        [n.replace(", ", ",\n").replace(" + ", "\n+ ") for n in names],
        fontsize=7,
    )
    ax[2].set_ylabel("mean error (m)")
    ax[2].set_title("(c) channel off by 3 dB / 0.3")
    ax[2].legend()
    del results
    fig.tight_layout()
    fig.savefig(out / "field.png", dpi=110)
    plt.close(fig)


# -- (d) consistency and OSPA ------------------------------------------------------------


def ospa(a: FloatArray, b: FloatArray, c: float = 10.0, p: float = 2.0) -> float:
    """OSPA distance between point sets ``a (m, 2)`` and ``b (n, 2)``."""
    m, n = len(a), len(b)
    if m == 0 and n == 0:
        return 0.0
    if m == 0 or n == 0:
        return c
    if m > n:
        a, b, m, n = b, a, n, m
    d = np.minimum(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2), c) ** p
    i, j = linear_sum_assignment(d)
    return float(((d[i, j].sum() + c**p * (n - m)) / n) ** (1.0 / p))


def section_d(
    site: Site, a: dict[str, Any], seed: int, out: Path, console: Console
) -> dict[str, Any]:
    res: fb.BankRun = a["imm_run"]
    truth = a["truth"]
    nees = _nees(res, truth)[:, 1:]
    nis = res.nis[:, 1:]
    R = nees.shape[0]
    lo, hi = chi2.ppf([0.025, 0.975], 2 * R) / R
    mean_nees = np.nanmean(nees, axis=0)
    mean_nis = np.nanmean(nis, axis=0)
    nees_in = float(np.mean((mean_nees >= lo) & (mean_nees <= hi)))
    nis_in = float(np.mean((mean_nis >= lo) & (mean_nis <= hi)))
    # OSPA of the tracker (2-D IMM on road-constrained fixes) with several vehicles
    scen = random_scenario(site, 8, 300.0, seed + 3, speed_choices_kmh=(10.0, 20.0))
    tracker = Tracker(site, TrackerConfig(positioning="ml", road="road-ml", motion="imm"))
    truth_at: dict[int, dict[str, tuple[float, float]]] = {}
    est_at: dict[int, dict[str, tuple[float, float]]] = {}
    batch: list[RssiReport] = []
    tick_ms = 1000

    def flush() -> None:
        for e in tracker.step(batch):
            est_at.setdefault(e.ts_ms // tick_ms, {})[e.vehicle] = (e.x_m, e.y_m)
        batch.clear()

    last_tick = None
    for t_ms, kind, model in simulate(scen):
        tick = t_ms // tick_ms
        if last_tick is not None and tick != last_tick:
            flush()
        last_tick = tick
        if kind == "rssi":
            assert isinstance(model, RssiReport)
            batch.append(model)
        elif kind == "truth":
            assert isinstance(model, GroundTruth)
            truth_at.setdefault(model.ts_ms // tick_ms, {})[model.vehicle] = (model.x_m, model.y_m)
    flush()
    values = []
    for tick in sorted(truth_at):
        tv = truth_at[tick]
        ev = est_at.get(tick, {})
        values.append(
            ospa(
                np.array(list(tv.values())).reshape(-1, 2),
                np.array(list(ev.values())).reshape(-1, 2),
            )
        )
    mean_ospa = float(np.mean(values)) if values else float("nan")
    table = Table(title="(d) IMM consistency (study simulation) and OSPA (uab-campus, 8 vehicles)")
    table.add_column("measure")
    table.add_column("value")
    table.add_row("mean NEES (position, 2 dof)", f"{np.nanmean(nees):.2f}")
    table.add_row(f"steps with run-averaged NEES in [{lo:.2f}, {hi:.2f}]", f"{nees_in:.2%}")
    table.add_row("mean NIS (2 dof)", f"{np.nanmean(nis):.2f}")
    table.add_row(f"steps with run-averaged NIS in [{lo:.2f}, {hi:.2f}]", f"{nis_in:.2%}")
    table.add_row("mean OSPA (c = 10 m, p = 2)", f"{mean_ospa:.2f} m")
    console.print(table)
    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    ax[0].plot(mean_nees, label="NEES")
    ax[0].plot(mean_nis, label="NIS")
    ax[0].axhline(lo, color="k", ls="--", lw=0.8)
    ax[0].axhline(hi, color="k", ls="--", lw=0.8)
    ax[0].set_xlabel("step")
    ax[0].set_title("IMM: run-averaged NEES / NIS with 95 % bounds")
    ax[0].legend()
    ticks = sorted(truth_at)
    ax[1].plot(np.asarray(ticks) - ticks[0] if ticks else ticks, values)
    ax[1].set_xlabel("time since the first report (s)")
    ax[1].set_ylabel("OSPA (m)")
    ax[1].set_title("tracker OSPA, 8 vehicles")
    fig.tight_layout()
    fig.savefig(out / "consistency.png", dpi=110)
    plt.close(fig)
    return {
        "mean_nees": float(np.nanmean(nees)),
        "nees_in_bounds": nees_in,
        "mean_nis": float(np.nanmean(nis)),
        "nis_in_bounds": nis_in,
        "bounds": (float(lo), float(hi)),
        "mean_ospa_m": mean_ospa,
    }


# -- report ------------------------------------------------------------------------------


def _markdown(
    a: dict[str, Any],
    bc: dict[str, Any],
    d: dict[str, Any],
    summary: dict[str, Any],
    seconds: float,
) -> str:
    lines = [
        "# Accuracy benchmark",
        "",
        f"`parkwise bench accuracy --runs {a['runs']}`, {seconds:.0f} s.",
        "",
        f"## (a) Study simulation ({a['runs']} scored runs, {a['tune_runs']} tuning runs)",
        "",
        "| filter | RMSE m | / raw | parameters |",
        "|---|---|---|---|",
    ]
    for name, row in a["rows"].items():
        lines.append(
            f"| {name} | {row['rmse']:.2f} | {row['rmse'] / a['raw']:.3f} | {row['params']} |"
        )
    m = a["modes"]
    lines += [
        "",
        f"{IMM_TWO} is the two-model IMM; IMM may add fixed-rate CT pairs (rates chosen "
        "on the tuning runs with the other parameters, from none, +-6, +-12, +-24 and all "
        "three). RMSE on the turns / on the straights: "
        f"{IMM_TWO} {m['two_rmse_turns']:.2f} / {m['two_rmse_straights']:.2f} m, "
        f"IMM {m['imm_rmse_turns']:.2f} / {m['imm_rmse_straights']:.2f} m. Mean mode "
        "probability of CT (the CT EKF and the fixed-rate pairs) on the turns / on the "
        f"straights: {IMM_TWO} {m['two_mu_ct_turns']:.2f} / {m['two_mu_ct_straights']:.2f}, "
        f"IMM {m['imm_mu_ct_turns']:.2f} / {m['imm_mu_ct_straights']:.2f}: with 10 m noise "
        "and legs of 9-10 reports the likelihoods hardly tell a turn from a straight. The "
        "CT EKF learns a turn rate only over several reports, by when the turn is half "
        "over; a fixed-rate model bends from the first report. A KF told the true turn "
        f"rate of every step reaches {m['known_turn_rmse']:.2f} m "
        f"({m['known_turn_rmse'] / a['raw']:.3f} of raw): what is left is mode "
        "detection, not the filters.",
        "",
        "Shadowing sweep (ML fixes from kerbside sensors every 10 m, 5 m either side):",
        "",
        "| shadowing dB | " + " | ".join(a["sweep"]) + " |",
        "|---" * (len(a["sweep"]) + 1) + "|",
    ]
    for i, sd in enumerate(a["sigmas"]):
        lines.append(
            f"| {sd:.0f} | " + " | ".join(f"{a['sweep'][n][i]:.2f}" for n in a["sweep"]) + " |"
        )
    lines += [
        "",
        "![study simulation](sim_study.png)",
        "",
        f"## (b) Field experiment, uab-campus R1 ({bc['runs']} drives per speed)",
        "",
        "| pipeline | 10 km/h mean | 10 km/h RMSE | 20 km/h mean | 20 km/h RMSE | tuned |",
        "|---|---|---|---|---|---|",
    ]
    for name, by in bc["field"].items():
        lines.append(
            f"| {name} | "
            + " | ".join(f"{by[v][i]:.2f}" for v in bc["speeds"] for i in (0, 1))
            + f" | {bc['chosen'].get(name, 'as road-ML + 1-D KF')} |"
        )
    lines += [
        "",
        "## (c) Configured channel off by +3 dB (P0) and +0.3 (gamma)",
        "",
        "| pipeline | 10 km/h mean | 10 km/h RMSE | 20 km/h mean | 20 km/h RMSE |",
        "|---|---|---|---|---|",
    ]
    for name, by in bc["mismatch"].items():
        lines.append(
            f"| {name} | "
            + " | ".join(f"{by[v][i]:.2f}" for v in bc["speeds"] for i in (0, 1))
            + " |"
        )
    for v, st in bc["calibration"].items():
        lines.append(
            f"\nOnline calibration at {v:.0f} km/h: P0 bias {st['p0_bias_db']:+.2f} dB "
            f"(RMS {st['p0_rms_db']:.2f} dB), gamma bias {st['gamma_bias']:+.3f} "
            f"(RMS {st['gamma_rms']:.3f})."
        )
    lines += [
        "",
        "![field](field.png)",
        "",
        "## (d) Consistency and OSPA",
        "",
        f"- IMM mean NEES {d['mean_nees']:.2f} (2 dof), run-averaged NEES inside the 95 % "
        f"bounds [{d['bounds'][0]:.2f}, {d['bounds'][1]:.2f}] at "
        f"{d['nees_in_bounds']:.0%} of steps;",
        f"- mean NIS {d['mean_nis']:.2f}, inside the bounds at {d['nis_in_bounds']:.0%} of steps;",
        f"- tracker OSPA (c = 10 m, p = 2) on 8 vehicles: {d['mean_ospa_m']:.2f} m.",
        "",
        "![consistency](consistency.png)",
        "",
        "## Summary",
        "",
        "```json",
        str(summary).replace("'", '"'),
        "```",
        "",
    ]
    return "\n".join(lines)


def run(
    runs: int = 200, out: Path = Path("results"), seed: int = 2026, console: Console | None = None
) -> dict[str, Any]:
    """Run every section; write ``accuracy.md`` and plots into ``out``; return the summary."""
    console = console or Console()
    out.mkdir(parents=True, exist_ok=True)
    site = load_site(SITES / "uab-campus.geojson")
    t0 = time.perf_counter()
    a = section_a(runs, seed, out, console)
    bc = section_bc(site, runs, seed, out, console)
    d = section_d(site, a, seed, out, console)
    f = bc["field"][BEST_PIPELINE]
    m = bc["mismatch"]["road-ML + 1-D KF + online self-calibration (the default)"]
    summary = {
        "bench": "accuracy",
        "field_10kmh_mean_m": round(f[10.0][0], 3),
        "field_20kmh_mean_m": round(f[20.0][0], 3),
        "mismatch_10kmh_mean_m": round(m[10.0][0], 3),
        "mismatch_20kmh_mean_m": round(m[20.0][0], 3),
        "sim_imm_over_raw": round(a["imm_over_raw"], 4),
        "sim_imm_over_best_single": round(a["imm_over_best_single"], 4),
    }
    seconds = time.perf_counter() - t0
    (out / "accuracy.md").write_text(_markdown(a, bc, d, summary, seconds))
    console.print(f"wrote {out / 'accuracy.md'} and plots in {seconds:.0f} s")
    return summary
