"""Trace files: field traffic (simulated or recorded) as JSON Lines.

Line 1 is the header::

    {"format": "parkwise-trace", "version": 1, "site": <site id>, "start_ms": <epoch ms>,
     "created": <ISO 8601 UTC>, "generator": {...parameters}}

then one record per message, in time order::

    {"t_ms": <offset from start_ms>, "kind": "rssi" | "occupancy" | "truth",
     "payload": {...the wire contract as JSON...}}

with the payload an ``RssiReport``, ``OccupancyReport`` or ``GroundTruth``
(``shared.contracts``). Writing streams record by record (constant memory) into
``<path>.part`` and renames it on success, so a trace on disk is always complete.
Reading validates every line and reports the first bad one as ``path:line: reason:
detail``. ``created`` follows ``SOURCE_DATE_EPOCH`` when it is set, so that a simulation
is byte-for-byte reproducible.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO, Literal, NamedTuple

import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from field.simulator.channel import RadioChannel
from field.simulator.scenario import (
    DEFAULT_SPEED_KMH,
    DEFAULT_START_MS,
    random_scenario,
    simulate_json,
)
from shared.contracts import GroundTruth, OccupancyReport, RssiReport
from shared.site import load_site

__all__ = [
    "CONTRACTS",
    "TRACE_FORMAT",
    "TRACE_VERSION",
    "TraceError",
    "TraceHeader",
    "TraceKind",
    "TraceReader",
    "TraceRecord",
    "make_header",
    "read_trace",
    "simulate_to_trace",
    "write_trace",
]

TRACE_FORMAT = "parkwise-trace"
TRACE_VERSION = 1
TraceKind = Literal["rssi", "occupancy", "truth"]
CONTRACTS: dict[str, type[BaseModel]] = {
    "rssi": RssiReport,
    "occupancy": OccupancyReport,
    "truth": GroundTruth,
}
PROGRESS_EVERY = 4096
MAX_LINE_BYTES = 1 << 22


class TraceError(ValueError):
    """A trace line is unusable; ``line`` is 1-based, ``reason`` machine-readable."""

    def __init__(self, path: Path, line: int, reason: str, detail: str) -> None:
        super().__init__(f"{path}:{line}: {reason}: {detail}")
        self.path, self.line, self.reason, self.detail = path, line, reason, detail


class TraceHeader(BaseModel):
    """The first line of a trace."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format: Literal["parkwise-trace"] = "parkwise-trace"
    version: Literal[1] = 1
    site: str = Field(min_length=1, max_length=64)
    start_ms: int = Field(ge=0, lt=2**53)
    created: str = Field(min_length=1, description="ISO 8601 UTC")
    generator: dict[str, Any] = Field(default_factory=dict)


class TraceRecord(NamedTuple):
    """One message of a trace."""

    t_ms: int
    kind: TraceKind
    payload: BaseModel


Payload = BaseModel | Mapping[str, Any] | bytes


def _created(created: datetime | str | None) -> str:
    if isinstance(created, str):
        return created
    if created is None:
        epoch = os.environ.get("SOURCE_DATE_EPOCH")
        created = (
            datetime.fromtimestamp(int(epoch), UTC)
            if epoch
            else datetime.now(UTC).replace(microsecond=0)
        )
    return created.astimezone(UTC).isoformat().replace("+00:00", "Z")


def make_header(
    site: str,
    start_ms: int,
    generator: Mapping[str, Any] | None = None,
    created: datetime | str | None = None,
) -> TraceHeader:
    """A header; ``created`` defaults to ``SOURCE_DATE_EPOCH`` or now, in UTC."""
    return TraceHeader(
        site=site, start_ms=start_ms, created=_created(created), generator=dict(generator or {})
    )


def _payload_json(payload: Payload) -> bytes:
    if isinstance(payload, bytes):
        return payload  # already the contract's JSON (the simulator's fast path)
    if isinstance(payload, BaseModel):
        return orjson.dumps(payload.model_dump(mode="json"))
    return orjson.dumps(dict(payload))


def write_trace(
    path: str | Path,
    header: TraceHeader,
    records: Iterable[TraceRecord | tuple[int, str, Payload]],
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Write a trace, streaming; returns the number of records.

    ``records`` are ``(t_ms, kind, payload)`` with the payload a contract model, a mapping
    already in wire JSON form, or its JSON bytes. ``progress(records_written, t_ms)`` is
    called every ``PROGRESS_EVERY`` records and once at the end.
    """
    out = Path(path)
    tmp = out.with_name(out.name + ".part")
    n, t_last = 0, 0
    try:
        with tmp.open("wb", buffering=1 << 20) as fh:
            fh.write(orjson.dumps(header.model_dump(mode="json")) + b"\n")
            for t_ms, kind, payload in records:
                if kind not in CONTRACTS:
                    raise ValueError(f"record {n}: unknown kind {kind!r}")
                if not isinstance(t_ms, int) or isinstance(t_ms, bool) or t_ms < 0:
                    raise ValueError(f"record {n}: t_ms must be an int >= 0, not {t_ms!r}")
                fh.write(
                    b'{"t_ms":%d,"kind":"%s","payload":%s}\n'
                    % (t_ms, kind.encode(), _payload_json(payload))
                )
                n += 1
                t_last = t_ms
                if progress is not None and n % PROGRESS_EVERY == 0:
                    progress(n, t_last)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if progress is not None:
        progress(n, t_last)
    return n


class TraceReader:
    """Reads a trace: ``header`` at once, then records by iteration, each validated."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._fh: BinaryIO = self.path.open("rb")
        except OSError as exc:
            raise TraceError(self.path, 0, "unreadable", str(exc)) from exc
        try:
            self.header = self._header(self._fh.readline())
        except BaseException:
            self._fh.close()
            raise

    def _header(self, line: bytes) -> TraceHeader:
        if not line.strip():
            raise TraceError(self.path, 1, "no_header", "the file is empty")
        try:
            raw = orjson.loads(line)
        except orjson.JSONDecodeError as exc:
            raise TraceError(self.path, 1, "malformed_json", str(exc)) from exc
        if not isinstance(raw, dict) or raw.get("format") != TRACE_FORMAT:
            raise TraceError(
                self.path,
                1,
                "not_a_trace",
                f'the first line must be a {{"format": "{TRACE_FORMAT}"}} header',
            )
        try:
            return TraceHeader.model_validate(raw)
        except ValidationError as exc:
            raise TraceError(self.path, 1, "header", _first(exc)) from exc

    def _record(self, lineno: int, line: bytes) -> TraceRecord:
        if len(line) > MAX_LINE_BYTES:
            raise TraceError(self.path, lineno, "oversized", f"{len(line)} bytes")
        try:
            raw = orjson.loads(line)
        except orjson.JSONDecodeError as exc:
            raise TraceError(self.path, lineno, "malformed_json", str(exc)) from exc
        if not isinstance(raw, dict) or set(raw) != {"t_ms", "kind", "payload"}:
            raise TraceError(
                self.path,
                lineno,
                "not_a_record",
                "expected an object with exactly t_ms, kind and payload",
            )
        t_ms, kind, payload = raw["t_ms"], raw["kind"], raw["payload"]
        if not isinstance(t_ms, int) or isinstance(t_ms, bool) or t_ms < 0:
            raise TraceError(self.path, lineno, "t_ms", f"must be an integer >= 0, not {t_ms!r}")
        contract = CONTRACTS.get(kind) if isinstance(kind, str) else None
        if contract is None:
            raise TraceError(self.path, lineno, "kind", f"one of {sorted(CONTRACTS)}, not {kind!r}")
        if not isinstance(payload, dict):
            raise TraceError(self.path, lineno, "payload", "must be an object")
        try:
            model = contract.model_validate(payload)
        except ValidationError as exc:
            raise TraceError(self.path, lineno, "payload", _first(exc)) from exc
        return TraceRecord(t_ms, kind, model)

    def __iter__(self) -> Iterator[TraceRecord]:
        try:
            for lineno, line in enumerate(self._fh, start=2):
                if line.strip():
                    yield self._record(lineno, line)
        finally:
            self.close()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> TraceReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _first(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "<root>"
    return f"{where}: {err['msg']}"


def read_trace(path: str | Path) -> TraceReader:
    """Open a trace: ``reader.header``, then ``for record in reader``.

    Raises ``TraceError`` (with the line number) on the first unusable line.
    """
    return TraceReader(path)


def simulate_to_trace(
    site_path: str | Path,
    vehicles: int,
    duration_s: float,
    seed: int,
    out: str | Path,
    progress_callback: Callable[[float], None] | None = None,
    *,
    channel: RadioChannel | None = None,
    start_ms: int = DEFAULT_START_MS,
    created: datetime | str | None = None,
    speed_choices_kmh: Sequence[float] | None = None,
) -> dict[str, Any]:
    """Simulate ``random_scenario(site, vehicles, duration_s, seed)`` into a trace file.

    ``progress_callback(t_s)`` gets the simulated seconds written so far. Speeds are
    uniform in 5-40 km/h unless ``speed_choices_kmh`` (e.g. the field's 10 and 20 km/h).
    Returns a summary: counts, file size and wall time.
    """
    t_wall = time.perf_counter()
    site = load_site(site_path)
    scenario = random_scenario(
        site,
        vehicles,
        duration_s,
        seed,
        channel,
        start_ms=start_ms,
        speed_choices_kmh=speed_choices_kmh,
    )
    radio = scenario.radio
    header = make_header(
        site.id,
        start_ms,
        {
            "name": "parkwise-simulator",
            "scenario": "random_scenario",
            "site_file": Path(site_path).name,
            "vehicles": vehicles,
            "duration_s": duration_s,
            "seed": seed,
            "report_period_s": scenario.report_period_s,
            "jitter_s": scenario.jitter_s,
            "speed_kmh": (
                {"choices": list(speed_choices_kmh)}
                if speed_choices_kmh
                else {"uniform": list(DEFAULT_SPEED_KMH)}
            ),
            "channel": radio.as_dict(),
        },
        created,
    )
    counts = {"rssi": 0, "truth": 0, "readings": 0}

    def records() -> Iterator[tuple[int, str, bytes]]:
        for t_ms, kind, payload in simulate_json(scenario):
            counts[kind] += 1
            if kind == "rssi":
                counts["readings"] += payload.count(b'{"sensor":')
            yield t_ms, kind, payload

    def progress(_: int, t_ms: int) -> None:
        if progress_callback is not None:
            progress_callback(min(t_ms / 1000.0, duration_s))

    n = write_trace(out, header, records(), progress)
    if progress_callback is not None:
        progress_callback(float(duration_s))
    return {
        "records": n,
        "rssi_reports": counts["rssi"],
        "truth": counts["truth"],
        "readings": counts["readings"],
        "readings_per_report": round(counts["readings"] / max(counts["rssi"], 1), 2),
        "bytes": Path(out).stat().st_size,
        "wall_s": round(time.perf_counter() - t_wall, 2),
    }
