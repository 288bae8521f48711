"""The replayer and the recorder on the in-memory bus: keys, loops, stops, garbage.

The gateway service runs in-process on the same network with its real clock, so "every
replayed report is accepted" is checked against the real validation, not a copy.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter
from pathlib import Path

import orjson
import pytest

from field.replay.demo import write_demo_trace
from field.replay.recorder import MAX_PAYLOAD_BYTES, FieldClassifier, record
from field.replay.replayer import ReplayProgress, plan_replay, replay
from field.simulator.trace import TraceError, read_trace
from gateway.service import GatewayService
from services.runtime.bus import MemoryBus, MemoryNetwork
from shared.contracts import GroundTruth, OccupancyReport, RssiReport, decode
from shared.frames import MeasurementFrame, StationFrame, station_frame
from shared.keys import SiteKeys, parse_rssi_frame, parse_rssi_report
from shared.site import Site

ROOT = Path(__file__).resolve().parents[2]
SITE_PATH = ROOT / "deploy" / "sites" / "uab-campus.geojson"
KEYS = SiteKeys("uab-campus")


@pytest.fixture(scope="module")
def trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("traces") / "short.trace.jsonl"
    write_demo_trace(SITE_PATH, out, vehicles=3, duration_s=20.0, seed=7, mean_dwell_s=30.0)
    return out


def test_two_loops_land_on_the_field_keys_and_the_gateway_accepts_all(
    site: Site, trace: Path
) -> None:
    plan = plan_replay(trace)
    counts = plan.scan.counts

    async def scenario() -> None:
        net = MemoryNetwork()
        field, gw_bus, watcher = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        raw = watcher.subscribe(KEYS.everything(), queue_size=100_000)
        meas = watcher.subscribe(KEYS.measurements(), queue_size=100_000)
        rejects = watcher.subscribe(KEYS.rejects(), queue_size=100_000)
        gateway = GatewayService(site, gw_bus)
        gw_task = asyncio.create_task(gateway.run())
        seen: list[ReplayProgress] = []
        summary = await replay(field, plan, speed=200.0, loops=2, progress=seen.append)
        await asyncio.sleep(0)
        gw_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await gw_task  # its last measurement frames go out as it stops
        assert summary.loops == 2 and not summary.stopped and summary.no_subscriber == []
        assert dict(summary.sent) == {k: 2 * n for k, n in counts.items()}
        assert seen[-1] == ReplayProgress(1, plan.scan.records, 2 * plan.scan.records)
        assert gateway.counters["accepted_rssi"] == 2 * counts["rssi"]
        assert gateway.counters["accepted_occupancy"] == 2 * counts["occupancy"]
        assert rejects.pending == 0
        n_meas = 0
        while (frame := meas.get_nowait()) is not None:
            n_meas += len(decode(MeasurementFrame, frame.payload).reports)
        assert n_meas == 2 * counts["rssi"]
        assert summary.rssi_frames > 0  # at 200x, a station's reports share windows
        by_station: dict[str, list[int]] = {}
        kinds: Counter[str] = Counter()
        while (sample := raw.get_nowait()) is not None:
            if "/field/rssi/" in sample.key:
                report = decode(RssiReport, sample.payload)
                assert parse_rssi_report(sample.key).station == report.station
                by_station.setdefault(report.station, []).append(report.seq)
                kinds["rssi"] += 1
            elif "/field/rssi-frame/" in sample.key:
                frame = decode(StationFrame, sample.payload)
                assert parse_rssi_frame(sample.key).station == frame.station
                assert len(frame.reports) > 1
                for report in frame.reports:
                    assert report.station == frame.station
                    by_station.setdefault(report.station, []).append(report.seq)
                    kinds["rssi"] += 1
            elif "/field/occupancy/" in sample.key:
                assert decode(OccupancyReport, sample.payload).sensor in sample.key
                kinds["occupancy"] += 1
            elif "/sim/truth/" in sample.key:
                assert sample.key == KEYS.sim_truth(decode(GroundTruth, sample.payload).vehicle)
                kinds["truth"] += 1
        assert kinds == Counter({k: 2 * n for k, n in counts.items()})
        for seqs in by_station.values():
            assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)

    asyncio.run(scenario())


def test_a_looping_replay_stops_on_the_event_with_its_summary(trace: Path) -> None:
    plan = plan_replay(trace)

    async def scenario() -> None:
        bus = MemoryBus()
        sub = bus.subscribe(KEYS.field_reports(), queue_size=100_000)
        stop = asyncio.Event()

        def progress(p: ReplayProgress) -> None:
            if p.loop == 2:
                stop.set()

        summary = await replay(
            bus, plan, speed=500.0, loops=None, stop=stop, progress=progress, frame_ms=0
        )
        assert summary.stopped and summary.loops == 2
        assert sub.pending == sum(summary.sent[k] for k in ("rssi", "occupancy"))

    asyncio.run(asyncio.wait_for(scenario(), 30))


def test_site_override_and_missing_subscribers(trace: Path) -> None:
    plan = plan_replay(trace)

    async def scenario() -> None:
        bus = MemoryBus()
        other = SiteKeys("elsewhere")
        summary = await replay(bus, plan, speed=1000.0, site="elsewhere", wait_s=0.0)
        assert summary.site == "elsewhere"
        assert summary.no_subscriber == ["rssi", "occupancy", "truth"]
        sub = bus.subscribe(other.field_reports(), queue_size=100_000)
        summary = await replay(bus, plan, speed=1000.0, site="elsewhere", wait_s=1.0, frame_ms=0)
        assert summary.no_subscriber == ["truth"]
        assert sub.pending == plan.scan.counts["rssi"] + plan.scan.counts["occupancy"]

    asyncio.run(scenario())


def test_a_bad_trace_is_refused_before_anything_is_sent(trace: Path, tmp_path: Path) -> None:
    lines = trace.read_bytes().splitlines(keepends=True)
    bad = tmp_path / "bad.jsonl"
    bad.write_bytes(b"".join([*lines[:5], b'{"t_ms": 1, "kind": "rssi", "payload": {}}\n']))
    with pytest.raises(TraceError, match=":6: payload"):
        plan_replay(bad)


# --- recorder ------------------------------------------------------------------------------

GOOD_RSSI = {
    "v": 1,
    "station": "obu-1",
    "vehicle": "car-1",
    "seq": 3,
    "ts_ms": 1_800_000_000_000,
    "readings": [{"sensor": "S01", "rssi_dbm": -61.5}],
}


@pytest.mark.parametrize(
    ("key", "payload", "expected"),
    [
        (KEYS.rssi_report("obu-1"), orjson.dumps(GOOD_RSSI), "rssi"),
        (KEYS.rssi_report("obu-1"), b"{not json", "malformed_json"),
        (KEYS.rssi_report("obu-1"), b"[1, 2]", "not_an_object"),
        (KEYS.rssi_report("obu-1"), orjson.dumps({**GOOD_RSSI, "seq": "3"}), "schema"),
        (KEYS.rssi_report("obu-2"), orjson.dumps(GOOD_RSSI), "source_mismatch"),
        (KEYS.rssi_report("obu-1"), b" " * (MAX_PAYLOAD_BYTES + 1), "oversized"),
        (SiteKeys("other").rssi_report("obu-1"), orjson.dumps(GOOD_RSSI), "unknown_key"),
        (KEYS.track("car-1"), orjson.dumps(GOOD_RSSI), "unknown_key"),
        (
            KEYS.occupancy_report("S01"),
            b'{"v":1,"sensor":"S01","seq":1,"ts_ms":5,"occupied":true}',
            "occupancy",
        ),
        (KEYS.occupancy_report("S01"), b'{"v":1,"sensor":"S01","seq":1}', "schema"),
        (
            KEYS.sim_truth("car-1"),
            b'{"vehicle":"car-1","ts_ms":5,"x_m":1,"y_m":2,"vx_mps":0,"vy_mps":0}',
            "truth",
        ),
        (
            KEYS.sim_truth("car-2"),
            b'{"vehicle":"car-1","ts_ms":5,"x_m":1,"y_m":2,"vx_mps":0,"vy_mps":0}',
            "source_mismatch",
        ),
    ],
)
def test_the_classifier_keeps_the_contract_and_names_the_rest(
    key: str, payload: bytes, expected: str
) -> None:
    outcome = FieldClassifier("uab-campus").classify(key, payload)
    if expected in ("rssi", "occupancy", "truth"):
        assert isinstance(outcome, tuple) and outcome[0] == expected
        assert b"\n" not in outcome[1] and orjson.loads(outcome[1]) == orjson.loads(payload)
    else:
        assert outcome == expected


def test_the_classifier_takes_a_station_frame_as_one_record_a_report() -> None:
    c = FieldClassifier("uab-campus")
    reports = [orjson.dumps({**GOOD_RSSI, "seq": n}) for n in (3, 4, 5)]
    frame = station_frame("obu-1", reports)
    got = c.records_of(KEYS.rssi_frame("obu-1"), frame)
    assert got == [("rssi", orjson.dumps(orjson.loads(r))) for r in reports]
    assert c.records_of(KEYS.rssi_frame("obu-2"), frame) == "source_mismatch"
    other = station_frame("obu-1", [reports[0], orjson.dumps({**GOOD_RSSI, "station": "x"})])
    assert c.records_of(KEYS.rssi_frame("obu-1"), other) == "source_mismatch"
    assert c.records_of(KEYS.rssi_frame("obu-1"), frame[:-1]) == "malformed_json"
    assert c.records_of(KEYS.rssi_frame("obu-1"), b'{"v": 1, "station": "obu-1"}') == "schema"


def test_the_recorder_writes_what_the_replayer_sends_and_counts_garbage(
    trace: Path, tmp_path: Path
) -> None:
    plan = plan_replay(trace)
    out = tmp_path / "sub" / "recorded.jsonl"

    async def scenario() -> None:
        net = MemoryNetwork()
        field, rec_bus = MemoryBus(net), MemoryBus(net)
        ready = asyncio.Event()
        recording = asyncio.create_task(
            record(
                rec_bus, "uab-campus", out, count=plan.scan.records, on_ready=lambda _: ready.set()
            )
        )
        await ready.wait()
        await field.publish(KEYS.rssi_report("obu-1"), b"{garbage")
        await field.publish(KEYS.occupancy_report("S01"), b'{"v": 1}')
        summary_replay = await replay(field, plan, speed=1000.0, frame_ms=0)
        summary = await asyncio.wait_for(recording, 10)
        assert summary.records == plan.scan.records == sum(summary_replay.sent.values())
        assert summary.skipped == Counter({"malformed_json": 1, "schema": 1})
        assert summary.dropped == 0 and summary.bytes == out.stat().st_size

    asyncio.run(scenario())
    assert not out.with_name(out.name + ".part").exists()
    recorded = read_trace(out)
    assert recorded.header.site == "uab-campus"
    assert recorded.header.generator["name"] == "parkwise-recorder"
    got = [(kind, p.model_dump(exclude={"ts_ms"})) for _, kind, p in recorded]
    sent = [(kind, p.model_dump(exclude={"ts_ms"})) for _, kind, p in read_trace(trace)]
    for kind in ("rssi", "occupancy", "truth"):  # truth and field come by two subscriptions
        assert [p for k, p in got if k == kind] == [p for k, p in sent if k == kind], kind
    times = [t for t, _, _ in read_trace(out)]
    assert times == sorted(times)


def test_the_recorder_stops_on_its_event_and_after_its_duration(tmp_path: Path) -> None:
    async def scenario() -> None:
        bus = MemoryBus()
        stop = asyncio.Event()
        task = asyncio.create_task(record(bus, "uab-campus", tmp_path / "a.jsonl", stop=stop))
        await asyncio.sleep(0)
        await bus.publish(KEYS.rssi_report("obu-1"), orjson.dumps(GOOD_RSSI))
        stop.set()
        summary = await asyncio.wait_for(task, 10)
        assert summary.records == 1  # queued before the stop: written
        summary = await asyncio.wait_for(
            record(bus, "uab-campus", tmp_path / "b.jsonl", duration_s=0.05), 10
        )
        assert summary.records == 0 and summary.duration_s >= 0.05

    asyncio.run(scenario())
    assert [kind for _, kind, _ in read_trace(tmp_path / "a.jsonl")] == ["rssi"]
    assert list(read_trace(tmp_path / "b.jsonl")) == []


def test_a_recorder_that_cannot_write_stops_and_says_why(tmp_path: Path) -> None:
    (tmp_path / "x.jsonl.part").mkdir()  # where the writer would open its file

    async def scenario() -> None:
        await record(MemoryBus(), "uab-campus", tmp_path / "x.jsonl")  # no duration

    with pytest.raises(IsADirectoryError):
        asyncio.run(asyncio.wait_for(scenario(), 10))


def test_a_stop_while_waiting_for_subscribers_sends_nothing(trace: Path) -> None:
    plan = plan_replay(trace)

    async def scenario() -> None:
        bus = MemoryBus()
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(0.05, stop.set)
        summary = await asyncio.wait_for(replay(bus, plan, wait_s=30.0, stop=stop), 5)
        assert summary.stopped and summary.loops == 0 and sum(summary.sent.values()) == 0

    asyncio.run(scenario())
