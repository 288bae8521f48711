"""The tracker: RSSI reports in, track estimates out, one track per vehicle.

Composed from parts, each chosen by ``TrackerConfig``:

1. positioning of each report (``ml``: maximum likelihood in the RSSI domain, ``wapm``:
   Weighted Average Power Method with linear-power weights, ``wapm-study``: WAPM with the
   reference study's dBm weights, ``multilat``: the study's range-domain weighted
   multilateration), optionally on the ``strongest_k`` readings only;
2. the road constraint (``none``; ``project``: the fix projected onto the nearest road;
   ``road-ml``: the maximum-likelihood position along the nearest road);
3. the motion model (``raw``: the fix itself; ``cv``, ``ct``, ``imm``: the 2-D filters of
   the batched engine; ``kf1d``: a 1-D nearly-constant-velocity KF along the road);
4. the lifecycle (``services.tracking.lifecycle``): initiation, M-of-N confirmation, NIS
   gating, coasting and deletion, out-of-order reports dropped.

``snapshot()`` freezes everything the tracker needs to go on exactly as it would have (each
track's filter state, covariances and model probabilities in the same slots, its lifecycle
record, the counters, the channel in use and, with self-calibration, the fitted channel,
its refit schedule and the parallel tracker), and ``Tracker.restore`` brings it back. Not
kept: the readings the calibrator stores, so a restored tracker refits from new reports.

A road fix with along-road variance ``s2`` and across-road standard deviation ``c`` feeds a
2-D filter as ``z`` = the road point with ``R = T diag(s2, c^2) T'``, ``T = [t n]`` the
road's tangent and normal. The tracker is pushed batches: ``step(reports) -> estimates``;
``tick(now_ms)`` coasts and deletes silent tracks.
"""

from __future__ import annotations

import zlib
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

from services.tracking.filters import BatchedIMM, BatchedKF1D, IMMParams, initial_state
from services.tracking.filters.models import model_family
from services.tracking.lifecycle import Lifecycle, LifecycleParams, Status, TrackRecord
from services.tracking.localization import (
    ChannelFit,
    OnlineChannelCalibrator,
    ml_fix,
    range_multilateration,
    road_ml_fix,
    strongest_k,
    wapm_fix,
)
from services.tracking.localization.sparse import Readings
from services.tracking.snapshot import SnapshotError, pack, unpack
from shared.contracts import RssiReport, TrackEstimate
from shared.roads import RoadNetwork
from shared.site import Channel, Site

__all__ = [
    "FixBatch",
    "Tracker",
    "TrackerConfig",
    "channel_from_fit",
    "channel_insensitive_config",
    "make_calibrator",
]

_STATUS: tuple[Status, ...] = get_args(Status)  # the codes of a snapshot's track status

FloatArray = npt.NDArray[np.float64]
Positioning = Literal["ml", "wapm", "wapm-study", "multilat"]
RoadMode = Literal["none", "project", "road-ml"]
Motion = Literal["raw", "cv", "ct", "imm", "kf1d"]


@dataclass(frozen=True)
class TrackerConfig:
    """How reports become tracks; the defaults are the most accurate pipeline."""

    positioning: Positioning = "ml"
    road: RoadMode = "road-ml"
    motion: Motion = "kf1d"
    strongest_k: int | None = None
    imm: IMMParams = field(default_factory=IMMParams)
    sigma_1d_mps2: float = 1.0
    across_road_m: float = 1.5
    fix_var_scale: float = 4.0
    candidate_road_m: float = 25.0
    road_snap_m: float = 25.0
    init_speed_sigma_mps: float = 12.0
    init_omega_sigma_radps: float = 0.3
    lifecycle: LifecycleParams = field(default_factory=LifecycleParams)
    self_calibrate: bool = True
    calibrate_every: int = 100
    calibration_min_readings: int = 1000

    def __post_init__(self) -> None:
        if self.motion == "kf1d" and self.road == "none":
            raise ValueError(
                "motion 'kf1d' tracks along a road: choose road 'project' or 'road-ml'"
            )
        if self.strongest_k is not None and self.strongest_k < 1:
            raise ValueError("strongest_k must be >= 1")


@dataclass(frozen=True)
class FixBatch:
    """Position fixes of a batch of reports, in the local frame."""

    xy: FloatArray  # (k, 2)
    cov: FloatArray  # (k, 2, 2)
    ok: npt.NDArray[np.bool_]  # (k,)
    road: npt.NDArray[np.int64]  # (k,) road index, -1 when unconstrained
    along: FloatArray  # (k,) along-road coordinate, m
    var_along: FloatArray  # (k,) along-road variance, m^2
    tangent: FloatArray  # (k, 2) unit tangent of the road at the fix


def channel_insensitive_config(lifecycle: LifecycleParams | None = None) -> TrackerConfig:
    """Linear-power WAPM, road projection and a 1-D KF: positions that need no P0 or gamma."""
    return TrackerConfig(
        positioning="wapm",
        road="project",
        motion="kf1d",
        lifecycle=lifecycle or LifecycleParams(),
        self_calibrate=False,
    )


def make_calibrator(
    site: Site, network: RoadNetwork, min_readings: int = 1000
) -> OnlineChannelCalibrator:
    """The online fit of P0, gamma and per-sensor offsets (offsets shrunk towards 0, 2 dB)."""
    ch = site.channel
    return OnlineChannelCalibrator(
        site.sensor_xy,
        ch.antenna_height_m,
        p0_dbm=site.sensor_p0_dbm,
        gamma=ch.gamma,
        sigma_db=max(ch.shadowing_db, 1.0),
        network=network,
        per_sensor=True,
        offset_prior_db=2.0,
        min_readings=min_readings,
        # reports are stored densely (one column per sensor): bound the memory on big sites
        capacity=max(200, min(5000, 10_000_000 // max(len(site.sensors), 1))),
        # with per-sensor offsets the common level is uncertain to about 2 dB / sqrt(n):
        # judge convergence on 1 dB (the per-sensor P0 are what positioning uses)
        tol_p0_db=1.0,
    )


def channel_from_fit(site: Site, fit: ChannelFit) -> tuple[Channel, FloatArray]:
    """The site's channel with a fitted P0 and gamma, and the fitted per-sensor P0."""
    channel = site.channel.model_copy(update={"p0_dbm": fit.p0_dbm, "gamma": fit.gamma})
    return channel, fit.sensor_p0_dbm(len(site.sensors))


class Tracker:
    """Tracks every vehicle of a site from its RSSI reports."""

    def __init__(self, site: Site, config: TrackerConfig | None = None) -> None:
        self.site = site
        self.config = config or TrackerConfig()
        self.network = RoadNetwork.from_site(site)
        self.lifecycle = Lifecycle(self.config.lifecycle)
        self.counters: Counter[str] = self.lifecycle.counters
        self.channel: Channel = site.channel
        self._p0 = np.array(site.sensor_p0_dbm, dtype=float)
        self._imm = BatchedIMM(self.imm_params, capacity=256)
        self._kf1d = BatchedKF1D(self.config.sigma_1d_mps2, capacity=256)
        self._shadow: Tracker | None = None
        self._calibrator: OnlineChannelCalibrator | None = None
        self._since_refit = 0
        if self.config.self_calibrate:
            self._start_calibration()

    # -- configuration -------------------------------------------------------------------

    @property
    def imm_params(self) -> IMMParams:
        """The 2-D filter: the IMM, or one of its models alone for ``cv`` / ``ct``."""
        p = self.config.imm
        if self.config.motion in ("cv", "ct"):
            return IMMParams.single(
                self.config.motion,
                sigma_cv_mps2=p.sigma_cv_mps2,
                sigma_ct_mps2=p.sigma_ct_mps2,
                sigma_omega_radps2=p.sigma_omega_radps2,
            )
        return p

    def set_channel(self, channel: Channel, p0_dbm: FloatArray | None = None) -> None:
        """Use another channel from now on (for example a self-calibrated one)."""
        self.channel = channel
        self._p0 = np.full(len(self.site.sensors), channel.p0_dbm) if p0_dbm is None else p0_dbm

    # -- self-calibration ----------------------------------------------------------------

    refit_backoff_max = 16  # a converged refit waits at most 16 times the stored reports

    def _start_calibration(self) -> None:
        """Track in parallel with a channel-insensitive pipeline and refit the channel from it.

        Linear-power WAPM, road projection and a 1-D KF use only the order and ratios of the
        readings, not P0 or gamma; their positions, paired with the reports, feed an online
        least-squares fit of P0, gamma and each sensor's offset. Once two successive refits
        agree (``OnlineChannelCalibrator.converged``) the tracker positions with the fit.

        A refit costs in proportion to the reports it stores (``n``, at the last refit).
        Until the fit has converged, it runs every ``calibrate_every`` reports but not
        before ``n / 2`` new ones. Once converged, a channel changes slowly: the next refit
        waits ``b n`` reports, ``b`` = 1, 4, 16, ... growing with every refit that stays
        converged, up to ``refit_backoff_max``, and the parallel tracker follows only a
        fixed ``1 / b`` of the vehicles (by a hash of their id), which renews the stored
        reports about once per interval. A refit that does not converge restarts the
        schedule.
        """
        self._shadow = Tracker(self.site, channel_insensitive_config(self.config.lifecycle))
        self._calibrator = make_calibrator(
            self.site, self.network, self.config.calibration_min_readings
        )
        self._settled_refits = 0  # successive refits that converged
        self._refit_reports = 0  # reports stored at the last refit
        self._seen_since_refit = 0  # reports received since the last refit
        self._vehicle_rank: dict[str, float] = {}

    @property
    def _refit_backoff(self) -> int:
        """``b`` of ``_start_calibration``: 0 until the fit has converged."""
        if self._settled_refits == 0:
            return 0
        return int(min(4 ** (self._settled_refits - 1), self.refit_backoff_max))

    def _followed(self, reports: Sequence[RssiReport]) -> Sequence[RssiReport]:
        """The reports of the vehicles the parallel tracker follows (``_start_calibration``)."""
        b = self._refit_backoff
        if b <= 1:
            return reports
        import zlib

        rank = self._vehicle_rank
        for r in reports:
            if r.vehicle not in rank:
                rank[r.vehicle] = zlib.crc32(r.vehicle.encode()) / 2.0**32
        return [r for r in reports if rank[r.vehicle] < 1.0 / b]

    def _refit_due(self) -> bool:
        """Whether enough reports came in since the last refit (``_start_calibration``)."""
        every, base, b = self.config.calibrate_every, self._refit_reports, self._refit_backoff
        if b == 0:
            return self._since_refit >= max(every, base // 2)
        return self._seen_since_refit >= max(every, b * base)

    @property
    def sensor_p0_dbm(self) -> FloatArray:
        """The per-sensor P0 positioning uses now."""
        return self._p0.copy()

    @property
    def calibrated(self) -> bool:
        """Whether positioning now uses a self-calibrated channel."""
        return self.counters["calibrations_applied"] > 0

    def _calibrate(self, reports: Sequence[RssiReport]) -> None:
        shadow, cal = self._shadow, self._calibrator
        if shadow is None or cal is None or not reports:
            return
        self._seen_since_refit += len(reports)
        followed = self._followed(reports)
        estimates = shadow.step(followed) if followed else []
        if estimates:
            row_of = {(r.vehicle, r.ts_ms): i for i, r in enumerate(followed)}
            rows = [row_of[(e.vehicle, e.ts_ms)] for e in estimates]
            readings = shadow.readings([followed[i] for i in rows])  # sparse: O(readings)
            cal.add(np.array([[e.x_m, e.y_m] for e in estimates]), readings)
            self._since_refit += len(estimates)
        if not estimates or not self._refit_due() or cal.n_reports < 50:
            return
        self._since_refit = self._seen_since_refit = 0
        self._refit_reports = cal.n_reports
        fit = cal.refit()
        self.counters["calibration_refits"] += 1
        if fit is not None and cal.converged:
            self.set_channel(*channel_from_fit(self.site, fit))
            self.counters["calibrations_applied"] += 1
            self._settled_refits += 1
        else:
            self._settled_refits = 0

    # -- positioning ---------------------------------------------------------------------

    def readings(self, reports: Sequence[RssiReport]) -> Readings:
        """The heard readings of each report (sparse: a city has thousands of sensors)."""
        index = self.site.sensor_index
        counts = [len(r.readings) for r in reports]
        total = sum(counts)
        cols = np.fromiter(
            (index.get(x.sensor, -1) for r in reports for x in r.readings), np.intp, total
        )
        values = np.fromiter((x.rssi_dbm for r in reports for x in r.readings), float, total)
        unknown = int(np.count_nonzero(cols < 0))
        if unknown:
            self.counters["unknown_sensor_readings"] += unknown
        return Readings.from_flat(counts, cols, values, len(index))

    def rssi_matrix(self, reports: Sequence[RssiReport]) -> FloatArray:
        """``(k, n_sensors)`` RSSI in dBm, NaN where a sensor was not heard."""
        return self.readings(reports).dense()

    def fixes(self, rssi: FloatArray | Readings) -> FixBatch:
        """Position every report (dense ``(k, n)`` or sparse) and apply the road constraint."""
        cfg = self.config
        ch = self.channel
        anchors = self.site.sensor_xy
        if cfg.strongest_k is not None:
            rssi = strongest_k(rssi, cfg.strongest_k)
        if cfg.positioning == "ml":
            f = ml_fix(
                rssi, anchors, self._p0, ch.gamma, max(ch.shadowing_db, 1.0), ch.antenna_height_m
            )
        elif cfg.positioning == "wapm":
            f = wapm_fix(rssi, anchors, weights="linear")
        elif cfg.positioning == "wapm-study":
            f = wapm_fix(rssi, anchors, weights="study")
        else:
            f = range_multilateration(
                rssi.dense() if isinstance(rssi, Readings) else rssi,
                anchors,
                self._p0,
                ch.gamma,
                max(ch.shadowing_db, 1.0),
                ch.antenna_height_m,
            )
        k = len(rssi)
        xy = np.array(f.xy, dtype=float)
        # the Fisher covariance ignores correlated shadowing and sensor offsets: inflate it
        cov = np.array(f.cov, dtype=float) * cfg.fix_var_scale
        ok = np.array(f.ok, dtype=bool)
        road = np.full(k, -1, dtype=np.int64)
        along = np.zeros(k)
        var_along = np.zeros(k)
        tangent = np.zeros((k, 2))
        if cfg.road == "none" or k == 0:
            return FixBatch(xy, cov, ok, road, along, var_along, tangent)
        proj = self.network.project(xy)
        near = ok & (proj.distance_m <= cfg.road_snap_m)
        road[near] = proj.road_idx[near]
        tangent[:] = proj.tangent
        along[:] = proj.along_m
        # along-road variance of a projected fix: t' C t
        var_along[:] = np.einsum("ki,kij,kj->k", proj.tangent, cov, proj.tangent)
        if cfg.road == "road-ml" and np.any(near):
            sel = np.flatnonzero(near)
            r = road_ml_fix(
                rssi.take(sel) if isinstance(rssi, Readings) else rssi[sel],
                anchors,
                self._p0,
                ch.gamma,
                max(ch.shadowing_db, 1.0),
                ch.antenna_height_m,
                self.network,
                candidate_m=cfg.candidate_road_m,
            )
            good = r.ok
            sel_ok = sel[good]
            road[sel_ok] = r.road_idx[good]
            along[sel_ok] = r.along_m[good]
            var_along[sel_ok] = r.var_along[good] * cfg.fix_var_scale
            xy[sel_ok] = r.xy[good]
            tangent[sel_ok] = r.tangent[good]
            road[sel[~good]] = -1
        elif np.any(near):
            xy[near] = proj.xy[near]
        return FixBatch(xy, cov, ok, road, along, var_along, tangent)

    def _road_measurement(
        self, fx: FixBatch, sel: npt.NDArray[np.int64]
    ) -> tuple[FloatArray, FloatArray]:
        """2-D measurement and covariance of the chosen fixes (road-aware where on a road)."""
        z = fx.xy[sel]
        R = fx.cov[sel].copy()
        on = fx.road[sel] >= 0
        if np.any(on):
            t = fx.tangent[sel][on]
            n = np.column_stack([-t[:, 1], t[:, 0]])
            s2 = np.maximum(fx.var_along[sel][on], 0.05)
            c2 = self.config.across_road_m**2
            R[on] = s2[:, None, None] * t[:, :, None] * t[:, None, :] + c2 * (
                n[:, :, None] * n[:, None, :]
            )
        return z, R

    # -- tracking ------------------------------------------------------------------------

    def step(self, reports: Sequence[RssiReport], now_ms: int | None = None) -> list[TrackEstimate]:
        """Apply a batch of reports; one estimate per processed report, in batch order.

        ``now_ms`` is the caller's clock when the batch arrived (a live service's wall
        clock): ``tick`` and ``coast`` then measure silence and predict on that clock, so
        a report stamped behind it is not taken for silence. Offline, leave it None.
        """
        if self._calibrator is not None:
            self._calibrate(reports)
        out: list[TrackEstimate | None] = [None] * len(reports)
        pending = list(range(len(reports)))
        while pending:
            # one round: at most one report per vehicle, earliest first
            seen: set[str] = set()
            this_round: list[int] = []
            rest: list[int] = []
            for i in sorted(pending, key=lambda j: reports[j].ts_ms):
                v = reports[i].vehicle
                (rest if v in seen else this_round).append(i)
                seen.add(v)
            for i, est in zip(
                this_round, self._round([reports[i] for i in this_round]), strict=True
            ):
                out[i] = est
            pending = rest
        if now_ms is not None:
            tracks = self.lifecycle.tracks
            for rep in reports:
                rec = tracks.get(rep.vehicle)
                if rec is not None:
                    rec.offset_ms = now_ms - rec.last_ms
        return [e for e in out if e is not None]

    def _round(self, reports: Sequence[RssiReport]) -> list[TrackEstimate | None]:
        cfg = self.config
        results: list[TrackEstimate | None] = [None] * len(reports)
        admitted: list[int] = []
        kinds: list[str] = []
        for i, rep in enumerate(reports):
            a = self.lifecycle.admit(rep.vehicle, rep.ts_ms)
            if a != "out_of_order":
                admitted.append(i)
                kinds.append(a)
        if not admitted:
            return results
        fx = self.fixes(self.readings([reports[i] for i in admitted]))
        self.counters["reports"] += len(admitted)
        new_rows: list[int] = []
        cont_rows: list[int] = []
        for row, (i, kind) in enumerate(zip(admitted, kinds, strict=True)):
            rec = self.lifecycle.tracks.get(reports[i].vehicle)
            if not fx.ok[row]:
                self.counters["no_fix"] += 1
                if kind == "new":
                    continue
            if kind == "new" or (rec is not None and self.lifecycle.lost(rec)):
                if not fx.ok[row]:
                    continue  # (counted above) a track starts or restarts on a fix
                if cfg.motion == "kf1d" and fx.road[row] < 0:
                    self.counters["no_road_fix"] += 1  # a 1-D track needs a road under it
                    continue
                new_rows.append(row)
            else:
                cont_rows.append(row)
        recs: dict[int, TrackRecord] = {}
        if new_rows:
            self._initiate([reports[admitted[r]] for r in new_rows], fx, np.array(new_rows), recs)
        if cont_rows:
            self._continue([reports[admitted[r]] for r in cont_rows], fx, np.array(cont_rows), recs)
        rows = sorted(recs)
        if rows:
            stamps = [(reports[admitted[r]].vehicle, reports[admitted[r]].ts_ms) for r in rows]
            ests = self._estimates(stamps, [recs[r] for r in rows], fx, np.array(rows))
            for r, e in zip(rows, ests, strict=True):
                results[admitted[r]] = e
        return results

    def _initiate(
        self,
        reports: Sequence[RssiReport],
        fx: FixBatch,
        rows: npt.NDArray[np.int64],
        recs: dict[int, TrackRecord],
    ) -> None:
        cfg = self.config
        k = len(rows)
        for rep in reports:
            old = self.lifecycle.tracks.get(rep.vehicle)
            if old is not None:
                self._release(old)
        if cfg.motion == "raw":
            for r, rep in zip(rows, reports, strict=True):
                recs[int(r)] = self.lifecycle.start(rep.vehicle, -1, rep.ts_ms)
            return
        vs2 = cfg.init_speed_sigma_mps**2
        if cfg.motion == "kf1d":
            slots = self._kf1d.allocate(k)
            x0 = np.column_stack([fx.along[rows], np.zeros(k)])
            P0 = np.zeros((k, 2, 2))
            P0[:, 0, 0] = np.maximum(fx.var_along[rows], 0.05)
            P0[:, 1, 1] = vs2
            self._kf1d.initiate(slots, x0, P0)
        else:
            slots = self._imm.allocate(k)
            z, R = self._road_measurement(fx, rows)
            x0, P0 = initial_state(z, R, cfg.init_speed_sigma_mps, cfg.init_omega_sigma_radps)
            self._imm.initiate(slots, x0, P0)
        for r, rep, slot in zip(rows, reports, slots, strict=True):
            rec = self.lifecycle.start(rep.vehicle, int(slot), rep.ts_ms)
            rec.road = int(fx.road[r])
            recs[int(r)] = rec

    def _release(self, rec: TrackRecord) -> None:
        if rec.slot < 0:
            return
        slots = np.array([rec.slot])
        (self._kf1d if self.config.motion == "kf1d" else self._imm).release(slots)
        rec.slot = -1

    def _continue(
        self,
        reports: Sequence[RssiReport],
        fx: FixBatch,
        rows: npt.NDArray[np.int64],
        recs: dict[int, TrackRecord],
    ) -> None:
        cfg = self.config
        lc = self.lifecycle
        tracks = [lc.tracks[rep.vehicle] for rep in reports]
        if cfg.motion == "raw":
            for r, rep, rec in zip(rows, reports, tracks, strict=True):
                lc.record(rec, rep.ts_ms, bool(fx.ok[r]))
                recs[int(r)] = rec
            return
        slots = np.array([t.slot for t in tracks], dtype=np.int64)
        dt = np.array(
            [(rep.ts_ms - t.state_ms) / 1000.0 for rep, t in zip(reports, tracks, strict=True)]
        )
        late = dt < 0.0  # newer than the last update, older than a coasting prediction
        if np.any(late):
            self.counters["late_after_coast"] += int(late.sum())
            dt = np.maximum(dt, 0.0)
        ok = fx.ok[rows].copy()
        if cfg.motion == "kf1d":
            self._switch_roads(tracks, fx, rows, dt)
            self._kf1d.predict(slots, dt)
            zhat, hph = self._kf1d.predicted_measurement(slots)
            z = fx.along[rows]
            rvar = np.maximum(fx.var_along[rows], 0.05)
            nis = (z - zhat) ** 2 / (hph + rvar)
            ok &= fx.road[rows] == np.array([t.road for t in tracks])
            gate = ok & ~self._gated(tracks, nis)
            if np.any(gate):
                self._kf1d.update(slots[gate], z[gate], rvar[gate])
        else:
            self._imm.predict(slots, dt)
            zhat, hph = self._imm.predicted_measurement(slots)
            z, R = self._road_measurement(fx, rows)
            S = hph + R
            d = z - zhat
            nis = np.einsum("ki,kij,kj->k", d, np.linalg.inv(S), d)
            gate = ok & ~self._gated(tracks, nis)
            if np.any(gate):
                self._imm.update(slots[gate], z[gate], R[gate])
            if np.any(~gate):
                self._imm.skip(slots[~gate])
        for r, rep, rec, accepted, fix_ok in zip(rows, reports, tracks, gate, ok, strict=True):
            if fix_ok and not accepted:
                self.counters["gated_fixes"] += 1
            lc.record(rec, rep.ts_ms, bool(accepted))
            recs[int(r)] = rec

    def _gated(self, tracks: Sequence[TrackRecord], nis: FloatArray) -> npt.NDArray[np.bool_]:
        """Outlier fixes: only confirmed tracks gate (a young track's velocity is unknown)."""
        confirmed = np.array([t.status == "confirmed" and t.updates >= 5 for t in tracks])
        return confirmed & (nis > self.config.lifecycle.gate_nis)

    def _switch_roads(
        self,
        tracks: Sequence[TrackRecord],
        fx: FixBatch,
        rows: npt.NDArray[np.int64],
        dt: FloatArray,
    ) -> None:
        """Carry a 1-D track onto the road its fix is now on (at a junction)."""
        for r, rec in zip(rows, tracks, strict=True):
            new_road = int(fx.road[r])
            if new_road < 0 or new_road == rec.road or not fx.ok[r]:
                continue
            slot = np.array([rec.slot])
            x, P = self._kf1d.estimate(slot)
            pos, tan = self.network.point_at(np.array([rec.road]), x[:, 0])
            vel = tan[0] * x[0, 1]
            proj = self.network.project_onto(np.array([new_road]), pos)
            s_new = float(proj.along_m[0])
            v_new = float(vel @ proj.tangent[0])
            P_new = P.copy()
            self._kf1d.initiate(slot, np.array([[s_new, v_new]]), P_new)
            rec.road = new_road
            self.counters["road_changes"] += 1

    # -- output --------------------------------------------------------------------------

    def _estimates(
        self,
        stamps: Sequence[tuple[str, int]],
        tracks: Sequence[TrackRecord],
        fx: FixBatch | None = None,
        rows: npt.NDArray[np.int64] | None = None,
    ) -> list[TrackEstimate]:
        """Estimates of ``tracks`` stamped ``(vehicle, ts_ms)``; raw fixes need ``fx, rows``."""
        cfg = self.config
        k = len(tracks)
        road = np.array([t.road for t in tracks], dtype=np.int64)
        along = np.full(k, np.nan)
        if cfg.motion == "raw":
            assert fx is not None and rows is not None
            pos = fx.xy[rows]
            vel = np.zeros((k, 2))
            cov = fx.cov[rows]
            probs: list[dict[str, float]] = [{} for _ in range(k)]
            road = fx.road[rows]
            along = np.where(road >= 0, fx.along[rows], np.nan)
        elif cfg.motion == "kf1d":
            slots = np.array([t.slot for t in tracks])
            x, P = self._kf1d.estimate(slots)
            pos, tan = self.network.point_at(road, x[:, 0])
            vel = tan * x[:, 1:2]
            nrm = np.column_stack([-tan[:, 1], tan[:, 0]])
            cov = (
                P[:, 0, 0, None, None] * tan[:, :, None] * tan[:, None, :]
                + (cfg.across_road_m**2) * nrm[:, :, None] * nrm[:, None, :]
            )
            along = x[:, 0]
            probs = [{"cv": 1.0, "ct": 0.0} for _ in range(k)]
        else:
            slots = np.array([t.slot for t in tracks])
            x5, P5, mu = self._imm.estimate(slots)
            pos = x5[:, [0, 2]]
            vel = x5[:, [1, 3]]
            cov = P5[:, [0, 2]][:, :, [0, 2]]
            # by family: the fixed-rate turn models count as CT
            fam = [model_family(n) for n in self.imm_params.models]
            probs = []
            for m in mu:
                d: dict[str, float] = {}
                for j, f in enumerate(fam):
                    d[f] = d.get(f, 0.0) + float(m[j])
                probs.append(d)
            proj = self.network.project(pos)
            near = proj.distance_m <= cfg.road_snap_m
            road = np.where(near, proj.road_idx, -1)
            along = np.where(near, proj.along_m, np.nan)
        lat, lon = self.site.frame.to_wgs84(pos[:, 0], pos[:, 1])
        lat = np.atleast_1d(lat)
        lon = np.atleast_1d(lon)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        heading = np.degrees(np.arctan2(vel[:, 0], vel[:, 1])) % 360.0
        ids = self.network.ids
        out = []
        for j, ((vehicle, ts_ms), rec) in enumerate(zip(stamps, tracks, strict=True)):
            c = cov[j]
            out.append(
                TrackEstimate(
                    vehicle=vehicle,
                    ts_ms=ts_ms,
                    lat=float(lat[j]),
                    lon=float(lon[j]),
                    x_m=float(pos[j, 0]),
                    y_m=float(pos[j, 1]),
                    vx_mps=float(vel[j, 0]),
                    vy_mps=float(vel[j, 1]),
                    cov_xy_m2=((float(c[0, 0]), float(c[0, 1])), (float(c[1, 0]), float(c[1, 1]))),
                    model_probs=probs[j],
                    status=rec.status,
                    road=ids[int(road[j])] if road[j] >= 0 else None,
                    along_m=None if not np.isfinite(along[j]) else float(along[j]),
                    speed_mps=float(speed[j]),
                    heading_deg=float(heading[j]) if heading[j] < 360.0 else 0.0,
                    fix_method=f"{cfg.positioning}+{cfg.road}+{cfg.motion}",
                )
            )
        return out

    def coast(self, now_ms: int) -> list[TrackEstimate]:
        """Predict every coasting track to ``now_ms`` (no measurement) and report it.

        Each prediction is stamped in its track's report clock (``now_ms`` less the
        offset seen at its last update: see ``step``).
        """
        if self.config.motion == "raw":
            return []
        recs = [
            r
            for r in self.lifecycle.tracks.values()
            if r.status == "coasting" and r.slot >= 0 and now_ms - r.offset_ms > r.state_ms
        ]
        if not recs:
            return []
        slots = np.array([r.slot for r in recs])
        targets = [now_ms - r.offset_ms for r in recs]
        dt = np.array([(t - r.state_ms) / 1000.0 for t, r in zip(targets, recs, strict=True)])
        if self.config.motion == "kf1d":
            self._kf1d.predict(slots, dt)
        else:
            self._imm.predict(slots, dt)
            self._imm.skip(slots)
        for t, r in zip(targets, recs, strict=True):
            r.state_ms = t
        return self._estimates([(r.vehicle, t) for t, r in zip(targets, recs, strict=True)], recs)

    def tick(self, now_ms: int) -> tuple[list[str], list[str]]:
        """Mark silent tracks coasting and delete long-silent ones; returns their vehicle ids."""
        coasting, deleted = self.lifecycle.silent(now_ms)
        for rec in deleted:
            self._release(rec)
        return [r.vehicle for r in coasting], [r.vehicle for r in deleted]

    # -- snapshots -----------------------------------------------------------------------

    @property
    def fingerprint(self) -> str:
        """Identifies the configuration (a snapshot only restores into the same one)."""
        return f"{zlib.crc32(repr(self.config).encode()):08x}"

    def snapshot(self, scope: str = "", taken_ms: int | None = None) -> bytes:
        """Everything needed to go on exactly from here (module doc), as bytes.

        ``scope`` names whose tracks these are (``shard-0-of-2``); ``restore`` refuses a
        snapshot of another scope. ``taken_ms`` is the wall clock of the snapshot.
        """
        recs = list(self.lifecycle.tracks.values())
        k, n_out = len(recs), self.config.lifecycle.confirm_n
        outcomes = np.full((k, n_out), -1, dtype=np.int8)
        for i, rec in enumerate(recs):
            outcomes[i, : len(rec.outcomes)] = list(rec.outcomes)
        fields = np.array(
            [
                (
                    r.slot,
                    r.created_ms,
                    r.last_ms,
                    r.state_ms,
                    r.offset_ms,
                    r.updates,
                    r.gated_in_row,
                    r.road,
                    _STATUS.index(r.status),
                )
                for r in recs
            ],
            dtype=np.int64,
        ).reshape(k, 9)
        header: dict[str, Any] = {
            "site": self.site.id,
            "scope": scope,
            "motion": self.config.motion,
            "config": self.fingerprint,
            "taken_ms": taken_ms,
            "tracks": k,
            "counters": dict(self.counters),
            "channel": {"p0_dbm": self.channel.p0_dbm, "gamma": self.channel.gamma},
            "since_refit": self._since_refit,
        }
        arrays: dict[str, npt.ArrayLike] = {
            "vehicle": np.array([r.vehicle for r in recs], dtype=np.str_),
            "track": fields,
            "outcomes": outcomes,
            "sensor_p0_dbm": self._p0,
        }
        if self.config.motion != "raw":
            bank = self._kf1d if self.config.motion == "kf1d" else self._imm
            slots = np.flatnonzero(bank._slots.used)
            header["bank_capacity"] = bank.capacity
            arrays["bank_slots"] = slots
            arrays["bank_x"] = bank._x[..., slots]
            arrays["bank_P"] = bank._P[..., slots]
            if bank is self._imm:
                arrays["bank_mu"] = self._imm._mu[:, slots]
                arrays["bank_cbar"] = self._imm._cbar[:, slots]
        cal, shadow = self._calibrator, self._shadow
        if cal is not None and shadow is not None:
            fit = cal.fit
            header["calibration"] = {
                "p0_dbm": fit.p0_dbm,
                "gamma": fit.gamma,
                "sigma_db": fit.sigma_db,
                "n": fit.n,
                "converged": cal.converged,
                "settled_refits": self._settled_refits,
                "refit_reports": self._refit_reports,
                "seen_since_refit": self._seen_since_refit,
                "offsets": fit.sensor_offsets_db is not None,
            }
            arrays["cal_cov"] = fit.cov
            if fit.sensor_offsets_db is not None:
                arrays["cal_offsets"] = fit.sensor_offsets_db
            arrays["shadow"] = np.frombuffer(shadow.snapshot(scope, taken_ms), dtype=np.uint8)
        return pack(header, arrays)

    @classmethod
    def restore(
        cls, site: Site, data: bytes, config: TrackerConfig | None = None, scope: str = ""
    ) -> Tracker:
        """A tracker of ``site`` and ``config`` in the state of ``snapshot(scope)``.

        ``SnapshotError`` for a snapshot of another site, scope, configuration or version.
        """
        tracker = cls(site, config)
        head, arr = unpack(
            data,
            {
                "site": site.id,
                "scope": scope,
                "motion": tracker.config.motion,
                "config": tracker.fingerprint,
            },
        )
        try:
            tracker._load(head, arr, scope)
        except (KeyError, IndexError, ValueError, TypeError) as exc:
            raise SnapshotError(f"inconsistent snapshot: {exc!r}") from exc
        return tracker

    def _load(self, head: dict[str, Any], arr: dict[str, npt.NDArray[Any]], scope: str) -> None:
        cfg = self.config
        fields = arr["track"].reshape(-1, 9)
        vehicles = [str(v) for v in arr["vehicle"]]
        if len(vehicles) != fields.shape[0]:
            raise ValueError("track fields and vehicles differ in length")
        tracks = self.lifecycle.tracks
        for vehicle, row, outs in zip(vehicles, fields.tolist(), arr["outcomes"], strict=True):
            slot, created, last, state, offset, updates, gated, road, status = row
            tracks[vehicle] = TrackRecord(
                vehicle=vehicle,
                slot=slot,
                created_ms=created,
                last_ms=last,
                status=_STATUS[status],
                outcomes=deque(bool(o) for o in outs if o >= 0),
                gated_in_row=gated,
                updates=updates,
                road=road,
                state_ms=state,
                offset_ms=offset,
            )
        self.counters.clear()
        self.counters.update({str(k): int(v) for k, v in head["counters"].items()})
        channel = head["channel"]
        self.set_channel(
            self.site.channel.model_copy(
                update={"p0_dbm": float(channel["p0_dbm"]), "gamma": float(channel["gamma"])}
            ),
            np.array(arr["sensor_p0_dbm"], dtype=float),
        )
        self._since_refit = int(head["since_refit"])
        if cfg.motion != "raw":
            cap, slots = int(head["bank_capacity"]), np.asarray(arr["bank_slots"], dtype=np.intp)
            bank: BatchedKF1D | BatchedIMM
            if cfg.motion == "kf1d":
                bank = self._kf1d = BatchedKF1D(cfg.sigma_1d_mps2, capacity=cap)
            else:
                bank = self._imm = BatchedIMM(self.imm_params, capacity=cap)
                self._imm._mu[:, slots] = arr["bank_mu"]
                self._imm._cbar[:, slots] = arr["bank_cbar"]
            bank._slots.used[slots] = True
            bank._x[..., slots] = arr["bank_x"]
            bank._P[..., slots] = arr["bank_P"]
        cal_head = head.get("calibration")
        if cal_head is not None and self._calibrator is not None:
            cal = self._calibrator
            cal._fit = ChannelFit(
                p0_dbm=float(cal_head["p0_dbm"]),
                gamma=float(cal_head["gamma"]),
                sensor_offsets_db=(
                    np.array(arr["cal_offsets"], dtype=float) if cal_head["offsets"] else None
                ),
                sigma_db=float(cal_head["sigma_db"]),
                cov=np.array(arr["cal_cov"], dtype=float),
                n=int(cal_head["n"]),
            )
            cal._previous = None
            cal._converged = bool(cal_head["converged"])
            self._settled_refits = int(cal_head["settled_refits"])
            self._refit_reports = int(cal_head["refit_reports"])
            self._seen_since_refit = int(cal_head["seen_since_refit"])
            self._shadow = Tracker.restore(
                self.site,
                arr["shadow"].tobytes(),
                channel_insensitive_config(cfg.lifecycle),
                scope,
            )
