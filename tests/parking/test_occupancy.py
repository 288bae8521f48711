"""Spot occupancy: transitions, ordering laws, silence, operator closing, health, restore."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.parking.occupancy import (
    ChangeCause,
    OccupancyBook,
    OccupancyConfig,
    SpotSpec,
    SpotState,
)
from shared.contracts import OccupancyReport

TIMEOUT = 60_000
SPOTS = [SpotSpec(f"P{i}", "Z1" if i < 2 else "Z2", f"S{i}") for i in range(4)]


def book() -> OccupancyBook:
    return OccupancyBook(SPOTS, OccupancyConfig(silence_timeout_ms=TIMEOUT))


def rep(
    sensor: str, seq: int, ts_ms: int, occupied: bool, battery_v: float | None = 3.0
) -> OccupancyReport:
    return OccupancyReport(
        sensor=sensor, seq=seq, ts_ms=ts_ms, occupied=occupied, battery_v=battery_v
    )


def test_first_report_then_transitions_as_events() -> None:
    b = book()
    assert b.state("P0") == SpotState.UNKNOWN
    r = b.apply(rep("S0", 1, 1_000, False), 1_000)
    assert r.accepted and r.reason is None
    (c,) = r.changes
    assert (c.spot, c.zone, c.old, c.new, c.ts_ms, c.cause, c.sensor, c.seq) == (
        "P0",
        "Z1",
        SpotState.UNKNOWN,
        SpotState.FREE,
        1_000,
        ChangeCause.REPORT,
        "S0",
        1,
    )
    (c,) = b.apply(rep("S0", 2, 2_000, True), 2_000).changes
    assert (c.old, c.new) == (SpotState.FREE, SpotState.OCCUPIED)
    # the same state again: accepted (sensor health), no change
    r = b.apply(rep("S0", 3, 3_000, True), 3_000)
    assert r.accepted and r.changes == ()
    assert b.spot_of("S0") == "P0" and b.zone_of("P0") == "Z1" and len(b) == 4


def test_duplicate_and_stale_reports_change_nothing() -> None:
    b = book()
    first = rep("S0", 5, 5_000, True)
    assert b.apply(first, 5_000).changes
    again = b.apply(first, 5_000)
    assert not again.accepted and again.reason == "duplicate" and again.changes == ()
    old = b.apply(rep("S0", 4, 4_000, False), 5_000)
    assert not old.accepted and old.reason == "stale"
    assert b.state("P0") == SpotState.OCCUPIED
    h = b.health("S0", 5_000)
    assert (h.last_seq, h.last_ts_ms, h.duplicates, h.stale, h.reports) == (5, 5_000, 1, 1, 1)
    assert b.rejected["duplicate"] == 1 and b.rejected["stale"] == 1
    unknown = b.apply(rep("nope", 1, 1, True), 1)
    assert not unknown.accepted and unknown.reason == "unknown_sensor"


def test_gaps_are_counted_and_recovered_restarts_detected() -> None:
    b = book()
    b.apply(rep("S1", 10, 1_000, False), 1_000)
    r = b.apply(rep("S1", 14, 2_000, True), 2_000)
    assert r.accepted and r.missed == 3
    assert b.state("P1") == SpotState.OCCUPIED  # the report carries the full state
    r = b.apply(rep("S1", 0, 3_000, False), 3_000)  # rebooted: seq restarts, time goes on
    assert r.accepted and b.state("P1") == SpotState.FREE
    h = b.health("S1", 3_000)
    assert (h.missed, h.restarts) == (3, 1)


def test_unknown_after_silence_and_back() -> None:
    b = book()
    b.apply(rep("S0", 1, 0, True), 0)
    b.apply(rep("S1", 1, 30_000, False), 30_000)
    assert b.expire(59_999) == []
    (c,) = b.expire(60_000)
    assert (c.spot, c.old, c.new, c.cause, c.ts_ms) == (
        "P0",
        SpotState.OCCUPIED,
        SpotState.UNKNOWN,
        ChangeCause.SILENCE,
        60_000,
    )
    assert b.health("S0", 60_000).silent and not b.health("S1", 60_000).silent
    # a report that keeps S1 alive supersedes its first deadline
    b.apply(rep("S1", 2, 80_000, False), 80_000)
    assert b.expire(100_000) == []
    assert b.state("P1") == SpotState.FREE
    (c,) = b.expire(140_000)
    assert c.spot == "P1" and c.new == SpotState.UNKNOWN
    # S0 reports again: known again
    (c,) = b.apply(rep("S0", 2, 150_000, False), 150_000).changes
    assert (c.old, c.new, c.cause) == (SpotState.UNKNOWN, SpotState.FREE, ChangeCause.REPORT)
    assert sorted(b.silent_sensors(150_000)) == ["S1", "S2", "S3"]


def test_a_report_older_than_the_timeout_leaves_the_spot_unknown() -> None:
    b = book()
    b.apply(rep("S2", 1, 1_000, False), 1_000)
    (c,) = b.apply(rep("S2", 2, 2_000, True), 2_000 + TIMEOUT).changes
    assert c.new == SpotState.UNKNOWN and c.cause == ChangeCause.SILENCE
    assert b.sensed("P2") is True


def test_closed_overrides_reports_until_reopened() -> None:
    b = book()
    b.apply(rep("S0", 1, 1_000, False), 1_000)
    (c,) = b.close("P0", 2_000)
    assert (c.old, c.new, c.cause, c.sensor) == (
        SpotState.FREE,
        SpotState.CLOSED,
        ChangeCause.CLOSE,
        None,
    )
    assert b.close("P0", 2_500) == []  # already closed
    r = b.apply(rep("S0", 2, 3_000, True), 3_000)
    assert r.accepted and r.changes == () and b.state("P0") == SpotState.CLOSED
    assert b.sensed("P0") is True and b.is_closed("P0")
    assert b.expire(3_000 + TIMEOUT) == []  # silence does not reopen it either
    (c,) = b.reopen("P0", 3_000 + TIMEOUT)
    assert (c.new, c.cause) == (SpotState.UNKNOWN, ChangeCause.REOPEN)
    b.apply(rep("S0", 3, 200_000, True), 200_000)
    b.close("P0", 200_001)
    (c,) = b.reopen("P0", 200_002)
    assert c.new == SpotState.OCCUPIED
    assert b.reopen("P0", 200_003) == []


def test_records_restore_the_same_book() -> None:
    b = book()
    b.apply(rep("S0", 1, 1_000, True, 3.1), 1_000)
    b.apply(rep("S1", 7, 2_000, False, None), 2_000)
    b.close("P2", 2_000)
    again = book()
    again.restore(b.records(), 2_500)
    assert again.states() == b.states()
    assert again.health("S0", 2_500).battery_v == 3.1
    # the last report re-delivered after a restart is a duplicate
    assert again.apply(rep("S0", 1, 1_000, True, 3.1), 2_500).reason == "duplicate"
    assert again.expire(1_000 + TIMEOUT)[0].spot == "P0"


def test_a_doubted_spot_is_unknown_until_a_newer_report_even_across_a_restart() -> None:
    b = book()
    b.apply(rep("S0", 1, 1_000, False), 1_000)
    b.apply(rep("S1", 1, 1_000, True), 1_000)
    b.close("P1", 1_000)
    changes = b.doubt(["S0", "S1", "S-unknown"], 1_500)
    assert [(c.spot, c.new, c.cause, c.sensor) for c in changes] == [
        ("P0", SpotState.UNKNOWN, ChangeCause.GAP, "S0")
    ]  # a closed spot stays closed
    again = book()
    again.restore(b.records(), 1_600)
    assert again.state("P0") == SpotState.UNKNOWN
    # the same report again says nothing new; a newer one does
    assert again.apply(rep("S0", 1, 1_000, False), 1_700).reason == "duplicate"
    assert again.state("P0") == SpotState.UNKNOWN
    (c,) = again.apply(rep("S0", 2, 1_800, False), 1_800).changes
    assert (c.new, c.cause) == (SpotState.FREE, ChangeCause.REPORT)
    assert again.reopen("P1", 1_900)[0].new == SpotState.UNKNOWN  # its reports are doubted


def test_config_and_ids_are_checked() -> None:
    with pytest.raises(ValueError):
        OccupancyConfig(silence_timeout_ms=0)
    with pytest.raises(ValueError):
        OccupancyBook([SpotSpec("P", "Z", "S"), SpotSpec("P", "Z", "T")])


# -- the ordering law ------------------------------------------------------------------------

report_fields = st.tuples(
    st.sampled_from(["S0", "S1", "S2"]),
    st.integers(0, 6),  # seq
    st.integers(0, 5).map(lambda t: 10_000 * t),  # ts_ms (ties on purpose)
    st.booleans(),
    st.sampled_from([2.9, 3.0, 3.1]),
)


@settings(max_examples=150, deadline=None)
@given(
    stream=st.lists(report_fields, min_size=1, max_size=25),
    order=st.randoms(use_true_random=False),
    dup=st.lists(st.integers(0, 24), max_size=10),
    now=st.sampled_from([50_000, 90_000]),
)
def test_any_permutation_with_duplicates_gives_the_sorted_deduplicated_state(
    stream: list[tuple[str, int, int, bool, float]],
    order: random.Random,
    dup: list[int],
    now: int,
) -> None:
    reports = [rep(*f) for f in stream]
    shuffled = reports + [reports[i % len(reports)] for i in dup]
    order.shuffle(shuffled)
    a, b = book(), book()
    for r in shuffled:
        a.apply(r, now)
    a.expire(now)

    def key(r: OccupancyReport) -> tuple[int, int, bool, float]:
        return (r.ts_ms, r.seq, r.occupied, r.battery_v or -1.0)

    for r in sorted(set(reports), key=key):
        b.apply(r, now)
    b.expire(now)
    assert a.states() == b.states()
    assert a.records() == b.records()
    # and applying everything once more changes nothing
    assert all(not a.apply(r, now).accepted for r in shuffled)
    assert a.expire(now) == []


@settings(max_examples=80, deadline=None)
@given(stream=st.lists(report_fields, min_size=1, max_size=20))
def test_applying_a_stream_twice_is_idempotent(
    stream: list[tuple[str, int, int, bool, float]],
) -> None:
    b = book()
    for f in stream:
        b.apply(rep(*f), 60_000)
    before = (b.states(), b.records())
    changes = [c for f in stream for c in b.apply(rep(*f), 60_000).changes]
    assert changes == [] and (b.states(), b.records()) == before
