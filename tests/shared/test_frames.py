"""Frame contracts: station and measurement frames, their one-pass decoders and joins."""

from __future__ import annotations

import msgspec
import orjson
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.contracts import ContractError, RssiReading, RssiReport, decode, encode
from shared.frames import (
    AcceptedRssi,
    MeasurementFrame,
    RssiLike,
    StationFrame,
    decode_meas_frame,
    meas_frame,
    meas_reports,
    station_frame,
)


def _report(seq: int, station: str = "obu-1", vehicle: str = "car-1") -> RssiReport:
    return RssiReport(
        station=station,
        vehicle=vehicle,
        seq=seq,
        ts_ms=1_765_533_600_000 + seq,
        readings=(
            RssiReading(sensor="S01", rssi_dbm=-61.5),
            RssiReading(sensor="S02", rssi_dbm=-70),
        ),
    )


def test_a_station_frame_is_its_reports_with_the_station() -> None:
    reports = [_report(i) for i in range(3)]
    payload = station_frame("obu-1", [encode(r) for r in reports])
    frame = decode(StationFrame, payload)
    assert frame.v == 1 and frame.station == "obu-1" and list(frame.reports) == reports


@pytest.mark.parametrize(
    "payload",
    [
        b'{"v": 1, "station": "obu-1", "reports": []}',  # a frame has at least one report
        b'{"v": 2, "station": "obu-1", "reports": [REPORT]}',
        b'{"v": true, "station": "obu-1", "reports": [REPORT]}',
        b'{"v": 1, "station": "obu 1", "reports": [REPORT]}',
        b'{"v": 1, "station": "obu-1", "reports": [REPORT], "extra": 1}',
        b'{"v": 1, "station": "obu-1", "reports": [{"v": 1}]}',
        b'{"v": 1, "reports": [REPORT]}',
    ],
)
def test_a_bad_station_frame_is_refused_by_its_contract(payload: bytes) -> None:
    with pytest.raises(ContractError) as err:
        decode(StationFrame, payload.replace(b"REPORT", encode(_report(1))))
    assert err.value.reason == "schema"


def test_a_measurement_frame_joins_the_accepted_bytes_unchanged() -> None:
    items = [encode(_report(i, vehicle=f"car-{i}")) for i in range(4)]
    items[2] = (
        b' {"v": 1, "station": "obu-1", "vehicle": "car-2", "seq": 2, "ts_ms": 5,\n "readings": []}'
    )
    payload = meas_frame("gw-0", items)
    doc = orjson.loads(payload)
    assert doc["v"] == 1 and doc["gateway"] == "gw-0" and len(doc["reports"]) == 4
    model = decode(MeasurementFrame, payload)
    fast = decode_meas_frame(payload)
    assert fast.gateway == model.gateway == "gw-0"
    assert [AcceptedRssi.of(r) for r in model.reports] == fast.reports


@given(st.lists(st.integers(0, 2**40), min_size=1, max_size=30))
def test_measurement_frames_decode_in_one_pass_as_the_contract_says(seqs: list[int]) -> None:
    reports = [_report(s, vehicle=f"car-{s % 7}") for s in seqs]
    payload = meas_frame("0", [encode(r) for r in reports])
    got, bad = meas_reports(payload)
    assert bad == 0
    assert got == [AcceptedRssi.of(r) for r in reports]
    for g, r in zip(got, reports, strict=True):  # what the tracker reads
        one: RssiLike = g
        assert (one.vehicle, one.ts_ms, one.station, one.seq) == (
            r.vehicle,
            r.ts_ms,
            r.station,
            r.seq,
        )
        assert [(x.sensor, x.rssi_dbm) for x in one.readings] == [
            (x.sensor, x.rssi_dbm) for x in r.readings
        ]


def test_a_bad_item_of_a_measurement_frame_costs_only_itself() -> None:
    items = [encode(_report(1)), b'{"v": 1, "station": "obu-1"}', b"[1]", encode(_report(2))]
    got, bad = meas_reports(meas_frame("0", items))
    assert [r.seq for r in got] == [1, 2] and bad == 2
    for broken in (b"{not json", b"[1, 2]", b'{"v": 1, "gateway": "0"}'):
        with pytest.raises(msgspec.DecodeError):
            meas_reports(broken)
