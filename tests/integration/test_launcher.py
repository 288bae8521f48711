"""`parkwise run`: every service its own process, prefixed logs, a clean stop, deaths reported."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from rich.console import Console

from services.launcher import Platform, ServiceSpec

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_endpoint() -> str:
    return f"tcp/127.0.0.1:{_free_port()}"


def test_platform_runs_every_service_and_stops_cleanly(tmp_path: Path) -> None:
    env = {**os.environ, "DATABASE_URL": f"sqlite:///{tmp_path / 'parking.db'}"}
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "run",
            "--listen",
            _free_endpoint(),
            "--vehicles",
            "2",
            "--api-port",
            str(_free_port()),
            "--for-seconds",
            "12",
        ],
        capture_output=True,
        text=True,
        timeout=90,
        cwd=ROOT,
        env=env,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    lines = out.stdout.splitlines()
    for name in ("router", "gateway", "tracking-0", "parking", "api", "feed"):
        mine = [ln for ln in lines if ln.startswith(name)]
        assert mine, f"no output from {name}"
    stats = [ln for ln in lines if '"final stats"' in ln]
    assert any(ln.startswith("tracking-0") and '"estimates"' in ln for ln in stats), stats
    assert any(ln.startswith("gateway") and '"accepted_rssi"' in ln for ln in stats), stats
    # every process but the router stops through the service runner, which says so
    assert sum('"stopped"' in ln or "router stopped" in ln for ln in lines) == 6
    assert any(ln.startswith("api") and '"final stats"' in ln for ln in lines)
    assert any(ln.startswith("api") and '"api stopped"' in ln for ln in lines)
    assert any(ln.startswith("parking") and '"changes"' in ln for ln in stats), stats


def test_a_service_that_dies_is_reported_and_stops_the_platform(tmp_path: Path) -> None:
    endpoint = _free_endpoint()
    console = Console(file=(tmp_path / "out.txt").open("w"), width=200)
    specs = [
        ServiceSpec("router", ("router", "--listen", endpoint)),
        ServiceSpec("broken", ("site", "check", str(tmp_path / "missing.geojson"))),
    ]
    platform = Platform(specs, endpoint, console=console)
    platform.start()
    status = platform.watch(for_seconds=30)
    console.file.close()
    text = (tmp_path / "out.txt").read_text()
    assert status != 0 and "broken exited with status" in text
    assert all(p.poll() is not None for p in platform.procs.values())


def test_a_router_that_dies_is_started_again_and_the_services_reconnect(tmp_path: Path) -> None:
    """``parkwise run``'s router is killed: the launcher starts it again on the same port,
    the gateway (a client of it) reconnects by itself, and the platform goes on."""
    endpoint = _free_endpoint()
    console = Console(file=(tmp_path / "out.txt").open("w"), width=200)
    specs = [
        ServiceSpec("router", ("router", "--listen", endpoint)),
        ServiceSpec("gateway", ("gateway", "uab-campus")),
    ]
    platform = Platform(specs, endpoint, console=console)
    platform.start()
    first = platform.procs["router"]
    seen: dict[str, object] = {}

    def fault() -> None:  # the launcher watches from the main thread (it takes SIGTERM)
        watching = time.monotonic() + 30
        while signal.getsignal(signal.SIGTERM) is signal.SIG_DFL and time.monotonic() < watching:
            time.sleep(0.05)  # the launcher's SIGTERM handler is in place
        try:
            seen["gateway_up"] = _gateway_alive(endpoint, timeout_s=30.0)
            first.kill()
            deadline = time.monotonic() + 15
            while platform.procs["router"] is first or not _listening(endpoint):
                if time.monotonic() > deadline:
                    return
                time.sleep(0.1)
            seen["restarted"] = True
            seen["gateway_back"] = _gateway_alive(endpoint)
            seen["gateway_running"] = platform.procs["gateway"].poll() is None
        finally:  # seen or not, the launcher is told to stop as an operator would
            os.kill(os.getpid(), signal.SIGTERM)

    helper = threading.Thread(target=fault)
    helper.start()
    status = platform.watch(for_seconds=60)
    helper.join(30)
    console.file.close()
    text = (tmp_path / "out.txt").read_text()
    assert seen == {
        "gateway_up": True,
        "restarted": True,
        "gateway_back": True,
        "gateway_running": True,
    }, text[-3000:]
    assert status == 0 and "router exited with status" in text and "starting it again" in text
    assert all(p.poll() is not None for p in platform.procs.values())


def _listening(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, int(port))) == 0


def _gateway_alive(endpoint: str, timeout_s: float = 10.0) -> bool:
    import asyncio

    from services.runtime.bus import BusSettings
    from services.runtime.bus.zenoh_bus import ZenohBus
    from shared.keys import SiteKeys

    async def check() -> bool:
        async with await ZenohBus.open(BusSettings(connect=[endpoint])) as bus:
            watch = bus.watch_liveliness(SiteKeys("uab-campus").alive_watch("gateway"))
            try:
                event = await asyncio.wait_for(watch.recv(), timeout_s)
            except TimeoutError:
                return False
            return event.alive

    return asyncio.run(check())
