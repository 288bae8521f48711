"""Gateway throughput: accepted reports per second against a bare relay, in the same run.

A router and one relaying process run on this machine: first a *bare relay* (a bus client
that republishes every field report it receives on a measurement key, unchecked, one
frame of one report each), then the real gateway (``parkwise gateway``, which sends
measurement frames of many reports). The bench process publishes the same valid RSSI
reports to each, as fast as the bus takes them, and counts the reports of the
measurement frames that come out: throughput from the first publish to the last
receipt, and the reports lost. Both relays are the same kind of process on the same bus
adapter, so the ratio is what validation costs. The CPU time the relaying process spent
per report is printed too: when the relay keeps up with the publisher, the throughput is
the publisher's and the CPU time is what tells the two apart.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from typing import Any

import msgspec
import orjson
from rich.console import Console
from rich.table import Table

from bench import cpu
from services.console import phase
from services.runtime.bus import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from services.runtime.clock import wall_ms
from shared.frames import join_frame, meas_frame_head, meas_reports, station_frame
from shared.keys import SiteKeys

__all__ = ["run"]

SITE_ID = "uab-campus"


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _payloads(n: int, now_ms: int, frame: int = 1) -> list[tuple[str, bytes]]:
    """``n`` reports of 200 stations; with ``frame`` > 1, each station's consecutive reports
    in station frames of ``frame`` reports."""
    keys = SiteKeys(SITE_ID)
    out = []
    held: dict[str, list[bytes]] = {}
    for i in range(n):
        station = f"obu-{i % 200}"
        msg = {
            "v": 1,
            "station": station,
            "vehicle": f"car-{i % 200}",
            "seq": i // 200,
            "ts_ms": now_ms,
            "readings": [
                {"sensor": f"S{(i + k) % 20 + 1:02d}", "rssi_dbm": -60.0 - k} for k in range(16)
            ],
        }
        if frame <= 1:
            out.append((keys.rssi_report(station), orjson.dumps(msg)))
            continue
        items = held.setdefault(station, [])
        items.append(orjson.dumps(msg))
        if len(items) == frame:
            out.append((keys.rssi_frame(station), station_frame(station, items)))
            del held[station]
    out += [(keys.rssi_frame(s), station_frame(s, items)) for s, items in held.items()]
    return out


def _reports_in(payloads: list[tuple[str, bytes]]) -> int:
    return sum(
        len(_FRAME_ITEMS.decode(p).reports) if "/rssi-frame/" in k else 1 for k, p in payloads
    )


class _Items(msgspec.Struct):
    reports: list[msgspec.Raw]


_FRAME_ITEMS = msgspec.json.Decoder(_Items)


async def _relay(endpoint: str) -> None:
    """The bare relay: every field RSSI report republished on a measurement key, unchecked."""
    keys = SiteKeys(SITE_ID)
    bus = await ZenohBus.open(BusSettings(connect=[endpoint]))
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    sub = bus.subscribe(keys.field_reports(), queue_size=1_000_000, local=False)
    head = meas_frame_head("relay")

    async def pump() -> None:
        async for sample in sub:
            payload = bytes(sample.payload)
            if "/rssi-frame/" in sample.key:  # its items as they are, unchecked
                items = [bytes(r) for r in _FRAME_ITEMS.decode(payload).reports]
            else:
                items = [payload]
            await bus.publish(keys.measurement_frame(0), join_frame(head, items))

    task = asyncio.create_task(pump())
    print("ready", flush=True)
    await stop.wait()
    task.cancel()
    await bus.close()


async def _measure(
    endpoint: str, payloads: list[tuple[str, bytes]], timeout_s: float, relay_pid: int
) -> tuple[float, int, float]:
    """Reports per second out of the relay, reports lost, and its CPU us per report."""
    keys = SiteKeys(SITE_ID)
    bus = await ZenohBus.open(BusSettings(connect=[endpoint]))
    try:
        sub = bus.subscribe(keys.measurements(), queue_size=len(payloads) + 10)
        assert await bus.wait_for_subscribers(payloads[0][0], timeout_s=20), "relay not up"
        probe_deadline = time.monotonic() + 20
        while time.monotonic() < probe_deadline:  # the relay's output reaches us too
            if await bus.wait_for_subscribers(keys.measurement_frame(0), timeout_s=1):
                break
        cpu0 = cpu.process_seconds(relay_pid)
        t0 = time.perf_counter()
        for key, payload in payloads:
            await bus.publish(key, payload)
        got = 0
        want = _reports_in(payloads)
        last = t0
        deadline = time.monotonic() + timeout_s
        while got < want:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                sample = await asyncio.wait_for(sub.recv(), min(left, 2.0))
            except TimeoutError:
                break
            got += len(meas_reports(sample.payload)[0])
            last = time.perf_counter()
        spent = cpu.process_seconds(relay_pid) - cpu0
        return got / max(last - t0, 1e-9), want - got, spent / max(got, 1) * 1e6
    finally:
        await bus.close()


def _start(args: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
    )


def run(
    reports: int = 20_000, rounds: int = 3, console: Console | None = None, frame: int = 1
) -> dict[str, Any]:
    """Bare relay and gateway in turn, ``rounds`` times, on the same payloads; the figures.

    ``frame`` > 1: the field publishes station frames of that many reports.

    The rounds alternate (relay, gateway, relay, ...) so that a change of the machine's load
    falls on both; each figure is the median over the rounds, and the ratio is of medians.
    """
    console = console or Console()
    endpoint = _free_endpoint()
    env = {**os.environ, "PARKWISE_BUS_CONNECT": f'["{endpoint}"]'}
    router = _start(["-m", "services.runtime.bus.router", "--listen", endpoint], env)
    relays = {
        "bare relay": ["-m", "bench.gateway", endpoint],
        "gateway": ["-m", "services.cli", "gateway", SITE_ID, "--connect", endpoint],
    }
    results: dict[str, list[tuple[float, int, float]]] = {name: [] for name in relays}
    try:
        time.sleep(1.0)
        with phase("alternating rounds, relay and gateway", total=rounds * len(relays)) as step:
            for name, args in [(n, a) for _ in range(rounds) for n, a in relays.items()]:
                proc = _start(args, env)
                try:
                    payloads = _payloads(reports, wall_ms(), frame)
                    results[name].append(
                        asyncio.run(_measure(endpoint, payloads, timeout_s=120, relay_pid=proc.pid))
                    )
                finally:
                    proc.send_signal(signal.SIGTERM)
                    try:
                        proc.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                step(description=f"alternating rounds: {name} done")
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=10)
    table = Table(
        title=f"gateway throughput, {reports} RSSI reports of 16 readings"
        + (f" in station frames of {frame}" if frame > 1 else "")
        + f", median of {rounds} alternating rounds"
    )
    for col in ("relay", "reports/s", "rounds", "lost", "CPU us/report"):
        table.add_column(col)
    med: dict[str, tuple[float, int, float]] = {}
    for name, rows in results.items():
        rates = [r[0] for r in rows]
        med[name] = (
            statistics.median(rates),
            sum(r[1] for r in rows),
            statistics.median(r[2] for r in rows),
        )
        table.add_row(
            name,
            f"{med[name][0]:,.0f}",
            " ".join(f"{r:,.0f}" for r in rates),
            str(med[name][1]),
            f"{med[name][2]:.1f}",
        )
    console.print(table)
    gw, bare = med["gateway"], med["bare relay"]
    return {
        "bench": "gateway",
        "station_frame": frame,
        "accepted_per_s": round(gw[0], 1),
        "bare_relay_per_s": round(bare[0], 1),
        "ratio": round(gw[0] / bare[0], 3),
        "lost": gw[1],
        "cpu_us_per_report": round(gw[2], 1),
        "bare_relay_cpu_us_per_report": round(bare[2], 1),
    }


if __name__ == "__main__":
    asyncio.run(_relay(sys.argv[1]))
