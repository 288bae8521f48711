"""The track pipeline: reports -> fixes (a ``Locator``) -> tracks (lifecycle + ``MotionModel``).

Pushed a batch, ``step(reports) -> estimates``: the batch is applied in rounds of at most
one report per vehicle, earliest first. Each report is admitted by the lifecycle (new,
continued, out of order), positioned, and either starts a track (on a fix, and on a road
when the motion model needs one) or corrects its track: the model predicts over the
track's own ``dt`` and applies the fix unless it is an outlier, a normalised innovation
squared above ``gate_nis`` on a confirmed track with at least 5 updates. ``tick`` marks
silent tracks coasting and deletes long-silent ones; ``coast`` predicts coasting tracks.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from itertools import chain
from operator import attrgetter

import numpy as np
import numpy.typing as npt

from services.tracking.lifecycle import Lifecycle, LifecycleParams, TrackRecord
from services.tracking.localization.base import ChannelParams, FixBatch, Locator, Rssi
from services.tracking.localization.sparse import Readings
from services.tracking.motion.base import MotionModel, Round
from services.tracking.snapshot import PartState
from shared.arrays import FloatArray, IntArray
from shared.contracts import TrackEstimate
from shared.frames import RssiLike
from shared.roads import RoadNetwork
from shared.site import Site

__all__ = ["TrackPipeline"]

_READINGS = attrgetter("readings")
_SENSOR = attrgetter("sensor")
_RSSI = attrgetter("rssi_dbm")


class TrackPipeline:
    """Tracks the vehicles of a site with one locator and one motion model."""

    def __init__(
        self,
        site: Site,
        network: RoadNetwork,
        locator: Locator,
        motion: MotionModel,
        channel: ChannelParams,
        *,
        lifecycle: LifecycleParams,
        fix_method: str,
    ) -> None:
        self.site = site
        self.network = network
        self.locator = locator
        self.motion = motion
        self.channel = channel
        self.lifecycle = Lifecycle(lifecycle)
        self.counters: Counter[str] = self.lifecycle.counters
        self.fix_method = fix_method

    # -- positioning ---------------------------------------------------------------------

    def readings(self, reports: Sequence[RssiLike]) -> Readings:
        """The heard readings of each report (sparse: a city has thousands of sensors)."""
        index = self.site.sensor_index
        groups = list(map(_READINGS, reports))
        counts = list(map(len, groups))
        total = sum(counts)
        flat = list(chain.from_iterable(groups))
        try:
            cols = np.fromiter(map(index.__getitem__, map(_SENSOR, flat)), np.intp, total)
        except KeyError:  # an unknown sensor: -1, counted
            cols = np.fromiter((index.get(x.sensor, -1) for x in flat), np.intp, total)
        values = np.fromiter(map(_RSSI, flat), float, total)
        unknown = int(np.count_nonzero(cols < 0))
        if unknown:
            self.counters["unknown_sensor_readings"] += unknown
        return Readings.from_flat(counts, cols, values, len(index))

    def fixes(self, rssi: Rssi) -> FixBatch:
        """Position every report (dense ``(k, n)`` or sparse readings)."""
        return self.locator.locate(rssi, self.channel)

    # -- tracking ------------------------------------------------------------------------

    def step(self, reports: Sequence[RssiLike], now_ms: int | None = None) -> list[TrackEstimate]:
        """Apply a batch of reports; one estimate per processed report, in batch order.

        ``now_ms`` is the caller's clock when the batch arrived (a live service's wall
        clock): ``tick`` and ``coast`` then measure silence and predict on that clock, so
        a report stamped behind it is not taken for silence. Offline, leave it None.
        """
        out: list[TrackEstimate | None] = [None] * len(reports)
        pending = list(range(len(reports)))
        while pending:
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

    def _round(self, reports: Sequence[RssiLike]) -> list[TrackEstimate | None]:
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
                if self.motion.needs_road and fx.road[row] < 0:
                    self.counters["no_road_fix"] += 1
                    continue
                new_rows.append(row)
            else:
                cont_rows.append(row)
        recs: dict[int, TrackRecord] = {}
        for group, apply in ((new_rows, self._initiate), (cont_rows, self._continue)):
            if group:
                batch = [reports[admitted[r]] for r in group]
                recs.update(zip(group, apply(batch, fx, np.array(group)), strict=True))
        rows = sorted(recs)
        if rows:
            stamps = [(reports[admitted[r]].vehicle, reports[admitted[r]].ts_ms) for r in rows]
            ests = self._estimates(stamps, [recs[r] for r in rows], fx, np.array(rows))
            for r, e in zip(rows, ests, strict=True):
                results[admitted[r]] = e
        return results

    def _initiate(
        self, reports: Sequence[RssiLike], fx: FixBatch, rows: IntArray
    ) -> list[TrackRecord]:
        """Start (or restart) the tracks of ``reports`` on their fixes ``fx[rows]``."""
        for rep in reports:
            old = self.lifecycle.tracks.get(rep.vehicle)
            if old is not None:
                self._release(old)
        slots, roads = self.motion.start(fx, rows)
        started = []
        for rep, slot, road in zip(reports, slots, roads, strict=True):
            rec = self.lifecycle.start(rep.vehicle, int(slot), rep.ts_ms)
            rec.road = int(road)
            started.append(rec)
        return started

    def _release(self, rec: TrackRecord) -> None:
        if rec.slot < 0:
            return
        self.motion.release(rec.slot)
        rec.slot = -1

    def _continue(
        self, reports: Sequence[RssiLike], fx: FixBatch, rows: IntArray
    ) -> list[TrackRecord]:
        """Correct the tracks of ``reports`` with their fixes ``fx[rows]``."""
        lc = self.lifecycle
        tracks = [lc.tracks[rep.vehicle] for rep in reports]
        dt = np.array(
            [(rep.ts_ms - t.state_ms) / 1000.0 for rep, t in zip(reports, tracks, strict=True)]
        )
        late = dt < 0.0  # newer than the last update, older than a coasting prediction
        if np.any(late):
            self.counters["late_after_coast"] += int(late.sum())
            dt = np.maximum(dt, 0.0)
        c = self.motion.correct(Round(tracks, fx, rows, dt, self._gated))
        if c.road_changes:
            self.counters["road_changes"] += c.road_changes
        for rep, rec, accepted, fix_ok in zip(reports, tracks, c.accepted, c.ok, strict=True):
            if fix_ok and not accepted:
                self.counters["gated_fixes"] += 1
            lc.record(rec, rep.ts_ms, bool(accepted))
        return tracks

    def _gated(self, tracks: Sequence[TrackRecord], nis: FloatArray) -> npt.NDArray[np.bool_]:
        """Outlier fixes: only confirmed tracks gate (a young track's velocity is unknown)."""
        confirmed = np.array([t.status == "confirmed" and t.updates >= 5 for t in tracks])
        return confirmed & (nis > self.lifecycle.params.gate_nis)

    # -- output --------------------------------------------------------------------------

    def _estimates(
        self,
        stamps: Sequence[tuple[str, int]],
        tracks: Sequence[TrackRecord],
        fx: FixBatch | None = None,
        rows: IntArray | None = None,
    ) -> list[TrackEstimate]:
        """Estimates of ``tracks`` stamped ``(vehicle, ts_ms)``; raw fixes need ``fx, rows``."""
        kin = self.motion.kinematics(tracks, fx, rows)
        pos, vel, cov, road, along = kin.pos, kin.vel, kin.cov, kin.road, kin.along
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
                    model_probs=kin.probs[j],
                    status=rec.status,
                    road=ids[int(road[j])] if road[j] >= 0 else None,
                    along_m=None if not np.isfinite(along[j]) else float(along[j]),
                    speed_mps=float(speed[j]),
                    heading_deg=float(heading[j]) if heading[j] < 360.0 else 0.0,
                    fix_method=self.fix_method,
                )
            )
        return out

    def coast(self, now_ms: int) -> list[TrackEstimate]:
        """Predict every coasting track to ``now_ms`` (no measurement) and report it.

        Each prediction is stamped in its track's report clock (``now_ms`` less the
        offset seen at its last update: see ``step``). Tracks with no state are not.
        """
        recs = [
            r
            for r in self.lifecycle.tracks.values()
            if r.status == "coasting" and r.slot >= 0 and now_ms - r.offset_ms > r.state_ms
        ]
        if not recs:
            return []
        slots = np.array([r.slot for r in recs], dtype=np.int64)
        targets = [now_ms - r.offset_ms for r in recs]
        dt = np.array([(t - r.state_ms) / 1000.0 for t, r in zip(targets, recs, strict=True)])
        self.motion.coast(slots, dt)
        for t, r in zip(targets, recs, strict=True):
            r.state_ms = t
        return self._estimates([(r.vehicle, t) for t, r in zip(targets, recs, strict=True)], recs)

    def tick(self, now_ms: int) -> tuple[list[str], list[str]]:
        """Mark silent tracks coasting and delete long-silent ones; returns their vehicle ids."""
        coasting, deleted = self.lifecycle.silent(now_ms)
        for rec in deleted:
            self._release(rec)
        return [r.vehicle for r in coasting], [r.vehicle for r in deleted]

    # -- state ---------------------------------------------------------------------------

    def export_state(self) -> PartState:
        """The track records and counters, and the motion model's state."""
        return PartState(
            parts={
                "tracks": self.lifecycle.export_state(),
                "motion": self.motion.export_state(),
            }
        )

    def import_state(self, state: PartState) -> None:
        """Go on from a state of ``export_state``."""
        self.lifecycle.import_state(state.part("tracks"))
        self.motion.import_state(state.part("motion"))
