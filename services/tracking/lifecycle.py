"""Track lifecycle: initiation, M-of-N confirmation, coasting, deletion, ordering.

A track is born from the first fix of a vehicle (``tentative``). It is ``confirmed`` once
``confirm_m`` of its last ``confirm_n`` reports produced a fix the filter accepted. When
reports stop for ``coast_after_s`` the track is ``coasting`` (predict only); after
``delete_after_s`` of silence it is deleted. A report older than (or as old as) the last
one applied to its track is out of order: it is dropped and counted, never fed back in
time. A fix whose normalised innovation squared exceeds the gate is an outlier: counted,
not fed to the filter; ``reinit_after_gated`` outliers in a row mean the track is lost and
is re-initiated on the next fix.

This module is bookkeeping only; the estimation lives in the filters. ``export_state`` /
``import_state`` carry the records and counters for a snapshot.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from services.tracking.snapshot import PartState

__all__ = ["Admission", "Lifecycle", "LifecycleParams", "TrackRecord"]

Status = Literal["tentative", "confirmed", "coasting"]
Admission = Literal["new", "continue", "out_of_order"]
_STATUS: tuple[Status, ...] = get_args(Status)  # the codes of a snapshot's track status
_FIELDS = 9  # integer fields of a record in a snapshot (``export_state``)


@dataclass(frozen=True)
class LifecycleParams:
    """Thresholds of the track lifecycle."""

    confirm_m: int = 3
    confirm_n: int = 5
    coast_after_s: float = 3.0
    delete_after_s: float = 60.0
    gate_nis: float = 13.82  # chi-square, 2 dof, p = 0.999
    reinit_after_gated: int = 4
    max_dt_s: float = 30.0

    def __post_init__(self) -> None:
        if not 1 <= self.confirm_m <= self.confirm_n:
            raise ValueError("need 1 <= confirm_m <= confirm_n")
        if not 0 < self.coast_after_s < self.delete_after_s:
            raise ValueError("need 0 < coast_after_s < delete_after_s")
        if self.gate_nis <= 0 or self.reinit_after_gated < 1:
            raise ValueError("gate_nis must be positive and reinit_after_gated >= 1")


@dataclass
class TrackRecord:
    """The lifecycle state of one vehicle's track."""

    vehicle: str
    slot: int
    created_ms: int
    last_ms: int
    status: Status = "tentative"
    outcomes: deque[bool] = field(default_factory=deque)
    gated_in_row: int = 0
    updates: int = 0
    road: int = -1  # road index the along-road state refers to (1-D tracking)
    state_ms: int = -1  # the time the filter state refers to (>= last_ms after coasting)
    # the clock the caller's ``now`` runs on minus the report clock, at the last update
    # (0 offline; a live service passes its wall clock, and reports may be stamped behind it)
    offset_ms: int = 0

    def __post_init__(self) -> None:
        self.state_ms = max(self.state_ms, self.last_ms)


class Lifecycle:
    """The tracks of one tracker, keyed by vehicle id, and the counters of what happened."""

    def __init__(self, params: LifecycleParams | None = None) -> None:
        self.params = params or LifecycleParams()
        self.tracks: dict[str, TrackRecord] = {}
        self.counters: Counter[str] = Counter()

    def admit(self, vehicle: str, ts_ms: int) -> Admission:
        """Decide what a report at ``ts_ms`` is to the vehicle's track."""
        rec = self.tracks.get(vehicle)
        if rec is None:
            return "new"
        if ts_ms <= rec.last_ms:
            self.counters["out_of_order"] += 1
            return "out_of_order"
        if (ts_ms - rec.last_ms) / 1000.0 > self.params.max_dt_s:
            return "new"
        return "continue"

    def start(self, vehicle: str, slot: int, ts_ms: int) -> TrackRecord:
        """Open a track for a vehicle (replacing a stale one)."""
        rec = TrackRecord(vehicle=vehicle, slot=slot, created_ms=ts_ms, last_ms=ts_ms)
        rec.outcomes.append(True)
        rec.updates = 1
        if self.params.confirm_m == 1:
            rec.status = "confirmed"
        self.tracks[vehicle] = rec
        self.counters["initiated"] += 1
        return rec

    def record(self, rec: TrackRecord, ts_ms: int, accepted: bool) -> None:
        """Record the outcome of a report applied to a track at ``ts_ms``."""
        p = self.params
        rec.last_ms = ts_ms
        rec.state_ms = max(rec.state_ms, ts_ms)
        rec.outcomes.append(accepted)
        while len(rec.outcomes) > p.confirm_n:
            rec.outcomes.popleft()
        if accepted:
            rec.updates += 1
            rec.gated_in_row = 0
        else:
            rec.gated_in_row += 1
            self.counters["gated"] += 1
        hits = sum(rec.outcomes)
        if rec.status != "confirmed" and hits >= p.confirm_m:
            rec.status = "confirmed"
            self.counters["confirmed"] += 1
        elif rec.status == "coasting":
            rec.status = "confirmed" if hits >= p.confirm_m else "tentative"

    def lost(self, rec: TrackRecord) -> bool:
        """Whether a track has gated so many fixes in a row that it must be re-initiated."""
        return rec.gated_in_row >= self.params.reinit_after_gated

    def silent(self, now_ms: int) -> tuple[list[TrackRecord], list[TrackRecord]]:
        """Tracks that turn coasting at ``now_ms`` and tracks deleted (removed) at ``now_ms``."""
        p = self.params
        coasting: list[TrackRecord] = []
        deleted: list[TrackRecord] = []
        for rec in list(self.tracks.values()):
            quiet_s = (now_ms - rec.offset_ms - rec.last_ms) / 1000.0
            if quiet_s >= p.delete_after_s:
                deleted.append(self.tracks.pop(rec.vehicle))
                self.counters["deleted"] += 1
            elif quiet_s >= p.coast_after_s:
                if rec.status != "coasting":
                    self.counters["coasting"] += 1
                rec.status = "coasting"
                coasting.append(rec)
        return coasting, deleted

    def export_state(self) -> PartState:
        """Every record (its integer fields, its last outcomes) and the counters."""
        recs = list(self.tracks.values())
        k, n_out = len(recs), self.params.confirm_n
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
        ).reshape(k, _FIELDS)
        return PartState(
            meta={"counters": dict(self.counters)},
            arrays={
                "vehicle": np.array([r.vehicle for r in recs], dtype=np.str_),
                "track": fields,
                "outcomes": outcomes,
            },
        )

    def import_state(self, state: PartState) -> None:
        """Replace the records and counters by those of ``export_state``."""
        fields = state.arrays["track"].reshape(-1, _FIELDS)
        vehicles = [str(v) for v in state.arrays["vehicle"]]
        if len(vehicles) != fields.shape[0]:
            raise ValueError("track fields and vehicles differ in length")
        tracks: dict[str, TrackRecord] = {}
        rows = zip(vehicles, fields.tolist(), state.arrays["outcomes"], strict=True)
        for vehicle, row, outs in rows:
            slot, created, last, at, offset, updates, gated, road, status = row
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
                state_ms=at,
                offset_ms=offset,
            )
        self.tracks.clear()
        self.tracks.update(tracks)
        self.counters.clear()
        self.counters.update({str(k): int(v) for k, v in state.meta["counters"].items()})
