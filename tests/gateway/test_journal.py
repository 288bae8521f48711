"""The gateway's occupancy journal: numbering, pages, eviction, the wire forms."""

from __future__ import annotations

import orjson
import pytest

from gateway.journal import Journal, entry_bytes, page_bytes, report_bytes
from shared.contracts import JournalPage, OccupancyEntry, decode


def _report(sensor: str, seq: int) -> bytes:
    return orjson.dumps(
        {"v": 1, "sensor": sensor, "seq": seq, "ts_ms": 1_000 + seq, "occupied": seq % 2 == 0}
    )


def test_entries_are_numbered_from_one_and_paged_in_order() -> None:
    j = Journal(epoch=7, capacity=100)
    for k in range(10):
        assert j.append(f"S{k % 3}", _report(f"S{k % 3}", k)) == k + 1
    page = j.after(4, epoch=7, limit=3)
    assert page.complete and page.more and [n for n, _, _ in page.entries] == [5, 6, 7]
    rest = j.after(7, epoch=7, limit=100)
    assert rest.complete and not rest.more and [n for n, _, _ in rest.entries] == [8, 9, 10]
    assert j.after(10, epoch=7) == j.after(99, epoch=7)
    assert not j.after(10, epoch=7).entries and j.after(10, epoch=7).complete


def test_evicted_or_other_epoch_gives_the_newest_entry_of_each_sensor() -> None:
    j = Journal(epoch=7, capacity=4)
    for k in range(12):
        j.append(f"S{k % 3}", _report(f"S{k % 3}", k))
    assert j.oldest == 9
    page = j.after(2, epoch=7)
    assert not page.complete
    assert [(n, s) for n, s, _ in page.entries] == [(10, "S0"), (11, "S1"), (12, "S2")]
    other = j.after(50, epoch=3)  # a number of another run means nothing here
    assert not other.complete and len(other.entries) == 3
    paged = j.after(2, epoch=7, limit=2)
    assert paged.more and [n for n, _, _ in paged.entries] == [10, 11]
    assert j.after(8, epoch=7).complete  # 9.. are all still held


def test_wire_forms_validate_and_keep_the_report_bytes() -> None:
    report = b'{"v": 1, "sensor": "S01", "seq": 7, "ts_ms": 1765533600123, "occupied": true}'
    entry = entry_bytes("gw-1", 1765533600000, 42, report)
    parsed = decode(OccupancyEntry, entry)
    assert (parsed.gateway, parsed.epoch, parsed.n, parsed.report.seq) == (
        "gw-1",
        1765533600000,
        42,
        7,
    )
    assert report_bytes(entry) == report
    j = Journal(epoch=5)
    j.append("S01", report)
    page = decode(JournalPage, page_bytes("gw-1", j.after(0)))
    assert page.complete and not page.more and page.head == 1
    assert page.entries[0].report.sensor == "S01"
    with pytest.raises(ValueError):
        report_bytes(b"not an entry")
