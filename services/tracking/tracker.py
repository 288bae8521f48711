"""The tracker: RSSI reports in, track estimates out, one track per vehicle.

Composed from parts chosen once from ``TrackerConfig`` (``config``): a ``TrackPipeline``
(``pipeline``) of a ``Locator`` (``localization``) and a ``MotionModel`` (``motion``) over
the track lifecycle, the channel the locator positions with, and, with self-calibration,
a ``CalibrationScheduler`` (``calibration.scheduler``) whose refits replace that channel.
Refits run in the step that makes them due unless the tracker is given a ``Refitter``
(``calibration.worker``, as the live service does): then off the loop, and a later step
takes the fit over.

``snapshot()`` freezes everything needed to go on exactly as before: each part's
``export_state`` (track records and counters, the motion model's filter bank, the channel,
the calibration schedule, fit and shadow pipeline) in one versioned archive
(``snapshot``); ``Tracker.restore`` imports them into a tracker of the same configuration.
Not kept: the readings the calibrator stores, so a restored tracker refits from new reports,
and a refit still running.
"""

from __future__ import annotations

import zlib
from collections import Counter
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from services.tracking.calibration.scheduler import (
    CalibrationScheduler,
    Refit,
    channel_from_fit,
    make_calibrator,
)
from services.tracking.calibration.worker import Refitter
from services.tracking.config import (
    TrackerConfig,
    build_locator,
    build_motion,
    channel_insensitive_config,
)
from services.tracking.lifecycle import Lifecycle
from services.tracking.localization.base import ChannelParams, FixBatch, Rssi
from services.tracking.localization.sparse import Readings
from services.tracking.pipeline import TrackPipeline
from services.tracking.snapshot import PartState, SnapshotError, pack_state, unpack_state
from shared.arrays import FloatArray
from shared.contracts import RssiReport, TrackEstimate
from shared.frames import RssiLike
from shared.roads import RoadNetwork
from shared.site import Channel, Site

__all__ = ["Tracker", "TrackerConfig", "build_pipeline"]


def build_pipeline(
    site: Site, network: RoadNetwork, config: TrackerConfig, channel: ChannelParams
) -> TrackPipeline:
    """The pipeline of ``config`` (its locator and motion model) on ``site``."""
    return TrackPipeline(
        site,
        network,
        build_locator(config, site.sensor_xy, network),
        build_motion(config, network),
        channel,
        lifecycle=config.lifecycle,
        fix_method=config.fix_method,
    )


class Tracker:
    """Tracks every vehicle of a site from its RSSI reports."""

    def __init__(
        self, site: Site, config: TrackerConfig | None = None, *, refitter: Refitter | None = None
    ) -> None:
        """``refitter``: where self-calibration refits run (module doc); None: in the step."""
        self.site = site
        self.config = config or TrackerConfig()
        self.network = RoadNetwork.from_site(site)
        self.channel: Channel = site.channel
        p0 = np.array(site.sensor_p0_dbm, dtype=float)
        self.pipeline = build_pipeline(
            site, self.network, self.config, ChannelParams.of(site.channel, p0)
        )
        self.calibration: CalibrationScheduler | None = None
        if self.config.self_calibrate:
            cfg = self.config
            shadow_cfg = channel_insensitive_config(cfg.lifecycle)
            shadow = build_pipeline(
                site, self.network, shadow_cfg, ChannelParams.of(site.channel, p0.copy())
            )
            self.calibration = CalibrationScheduler(
                shadow,
                make_calibrator(site, self.network, cfg.calibration_min_readings),
                cfg.calibrate_every,
                refitter,
            )
        self.last_refit: Refit | None = None  # the last refit that ended

    # -- parts ---------------------------------------------------------------------------

    @property
    def lifecycle(self) -> Lifecycle:
        """The tracks and their lifecycle."""
        return self.pipeline.lifecycle

    @property
    def counters(self) -> Counter[str]:
        """What happened so far (reports, fixes, tracks, refits)."""
        return self.pipeline.counters

    @property
    def sensor_p0_dbm(self) -> FloatArray:
        """The per-sensor P0 positioning uses now."""
        return np.array(self.pipeline.channel.p0_dbm, dtype=float)

    @property
    def calibrated(self) -> bool:
        """Whether positioning now uses a self-calibrated channel."""
        return self.counters["calibrations_applied"] > 0

    def set_channel(self, channel: Channel, p0_dbm: FloatArray | None = None) -> None:
        """Use another channel from now on (for example a self-calibrated one)."""
        self.channel = channel
        p0 = np.full(len(self.site.sensors), channel.p0_dbm) if p0_dbm is None else p0_dbm
        self.pipeline.channel = ChannelParams.of(channel, p0)

    def readings(self, reports: Sequence[RssiLike]) -> Readings:
        """The heard readings of each report (sparse); unknown sensors are counted."""
        return self.pipeline.readings(reports)

    def fixes(self, rssi: Rssi) -> FixBatch:
        """Position every report (dense ``(k, n)`` or sparse) with the road constraint."""
        return self.pipeline.fixes(rssi)

    # -- tracking ------------------------------------------------------------------------

    def step(self, reports: Sequence[RssiLike], now_ms: int | None = None) -> list[TrackEstimate]:
        """Apply a batch of reports; one estimate per processed report, in batch order.

        ``now_ms``: the caller's clock when the batch arrived (``TrackPipeline.step``).
        """
        if self.calibration is not None:
            # the scheduler reads only what RssiLike has of a report
            self._ended(
                self.calibration.observe(
                    cast("Sequence[RssiReport]", reports),
                    max(len(self.lifecycle.tracks), len(reports)),  # vehicles, about
                )
            )
        return self.pipeline.step(reports, now_ms)

    def _ended(self, refit: Refit | None) -> None:
        """Count a refit that ended; its fit, if it converged, is the channel from now on."""
        if refit is None:
            return
        self.last_refit = refit
        self.counters["calibration_refits"] += 1
        if refit.failed:
            self.counters["calibration_refits_failed"] += 1
        elif refit.fit is not None:
            self.set_channel(*channel_from_fit(self.site, refit.fit))
            self.counters["calibrations_applied"] += 1

    def coast(self, now_ms: int) -> list[TrackEstimate]:
        """Predict every coasting track to ``now_ms`` (no measurement) and report it."""
        return self.pipeline.coast(now_ms)

    def tick(self, now_ms: int) -> tuple[list[str], list[str]]:
        """Mark silent tracks coasting and delete long-silent ones; returns their vehicle ids.

        A refit that ended off the loop is taken in here too, when no report came since.
        """
        if self.calibration is not None:
            self._ended(self.calibration.collect())
        return self.pipeline.tick(now_ms)

    # -- snapshots -----------------------------------------------------------------------

    @property
    def fingerprint(self) -> str:
        """Identifies the configuration (a snapshot only restores into the same one)."""
        return f"{zlib.crc32(repr(self.config).encode()):08x}"

    def export_state(self) -> PartState:
        """The state of every part (module doc)."""
        parts = dict(self.pipeline.export_state().parts)
        parts["channel"] = PartState(
            meta={"p0_dbm": self.channel.p0_dbm, "gamma": self.channel.gamma},
            arrays={"sensor_p0_dbm": self.sensor_p0_dbm},
        )
        if self.calibration is not None:
            parts["calibration"] = self.calibration.export_state()
        return PartState(parts=parts)

    def import_state(self, state: PartState) -> None:
        """Go on from a state of ``export_state``."""
        self.pipeline.import_state(state)
        ch = state.part("channel")
        self.set_channel(
            self.site.channel.model_copy(
                update={"p0_dbm": float(ch.meta["p0_dbm"]), "gamma": float(ch.meta["gamma"])}
            ),
            np.array(ch.arrays["sensor_p0_dbm"], dtype=float),
        )
        if self.calibration is not None:
            self.calibration.import_state(state.part("calibration"))

    def snapshot(self, scope: str = "", taken_ms: int | None = None) -> bytes:
        """Everything needed to go on exactly from here (module doc), as bytes.

        ``scope`` names whose tracks these are (``shard-0-of-2``); ``restore`` refuses a
        snapshot of another scope. ``taken_ms`` is the wall clock of the snapshot.
        """
        header: dict[str, Any] = {
            "site": self.site.id,
            "scope": scope,
            "motion": self.config.motion,
            "config": self.fingerprint,
            "taken_ms": taken_ms,
            "tracks": len(self.lifecycle.tracks),
        }
        return pack_state(header, self.export_state())

    @classmethod
    def restore(
        cls,
        site: Site,
        data: bytes,
        config: TrackerConfig | None = None,
        scope: str = "",
        *,
        refitter: Refitter | None = None,
    ) -> Tracker:
        """A tracker of ``site`` and ``config`` in the state of ``snapshot(scope)``.

        ``SnapshotError`` for a snapshot of another site, scope, configuration or version.
        ``refitter``: as for a new tracker (not part of the snapshot).
        """
        tracker = cls(site, config, refitter=refitter)
        expect = {
            "site": site.id,
            "scope": scope,
            "motion": tracker.config.motion,
            "config": tracker.fingerprint,
        }
        _, state = unpack_state(data, expect)
        try:
            tracker.import_state(state)
        except (KeyError, IndexError, ValueError, TypeError) as exc:
            raise SnapshotError(f"inconsistent snapshot: {exc!r}") from exc
        return tracker
