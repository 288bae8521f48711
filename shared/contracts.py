"""Wire contracts: the one definition of every message on the bus.

Field messages (``RssiReport``, ``OccupancyReport``) are external interfaces that
base-station and sensor firmware is written against; their field names never change
within a schema version ``v``. Every model is frozen and refuses unknown fields.

Times are UTC epoch milliseconds (``ts_ms``); units are in the field names.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, TypeVar

import orjson
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    ValidationError,
    field_validator,
)

from shared.ids import Identifier

__all__ = [
    "CONFIDENCE_CHI2_95",
    "MAX_FRAME_ITEMS",
    "SCHEMA_VERSION",
    "Contract",
    "ContractError",
    "GroundTruth",
    "GuidanceAnswer",
    "JournalHead",
    "JournalPage",
    "OccupancyEntry",
    "OccupancyReport",
    "PanelState",
    "Reject",
    "RssiReading",
    "RssiReport",
    "SpotState",
    "TrackEstimate",
    "TrackFrame",
    "TrackStatus",
    "TrendName",
    "ZoneState",
    "confidence_radius_m",
    "decode",
    "encode",
    "validate",
]

SCHEMA_VERSION = 1
M = TypeVar("M", bound=BaseModel)

# numbers and booleans are taken as sent, never coerced from strings ("7" is not a seq)
EpochMs = Annotated[int, Strict(), Field(ge=0, lt=2**53)]
Seq = Annotated[int, Strict(), Field(ge=0, lt=2**63)]
Dbm = Annotated[float, Strict()]


class ContractError(ValueError):
    """A payload does not match its wire contract; ``reason`` is machine-readable."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class Contract(BaseModel):
    """The base of every wire contract: frozen, no unknown fields, the version as sent."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=False, allow_inf_nan=False)

    @field_validator("v", mode="before", check_fields=False)
    @classmethod
    def _version_is_an_integer(cls, value: object) -> object:
        # the schema version is taken as sent: ``true`` and ``1.0`` equal 1 in Python, and
        # are not version 1
        if type(value) is not int:
            raise ValueError("v must be the integer 1")
        return value


class RssiReading(Contract):
    """The signal strength one base station received from one spot sensor."""

    sensor: Identifier
    rssi_dbm: Dbm = Field(description="Received signal strength, dBm")


class RssiReport(Contract):
    """What a vehicle's base station heard in one listening window."""

    v: Literal[1] = 1
    station: Identifier
    vehicle: Identifier
    seq: Seq
    ts_ms: EpochMs
    readings: tuple[RssiReading, ...] = Field(max_length=4096)

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "v": 1,
                    "station": "obu-17",
                    "vehicle": "car-17",
                    "seq": 42,
                    "ts_ms": 1765533600123,
                    "readings": [{"sensor": "S01", "rssi_dbm": -67.5}],
                }
            ]
        }
    )


class OccupancyReport(Contract):
    """A spot sensor's occupancy state and battery voltage."""

    v: Literal[1] = 1
    sensor: Identifier
    seq: Seq
    ts_ms: EpochMs
    occupied: StrictBool
    battery_v: Annotated[float, Strict()] | None = Field(default=None, ge=0.0, le=10.0)

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "v": 1,
                    "sensor": "S01",
                    "seq": 7,
                    "ts_ms": 1765533600123,
                    "occupied": True,
                    "battery_v": 3.02,
                }
            ]
        }
    )


TrackStatus = Literal["tentative", "confirmed", "coasting"]


class TrackEstimate(Contract):
    """A vehicle's estimated state after one processed report (or one coasting step).

    ``x_m`` is east and ``y_m`` north of the site origin in its local tangent plane;
    ``ts_ms`` is the time of the report the estimate answers.
    """

    v: Literal[1] = 1
    vehicle: Identifier
    ts_ms: EpochMs
    lat: float = Field(ge=-90.0, le=90.0)
    lon: float = Field(ge=-180.0, le=180.0)
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    cov_xy_m2: tuple[tuple[float, float], tuple[float, float]]
    model_probs: dict[str, float]
    status: TrackStatus
    road: Identifier | None = None
    along_m: float | None = Field(default=None, description="Distance along `road`, m")
    speed_mps: float = Field(ge=0.0)
    heading_deg: float = Field(ge=0.0, lt=360.0, description="Clockwise from north")
    fix_method: str = Field(default="", max_length=32)

    @field_validator("cov_xy_m2")
    @classmethod
    def _finite_cov(
        cls, value: tuple[tuple[float, float], tuple[float, float]]
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        if not all(math.isfinite(c) for row in value for c in row):
            raise ValueError("covariance must be finite")
        return value

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "v": 1,
                    "vehicle": "car-17",
                    "ts_ms": 1765533600123,
                    "lat": 41.5012,
                    "lon": 2.1105,
                    "x_m": 31.2,
                    "y_m": 27.4,
                    "vx_mps": 2.1,
                    "vy_mps": 1.8,
                    "cov_xy_m2": [[1.2, 0.3], [0.3, 1.1]],
                    "model_probs": {"cv": 0.93, "ct": 0.07},
                    "status": "confirmed",
                    "road": "R1",
                    "along_m": 41.3,
                    "speed_mps": 2.77,
                    "heading_deg": 49.4,
                    "fix_method": "ml",
                }
            ]
        }
    )


MAX_FRAME_ITEMS = 10_000


class TrackFrame(Contract):
    """The estimates one tracking shard produced in one tick, in one message.

    ``ts_ms`` is when the shard published it (its clock); each estimate keeps its own time.
    Readers take the estimates one by one (``frame_items``), so a bad one is refused alone.
    """

    v: Literal[1] = 1
    shard: int = Field(ge=0, lt=4096, strict=True)
    ts_ms: EpochMs
    estimates: tuple[TrackEstimate, ...] = Field(max_length=MAX_FRAME_ITEMS)

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "v": 1,
                    "shard": 0,
                    "ts_ms": 1765533600140,
                    "estimates": [TrackEstimate.model_json_schema()["examples"][0]],
                }
            ]
        }
    )


class GroundTruth(Contract):
    """A simulated vehicle's true state at the time of one of its reports."""

    v: Literal[1] = 1
    vehicle: Identifier
    ts_ms: EpochMs
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    omega_radps: float = 0.0
    road: Identifier | None = None
    along_m: float | None = None


class Reject(Contract):
    """A field message the gateway refused, and why (published on the reject key)."""

    v: Literal[1] = 1
    kind: Literal["rssi", "occupancy"]
    reason: str = Field(min_length=1, max_length=32, pattern=r"^[a-z_]+$")
    detail: str = Field(max_length=500)
    source: Identifier | None = None
    key: str = Field(max_length=500)
    size_bytes: int = Field(ge=0)
    gateway_ms: EpochMs

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "v": 1,
                    "kind": "rssi",
                    "reason": "unknown_sensor",
                    "detail": "sensor 'S99'",
                    "source": "obu-17",
                    "key": "parkwise/uab-campus/field/rssi/obu-17",
                    "size_bytes": 118,
                    "gateway_ms": 1765533600200,
                }
            ]
        }
    )


SpotStatus = Literal["free", "occupied", "unknown", "closed"]
ZoneStatusName = Literal["spacesAvailable", "almostFull", "full"]
TrendName = Literal["increasing", "decreasing", "stable"]


class SpotState(Contract):
    """A spot's status after a change (parking to everyone)."""

    v: Literal[1] = 1
    spot: Identifier
    zone: Identifier
    status: SpotStatus
    ts_ms: EpochMs
    cause: str = Field(max_length=32)


class ZoneState(Contract):
    """A zone's counts, DATEX II-style status and trend."""

    v: Literal[1] = 1
    zone: Identifier
    total: int = Field(ge=0)
    free: int = Field(ge=0)
    occupied: int = Field(ge=0)
    unknown: int = Field(ge=0)
    closed: int = Field(ge=0)
    occupancy: float = Field(ge=0.0, le=1.0)
    status: ZoneStatusName
    trend: TrendName
    ts_ms: EpochMs


class PanelLineState(Contract):
    zone: Identifier
    arrow: Literal["left", "right", "straight"]
    free: int = Field(ge=0)
    status: ZoneStatusName


class PanelState(Contract):
    """What a guidance panel shows."""

    v: Literal[1] = 1
    panel: Identifier
    name: str = Field(max_length=200)
    lines: tuple[PanelLineState, ...]
    ts_ms: EpochMs


class GuidanceAnswer(Contract):
    """The best free spot for a vehicle, the route to it, and the hold on it."""

    v: Literal[1] = 1
    vehicle: Identifier
    spot: Identifier
    zone: Identifier
    spot_lat: float = Field(ge=-90.0, le=90.0)
    spot_lon: float = Field(ge=-180.0, le=180.0)
    distance_m: float = Field(ge=0.0)
    eta_s: float = Field(ge=0.0)
    route_latlon: tuple[tuple[float, float], ...]
    roads: tuple[Identifier, ...]
    hold_expires_ms: EpochMs | None


class OccupancyEntry(Contract):
    """An accepted occupancy report as the gateway publishes it: numbered in its journal.

    ``epoch`` names one run of gateway ``gateway`` (it changes when the gateway restarts);
    ``n`` counts the reports that run accepted, from 1, without gaps, so a consumer that
    sees ``n`` jump knows how many it missed and asks the gateway's journal for them.
    """

    v: Literal[1] = 1
    gateway: Identifier
    epoch: EpochMs
    n: Annotated[int, Strict(), Field(ge=1, lt=2**63)]
    report: OccupancyReport


class JournalHead(Contract):
    """A gateway's heartbeat: the newest entry of its journal (0 before any)."""

    v: Literal[1] = 1
    gateway: Identifier
    epoch: EpochMs
    head: Seq
    ts_ms: EpochMs


class JournalPage(Contract):
    """A gateway's answer to a journal query: the entries after ``after``, in order.

    ``complete`` says whether ``entries`` is every entry after ``after`` (up to ``head``,
    or up to the last one given when ``more``); when the journal no longer holds them all
    (evicted, or ``after`` belongs to another epoch) it is false and ``entries`` is the
    newest entry of each sensor reported since, which gives the current state of every
    spot but not the intermediate changes.
    """

    v: Literal[1] = 1
    gateway: Identifier
    epoch: EpochMs
    head: Seq
    complete: StrictBool
    more: StrictBool
    entries: tuple[OccupancyEntry, ...]


def encode(message: BaseModel) -> bytes:
    """Serialise a contract to its JSON wire form."""
    return orjson.dumps(message.model_dump(mode="json"))


def decode(kind: type[M], payload: bytes | str) -> M:
    """Parse and validate a wire payload, raising ``ContractError`` with a reason."""
    try:
        raw = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:
        raise ContractError("malformed_json", str(exc)) from exc
    return validate(kind, raw)


def validate(kind: type[M], raw: object) -> M:
    """Validate an already parsed JSON value, raising ``ContractError`` with a reason."""
    if not isinstance(raw, dict):
        raise ContractError("not_an_object", f"expected a JSON object, got {type(raw).__name__}")
    try:
        return kind.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "<root>"
        raise ContractError("schema", f"{where}: {first['msg']}") from exc


CONFIDENCE_CHI2_95 = 5.991464547107979  # chi-square quantile, 2 degrees of freedom, p = 0.95


def confidence_radius_m(
    cov_xy_m2: tuple[tuple[float, float], tuple[float, float]], chi2: float = CONFIDENCE_CHI2_95
) -> float:
    """Radius of the circle that holds the 95 % error ellipse of a position covariance.

    The ellipse's semi-major axis: sqrt(chi2 x the largest eigenvalue of the 2x2 matrix).
    """
    (a, b), (_, d) = cov_xy_m2
    half_tr = 0.5 * (a + d)
    lam = half_tr + math.sqrt(max(0.25 * (a - d) ** 2 + b * b, 0.0))
    return math.sqrt(max(chi2 * lam, 0.0))
