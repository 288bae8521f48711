"""Frame contracts: many RSSI reports in one bus message, on the hot path.

Two frames, both versioned (``v``) and both carrying ``RssiReport`` items unchanged:

- ``StationFrame``, from a base station on ``field/rssi-frame/<station>``: the reports it
  collected in a short window. The gateway checks the frame itself (size, JSON, shape,
  ``max_frame_reports``, the station of its key), then every item exactly as a single
  report on ``field/rssi/<station>``: a bad item is refused alone, the others go on.
- ``MeasurementFrame``, from a gateway on ``meas/<shard>``: the accepted reports of one
  tracking shard of one short tick, each item the bytes the gateway accepted.

The pydantic models are the contracts (their JSON Schema is what firmware and consumers
are written against); the msgspec structs are the one-pass decoders of the hot path:
``RawStationFrame`` leaves every item undecoded (``msgspec.Raw``) for the gateway to
validate on its own, ``MeasFrame`` decodes a measurement frame and its reports at once.
``AcceptedRssi`` is an accepted report as a struct; it has every attribute the tracker
reads (``RssiLike``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Annotated, Any, Literal, Protocol

import msgspec
import orjson
from pydantic import ConfigDict, Field
from pydantic.config import JsonDict

from shared.contracts import MAX_FRAME_ITEMS, SCHEMA_VERSION, Contract, ContractError, RssiReport
from shared.ids import Identifier

__all__ = [
    "FRAME_VERSION",
    "AcceptedReading",
    "AcceptedRssi",
    "EstimateHead",
    "MeasFrame",
    "MeasurementFrame",
    "RawStationFrame",
    "ReadingLike",
    "RssiLike",
    "StationFrame",
    "decode_estimate_head",
    "decode_meas_frame",
    "frame_items",
    "join_frame",
    "meas_frame",
    "meas_frame_head",
    "meas_reports",
    "station_frame",
    "track_frame_bytes",
]

FRAME_VERSION = 1


_Frame = Contract  # frozen, no unknown fields, ``v`` taken as sent


_EXAMPLE_REPORT: JsonDict = RssiReport.model_json_schema()["examples"][0]


class StationFrame(_Frame):
    """What one base station collected in a short window, published as one message."""

    v: Literal[1] = 1
    station: Identifier
    reports: tuple[RssiReport, ...] = Field(min_length=1, max_length=4096)

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "v": 1,
                    "station": "obu-17",
                    "reports": [_EXAMPLE_REPORT, {**_EXAMPLE_REPORT, "seq": 43}],
                }
            ]
        }
    )


class MeasurementFrame(_Frame):
    """The reports a gateway accepted for one tracking shard in one tick."""

    v: Literal[1] = 1
    gateway: Identifier
    reports: tuple[RssiReport, ...] = Field(min_length=1)

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"v": 1, "gateway": "0", "reports": [_EXAMPLE_REPORT]}],
        }
    )


# --- the hot path: msgspec structs ------------------------------------------------------

# shared.contracts.Identifier, checked on the gateway's fast path for the station and the
# vehicle (a sensor id is checked against the site, whose ids are identifiers)
_Str64 = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]


class ReadingLike(Protocol):
    """What the tracker reads of one reading."""

    @property
    def sensor(self) -> str: ...

    @property
    def rssi_dbm(self) -> float: ...


class RssiLike(Protocol):
    """What the tracker reads of one report (``RssiReport`` and ``AcceptedRssi`` have it)."""

    @property
    def station(self) -> str: ...

    @property
    def vehicle(self) -> str: ...

    @property
    def seq(self) -> int: ...

    @property
    def ts_ms(self) -> int: ...

    @property
    def readings(self) -> Sequence[ReadingLike]: ...


class AcceptedReading(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One reading of an accepted RSSI report."""

    sensor: _Str64
    rssi_dbm: float


class AcceptedRssi(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An accepted RSSI report: the fields of ``RssiReport``, checked, without a model."""

    station: _Str64
    vehicle: _Str64
    seq: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
    ts_ms: Annotated[int, msgspec.Meta(ge=0, le=2**53 - 1)]
    readings: Annotated[tuple[AcceptedReading, ...], msgspec.Meta(max_length=4096)]
    v: Literal[1] = 1

    @classmethod
    def of(cls, report: RssiReport) -> AcceptedRssi:
        return cls(
            report.station,
            report.vehicle,
            report.seq,
            report.ts_ms,
            tuple(AcceptedReading(r.sensor, float(r.rssi_dbm)) for r in report.readings),
            report.v,
        )


class RawStationFrame(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A station frame with its items left undecoded, each validated on its own."""

    v: Literal[1]
    station: _Str64
    reports: list[msgspec.Raw]


class MeasFrame(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A measurement frame decoded in one pass, its reports as structs."""

    v: Literal[1]
    gateway: _Str64
    reports: list[AcceptedRssi]


class _RawMeasFrame(msgspec.Struct, frozen=True):
    reports: list[msgspec.Raw]


STATION_FRAME_DECODER = msgspec.json.Decoder(RawStationFrame)
_MEAS_FRAME_DECODER = msgspec.json.Decoder(MeasFrame)
_RAW_MEAS_DECODER = msgspec.json.Decoder(_RawMeasFrame)
_RSSI_DECODER = msgspec.json.Decoder(AcceptedRssi)


class EstimateHead(msgspec.Struct, frozen=True):
    """What a reader of track frames needs to route an estimate (``TrackEstimate``'s
    vehicle, time and position), decoded in one pass; the other fields are skipped."""

    vehicle: _Str64
    ts_ms: Annotated[int, msgspec.Meta(ge=0, le=2**53 - 1)]
    lat: Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]
    lon: Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]


_HEAD_DECODER = msgspec.json.Decoder(EstimateHead)


def decode_estimate_head(payload: bytes) -> EstimateHead:
    """The head of one estimate (``msgspec.DecodeError`` if it has none)."""
    return _HEAD_DECODER.decode(payload)


def decode_meas_frame(payload: bytes) -> MeasFrame:
    """A measurement frame and its reports (``msgspec.DecodeError`` if it is not one)."""
    return _MEAS_FRAME_DECODER.decode(payload)


def meas_reports(payload: bytes) -> tuple[list[AcceptedRssi], int]:
    """The reports of a measurement frame and how many of its items were unusable.

    One pass when the frame is sound (always, from a gateway); otherwise item by item, so
    that one bad item costs only itself. ``msgspec.DecodeError`` if it is not a frame.
    """
    try:
        return _MEAS_FRAME_DECODER.decode(payload).reports, 0
    except msgspec.DecodeError:
        raw = _RAW_MEAS_DECODER.decode(payload)
    good: list[AcceptedRssi] = []
    for item in raw.reports:
        with contextlib.suppress(msgspec.DecodeError):
            good.append(_RSSI_DECODER.decode(item))
    return good, len(raw.reports) - len(good)


def join_frame(head: bytes, items: Sequence[bytes], field: str = "reports") -> bytes:
    """``{<head>,"<field>":[<item>,...]}``: items already JSON, joined as they are."""
    return b"{" + head + b',"' + field.encode() + b'":[' + b",".join(items) + b"]}"


def track_frame_bytes(shard: int, ts_ms: int, estimates: Sequence[bytes]) -> bytes:
    """A ``TrackFrame`` (``shared.contracts``) of estimates already encoded."""
    head = b'"v":1,"shard":%d,"ts_ms":%d' % (int(shard), int(ts_ms))
    return join_frame(head, estimates, "estimates")


_FRAME_DECODERS: dict[str, msgspec.json.Decoder[Any]] = {}


def frame_items(payload: bytes, items: str, *, max_items: int = MAX_FRAME_ITEMS) -> list[bytes]:
    """The raw JSON of each item of a frame's ``items`` array, not decoded, so that each is
    checked on its own; a payload that is not such a frame raises ``ContractError``."""
    decoder = _FRAME_DECODERS.get(items)
    if decoder is None:
        frame_type = msgspec.defstruct(
            f"_Frame_{items}", [("v", int), (items, list[msgspec.Raw])], forbid_unknown_fields=False
        )
        decoder = _FRAME_DECODERS[items] = msgspec.json.Decoder(frame_type)
    try:
        frame = decoder.decode(payload)
    except msgspec.ValidationError as exc:
        raise ContractError("schema", str(exc)) from exc
    except msgspec.DecodeError as exc:
        raise ContractError("malformed_json", str(exc)) from exc
    if frame.v != SCHEMA_VERSION:
        raise ContractError("schema", f"v: {frame.v} is not {SCHEMA_VERSION}")
    raws: list[msgspec.Raw] = getattr(frame, items)
    if len(raws) > max_items:
        raise ContractError("schema", f"{items}: {len(raws)} items > {max_items}")
    return [bytes(r) for r in raws]


def meas_frame_head(gateway: str) -> bytes:
    """The fields of a measurement frame before its reports."""
    return b'"v":1,"gateway":' + orjson.dumps(gateway)


def meas_frame(gateway: str, items: Sequence[bytes]) -> bytes:
    """A measurement frame of already encoded reports."""
    return join_frame(meas_frame_head(gateway), items)


def station_frame(station: str, items: Sequence[bytes]) -> bytes:
    """A station frame of already encoded reports."""
    return join_frame(b'"v":1,"station":' + orjson.dumps(station), items)
