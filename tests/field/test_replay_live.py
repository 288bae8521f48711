"""``replay`` and ``record`` as separate processes over real Zenoh, with the real gateway.

A router (``python -m services.runtime.bus.router``) runs in a child process on a free loopback
port for the module. The replayer, the recorder and the gateway each run as their own
process (``python -m field.replay replay | record``, ``python -m services.cli
gateway``); the test process is a client session that watches. Every wait is on an
event with a deadline (a process exiting, samples counted, a subscriber known); every
child is stopped at the end and must exit 0.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import orjson
import pytest

from field.replay.demo import write_demo_trace
from field.simulator.trace import read_trace
from services.runtime.bus import BusSettings, Sample, Subscription
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import OccupancyEntry, Reject, RssiReport, decode
from shared.frames import MeasurementFrame
from shared.keys import SiteKeys
from tests.field.procs import ROOT, WAIT_S, Proc, free_port

SITE_PATH = ROOT / "deploy" / "sites" / "uab-campus.geojson"
KEYS = SiteKeys("uab-campus")
REPLAY = ["field.replay", "replay"]
RECORD = ["field.replay", "record", "uab-campus"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("logs")


@pytest.fixture(scope="module")
def router(logs: Path) -> Iterator[str]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = Proc("router", ["services.runtime.bus.router", "--listen", endpoint], logs)
    try:
        proc.wait_listening(port)
        yield endpoint
    finally:
        assert proc.stop() == 0, proc.tail()


@pytest.fixture(scope="module")
def trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("traces") / "short.trace.jsonl"
    write_demo_trace(SITE_PATH, out, vehicles=3, duration_s=20.0, seed=11, mean_dwell_s=30.0)
    return out


async def _collect(sub: Subscription[Sample], n: int, what: str) -> list[Sample]:
    got: list[Sample] = []
    try:
        async with asyncio.timeout(WAIT_S):
            while len(got) < n:
                got.append(await sub.recv())
    except TimeoutError:
        pytest.fail(f"only {len(got)} of {n} {what} arrived")
    return got


async def _collect_reports(sub: Subscription[Sample], n: int) -> list[RssiReport]:
    """The first ``n`` reports of the measurement frames arriving on ``sub``."""
    got: list[RssiReport] = []
    try:
        async with asyncio.timeout(WAIT_S):
            while len(got) < n:
                got += decode(MeasurementFrame, (await sub.recv()).payload).reports
    except TimeoutError:
        pytest.fail(f"only {len(got)} of {n} measurements arrived")
    return got


def test_the_gateway_accepts_every_report_of_two_loops(
    router: str, trace: Path, logs: Path
) -> None:
    counts: Counter[str] = Counter(kind for _, kind, _ in read_trace(trace))
    gateway = Proc("gateway", ["services.cli", "gateway", "uab-campus", "--connect", router], logs)

    async def scenario() -> None:
        async with await ZenohBus.open(BusSettings(connect=[router])) as bus:
            meas = bus.subscribe(KEYS.measurements(), queue_size=100_000)
            changes = bus.subscribe(KEYS.occupancy_changes(), queue_size=100_000)
            rejects = bus.subscribe(KEYS.rejects(), queue_size=100_000)
            assert await bus.wait_for_subscribers(KEYS.rssi_report("obu-0"), timeout_s=WAIT_S)
            replayer = Proc(
                "replay-gw",
                [*REPLAY, str(trace), "--loops", "2", "--speed", "40", "--connect", router],
                logs,
            )
            assert await asyncio.to_thread(replayer.wait) == 0, replayer.tail()
            summary = replayer.last_json()
            assert summary["loops"] == 2 and summary["stopped"] is False
            assert summary["sent"] == {k: 2 * counts[k] for k in ("rssi", "occupancy", "truth")}
            got_meas = await _collect_reports(meas, 2 * counts["rssi"])
            got_changes = await _collect(changes, 2 * counts["occupancy"], "occupancy changes")
            # the gateway publishes a refusal before the reports that follow it: none came
            refused = []
            while (sample := rejects.get_nowait()) is not None:
                refused.append(decode(Reject, sample.payload))
            assert refused == []
        seqs: dict[str, list[int]] = {}
        for report in got_meas:
            seqs.setdefault(report.station, []).append(report.seq)
        for station, numbers in seqs.items():
            assert len(set(numbers)) == len(numbers), station  # loop 2 numbered anew
        entries = [decode(OccupancyEntry, s.payload) for s in got_changes]
        assert [e.n for e in entries] == list(range(1, len(entries) + 1))  # numbered, no gap
        assert len(Counter(e.report.sensor for e in entries)) == 20

    try:
        asyncio.run(scenario())
    finally:
        assert gateway.stop() == 0, gateway.tail()


def test_record_holds_what_replay_sent(
    router: str, trace: Path, tmp_path: Path, logs: Path
) -> None:
    records = sum(1 for _ in read_trace(trace))
    out = tmp_path / "recorded.jsonl"
    recorder = Proc(
        "record",
        [*RECORD, "--out", str(out), "--count", str(records), "--connect", router],
        logs,
    )

    async def garbage() -> None:
        async with await ZenohBus.open(BusSettings(connect=[router])) as bus:
            key = KEYS.rssi_report("obu-0")
            assert await bus.wait_for_subscribers(key, timeout_s=WAIT_S)  # the recorder
            await bus.publish(key, b"{not json")
            await bus.publish(KEYS.occupancy_report("S01"), b'{"v": 1, "sensor": "S01"}')

    try:
        asyncio.run(garbage())
        replayer = Proc(
            "replay-rec",
            [*REPLAY, str(trace), "--speed", "40", "--connect", router],
            logs,
        )
        assert replayer.wait() == 0, replayer.tail()
        assert recorder.wait() == 0, recorder.tail()
    finally:
        recorder.kill()
    summary = recorder.last_json()
    assert summary["records"] == records
    assert summary["skipped"] == {"malformed_json": 1, "schema": 1}
    assert not out.with_name(out.name + ".part").exists()
    recorded = read_trace(out)
    assert recorded.header.site == "uab-campus"
    got = Counter((kind, orjson.dumps(p.model_dump(exclude={"ts_ms"}))) for _, kind, p in recorded)
    sent = Counter(
        (kind, orjson.dumps(p.model_dump(exclude={"ts_ms"}))) for _, kind, p in read_trace(trace)
    )
    assert got == sent


def test_sigterm_stops_a_looping_replay_and_a_recording_cleanly(
    router: str, trace: Path, tmp_path: Path, logs: Path
) -> None:
    out = tmp_path / "partial.jsonl"
    connect = ["--connect", router]
    recorder = Proc(
        "record-sig",
        [*RECORD, "-o", str(out), *connect],
        logs,
    )

    async def scenario() -> None:
        async with await ZenohBus.open(BusSettings(connect=[router])) as bus:
            # the recorder is subscribed (before this session subscribes: its own counts too)
            assert await bus.wait_for_subscribers(KEYS.rssi_report("obu-0"), timeout_s=WAIT_S)
            field = bus.subscribe(KEYS.field_reports(), queue_size=100_000)
            replayer = Proc(
                "replay-sig",
                [*REPLAY, str(trace), "--loop", "--speed", "10", "--seq-base", "clock", *connect],
                logs,
            )
            try:
                seen = await _collect(field, 50, "field reports")
            finally:
                code = await asyncio.to_thread(replayer.stop)
            assert code == 0, replayer.tail()
            summary = replayer.last_json()
            assert summary["stopped"] is True and summary["loops"] == 0
            sent = summary["sent"]
            assert isinstance(sent, dict) and sent["rssi"] >= 1
            first = next(s for s in seen if "/field/rssi/" in s.key)
            assert decode(RssiReport, first.payload).seq > 1_000_000_000_000  # --seq-base clock

    try:
        asyncio.run(scenario())
        assert recorder.stop() == 0, recorder.tail()
    finally:
        recorder.kill()
    summary = recorder.last_json()
    assert isinstance(summary["records"], int) and summary["records"] >= 50
    assert summary["skipped"] == {}
    assert sum(1 for _ in read_trace(out)) == summary["records"]
