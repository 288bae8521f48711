"""The router killed (SIGKILL) and restarted on its port, under traffic, real processes.

Router, gateway, tracking, parking and the API (a real uvicorn server) each run as their
own process (``bench.faults_router.RouterRestartPlatform``); the test process is
the field (RSSI reports of a vehicle, a spot sensor toggling) on Zenoh and an operator on
the API's WebSocket subscribed to ``all``. After the restart every service must be back
within 5 s of the router listening again, the WebSocket must never have closed, and
fresh track, spot and zone frames must arrive on it.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import httpx
from rich.console import Console

from bench.faults_router import (
    RECONNECT_TARGET_S,
    SERVICES,
    RouterRestartPlatform,
    run_router_restart,
)
from services.runtime.sites import resolve_site_path
from shared.site import load_site

SITE = load_site(resolve_site_path("uab-campus"))


def test_every_service_is_back_within_5_s_and_the_websocket_gets_fresh_frames(
    tmp_path: Path,
) -> None:
    console = Console(file=(tmp_path / "console.log").open("w"), width=200)
    with RouterRestartPlatform(tmp_path) as platform:
        run = asyncio.run(run_router_restart(platform, SITE, console, down_s=2.0, after_s=6.0))
        # REST reads that are queries to parking's queryables answer again
        r = httpx.get(f"{platform.api_url}/readyz", timeout=5)
        assert r.status_code == 200, r.text
        exits = platform.stop()
    print(run.result().to_json())
    assert exits == dict.fromkeys([*reversed(SERVICES), "router"], 0), exits
    assert run.ws_disconnects == 0
    assert run.heartbeats_down >= 2  # the API kept its clients alive while cut off
    for name in SERVICES:
        token_s, answer_s = run.reconnect_s[name], run.answer_s[name]
        assert token_s is not None and token_s < RECONNECT_TARGET_S, (name, run.reconnect_s)
        assert answer_s is not None and answer_s < RECONNECT_TARGET_S, (name, run.answer_s)
    assert run.recovery_s is not None and run.recovery_s < RECONNECT_TARGET_S
    assert run.spot_s is not None and run.spot_s < RECONNECT_TARGET_S
    assert run.zone_s is not None and run.zone_s < RECONNECT_TARGET_S
    # nothing sent while the router was down counts as accepted, and once the gateway's
    # subscription is back every accepted report reaches the WebSocket but the few taken
    # while tracking's was still on its way
    assert run.sent_down > 0
    assert run.accepted > 0.8 * run.sent
    assert run.applied >= run.accepted - 3
    assert run.occupancy_applied >= run.occupancy_accepted - 1
