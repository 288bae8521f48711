"""The data path over real Zenoh between separate processes.

A router, the gateway and two tracking shards each run as their own process
(``parkwise router | gateway | tracking``); the test process is the field (a client
session publishing RSSI reports, good and bad) and the consumer of track estimates and
refusals. Every wait is on an event with a deadline; every child is killed at the end.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import orjson
import pytest

from bench.accuracy import field_data
from services.runtime.bus import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import Reject, TrackEstimate, decode, encode
from shared.frames import station_frame
from shared.keys import SiteKeys
from shared.site import load_site

ROOT = Path(__file__).resolve().parents[2]
SITE = load_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")
KEYS = SiteKeys(SITE.id)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def platform(tmp_path: Path) -> Iterator[str]:
    """Router, gateway, tracking shards 0 and 1 of 2, parking; yields the router endpoint."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    env = {
        **os.environ,
        "PARKWISE_BUS_CONNECT": f'["{endpoint}"]',
        "DATABASE_URL": f"sqlite:///{tmp_path / 'parking.db'}",
    }
    env.pop("PARKWISE_BUS_LISTEN", None)
    exe = [sys.executable, "-m", "services.cli"]
    procs: list[subprocess.Popen[bytes]] = []
    logs = []

    def start(name: str, *args: str) -> None:
        log = (tmp_path / f"{name}.log").open("wb")
        logs.append(log)
        procs.append(subprocess.Popen([*exe, *args], env=env, stdout=log, stderr=log, cwd=ROOT))

    start("router", "router", "--listen", endpoint)
    deadline = time.monotonic() + 15
    host, port = endpoint.removeprefix("tcp/").split(":")
    while True:
        try:
            socket.create_connection((host, int(port)), timeout=0.2).close()
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    start("gateway", "gateway", "uab-campus", "--shards", "2")
    start("tracking-0", "tracking", "uab-campus", "--shard", "0", "--shards", "2")
    start("tracking-1", "tracking", "uab-campus", "--shard", "1", "--shards", "2")
    start("parking", "parking", "uab-campus")
    try:
        yield endpoint
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
        for p, name in zip(
            procs, ["router", "gateway", "tracking-0", "tracking-1", "parking"], strict=True
        ):
            # a clean stop on SIGTERM, not a crash
            assert p.returncode == 0, (name, (tmp_path / f"{name}.log").read_text()[-8000:])


async def _both_shards_alive(bus: ZenohBus) -> None:
    """Until both tracking shards' health tokens are up (20 s at most)."""
    alive = bus.watch_liveliness(KEYS.alive_watch("tracking"))
    shards: set[str] = set()
    async with asyncio.timeout(20):
        while len(shards) < 2:
            ev = await alive.recv()
            if ev.alive:
                shards.add(ev.key.rsplit("/", 1)[1])
    alive.close()


def test_reports_in_tracks_out_bad_input_refused(platform: str) -> None:
    drives = field_data(SITE, 10.0, range(300, 306))

    async def scenario() -> None:
        bus = await ZenohBus.open(BusSettings(connect=[platform]))
        try:
            tracks = bus.subscribe(KEYS.tracks(), queue_size=10_000)
            rejects = bus.subscribe(KEYS.rejects(), queue_size=10_000)
            await _both_shards_alive(bus)
            probe = KEYS.rssi_report("obu-probe")
            assert await bus.wait_for_subscribers(probe, timeout_s=20)
            # 20 reports a vehicle, one a second, sent at once: stamped in the recent past,
            # within the gateway's allowed clock skew
            t0 = time.time_ns() // 1_000_000 - 25_000
            steps = drives.reports(SITE, prefix="car", t0_ms=t0 - 1_765_533_600_000)
            bad = [
                b"{truncated",
                b'{"v": 1, "station": "obu-bad", "vehicle": "car-x", "seq": "1", "ts_ms": 1,'
                b' "readings": []}',
                orjson.dumps(
                    {
                        "v": 1,
                        "station": "obu-bad",
                        "vehicle": "car-x",
                        "seq": 2,
                        "ts_ms": t0,
                        "readings": [{"sensor": "S99", "rssi_dbm": -50}],
                    }
                ),
                b'{"v": 1, "station": "obu-bad", "vehicle": "car-x", "seq": 3, "ts_ms": 1,'
                b' "readings": [{"sensor": "S01", "rssi_dbm": NaN}]}',
                b"x" * 20_000,
            ]
            sent = 0
            for k, step in enumerate(steps[:20]):
                for rep in step:
                    rep = rep.model_copy(update={"ts_ms": t0 + 1000 * k})
                    await bus.publish(KEYS.rssi_report(rep.station), encode(rep))
                    sent += 1
                if k < len(bad):
                    await bus.publish(KEYS.rssi_report("obu-bad"), bad[k])
                if k == 6:  # the same report again
                    await bus.publish(KEYS.rssi_report(rep.station), encode(rep))
                await asyncio.sleep(0.05)
            estimates: list[TrackEstimate] = []  # one per report (coasting ones apart)
            async with asyncio.timeout(20):
                while len(estimates) < sent:
                    est = decode(TrackEstimate, (await tracks.recv()).payload)
                    if est.status != "coasting":
                        estimates.append(est)
            refused: list[Reject] = []
            async with asyncio.timeout(10):
                while len(refused) < len(bad) + 1:
                    refused.append(decode(Reject, (await rejects.recv()).payload))
            await asyncio.sleep(0.5)
            while (extra := tracks.get_nowait()) is not None:  # only coasting predictions
                assert decode(TrackEstimate, extra.payload).status == "coasting"
        finally:
            await bus.close()
        per_report = Counter((e.vehicle, e.ts_ms) for e in estimates)
        assert set(per_report.values()) == {1}  # each vehicle tracked by exactly one shard
        assert {e.vehicle for e in estimates} == {f"car-{r}" for r in range(6)}
        errors = []
        for e in estimates:
            r = int(e.vehicle.split("-")[1])
            k = (e.ts_ms - t0) // 1000
            errors.append(np.hypot(e.x_m - drives.truth[r, k, 0], e.y_m - drives.truth[r, k, 1]))
        assert np.mean(errors) < 3.0, np.mean(errors)
        reasons = Counter(r.reason for r in refused)
        assert reasons == Counter(
            {"malformed_json": 2, "schema": 1, "unknown_sensor": 1, "oversized": 1, "duplicate": 1}
        ), reasons

    asyncio.run(scenario())


def test_station_frames_in_each_bad_report_refused_alone_positions_out(platform: str) -> None:
    """A base station's frames of six vehicles' reports, bad ones among them: every good
    report gets its position, every bad one its refusal, a bad frame one refusal."""
    drives = field_data(SITE, 10.0, range(310, 316))

    async def scenario() -> None:
        bus = await ZenohBus.open(BusSettings(connect=[platform]))
        try:
            tracks = bus.subscribe(KEYS.tracks(), queue_size=10_000)
            rejects = bus.subscribe(KEYS.rejects(), queue_size=10_000)
            await _both_shards_alive(bus)
            key = KEYS.rssi_frame("hub-1")
            assert await bus.wait_for_subscribers(key, timeout_s=20)
            t0 = time.time_ns() // 1_000_000 - 25_000
            steps = drives.reports(SITE, prefix="car", t0_ms=t0 - 1_765_533_600_000)
            sent_items = good = 0
            last: list[bytes] = []
            for k, step in enumerate(steps[:20]):
                items = [
                    encode(
                        rep.model_copy(
                            update={"station": "hub-1", "seq": 100 * k + r, "ts_ms": t0 + 1000 * k}
                        )
                    )
                    for r, rep in enumerate(step)
                ]
                good += len(items)
                bad = {
                    2: [items[0].replace(b'"S', b'"X', 1)],  # unknown sensor
                    4: [b'{"v": 1, "station": "hub-1", "seq": "1"}'],  # schema
                    6: [last[1]] if last else [],  # duplicate of the frame before
                    8: [items[2].replace(b'"hub-1"', b'"hub-2"')],  # another station's
                }.get(k, [])
                payload = station_frame("hub-1", [*items[:3], *bad, *items[3:]])
                sent_items += len(items) + len(bad)
                await bus.publish(key, payload)
                last = items
                await asyncio.sleep(0.05)
            # frames refused whole: another station's on this key, and broken JSON
            await bus.publish(key, station_frame("hub-2", last))
            await bus.publish(key, station_frame("hub-1", last)[:-2])
            estimates: list[TrackEstimate] = []
            async with asyncio.timeout(20):
                while len(estimates) < good:
                    est = decode(TrackEstimate, (await tracks.recv()).payload)
                    if est.status != "coasting":
                        estimates.append(est)
            refused: list[Reject] = []
            async with asyncio.timeout(10):
                while len(refused) < 6:
                    refused.append(decode(Reject, (await rejects.recv()).payload))
            await asyncio.sleep(0.5)
            while (extra := tracks.get_nowait()) is not None:
                assert decode(TrackEstimate, extra.payload).status == "coasting"
            assert rejects.get_nowait() is None
        finally:
            await bus.close()
        assert sent_items - len(estimates) == 4  # the four bad items, nothing else
        per_report = Counter((e.vehicle, e.ts_ms) for e in estimates)
        assert set(per_report.values()) == {1} and len(per_report) == good
        errors = []
        for e in estimates:
            r = int(e.vehicle.split("-")[1])
            k = (e.ts_ms - t0) // 1000
            errors.append(np.hypot(e.x_m - drives.truth[r, k, 0], e.y_m - drives.truth[r, k, 1]))
        assert np.mean(errors) < 3.0, np.mean(errors)
        assert Counter(r.reason for r in refused) == Counter(
            {
                "unknown_sensor": 1,
                "schema": 1,
                "duplicate": 1,
                "source_mismatch": 2,
                "malformed_json": 1,
            }
        )
        assert all(r.key == key and r.kind == "rssi" for r in refused)

    asyncio.run(scenario())


def test_occupancy_in_zone_counts_and_guidance_out(platform: str) -> None:
    from shared.contracts import GuidanceAnswer, ZoneState
    from shared.keys import selector

    async def scenario() -> None:
        bus = await ZenohBus.open(BusSettings(connect=[platform]))
        try:
            zones = bus.subscribe(KEYS.zones(), queue_size=10_000)
            assert await bus.wait_for_queryables(KEYS.guidance(), timeout_s=20)
            assert await bus.wait_for_subscribers(KEYS.occupancy_report("S01"), timeout_s=20)
            now = time.time_ns() // 1_000_000
            free = {"S03", "S07"}  # spots A03 and A07 of zone Z1
            for s in SITE.sensors:
                msg = {
                    "v": 1,
                    "sensor": s.id,
                    "seq": 1,
                    "ts_ms": now,
                    "occupied": s.id not in free,
                    "battery_v": 3.0,
                }
                await bus.publish(KEYS.occupancy_report(s.id), orjson.dumps(msg))
            await bus.publish(KEYS.occupancy_report("S01"), b'{"v": 1, "sensor": "S01"')
            last: dict[str, ZoneState] = {}
            async with asyncio.timeout(15):
                while not (
                    last.get("Z1")
                    and last["Z1"].free == 2
                    and last.get("Z2")
                    and last["Z2"].unknown == 0
                ):
                    z = decode(ZoneState, (await zones.recv()).payload)
                    last[z.zone] = z
            assert last["Z2"].free == 0 and last["Z2"].status == "full"
            ask = {"x": 1.0, "y": 1.0, "heading": 49.0}
            a = decode(
                GuidanceAnswer,
                (await bus.query(selector(KEYS.guidance(), {"vehicle": "car-a", **ask})))[
                    0
                ].unwrap(),
            )
            b = decode(
                GuidanceAnswer,
                (await bus.query(selector(KEYS.guidance(), {"vehicle": "car-b", **ask})))[
                    0
                ].unwrap(),
            )
            assert {a.spot, b.spot} == {"A03", "A07"} and a.spot == "A03"
            assert a.distance_m < b.distance_m and a.hold_expires_ms is not None
        finally:
            await bus.close()

    asyncio.run(scenario())


def test_health_checks_see_each_live_service(platform: str) -> None:
    exe = [sys.executable, "-m", "services.cli", "health"]
    for service in ("gateway", "tracking", "parking"):
        p = subprocess.run(
            [*exe, service, "--connect", platform, "--timeout", "20"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=ROOT,
        )
        assert p.returncode == 0, (service, p.stderr)
    p = subprocess.run(
        [*exe, "api", "--connect", platform, "--timeout", "1"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert p.returncode == 1 and "no live instance" in p.stderr  # no API in this platform
