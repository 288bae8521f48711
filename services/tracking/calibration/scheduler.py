"""The calibration scheduler: when to refit the channel, and when the fit takes over.

A shadow pipeline that needs no P0 or gamma (linear-power WAPM, road projection, a 1-D KF:
it uses only the order and ratios of the readings) tracks the same reports; its positions,
paired with the reports, feed the online calibrator. A fit takes over once two successive
refits agree (``OnlineChannelCalibrator.converged``).

Schedule, with ``n`` the reports stored at the last refit and ``b`` the backoff: until
the fit has converged (``b = 0``) a refit runs every ``every`` shadow estimates but not
before ``n / 2`` new ones; once converged, after ``max(every, b n)`` reports received,
``b = 4^(r - 1)`` for ``r`` successive converged refits, at most ``backoff_max``, and the
shadow pipeline follows only the vehicles whose ``crc32(id) / 2^32 < 1 / b``, which renews
the stored reports about once per interval. A refit that does not converge restarts the
schedule. Refits need at least 50 stored reports.

However many vehicles a shard tracks, the shadow pipeline follows about ``max_followed``
of them (the same hash, below ``max_followed / V`` for ``V`` tracked vehicles), and the
schedule counts the reports received at that share (``max_followed / V`` of each): a city
is refitted as often as a site of ``max_followed`` vehicles. The calibrator stores a
bounded window of reports (``capacity``), so a city's worth of vehicles would only renew
it faster, at the cost of a second pipeline on every report and of a refit (seconds of a
core on a city's sensors) every few seconds. A small site is followed whole. While it
follows a share, the shadow pipeline steps in batches of at least ``shadow_batch``
reports (or of ``shadow_hold_ms`` of report time): its positions are only for the fit,
which needs no haste, and a tick's few followed reports would cost it a whole batch's
fixed cost each time.

Where a refit runs (``worker``): without a ``Refitter``, in the step that makes it due, as
above; with one, off the tracking loop: the step submits a copy of the calibrator and the
first step (or ``collect``) after the fit is ready adopts it
(``OnlineChannelCalibrator.adopt``, the same checks), so the schedule counts from the
submission, one refit at a time. A refit that failed (its worker died) changes nothing and
the next one comes on schedule. A pending refit is not part of a snapshot:
``import_state`` drops it and the schedule goes on.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.tracking.calibration.fit import ChannelFit
from services.tracking.calibration.online import OnlineChannelCalibrator
from services.tracking.calibration.worker import Pending, Refitter
from services.tracking.pipeline import TrackPipeline
from services.tracking.snapshot import PartState
from shared.arrays import FloatArray
from shared.contracts import RssiReport
from shared.roads import RoadNetwork
from shared.site import Channel, Site

__all__ = ["CalibrationScheduler", "Refit", "channel_from_fit", "make_calibrator"]

MIN_REPORTS = 50  # stored reports a refit needs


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


@dataclass(frozen=True)
class Refit:
    """A refit that ran: ``fit`` is the channel to take over, None when it did not converge
    (or ``failed``: it did not run to the end, off the loop). ``took_s``: its own time."""

    fit: ChannelFit | None
    failed: bool = False
    took_s: float = 0.0


class CalibrationScheduler:
    """Feeds the calibrator from a shadow pipeline and refits on the schedule (module doc)."""

    backoff_max = 16  # a converged refit waits at most 16 times the stored reports
    max_followed = 200  # vehicles the shadow pipeline follows at most, about (module doc)
    shadow_batch = 64  # following a share: the shadow steps on this many reports at least
    shadow_hold_ms = 2000  # ... or on what it holds once it spans this much report time

    def __init__(
        self,
        shadow: TrackPipeline,
        calibrator: OnlineChannelCalibrator,
        every: int,
        refitter: Refitter | None = None,
    ) -> None:
        self.shadow = shadow
        self.calibrator = calibrator
        self.every = every
        self.refitter = refitter  # None: refits run in the step (module doc)
        self.pending: Pending | None = None
        self.settled_refits = 0  # successive refits that converged
        self.refit_reports = 0  # reports stored at the last refit
        self.seen_since_refit = 0.0  # reports received since the last refit (at the share)
        self.since_refit = 0  # shadow estimates stored since the last refit
        self._rank: dict[str, float] = {}
        self._held: list[RssiReport] = []  # followed reports for the shadow's next batch

    @property
    def backoff(self) -> int:
        """``b`` of the module doc: 0 until the fit has converged."""
        if self.settled_refits == 0:
            return 0
        return int(min(4 ** (self.settled_refits - 1), self.backoff_max))

    def _followed(self, reports: Sequence[RssiReport], capped: float) -> Sequence[RssiReport]:
        """The reports of the vehicles the shadow pipeline follows (``capped``: the share
        ``max_followed`` leaves, module doc)."""
        share = min(1.0 / max(self.backoff, 1), capped)
        if share >= 1.0:
            return reports
        rank = self._rank
        if len(rank) > 100_000:  # vehicles come and go: bounded, as the other caches
            rank.clear()
        for r in reports:
            if r.vehicle not in rank:
                rank[r.vehicle] = zlib.crc32(r.vehicle.encode()) / 2.0**32
        return [r for r in reports if rank[r.vehicle] < share]

    def _due(self) -> bool:
        """Whether enough reports came in since the last refit."""
        every, base, b = self.every, self.refit_reports, self.backoff
        if b == 0:
            return self.since_refit >= max(every, base // 2)
        return self.seen_since_refit >= max(every, b * base)

    def observe(self, reports: Sequence[RssiReport], vehicles: int = 0) -> Refit | None:
        """Track ``reports`` in the shadow pipeline, store them, and refit when due;
        ``vehicles``: how many the tracker follows now (module doc).

        Returns the refit that ended in this step, if any (module doc).
        """
        shadow, cal = self.shadow, self.calibrator
        if not reports:
            return None
        done = self.collect()
        capped = min(1.0, self.max_followed / max(vehicles, 1))
        self.seen_since_refit += len(reports) * capped
        followed = self._followed(reports, capped)
        if capped < 1.0 or self._held:  # a share: in batches (module doc)
            held = self._held
            held.extend(followed)
            if not held or (
                len(held) < self.shadow_batch
                and held[-1].ts_ms - held[0].ts_ms < self.shadow_hold_ms
            ):
                return done
            followed, self._held = held, []
        estimates = shadow.step(followed) if followed else []
        if estimates:
            row_of = {(r.vehicle, r.ts_ms): i for i, r in enumerate(followed)}
            rows = [row_of[(e.vehicle, e.ts_ms)] for e in estimates]
            readings = shadow.readings([followed[i] for i in rows])  # sparse: O(readings)
            cal.add(np.array([[e.x_m, e.y_m] for e in estimates]), readings)
            self.since_refit += len(estimates)
        if (
            not estimates
            or self.pending is not None
            or not self._due()
            or cal.n_reports < MIN_REPORTS
        ):
            return done
        self.since_refit, self.seen_since_refit = 0, 0.0
        self.refit_reports = cal.n_reports
        if self.refitter is None:
            t0 = time.perf_counter()
            fit = cal.refit()
            return self._settle(fit, time.perf_counter() - t0)
        self.pending = self.refitter.submit(cal.refit_job())
        return done

    def collect(self) -> Refit | None:
        """The pending refit if it is done, adopted (``observe`` does it first; a caller
        may also between batches)."""
        pending, refitter = self.pending, self.refitter
        if pending is None or refitter is None or not pending.done():
            return None
        self.pending = None
        solved = refitter.collect(pending)
        if solved is None:
            return Refit(None, failed=True)
        return self._settle(self.calibrator.adopt(solved.fit), solved.took_s)

    def _settle(self, fit: ChannelFit | None, took_s: float) -> Refit:
        if fit is not None and self.calibrator.converged:
            self.settled_refits += 1
            return Refit(fit, took_s=took_s)
        self.settled_refits = 0
        return Refit(None, took_s=took_s)

    def export_state(self) -> PartState:
        """The schedule, the calibrator's fit and the shadow pipeline (not stored readings,
        nor the reports held for the shadow's next batch)."""
        return PartState(
            meta={
                "settled_refits": self.settled_refits,
                "refit_reports": self.refit_reports,
                "seen_since_refit": self.seen_since_refit,
                "since_refit": self.since_refit,
            },
            parts={
                "calibrator": self.calibrator.export_state(),
                "shadow": self.shadow.export_state(),
            },
        )

    def import_state(self, state: PartState) -> None:
        """Go on from a state of ``export_state`` (a pending refit is dropped)."""
        if self.pending is not None:
            self.pending.future.cancel()
            self.pending = None
        self._held = []
        meta = state.meta
        self.settled_refits = int(meta["settled_refits"])
        self.refit_reports = int(meta["refit_reports"])
        self.seen_since_refit = float(meta["seen_since_refit"])
        self.since_refit = int(meta["since_refit"])
        self.calibrator.import_state(state.part("calibrator"))
        self.shadow.import_state(state.part("shadow"))
