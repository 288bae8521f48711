"""Gateway validation: every bad message refused with its reason, every good one accepted."""

from __future__ import annotations

import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.validation import (
    AcceptedRssi,
    FieldValidator,
    GatewayLimits,
    Reason,
    Refusal,
    SeqGuard,
)
from shared.contracts import OccupancyReport
from shared.site import Site

NOW = 1_765_533_600_000


def rssi(seq: int = 1, ts: int = NOW, **over: object) -> bytes:
    msg: dict[str, object] = {
        "v": 1,
        "station": "obu-1",
        "vehicle": "car-1",
        "seq": seq,
        "ts_ms": ts,
        "readings": [{"sensor": "S01", "rssi_dbm": -61.5}, {"sensor": "S02", "rssi_dbm": -70.0}],
    }
    msg.update(over)
    return orjson.dumps(msg)


def occ(seq: int = 1, ts: int = NOW, **over: object) -> bytes:
    msg: dict[str, object] = {
        "v": 1,
        "sensor": "S01",
        "seq": seq,
        "ts_ms": ts,
        "occupied": True,
        "battery_v": 3.0,
    }
    msg.update(over)
    return orjson.dumps(msg)


BAD_RSSI = [
    (b'{"v": 1, "station": "obu-1"', Reason.MALFORMED_JSON),
    (b"[1, 2]", Reason.NOT_AN_OBJECT),
    (rssi().replace(b"-61.5", b"NaN"), Reason.MALFORMED_JSON),
    (rssi(seq="7"), Reason.SCHEMA),  # wrong type
    (rssi(v=2), Reason.SCHEMA),
    (rssi(extra=1), Reason.SCHEMA),
    (rssi(readings=[{"sensor": "S99", "rssi_dbm": -60.0}]), Reason.UNKNOWN_SENSOR),
    (rssi(readings=[{"sensor": "S01", "rssi_dbm": 12.0}]), Reason.RSSI_OUT_OF_RANGE),
    (rssi(readings=[{"sensor": "S01", "rssi_dbm": -300.0}]), Reason.RSSI_OUT_OF_RANGE),
    (rssi(readings=[{"sensor": "S01", "rssi_dbm": -60.0}] * 65), Reason.TOO_MANY_READINGS),
    (rssi(ts=NOW + 60_000), Reason.CLOCK_SKEW),
    (rssi(ts=NOW - 3_600_000), Reason.CLOCK_SKEW),
    (b"{" + b'"x": 1,' * 4000 + b'"v": 1}', Reason.OVERSIZED),
    (rssi(station="obu/../x"), Reason.SCHEMA),
]


@pytest.mark.parametrize(("payload", "reason"), BAD_RSSI)
def test_bad_rssi_reports_are_refused_with_their_reason(
    site: Site, payload: bytes, reason: Reason
) -> None:
    v = FieldValidator(site)
    out = v.check_rssi(payload, NOW)
    assert isinstance(out, Refusal) and out.reason == reason and out.detail
    assert v.counters[f"refused_{reason}"] == 1
    assert isinstance(v.check_rssi(rssi(seq=2), NOW), AcceptedRssi)  # the next good one passes


def test_duplicates_and_replayed_seq(site: Site) -> None:
    v = FieldValidator(site)
    assert isinstance(v.check_rssi(rssi(seq=5), NOW), AcceptedRssi)
    same = v.check_rssi(rssi(seq=5), NOW)
    assert isinstance(same, Refusal) and same.reason == Reason.DUPLICATE
    # the same message with other JSON spacing is still the same message
    spaced = rssi(seq=5).replace(b",", b", ")
    dup = v.check_rssi(spaced, NOW)
    assert isinstance(dup, Refusal) and dup.reason == Reason.DUPLICATE
    replay = v.check_rssi(rssi(seq=5, ts=NOW + 1000), NOW)
    assert isinstance(replay, Refusal) and replay.reason == Reason.REPLAYED_SEQ
    # reordering is fine: an unseen lower seq is accepted once
    assert isinstance(v.check_rssi(rssi(seq=3), NOW), AcceptedRssi)
    # another station has its own numbering
    assert isinstance(v.check_rssi(rssi(seq=5, station="obu-2"), NOW), AcceptedRssi)


def test_occupancy_reports(site: Site) -> None:
    v = FieldValidator(site)
    assert isinstance(v.check_occupancy(occ(), NOW), OccupancyReport)
    for payload, reason in [
        (occ(), Reason.DUPLICATE),
        (occ(sensor="S99", seq=2), Reason.UNKNOWN_SENSOR),
        (occ(seq=3, occupied="yes"), Reason.SCHEMA),
        (occ(seq=4, battery_v=7.5).replace(b"7.5", b"1e999"), Reason.MALFORMED_JSON),
        (occ(seq=1, occupied=False), Reason.REPLAYED_SEQ),
    ]:
        out = v.check_occupancy(payload, NOW)
        assert isinstance(out, Refusal) and out.reason == reason, (payload, out)


def test_seq_window_is_bounded() -> None:
    g = SeqGuard(window=8, max_sources=2)
    for s in range(100):
        assert g.check("a", s, bytes([s % 256])) is None
    assert g.check("a", 50, b"x") == Reason.REPLAYED_SEQ  # too old to check
    assert g.check("a", 95, bytes([95])) == Reason.DUPLICATE
    g.check("b", 0, b"0")
    g.check("c", 0, b"0")  # "a" is forgotten (least recently heard)
    assert g.check("a", 0, b"new") is None


def test_a_long_stream_costs_the_same_per_message_and_holds_at_most_twice_the_window() -> None:
    g = SeqGuard(window=64, max_sources=1)
    sizes = []
    for s in range(10_000):
        assert g.check("a", s, s.to_bytes(4, "big")) is None
        sizes.append(len(g._seen["a"][1]))
    assert max(sizes) <= 2 * 64 + 1 and min(sizes[1000:]) >= 64
    assert g.check("a", 9_999 - 64, b"other") == Reason.REPLAYED_SEQ  # past the window
    assert g.check("a", 9_990, (9_990).to_bytes(4, "big")) == Reason.DUPLICATE


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_arbitrary_bytes_never_crash_and_are_refused_with_a_reason(site: Site, data: bytes) -> None:
    v = FieldValidator(site, GatewayLimits())
    for out in (v.check_rssi(data, NOW), v.check_occupancy(data, NOW)):
        assert isinstance(out, Refusal | AcceptedRssi | OccupancyReport)
        if isinstance(out, Refusal):
            assert out.reason in set(Reason) and out.detail


@settings(max_examples=100, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(),
        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(), c, max_size=4),
        max_leaves=20,
    )
)
def test_arbitrary_json_never_crashes(site: Site, doc: object) -> None:
    try:
        payload = orjson.dumps(doc)
    except (TypeError, orjson.JSONEncodeError):
        return
    v = FieldValidator(site)
    out = v.check_rssi(payload, NOW)
    assert isinstance(out, Refusal | AcceptedRssi)
