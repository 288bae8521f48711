"""Wire contracts: field names as firmware sends them, refusals with reasons, snapshots."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared import contracts, frames, replies
from shared.contracts import (
    ContractError,
    GroundTruth,
    OccupancyReport,
    Reject,
    RssiReport,
    TrackEstimate,
    decode,
    encode,
)
from shared.frames import frame_items, track_frame_bytes

SNAPSHOTS = Path(__file__).parent / "schemas"
CONTRACTS = [
    RssiReport,
    OccupancyReport,
    TrackEstimate,
    contracts.TrackFrame,
    GroundTruth,
    Reject,
    contracts.SpotState,
    contracts.ZoneState,
    contracts.PanelState,
    contracts.GuidanceAnswer,
    contracts.OccupancyEntry,
    contracts.JournalHead,
    contracts.JournalPage,
    # frames
    frames.StationFrame,
    frames.MeasurementFrame,
    # query replies
    replies.Refusal,
    replies.SpotItem,
    replies.SensorItem,
    replies.HistoryPoint,
    replies.AuditEntry,
    replies.SpotAction,
    replies.HoldReleased,
    replies.SiteSummary,
    replies.JournalStats,
    replies.RejectStats,
    replies.TrackingStats,
]

FIRMWARE_RSSI = (
    b'{"v": 1, "station": "obu-17", "vehicle": "car-17", "seq": 42, "ts_ms": 1765533600123,'
    b' "readings": [{"sensor": "S01", "rssi_dbm": -67.5}]}'
)
FIRMWARE_OCC = (
    b'{"v": 1, "sensor": "S01", "seq": 7, "ts_ms": 1765533600123, "occupied": true,'
    b' "battery_v": 3.02}'
)


def test_firmware_rssi_report_parses_with_its_field_names() -> None:
    r = decode(RssiReport, FIRMWARE_RSSI)
    assert (r.station, r.vehicle, r.seq, r.ts_ms) == ("obu-17", "car-17", 42, 1765533600123)
    assert r.readings[0].sensor == "S01" and r.readings[0].rssi_dbm == -67.5
    assert json.loads(encode(r)) == json.loads(FIRMWARE_RSSI)


def test_firmware_occupancy_report_parses_with_its_field_names() -> None:
    o = decode(OccupancyReport, FIRMWARE_OCC)
    assert (o.sensor, o.seq, o.occupied, o.battery_v) == ("S01", 7, True, 3.02)
    assert json.loads(encode(o)) == json.loads(FIRMWARE_OCC)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"v": 1, "station": "obu-17"', "malformed_json"),
        (b"[1, 2]", "not_an_object"),
        (FIRMWARE_RSSI.replace(b"-67.5", b"NaN"), "malformed_json"),
        (FIRMWARE_RSSI.replace(b"-67.5", b'"loud"'), "schema"),
        (FIRMWARE_RSSI.replace(b'"v": 1', b'"v": 2'), "schema"),
        (FIRMWARE_RSSI.replace(b'"seq": 42', b'"seq": -1'), "schema"),
        (FIRMWARE_RSSI.replace(b'"seq": 42', b'"seq": 42, "extra": 1'), "schema"),
        (FIRMWARE_RSSI.replace(b'"car-17"', b'""'), "schema"),
        (FIRMWARE_RSSI.replace(b'"car-17"', b'"car 17/../x"'), "schema"),
        (b"\xff\xfe", "malformed_json"),
    ],
)
def test_bad_payloads_are_refused_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(ContractError) as info:
        decode(RssiReport, payload)
    assert info.value.reason == reason
    assert info.value.detail


def test_contracts_are_frozen() -> None:
    r = decode(RssiReport, FIRMWARE_RSSI)
    with pytest.raises(Exception, match="frozen"):
        r.seq = 43  # type: ignore[misc]


def test_examples_in_the_schemas_validate() -> None:
    for model in CONTRACTS:
        for example in model.model_json_schema().get("examples", []):
            model.model_validate(example)


@pytest.mark.parametrize("model", CONTRACTS, ids=lambda m: m.__name__)
def test_json_schema_matches_its_snapshot(model: type) -> None:
    """A breaking change to a contract fails here; regenerate deliberately with
    PARKWISE_UPDATE_SNAPSHOTS=1 after bumping the schema version where needed."""
    path = SNAPSHOTS / f"{model.__name__}.json"
    schema = json.dumps(model.model_json_schema(), indent=2, sort_keys=True) + "\n"
    if os.environ.get("PARKWISE_UPDATE_SNAPSHOTS") == "1":
        path.write_text(schema)
    assert path.exists(), f"missing snapshot {path}"
    assert schema == path.read_text(), f"{model.__name__} schema changed"


ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,20}", fullmatch=True)
readings = st.builds(
    contracts.RssiReading,
    sensor=ids,
    rssi_dbm=st.floats(-130, 0, allow_nan=False),
)


@given(
    station=ids,
    vehicle=ids,
    seq=st.integers(0, 2**62),
    ts=st.integers(0, 2**52),
    rs=st.lists(readings, max_size=30),
)
def test_encode_then_decode_is_identity(
    station: str, vehicle: str, seq: int, ts: int, rs: list[contracts.RssiReading]
) -> None:
    r = RssiReport(station=station, vehicle=vehicle, seq=seq, ts_ms=ts, readings=tuple(rs))
    assert decode(RssiReport, encode(r)) == r


@pytest.mark.parametrize("version", ["true", "1.0", "2", '"1"'])
def test_the_schema_version_is_the_integer_1_as_sent(version: str) -> None:
    for kind, firmware in ((RssiReport, FIRMWARE_RSSI), (OccupancyReport, FIRMWARE_OCC)):
        payload = firmware.replace(b'"v": 1', b'"v": ' + version.encode())
        with pytest.raises(ContractError) as err:
            decode(kind, payload)
        assert err.value.reason == "schema" and "v" in err.value.detail


@given(st.text(max_size=80) | ids)
def test_one_identifier_rule(value: str) -> None:
    """``is_identifier`` and the ``Identifier`` field agree; an identifier is a key chunk."""
    from pydantic import TypeAdapter, ValidationError

    from shared.ids import Identifier, is_identifier
    from shared.keys import check_chunk

    try:
        TypeAdapter(Identifier).validate_python(value)
        valid = True
    except ValidationError:
        valid = False
    assert is_identifier(value) == valid
    if valid:
        assert check_chunk(value) == value


def test_a_refusal_carries_a_code() -> None:
    payload = replies.refusal(replies.RefusalCode.NOT_FOUND, "unknown zone")
    got = decode(replies.Refusal, payload)
    assert (got.code, got.detail) == (replies.RefusalCode.NOT_FOUND, "unknown zone")
    # an error reply that is not a refusal (a handler that failed) reads as unavailable
    other = replies.decode_refusal(b"handler failed: KeyError")
    assert other.code == replies.RefusalCode.UNAVAILABLE and "KeyError" in other.detail
    with pytest.raises(ContractError):
        decode(replies.Refusal, b'{"v": 1, "code": "teapot", "detail": "x"}')


def test_state_replies_are_lists_of_items() -> None:
    item = replies.SpotItem(spot="A01", zone="Z1", status="free", ts_ms=None)
    payload = replies.encode_items([item, item])
    assert replies.decode_items(replies.SpotItem, payload) == (item, item)
    with pytest.raises(ContractError) as err:
        replies.decode_items(replies.SpotItem, b'{"spot": "A01"}')
    assert err.value.reason == "not_a_list"


def test_tracking_stats_take_numeric_counters_only() -> None:
    base = {
        "instance": "tracking-0",
        "candidate": "c1",
        "role": "owner",
        "shards": [0],
        "owned": [0],
        "standing_by": [],
        "snapshot_age_ms": {"0": 12},
        "tracks": 3,
        "buffered": 0,
        "dropped_queue_full": 0,
    }
    stats = replies.TrackingStats.model_validate({**base, "estimates": 7})
    assert stats.model_dump()["estimates"] == 7
    with pytest.raises(Exception, match="estimates"):
        replies.TrackingStats.model_validate({**base, "estimates": "seven"})


# -- frames -------------------------------------------------------------------------------

EXAMPLE_ESTIMATE = TrackEstimate.model_validate(TrackEstimate.model_json_schema()["examples"][0])


def test_a_track_frame_joins_encoded_estimates_into_its_contract() -> None:
    one, two = encode(EXAMPLE_ESTIMATE), encode(EXAMPLE_ESTIMATE.model_copy(update={"x_m": 1.0}))
    payload = track_frame_bytes(3, 1765533600140, [one, two])
    frame = decode(contracts.TrackFrame, payload)
    assert (frame.v, frame.shard, frame.ts_ms) == (1, 3, 1765533600140)
    assert [e.x_m for e in frame.estimates] == [31.2, 1.0]
    assert frame_items(payload, "estimates") == [one, two]
    empty = track_frame_bytes(0, 0, [])
    assert decode(contracts.TrackFrame, empty).estimates == ()


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"v": 1, "estimates": [', "malformed_json"),
        (b"[]", "schema"),
        (b'{"v": 2, "estimates": []}', "schema"),
        (b'{"v": 1}', "schema"),
        (b'{"v": 1, "estimates": {}}', "schema"),
        (b'{"v": true, "estimates": []}', "schema"),
    ],
)
def test_a_payload_that_is_not_a_frame_is_refused_with_a_reason(
    payload: bytes, reason: str
) -> None:
    with pytest.raises(ContractError) as info:
        frame_items(payload, "estimates")
    assert info.value.reason == reason


def test_a_frame_hands_over_its_items_undecoded_so_each_is_checked_alone() -> None:
    good = encode(EXAMPLE_ESTIMATE)
    payload = b'{"v": 1, "shard": 0, "estimates": [' + good + b', 7, {"vehicle": ""}]}'
    items = frame_items(payload, "estimates")
    assert items[0] == good and items[1:] == [b"7", b'{"vehicle": ""}']
    assert decode(TrackEstimate, items[0]) == EXAMPLE_ESTIMATE
    for bad in items[1:]:
        with pytest.raises(ContractError):
            decode(TrackEstimate, bad)
    many = b'{"v": 1, "estimates": [' + b",".join([b"1"] * 11) + b"]}"
    with pytest.raises(ContractError, match="11 items > 10"):
        frame_items(many, "estimates", max_items=10)
