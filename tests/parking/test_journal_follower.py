"""Following gateway journals: every entry applied once, in order, whatever the link does."""

from __future__ import annotations

import orjson
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.journal import Journal, entry_bytes, page_bytes
from services.parking.journal import Cursor, Decision, JournalFollower
from shared.contracts import JournalHead, JournalPage, OccupancyEntry, decode

GW = "gw-0"


def _entry(j: Journal, sensor: str, seq: int) -> OccupancyEntry:
    report = orjson.dumps(
        {"v": 1, "sensor": sensor, "seq": seq, "ts_ms": 10_000 + seq, "occupied": seq % 3 == 0}
    )
    n = j.append(sensor, report)
    return decode(OccupancyEntry, entry_bytes(GW, j.epoch, n, report))


def _head(j: Journal) -> JournalHead:
    return JournalHead(gateway=GW, epoch=j.epoch, head=j.head, ts_ms=1)


def _recover(f: JournalFollower, j: Journal, now: int, limit: int = 7) -> list[OccupancyEntry]:
    """Answer every recovery the follower asks for from the journal, page by page."""
    applied: list[OccupancyEntry] = []
    for gateway, epoch, after in f.recovery(now):
        while True:
            page = decode(JournalPage, page_bytes(gateway, j.after(after, epoch, limit)))
            applied += f.on_page(page, epoch, now).apply
            c = f.cursor(gateway)
            assert c is not None
            if not page.more:
                break
            epoch, after = c.epoch, c.applied
    return applied


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(["ok", "drop", "dup", "late"]), st.integers(0, 4)),
        min_size=1,
        max_size=80,
    )
)
def test_a_lossy_link_still_applies_every_entry_exactly_once_in_order(
    plan: list[tuple[str, int]],
) -> None:
    j = Journal(epoch=1_000, capacity=10_000)
    f = JournalFollower(grace_ms=100)
    applied: list[int] = []
    held: list[OccupancyEntry] = []
    now = 0
    for k, (fate, sensor) in enumerate(plan):
        e = _entry(j, f"S{sensor}", k)
        now += 10
        deliveries = {"ok": [e], "drop": [], "dup": [e, e], "late": []}[fate]
        if fate == "late":
            held.append(e)
        for d in deliveries:
            applied += [x.n for x in f.on_entry(d, now).apply]
        if k % 5 == 4:
            for late in held:  # delivered out of order, after newer ones
                applied += [x.n for x in f.on_entry(late, now).apply]
            held.clear()
            applied += [x.n for x in f.on_head(_head(j), now).apply]
            applied += [x.n for x in _recover(f, j, now)]
    now += 1_000
    applied += [x.n for x in f.on_head(_head(j), now).apply]
    now += 1_000
    applied += [x.n for x in _recover(f, j, now)]
    assert applied == list(range(1, j.head + 1))
    assert not f.recovery(now + 10_000)


def test_an_evicted_gap_restores_each_sensor_newest_report_and_counts_the_rest() -> None:
    j = Journal(epoch=5, capacity=3)
    f = JournalFollower(grace_ms=0)
    first = _entry(j, "S0", 0)
    assert [e.n for e in f.on_entry(first, 0).apply] == [1]
    for k in range(1, 10):  # 2..10 never arrive; only 8..10 are still held in full
        _entry(j, f"S{k % 2}", k)
    f.on_head(_head(j), 0)
    got = _recover(f, j, 1)
    assert [(e.n, e.report.sensor) for e in got] == [(9, "S0"), (10, "S1")]
    assert f.unrecoverable == 7 and f.cursor(GW) == Cursor(GW, 5, 10, 10)


def test_a_gateway_restart_with_entries_missing_doubts_its_sensors() -> None:
    old = Journal(epoch=5)
    f = JournalFollower(grace_ms=0)
    f.on_entry(_entry(old, "S0", 0), 0)
    _entry(old, "S0", 1)  # published, never delivered
    f.on_head(_head(old), 0)  # the head shows it is missing
    new = Journal(epoch=9)
    d: Decision = f.on_entry(_entry(new, "S1", 0), 1)
    assert d.doubt_gateways == [GW] and [e.n for e in d.apply] == [1]
    assert f.cursor(GW) == Cursor(GW, 9, 1, 1) and f.unrecoverable == 1


def test_a_clean_gateway_restart_doubts_nothing() -> None:
    old = Journal(epoch=5)
    f = JournalFollower(grace_ms=0)
    f.on_entry(_entry(old, "S0", 0), 0)
    f.on_head(_head(old), 0)
    d = f.on_head(JournalHead(gateway=GW, epoch=9, head=0, ts_ms=2), 1)
    assert d.doubt_gateways == [] and f.cursor(GW) == Cursor(GW, 9, 0, 0)


def test_a_restored_cursor_asks_for_what_came_after_it() -> None:
    j = Journal(epoch=5)
    entries = [_entry(j, "S0", k) for k in range(6)]
    f = JournalFollower([Cursor(GW, 5, 4, 4)], grace_ms=10_000)
    assert f.recovery(0) == [(GW, 5, 4)]  # asked at once, whatever the grace
    got = _recover(f, j, 0)
    assert [e.n for e in got] == [5, 6] and got[-1] == entries[-1]
    assert f.recovery(1) == []


def test_an_unreachable_gateway_with_a_gap_doubts_its_sensors_once() -> None:
    j = Journal(epoch=5)
    f = JournalFollower(grace_ms=0)
    f.on_entry(_entry(j, "S0", 0), 0)
    _entry(j, "S0", 1)
    f.on_head(_head(j), 0)
    assert f.unreachable(GW).doubt_gateways == [GW]
    assert f.unreachable(GW).doubt_gateways == []
    assert f.recovery(1) == []


def test_a_restored_cursor_whose_gateway_restarted_meanwhile_doubts_its_sensors() -> None:
    f = JournalFollower([Cursor(GW, 5, 4, 4)], grace_ms=0)
    new = Journal(epoch=9)
    d = f.on_head(_head(new), 0)  # the old run was never heard from: its tail is unknowable
    assert d.doubt_gateways == [GW] and f.cursor(GW) == Cursor(GW, 9, 0, 0)
    # once its own run has been heard from, a later restart that left nothing behind is clean
    f.on_head(JournalHead(gateway=GW, epoch=9, head=0, ts_ms=1), 1)
    assert f.on_head(JournalHead(gateway=GW, epoch=12, head=0, ts_ms=2), 2).doubt_gateways == []


def test_a_restored_cursor_of_a_gateway_that_is_gone_is_doubted_then_left_alone() -> None:
    f = JournalFollower([Cursor(GW, 5, 4, 4)], grace_ms=0)
    assert f.recovery(0) == [(GW, 5, 4)]
    assert f.unreachable(GW).doubt_gateways == [GW]
    assert f.recovery(1) == []  # not asked again
