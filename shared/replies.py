"""Query replies: the one definition of what a queryable answers, and of how it refuses.

A state query (``.../query/state/<topic>[/<item>]``) is answered with a JSON array of the
topic's item contract (one element when an item is named), each element carrying its
schema version ``v``: ``zones`` -> ``ZoneState``, ``spots`` -> ``SpotItem``, ``panels`` ->
``PanelState``, ``sensors`` -> ``SensorItem``, ``vehicles`` -> ``TrackEstimate``,
``history`` -> ``HistoryPoint``, ``audit`` -> ``AuditEntry``, ``site`` -> ``SiteSummary``,
``journal`` -> ``JournalStats`` (parking); ``rejects`` -> ``RejectStats`` (gateway);
``tracking/<instance>`` -> ``TrackingStats``. The other queries answer one object: guidance
a ``GuidanceAnswer`` (or ``HoldReleased``), an operator action a ``SpotAction``, a journal
query a ``JournalPage``.

A refusal is an error reply whose payload is a ``Refusal``: an enum ``code`` that callers
act on, and a ``detail`` for people. Callers never read the detail to decide anything.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import StrEnum
from typing import Literal, TypeVar

import orjson
from pydantic import BaseModel, ConfigDict, Field

from shared.contracts import (
    ContractError,
    EpochMs,
    Reject,
    SpotStatus,
    TrackStatus,
    TrendName,
    ZoneStatusName,
    decode,
    validate,
)
from shared.ids import Identifier

__all__ = [
    "AuditEntry",
    "CursorStats",
    "HistoryPoint",
    "HoldReleased",
    "ReasonCount",
    "Refusal",
    "RefusalCode",
    "RejectStats",
    "SensorItem",
    "SiteSummary",
    "SpotAction",
    "SpotItem",
    "TrackingStats",
    "WriterStats",
    "decode_items",
    "decode_refusal",
    "encode_items",
    "refusal",
]

M = TypeVar("M", bound=BaseModel)


class _Reply(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", strict=False, allow_inf_nan=False)


# --- refusals ------------------------------------------------------------------------------


class RefusalCode(StrEnum):
    """Why a query was refused; the API maps each to one HTTP status."""

    NOT_FOUND = "not_found"  # the item asked for does not exist (or has no data)
    INVALID = "invalid"  # the query itself is wrong: a missing or malformed parameter
    CONFLICT = "conflict"  # well formed, but the current state does not allow it
    FORBIDDEN = "forbidden"  # the caller may not ask this
    UNAVAILABLE = "unavailable"  # the service cannot answer now


class Refusal(_Reply):
    """An error reply: what kind of refusal, and a human-readable detail."""

    v: Literal[1] = 1
    code: RefusalCode
    detail: str = Field(max_length=500)

    model_config = ConfigDict(
        json_schema_extra={"examples": [{"v": 1, "code": "not_found", "detail": "unknown zone"}]}
    )


def refusal(code: RefusalCode, detail: str) -> bytes:
    """The payload of an error reply refusing a query."""
    return orjson.dumps(Refusal(code=code, detail=detail[:500]).model_dump(mode="json"))


def decode_refusal(payload: bytes) -> Refusal:
    """The refusal an error reply carries; an error reply that is not one (a handler that
    failed, a bus error) is ``unavailable``, its text the detail."""
    try:
        return decode(Refusal, payload)
    except ContractError:
        text = payload.decode("utf-8", "replace")[:500] or "error reply"
        return Refusal(code=RefusalCode.UNAVAILABLE, detail=text)


# --- lists ---------------------------------------------------------------------------------


def encode_items(items: Iterable[BaseModel]) -> bytes:
    """A state reply: the JSON array of its items."""
    return orjson.dumps([i.model_dump(mode="json") for i in items])


def decode_items(kind: type[M], payload: bytes) -> tuple[M, ...]:
    """The items of a state reply, each validated; ``ContractError`` if one is not."""
    try:
        raw = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:
        raise ContractError("malformed_json", str(exc)) from exc
    if not isinstance(raw, list):
        raise ContractError("not_a_list", f"expected a JSON array, got {type(raw).__name__}")
    return tuple(validate(kind, item) for item in raw)


# --- parking -------------------------------------------------------------------------------


class SpotItem(_Reply):
    """A spot as the ``spots`` topic lists it: its status and the time it last changed."""

    v: Literal[1] = 1
    spot: Identifier
    zone: Identifier
    status: SpotStatus
    ts_ms: EpochMs | None


class SensorItem(_Reply):
    """A sensor's health: its last report, battery, silence and counters."""

    v: Literal[1] = 1
    sensor: Identifier
    spot: Identifier
    last_seq: int | None
    last_seen_ms: EpochMs | None
    battery_v: float | None
    low_battery: bool
    silent: bool
    reports: int = Field(ge=0)
    duplicates: int = Field(ge=0)
    stale: int = Field(ge=0)
    missed: int = Field(ge=0)
    restarts: int = Field(ge=0)


class HistoryPoint(_Reply):
    """A vehicle's sampled position at one time."""

    v: Literal[1] = 1
    vehicle: Identifier
    ts_ms: EpochMs
    lat: float
    lon: float
    x_m: float
    y_m: float
    speed_mps: float
    heading_deg: float
    radius_m: float
    status: TrackStatus
    road: Identifier | None


class AuditEntry(_Reply):
    """One operator action as the audit trail keeps it, whatever its outcome."""

    v: Literal[1] = 1
    ts_ms: EpochMs
    actor: str
    action: Literal["close", "reopen"]
    target: str
    reason: str
    result: Literal["changed", "unchanged", "unknown_spot"]


class SpotAction(_Reply):
    """The outcome of an operator action on a spot (an unknown spot is refused instead)."""

    v: Literal[1] = 1
    spot: Identifier
    status: SpotStatus
    result: Literal["changed", "unchanged"]
    ts_ms: EpochMs
    actor: str
    action: Literal["close", "reopen"]
    reason: str = Field(max_length=500)


class HoldReleased(_Reply):
    """The answer to a guidance release: whether the vehicle held a spot."""

    v: Literal[1] = 1
    vehicle: Identifier
    released: bool


class SiteSummary(_Reply):
    """The site-wide counts, status and trend, with the vehicles and holds known."""

    v: Literal[1] = 1
    site: Identifier
    name: str
    total: int = Field(ge=0)
    free: int = Field(ge=0)
    occupied: int = Field(ge=0)
    unknown: int = Field(ge=0)
    closed: int = Field(ge=0)
    occupancy: float = Field(ge=0.0, le=1.0)
    status: ZoneStatusName
    trend: TrendName
    ts_ms: EpochMs
    vehicles: int = Field(ge=0)
    holds: int = Field(ge=0)


class CursorStats(_Reply):
    """Where one gateway's journal has been applied up to."""

    gateway: Identifier
    epoch: int
    applied: int = Field(ge=0)
    head_seen: int = Field(ge=0)


class WriterStats(_Reply):
    """The database writer: its backlog, what it wrote, and its outages."""

    backlog: int = Field(ge=0)
    written: int = Field(ge=0)
    merged: int = Field(ge=0)
    dropped: int = Field(ge=0)
    retries: int = Field(ge=0)
    outages: int = Field(ge=0)
    down_s: float | None
    last_error: str | None


class JournalStats(_Reply):
    """The journal cursors, what recovery did, and the database writer's state."""

    v: Literal[1] = 1
    cursors: tuple[CursorStats, ...]
    recovered: int = Field(ge=0)
    unrecoverable: int = Field(ge=0)
    duplicates: int = Field(ge=0)
    epoch_changes: int = Field(ge=0)
    applied: int = Field(ge=0)
    live_gateways: tuple[str, ...]
    writer: WriterStats


# --- gateway -------------------------------------------------------------------------------


class ReasonCount(_Reply):
    """How many field messages of a kind were refused for one reason."""

    kind: Literal["rssi", "occupancy"]
    reason: str = Field(min_length=1, max_length=32)
    count: int = Field(ge=0)


class RejectStats(_Reply):
    """The gateway's counts since it started, and its newest refusals, newest first."""

    v: Literal[1] = 1
    since_ms: EpochMs
    ts_ms: EpochMs
    accepted_rssi: int = Field(ge=0)
    accepted_occupancy: int = Field(ge=0)
    refused: int = Field(ge=0)
    bad_keys: int = Field(ge=0)
    ignored_keys: int = Field(ge=0)
    by_reason: tuple[ReasonCount, ...]
    recent: tuple[Reject, ...]


# --- tracking ------------------------------------------------------------------------------


class TrackingStats(_Reply):
    """What a tracking instance does and did since it started.

    The fixed fields, then its counters, flat and open-ended (one per event it counts):
    the one contract that takes extra fields, and only numbers."""

    model_config = ConfigDict(extra="allow")
    __pydantic_extra__: dict[str, int | float]  # type: ignore[assignment]

    v: Literal[1] = 1
    instance: Identifier
    candidate: str
    role: Literal["owner", "standby"]
    shards: tuple[int, ...]
    owned: tuple[int, ...]
    standing_by: tuple[int, ...]
    snapshot_age_ms: dict[str, int | None]
    tracks: int = Field(ge=0)
    buffered: int = Field(ge=0)
    dropped_queue_full: int = Field(ge=0)
