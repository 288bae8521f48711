"""When and how each record of a trace is sent again: the pure part of the replayer.

A trace (``field.simulator.trace``) is a header and records ``(t_ms, kind, payload)``.
Replaying it at ``speed`` for ``loops`` rounds sends record ``r`` of loop ``k`` at

    offset_ms(k, r) = k * period_ms + (t_ms(r) - first_t_ms)
    period_ms       = (last_t_ms - first_t_ms) + gap_ms          (at least 1)
    due             = start + offset_ms / speed   (plus any slip, below)

so the spacing of the records is the trace's divided by ``speed``, and loop ``k + 1``
starts ``gap_ms`` of trace time after the last record of loop ``k``.

Every payload is sent as the field device would send it now:

- ``ts_ms`` is the wall clock at the record's due time (``start_wall_ms`` plus the same
  offset), so stamps keep the trace's spacing (divided by ``speed``) and stay within
  the gateway's allowed clock skew;
- ``seq`` (RSSI and occupancy reports) of source ``s`` in loop ``k`` is
  ``seq_base + seq + k * span(s)``, with ``span(s) = max_seq(s) - min_seq(s) + 1`` over
  the trace, so loop ``k + 1`` uses numbers above every one of loop ``k`` and the
  gateway's duplicate and replay checks accept them; within a loop the trace's own
  order, gaps and repeats are kept. Sources are per kind (a station and a sensor with
  the same id are different sources, as in the gateway). ``seq_base`` is 0 (loop 0 sends
  the trace's numbers) or the start time in ms, so that a restarted replayer continues
  above what a long-running gateway remembers from the previous run.

When the sender falls behind (a slow machine, or a speed no bus can follow), a record
more than ``max_lag_s`` late moves the whole remaining schedule later by its lateness (a
"slip", counted): stamps stay near the wall clock instead of drifting into the past and
being refused as skewed. Up to ``max_lag_s`` late, records are sent at once with their
scheduled stamp.

No I/O here: the caller passes the monotonic clock reading.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel

from field.simulator.trace import TraceRecord

__all__ = [
    "MAX_SEQ",
    "LoopPlan",
    "Pacer",
    "ReplayError",
    "TraceScan",
    "rewrite",
    "seq_of",
    "source_of",
]

MAX_SEQ = 2**63 - 1  # the contracts' Seq bound (exclusive 2**63)
_SOURCE_FIELD = {"rssi": "station", "occupancy": "sensor", "truth": "vehicle"}


class ReplayError(ValueError):
    """A trace that cannot be replayed, or a replay that cannot go on (seq overflow)."""


def source_of(kind: str, payload: BaseModel) -> str:
    """The station, sensor or vehicle a record comes from (its key's variable chunk)."""
    value = getattr(payload, _SOURCE_FIELD[kind])
    assert isinstance(value, str)
    return value


def seq_of(payload: BaseModel) -> int | None:
    """The record's ``seq`` (RSSI and occupancy reports), None for ground truth."""
    value = getattr(payload, "seq", None)
    return value if isinstance(value, int) else None


@dataclass
class TraceScan:
    """What a pass over a trace tells the replayer: counts, time span, seq spans."""

    records: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    first_t_ms: int | None = None
    last_t_ms: int | None = None
    first_source: dict[str, str] = field(default_factory=dict)
    seq_range: dict[tuple[str, str], tuple[int, int]] = field(default_factory=dict)

    def observe(self, t_ms: int, kind: str, source: str, seq: int | None) -> None:
        """Account for one record."""
        self.records += 1
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self.first_t_ms is None:
            self.first_t_ms = t_ms
        self.first_t_ms = min(self.first_t_ms, t_ms)
        self.last_t_ms = t_ms if self.last_t_ms is None else max(self.last_t_ms, t_ms)
        self.first_source.setdefault(kind, source)
        if seq is not None:
            slot = (kind, source)
            lo_hi = self.seq_range.get(slot)
            self.seq_range[slot] = (
                (seq, seq) if lo_hi is None else (min(lo_hi[0], seq), max(lo_hi[1], seq))
            )

    @classmethod
    def of(cls, records: Iterable[TraceRecord]) -> TraceScan:
        """Scan validated records (``read_trace``)."""
        scan = cls()
        for t_ms, kind, payload in records:
            scan.observe(t_ms, kind, source_of(kind, payload), seq_of(payload))
        return scan

    def plan(self, *, gap_ms: int = 1000, seq_base: int = 0) -> LoopPlan:
        """The loop plan of this trace; ``ReplayError`` if it has no records."""
        if self.first_t_ms is None or self.last_t_ms is None:
            raise ReplayError("the trace has no records")
        spans = {slot: hi - lo + 1 for slot, (lo, hi) in self.seq_range.items()}
        period = max(1, self.last_t_ms - self.first_t_ms + gap_ms)
        return LoopPlan(self.first_t_ms, period, spans, seq_base)


@dataclass(frozen=True)
class LoopPlan:
    """Offsets and sequence numbers of every record in every loop (see the module doc)."""

    first_t_ms: int
    period_ms: int
    spans: Mapping[tuple[str, str], int]
    seq_base: int = 0

    def __post_init__(self) -> None:
        if self.period_ms < 1:
            raise ValueError("period_ms must be >= 1")
        if not 0 <= self.seq_base <= MAX_SEQ:
            raise ValueError("seq_base must be in [0, 2**63)")

    def offset_ms(self, loop: int, t_ms: int) -> int:
        """Trace time of a record of loop ``loop`` since the replay started."""
        return loop * self.period_ms + (t_ms - self.first_t_ms)

    def seq(self, loop: int, kind: str, source: str, seq: int) -> int:
        """The sequence number a record carries in loop ``loop``."""
        span = self.spans.get((kind, source), 1)
        out = self.seq_base + seq + loop * span
        if out > MAX_SEQ:
            raise ReplayError(f"seq of {kind} source {source!r} overflows in loop {loop}")
        return out


class Pacer:
    """Due times and wall-clock stamps of trace offsets at ``speed``, with slips."""

    def __init__(
        self, speed: float, origin_mono: float, origin_wall_ms: int, *, max_lag_s: float = 1.0
    ) -> None:
        if not speed > 0:
            raise ValueError("speed must be positive")
        if max_lag_s < 0:
            raise ValueError("max_lag_s must be >= 0")
        self.speed = speed
        self.origin_mono = origin_mono
        self.origin_wall_ms = origin_wall_ms
        self.max_lag_s = max_lag_s
        self.slips = 0
        self.slipped_s = 0.0

    def due(self, offset_ms: int, now: float) -> tuple[float, int]:
        """``(seconds to wait, ts_ms to stamp)`` for the record at ``offset_ms``.

        ``now`` is the monotonic clock. A record more than ``max_lag_s`` late slips the
        schedule: it is due now, and so is everything after it, that much later.
        """
        target = self.slipped_s + offset_ms / 1000.0 / self.speed
        late = now - (self.origin_mono + target)
        if late > self.max_lag_s:
            self.slipped_s += late
            self.slips += 1
            target += late
        wait = max(0.0, self.origin_mono + target - now)
        return wait, self.origin_wall_ms + round(target * 1000.0)


def rewrite(payload: BaseModel, *, ts_ms: int, seq: int | None) -> dict[str, Any]:
    """The payload as wire JSON with a fresh ``ts_ms`` and, for reports, ``seq``."""
    out = payload.model_dump(mode="json", exclude_unset=True)  # the fields the trace has
    out["ts_ms"] = ts_ms
    if seq is not None:
        out["seq"] = seq
    return out
