"""Request and response models of the public API (documented in its OpenAPI spec)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from shared.contracts import (
    PanelState,
    Reject,
    SpotStatus,
    TrackEstimate,
    TrendName,
    ZoneState,
    ZoneStatusName,
)
from shared.ids import Identifier

__all__ = [
    "AuditOut",
    "ErrorOut",
    "GuidanceOut",
    "HealthOut",
    "HistoryOut",
    "PairIn",
    "PanelOut",
    "ReadyOut",
    "RejectCount",
    "RejectsOut",
    "ReleaseOut",
    "SensorOut",
    "SiteOut",
    "SpotActionIn",
    "SpotActionOut",
    "SpotOut",
    "TokenOut",
    "TrackPointOut",
    "VehicleOut",
    "ZoneOut",
]


# fixed-length number arrays, described as arrays of numbers with a length: what every
# OpenAPI tool reads alike (nested tuples become nested prefixItems, which some do not)
Pair = Annotated[list[float], Field(min_length=2, max_length=2)]
Triple = Annotated[list[int | float], Field(min_length=3, max_length=3)]


def _examples(*items: dict[str, Any]) -> ConfigDict:
    return ConfigDict(json_schema_extra={"examples": list(items)})


def _example_of(contract: type[BaseModel]) -> dict[str, Any]:
    """The first example of a wire contract, for the API's models that carry or extend it."""
    example: dict[str, Any] = contract.model_json_schema()["examples"][0]
    return example


class ErrorOut(BaseModel):
    detail: str = Field(description="What went wrong")
    model_config = _examples({"detail": "unknown zone"})


class TokenOut(BaseModel):
    access_token: str
    token_type: Literal["bearer"] = "bearer"
    role: Literal["operator", "driver"]
    subject: str = Field(description="Operator name or paired vehicle id")
    expires_at_ms: int
    model_config = _examples(
        {
            "access_token": "eyJhbGciOiJIUzI1NiIsInR5cCI6IkpXVCJ9...",
            "token_type": "bearer",
            "role": "driver",
            "subject": "car-17",
            "expires_at_ms": 1765576800000,
        }
    )


class PairIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"vehicle": "car-17", "code": "K3JD-Q7PA"}]},
    )
    vehicle: Identifier
    code: str = Field(min_length=8, max_length=16, description="Shown by the in-vehicle unit")


class SiteOut(BaseModel):
    site: str
    name: str
    origin_lat: float
    origin_lon: float
    total: int
    free: int
    occupied: int
    unknown: int
    closed: int
    occupancy: float = Field(description="Occupied share of the spots in service, 0..1")
    status: ZoneStatusName
    trend: TrendName
    vehicles: int = Field(description="Vehicles with a live track")
    holds: int = Field(description="Spots held for guided vehicles")
    ts_ms: int
    tile_url: str | None = Field(default=None, description="Map tile URL template, if any")
    model_config = _examples(
        {
            "site": "uab-campus",
            "name": "UAB campus test field",
            "origin_lat": 41.5009,
            "origin_lon": 2.1098,
            "total": 20,
            "free": 6,
            "occupied": 12,
            "unknown": 1,
            "closed": 1,
            "occupancy": 0.667,
            "status": "spacesAvailable",
            "trend": "stable",
            "vehicles": 3,
            "holds": 1,
            "ts_ms": 1765533600123,
            "tile_url": None,
        }
    )


class ZoneOut(ZoneState):
    """A zone's counts, DATEX-style status and trend."""

    name: str
    model_config = _examples(
        {
            "v": 1,
            "zone": "Z1",
            "name": "North row",
            "total": 10,
            "free": 3,
            "occupied": 6,
            "unknown": 1,
            "closed": 0,
            "occupancy": 0.667,
            "status": "spacesAvailable",
            "trend": "increasing",
            "ts_ms": 1765533600123,
        }
    )


class SpotOut(BaseModel):
    spot: str
    zone: str
    sensor: str
    status: SpotStatus
    ts_ms: int | None = Field(description="When the spot took this status (None: never heard)")
    lat: float
    lon: float
    model_config = _examples(
        {
            "spot": "A03",
            "zone": "Z1",
            "sensor": "S03",
            "status": "free",
            "ts_ms": 1765533600123,
            "lat": 41.50102,
            "lon": 2.11011,
        }
    )


class SensorOut(BaseModel):
    sensor: str
    spot: str
    last_seq: int | None
    last_seen_ms: int | None
    battery_v: float | None
    low_battery: bool
    silent: bool = Field(description="Never heard, or silent past the timeout")
    reports: int
    duplicates: int
    stale: int
    missed: int = Field(description="Reports skipped in seq (gaps)")
    restarts: int
    model_config = _examples(
        {
            "sensor": "S03",
            "spot": "A03",
            "last_seq": 412,
            "last_seen_ms": 1765533600123,
            "battery_v": 2.95,
            "low_battery": False,
            "silent": False,
            "reports": 412,
            "duplicates": 0,
            "stale": 0,
            "missed": 1,
            "restarts": 0,
        }
    )


class VehicleOut(TrackEstimate):
    """A vehicle's latest estimate, with the radius holding its position at 95 %."""

    cov_xy_m2: Annotated[list[Pair], Field(min_length=2, max_length=2)]  # type: ignore[assignment]
    confidence_radius_m: float = Field(description="95 % radius of the position")
    trail: list[Triple] = Field(
        default_factory=list, description="Recent [ts_ms, lat, lon], oldest first"
    )
    model_config = _examples(
        {
            **_example_of(TrackEstimate),
            "confidence_radius_m": 2.98,
            "trail": [[1765533599123, 41.50118, 2.11047]],
        }
    )


class TrackPointOut(BaseModel):
    ts_ms: int
    lat: float
    lon: float
    x_m: float
    y_m: float
    speed_mps: float
    heading_deg: float
    radius_m: float
    status: str
    road: str | None


class HistoryOut(BaseModel):
    vehicle: str
    since_ms: int
    until_ms: int
    points: list[TrackPointOut]
    model_config = _examples(
        {
            "vehicle": "car-17",
            "since_ms": 1765533000000,
            "until_ms": 1765533600000,
            "points": [
                {
                    "ts_ms": 1765533598000,
                    "lat": 41.5012,
                    "lon": 2.1105,
                    "x_m": 31.2,
                    "y_m": 27.4,
                    "speed_mps": 2.7,
                    "heading_deg": 49.0,
                    "radius_m": 2.9,
                    "status": "confirmed",
                    "road": "R1",
                }
            ],
        }
    )


class GuidanceOut(BaseModel):
    """The spot a vehicle is guided to, the way there, and how long it is held."""

    vehicle: str
    spot: str
    zone: str
    spot_lat: float
    spot_lon: float
    distance_m: float
    eta_s: float
    route: list[Pair] = Field(description="Route polyline, [lat, lon] points")
    roads: list[str]
    hold_expires_ms: int | None
    model_config = _examples(
        {
            "vehicle": "car-17",
            "spot": "A07",
            "zone": "Z1",
            "spot_lat": 41.50131,
            "spot_lon": 2.11072,
            "distance_m": 48.2,
            "eta_s": 17.4,
            "route": [[41.5012, 2.1105], [41.50131, 2.11072]],
            "roads": ["R1"],
            "hold_expires_ms": 1765533780123,
        }
    )


class ReleaseOut(BaseModel):
    vehicle: str
    released: bool
    model_config = _examples({"vehicle": "car-17", "released": True})


class PanelOut(PanelState):
    """What a guidance panel shows: per zone, the free count, the arrow and the status."""

    model_config = _examples(
        {
            "v": 1,
            "panel": "P1",
            "name": "Campus entrance",
            "ts_ms": 1765533600123,
            "lines": [
                {"zone": "Z1", "arrow": "left", "free": 3, "status": "spacesAvailable"},
                {"zone": "Z2", "arrow": "right", "free": 0, "status": "full"},
            ],
        }
    )


class RejectCount(BaseModel):
    kind: Literal["rssi", "occupancy"]
    reason: str
    count: int


class RejectsOut(BaseModel):
    """The gateway's counts since it started, and its newest refusals."""

    since_ms: int
    ts_ms: int
    accepted_rssi: int
    accepted_occupancy: int
    refused: int
    bad_keys: int = Field(
        default=0, description="Field messages on malformed keys (counted, no source to refuse)"
    )
    ignored_keys: int = Field(
        default=0, description="Messages under field/ on a key of no field kind (counted)"
    )
    by_reason: list[RejectCount]
    recent: list[Reject]
    model_config = _examples(
        {
            "since_ms": 1765530000000,
            "ts_ms": 1765533600123,
            "accepted_rssi": 120433,
            "accepted_occupancy": 5120,
            "refused": 7,
            "bad_keys": 0,
            "ignored_keys": 0,
            "by_reason": [{"kind": "rssi", "reason": "unknown_sensor", "count": 7}],
            "recent": [_example_of(Reject)],
        }
    )


class SpotActionIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"reason": "roadworks until Friday"}]}
    )
    reason: str = Field(default="", max_length=500)


class SpotActionOut(BaseModel):
    spot: str
    status: SpotStatus
    result: Literal["changed", "unchanged"]
    action: Literal["close", "reopen"]
    actor: str
    reason: str
    ts_ms: int
    model_config = _examples(
        {
            "spot": "A03",
            "status": "closed",
            "result": "changed",
            "action": "close",
            "actor": "alice",
            "reason": "roadworks until Friday",
            "ts_ms": 1765533600123,
        }
    )


class AuditOut(BaseModel):
    ts_ms: int
    actor: str
    action: str
    target: str
    reason: str
    result: str
    model_config = _examples(
        {
            "ts_ms": 1765533600123,
            "actor": "alice",
            "action": "close",
            "target": "A03",
            "reason": "roadworks until Friday",
            "result": "changed",
        }
    )


class HealthOut(BaseModel):
    status: Literal["ok"] = "ok"


class ReadyOut(BaseModel):
    ready: bool
    bus: bool
    parking: bool
    gateway: bool
    detail: str = ""
