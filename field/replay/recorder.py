"""The traffic recorder: a site's field input taken off the bus into a trace file.

It subscribes to the site's ground truth (``sim/truth/*``) and field reports
(``field/*/*``: RSSI per station, alone or in station frames, occupancy per sensor) and
writes each message as a trace record (each report of a station frame as its own ``rssi``
record) (``field.simulator.trace``): ``t_ms`` is the arrival time since the
recording started (``start_ms`` in the header, the wall clock then), ``kind`` follows
the key, and the payload is the message as received (re-serialised compactly, so one
record stays one line).

A recorder of field traffic must not die on garbage: a message that is not its key's
contract (``malformed_json``, ``not_an_object``, ``schema``), whose station, sensor or
vehicle is not the one its key names (``source_mismatch``: a trace cannot represent
it), larger than ``MAX_PAYLOAD_BYTES`` (``oversized``), or on a key outside the field
key space (``unknown_key``) is not written but counted by reason in the summary; a
station frame that is not a ``StationFrame`` is skipped whole (``schema``).

Writing streams through ``write_trace`` on a worker thread (the event loop only
classifies and queues), into ``<out>.part`` renamed to ``<out>`` when the recording
ends: on ``stop``, after ``duration_s``, or after ``count`` records. What is still
queued in the subscriptions when it stops is written first.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson
from pydantic import BaseModel

from field.simulator.trace import CONTRACTS, make_header, write_trace
from services.runtime.bus import Bus, Sample, Subscription
from services.runtime.clock import wall_ms
from shared.contracts import ContractError, validate
from shared.frames import StationFrame
from shared.keys import (
    KeySpaceError,
    SiteKeys,
    parse_occupancy_report,
    parse_rssi_frame,
    parse_rssi_report,
)

__all__ = ["MAX_PAYLOAD_BYTES", "FieldClassifier", "RecordSummary", "record"]

MAX_PAYLOAD_BYTES = 1 << 20
QUEUE_SIZE = 200_000
_SOURCE_FIELD = {"rssi": "station", "occupancy": "sensor", "truth": "vehicle"}


class FieldClassifier:
    """Turns a received ``(key, payload)`` into ``(kind, record JSON)`` or a skip reason."""

    def __init__(self, site: str) -> None:
        self.keys = SiteKeys(site)

    def kind_and_source(self, key: str) -> tuple[str, str] | None:
        """The record kind and source its key names; None if not a field or truth key."""
        for kind, parse in (
            ("rssi", parse_rssi_report),
            ("rssi-frame", parse_rssi_frame),
            ("occupancy", parse_occupancy_report),
        ):
            try:
                site, source = parse(key)
            except KeySpaceError:
                continue
            return (kind, source) if site == self.keys.site else None
        vehicle = key.rsplit("/", 1)[-1]
        try:
            if self.keys.sim_truth(vehicle) == key:
                return "truth", vehicle
        except KeySpaceError:
            pass
        return None

    def classify(self, key: str, payload: bytes) -> tuple[str, bytes] | str:
        """``(kind, compact JSON)`` for a message to record, else the reason it is not."""
        out = self.records_of(key, payload)
        if isinstance(out, str):
            return out
        if len(out) != 1:
            return "schema"
        return out[0]

    def records_of(self, key: str, payload: bytes) -> list[tuple[str, bytes]] | str:
        """The records of a message (several of a station frame), else why there are none."""
        found = self.kind_and_source(key)
        if found is None:
            return "unknown_key"
        if len(payload) > MAX_PAYLOAD_BYTES:
            return "oversized"
        kind, source = found
        if kind == "rssi-frame":
            try:
                raw = orjson.loads(payload)
                frame = validate(StationFrame, raw)
            except orjson.JSONDecodeError:
                return "malformed_json"
            except ContractError as exc:
                return exc.reason
            if frame.station != source or any(r.station != source for r in frame.reports):
                return "source_mismatch"
            return [("rssi", orjson.dumps(r)) for r in raw["reports"]]
        try:
            raw = orjson.loads(payload)
            model: BaseModel = validate(CONTRACTS[kind], raw)
        except orjson.JSONDecodeError:
            return "malformed_json"
        except ContractError as exc:
            return exc.reason
        if getattr(model, _SOURCE_FIELD[kind]) != source:
            return "source_mismatch"
        return [(kind, orjson.dumps(raw))]


@dataclass
class RecordSummary:
    """What a recording wrote and skipped."""

    out: str
    site: str
    keys: list[str] = field(default_factory=list)
    written: Counter[str] = field(default_factory=Counter)
    skipped: Counter[str] = field(default_factory=Counter)
    dropped: int = 0
    duration_s: float = 0.0
    bytes: int = 0

    @property
    def records(self) -> int:
        """Records written."""
        return sum(self.written.values())

    def as_dict(self) -> dict[str, object]:
        """The summary as plain JSON data."""
        return {
            "record": self.out,
            "site": self.site,
            "keys": self.keys,
            "written": {k: self.written.get(k, 0) for k in ("rssi", "occupancy", "truth")},
            "records": self.records,
            "skipped": dict(sorted(self.skipped.items())),
            "dropped": self.dropped,
            "duration_s": round(self.duration_s, 3),
            "bytes": self.bytes,
        }


_END = None


async def record(
    bus: Bus,
    site: str,
    out: str | Path,
    *,
    duration_s: float | None = None,
    count: int | None = None,
    stop: asyncio.Event | None = None,
    generator: Mapping[str, Any] | None = None,
    on_ready: Callable[[RecordSummary], None] | None = None,
) -> RecordSummary:
    """Record the site's field input into ``out`` until stopped; see the module doc.

    ``on_ready(summary)`` is called once subscribed, with the summary this recording
    keeps up to date (for a progress display) and returns at the end.
    """
    if count is not None and count < 1:
        raise ValueError("count must be >= 1")
    stop = stop or asyncio.Event()
    classifier = FieldClassifier(site)
    keys = classifier.keys
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # ground truth first: once a replayer sees the field subscription, this one is known
    exprs = [keys.sim_truths(), keys.field_reports()]
    summary = RecordSummary(str(out), keys.site, exprs)
    subs: list[Subscription[Sample]] = [
        bus.subscribe(expr, queue_size=QUEUE_SIZE) for expr in exprs
    ]
    start_ms = wall_ms()
    t0 = time.monotonic()
    header = make_header(
        keys.site,
        start_ms,
        {"name": "parkwise-recorder", "keys": exprs, **(generator or {})},
    )
    handoff: queue.SimpleQueue[tuple[int, str, bytes] | None] = queue.SimpleQueue()

    def records() -> Iterator[tuple[int, str, bytes]]:
        while (item := handoff.get()) is not _END:
            yield item

    writer = asyncio.ensure_future(asyncio.to_thread(write_trace, out, header, records()))
    writer.add_done_callback(lambda _: stop.set())  # a writer that fails stops the recording

    def handle(sample: Sample) -> None:
        if count is not None and summary.records >= count:
            return
        outcome = classifier.records_of(sample.key, sample.payload)
        if isinstance(outcome, str):
            summary.skipped[outcome] += 1
            return
        t_ms = int((time.monotonic() - t0) * 1000)
        for kind, body in outcome:
            if count is not None and summary.records >= count:
                break
            handoff.put((t_ms, kind, body))
            summary.written[kind] += 1
        if count is not None and summary.records >= count:
            stop.set()

    async def pump(sub: Subscription[Sample]) -> None:
        async for sample in sub:
            handle(sample)

    pumps = [asyncio.create_task(pump(sub)) for sub in subs]
    try:
        if on_ready is not None:
            on_ready(summary)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), duration_s)
    finally:
        for task in pumps:
            task.cancel()
        await asyncio.gather(*pumps, return_exceptions=True)
        for sub in subs:  # what arrived before the stop is written too
            if not sub.closed:
                while (sample := sub.get_nowait()) is not None:
                    handle(sample)
            summary.dropped += sub.dropped
            sub.close()
        handoff.put(_END)
        summary.duration_s = time.monotonic() - t0
        await writer  # raises what stopped the writer (the .part file is removed)
    summary.bytes = out.stat().st_size
    return summary
