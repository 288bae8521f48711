"""Trace files: round trip, line-numbered errors, atomic writes, the CLI entry point."""

from __future__ import annotations

from pathlib import Path

import orjson
import pytest

from field.simulator.scenario import DEFAULT_START_MS, random_scenario, simulate
from field.simulator.trace import (
    TraceError,
    TraceRecord,
    make_header,
    read_trace,
    simulate_to_trace,
    write_trace,
)
from shared.contracts import GroundTruth, OccupancyReport, RssiReport
from shared.site import load_site

CAMPUS = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "uab-campus.geojson"
CREATED = "2025-12-12T10:00:00Z"


def test_round_trip_gives_the_same_models(tmp_path: Path) -> None:
    scen = random_scenario(load_site(CAMPUS), 3, 40, seed=1)
    records = [TraceRecord(t, k, m) for t, k, m in simulate(scen)]
    occ = OccupancyReport(sensor="S01", seq=0, ts_ms=DEFAULT_START_MS + 5, occupied=True)
    records.insert(2, TraceRecord(5, "occupancy", occ))
    header = make_header("uab-campus", DEFAULT_START_MS, {"seed": 1}, CREATED)
    path = tmp_path / "t.jsonl"
    assert write_trace(path, header, records) == len(records)
    with read_trace(path) as trace:
        assert trace.header == header
        back = list(trace)
    assert back == records
    kinds = {type(r.payload) for r in back}
    assert kinds == {RssiReport, GroundTruth, OccupancyReport}


def test_simulate_to_trace_is_byte_reproducible(tmp_path: Path) -> None:
    seen: list[float] = []
    a, b, c = tmp_path / "a.jsonl", tmp_path / "b.jsonl", tmp_path / "c.jsonl"
    summary = simulate_to_trace(CAMPUS, 3, 60, 7, a, seen.append, created=CREATED)
    simulate_to_trace(CAMPUS, 3, 60, 7, b, created=CREATED)
    simulate_to_trace(CAMPUS, 3, 60, 8, c, created=CREATED)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    assert seen[-1] == 60.0 and seen == sorted(seen)
    assert (
        summary["rssi_reports"] == summary["truth"] and summary["records"] == 2 * summary["truth"]
    )
    assert summary["bytes"] == a.stat().st_size
    header = orjson.loads(a.read_bytes().split(b"\n", 1)[0])
    assert header["format"] == "parkwise-trace" and header["version"] == 1
    assert header["site"] == "uab-campus" and header["created"] == CREATED
    assert header["generator"]["seed"] == 7 and header["generator"]["vehicles"] == 3
    reader = read_trace(a)
    models = list(reader)
    assert len(models) == summary["records"]
    assert (
        sum(len(r.payload.readings) for r in models if isinstance(r.payload, RssiReport))
        == (summary["readings"])
    )


def test_source_date_epoch_fixes_created(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1765533600")
    assert make_header("x", 0).created == CREATED


def write_lines(path: Path, lines: list[bytes]) -> Path:
    path.write_bytes(b"\n".join(lines) + b"\n")
    return path


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (b'{"t_ms": 1, "kind": "rssi", "payload": {', "malformed_json"),
        (b'{"t_ms": -1, "kind": "truth", "payload": {}}', "t_ms"),
        (b'{"t_ms": 1, "kind": "gps", "payload": {}}', "kind"),
        (b'{"t_ms": 1, "kind": "truth"}', "not_a_record"),
        (b'{"t_ms": 1, "kind": "rssi", "payload": {"v": 1, "station": "obu-1"}}', "payload"),
    ],
)
def test_bad_lines_are_reported_with_their_number(tmp_path: Path, bad: bytes, reason: str) -> None:
    header = orjson.dumps(make_header("s", 0, created=CREATED).model_dump(mode="json"))
    good = orjson.dumps(
        {
            "t_ms": 0,
            "kind": "occupancy",
            "payload": OccupancyReport(sensor="S1", seq=0, ts_ms=0, occupied=False).model_dump(
                mode="json"
            ),
        }
    )
    path = write_lines(tmp_path / "t.jsonl", [header, good, bad, good])
    reader = read_trace(path)
    with pytest.raises(TraceError) as exc:
        list(reader)
    assert exc.value.line == 3 and exc.value.reason == reason
    assert str(exc.value).startswith(f"{path}:3: {reason}")


def test_a_file_without_header_is_refused(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "t.jsonl", [b'{"t_ms": 0, "kind": "rssi", "payload": {}}'])
    with pytest.raises(TraceError) as exc:
        read_trace(path)
    assert (exc.value.line, exc.value.reason) == (1, "not_a_trace")
    with pytest.raises(TraceError):
        read_trace(tmp_path / "missing.jsonl")


def test_a_failed_write_leaves_no_file(tmp_path: Path) -> None:
    def records():  # type: ignore[no-untyped-def]
        yield 0, "occupancy", OccupancyReport(sensor="S1", seq=0, ts_ms=0, occupied=True)
        raise RuntimeError("boom")

    path = tmp_path / "t.jsonl"
    with pytest.raises(RuntimeError):
        write_trace(path, make_header("s", 0, created=CREATED), records())
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="unknown kind"):
        write_trace(path, make_header("s", 0, created=CREATED), [(0, "gps", {})])
