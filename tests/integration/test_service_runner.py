"""The service runner on real processes: a bad setting stops a command before the bus, and
every instance (a tracking standby too) holds its health token, logs its stats and stops
with status 0 on SIGTERM."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import orjson
import pytest

from services.runtime.bus import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.keys import SiteKeys
from tests.field.procs import WAIT_S, Proc, free_port

KEYS = SiteKeys("uab-campus")


@pytest.fixture(autouse=True)
def _hermetic_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("PARKWISE_") or name == "DATABASE_URL":
            monkeypatch.delenv(name)


def test_a_bad_setting_stops_the_command_before_the_bus(tmp_path: Path) -> None:
    port = free_port()
    proc = Proc(
        "gateway",
        ["services.cli", "gateway", "uab-campus"],
        tmp_path,
        {"PARKWISE_GATEWAY_SHARDS": "0", "PARKWISE_BUS_CONNECT": f"tcp/127.0.0.1:{port}"},
    )
    assert proc.wait() == 2
    said = proc.err.read_text() + proc.out.read_text()
    assert "invalid GatewaySettings" in said and "shards" in said, said
    assert "cannot reach the router" not in said  # it never tried the bus


def test_every_instance_holds_a_health_token_and_stops_gracefully(tmp_path: Path) -> None:
    """Two tracking instances for one shard: one owns it, the standby still holds its
    health token; both log stats, and a SIGTERM stops each with status 0 and final stats."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {"PARKWISE_BUS_CONNECT": endpoint, "PARKWISE_TRACKING_STATS_INTERVAL_S": "0.5"}
    router = Proc("router", ["services.cli", "router", "--listen", endpoint], tmp_path)
    procs = [router]
    try:
        router.wait_listening(port)
        for name in ("tracking-a", "tracking-b"):
            procs.append(
                Proc(
                    name,
                    ["services.cli", "tracking", "uab-campus", "--instance", name],
                    tmp_path,
                    env,
                )
            )

        async def tokens() -> set[str]:
            bus = await ZenohBus.open(BusSettings(connect=[endpoint]))
            seen: set[str] = set()
            want = {KEYS.alive("tracking", n) for n in ("tracking-a", "tracking-b")}
            want.add(KEYS.alive("tracking", "shard-0"))
            try:
                watch = bus.watch_liveliness(KEYS.alive_watch("tracking"))
                async with asyncio.timeout(WAIT_S):
                    while not want <= seen:
                        event = await watch.recv()
                        if event.alive:
                            seen.add(event.key)
                await asyncio.sleep(1.5)  # a few stats periods
            finally:
                await bus.close()
            return seen

        seen = asyncio.run(tokens())
        # two health tokens and one owner: the standby is healthy, not an owner
        assert seen == {
            KEYS.alive("tracking", "tracking-a"),
            KEYS.alive("tracking", "tracking-b"),
            KEYS.alive("tracking", "shard-0"),
        }
        for p in procs[1:]:
            assert p.stop() == 0, p.tail()
            lines = [orjson.loads(ln) for ln in p.err.read_text().splitlines() if ln[:1] == "{"]
            messages = [ln["msg"] for ln in lines]
            assert "stats" in messages and messages[-2:] == ["final stats", "stopped"], messages
    finally:
        for p in reversed(procs):
            p.kill()
