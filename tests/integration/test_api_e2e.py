"""End to end across the real processes: an RSSI report put on Zenoh becomes a position on
a WebSocket, and an occupancy report a panel update.

Router, gateway, two tracking shards, parking and the API (``parkwise api``, a real
uvicorn server) each run as their own process. The test process is a base station and a
spot sensor on Zenoh, a phone paired with its vehicle, and a panel, on the API.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import orjson
import pytest
from websockets.asyncio.client import connect

from bench.accuracy import field_data
from services.api.auth import Authority
from services.api.settings import ApiSettings
from services.runtime.bus import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import encode
from tests.integration.test_platform import (  # noqa: F401
    KEYS,
    ROOT,
    SITE,
    _both_shards_alive,
    _free_port,
    platform,
)


@pytest.fixture
def api(platform: str, tmp_path: Path) -> Iterator[str]:  # noqa: F811
    port = _free_port()
    env = {**os.environ, "PARKWISE_BUS_CONNECT": f'["{platform}"]', "PARKWISE_API_PORT": str(port)}
    log = (tmp_path / "api.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "api", "--site", "uab-campus"],
        env=env,
        stdout=log,
        stderr=log,
        cwd=ROOT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise AssertionError((tmp_path / "api.log").read_text()[-3000:])
            time.sleep(0.1)
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=10) == 0, (tmp_path / "api.log").read_text()[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
            log.close()


def test_an_rssi_report_on_zenoh_becomes_a_position_on_a_websocket(
    platform: str,  # noqa: F811
    api: str,
) -> None:
    drives = field_data(SITE, 10.0, range(400, 401))
    vehicle = "run-0"
    code = Authority(ApiSettings(), SITE.id).pairing_code(vehicle)

    async def scenario() -> list[float]:
        async with httpx.AsyncClient(base_url=api) as http:
            paired = await http.post("/api/v1/auth/pair", json={"vehicle": vehicle, "code": code})
            assert paired.status_code == 200, paired.text
            token = paired.json()["access_token"]
            panel = await http.get("/api/v1/panels/P1", headers={"X-API-Key": "dev-P1"})
            assert panel.status_code == 200
        bus = await ZenohBus.open(BusSettings(connect=[platform]))
        ws_url = api.replace("http://", "ws://") + "/api/v1/ws"
        latencies: list[float] = []
        try:
            async with (
                connect(f"{ws_url}?token={token}", max_queue=None) as phone,
                connect(f"{ws_url}?key=dev-P1", max_queue=None) as board,
            ):
                hello = orjson.loads(await phone.recv())
                assert hello["data"] == {**hello["data"], "role": "driver", "subject": vehicle}
                probe = KEYS.rssi_report(f"obu-{vehicle}")
                await _both_shards_alive(bus)  # tracking serves once its kernels are loaded
                assert await bus.wait_for_subscribers(probe, timeout_s=20)
                t0 = time.time_ns() // 1_000_000 - 20_000
                steps = drives.reports(SITE, t0_ms=t0 - 1_765_533_600_000)
                for k, step in enumerate(steps[:15]):
                    (rep,) = step
                    rep = rep.model_copy(update={"ts_ms": t0 + 1000 * k})
                    sent = time.perf_counter()
                    await bus.publish(probe, encode(rep))
                    async with asyncio.timeout(10):
                        while True:
                            f = orjson.loads(await phone.recv())
                            if f["type"] == "tracks" and f["data"][-1]["ts_ms"] == rep.ts_ms:
                                break
                    latencies.append(time.perf_counter() - sent)
                    est = f["data"][-1]
                    assert est["vehicle"] == vehicle
                    err = np.hypot(
                        est["x_m"] - drives.truth[0, k, 0], est["y_m"] - drives.truth[0, k, 1]
                    )
                    assert err < 8.0, (k, err)
                # a spot sensor reports its spot occupied: the panel shows one spot fewer
                await _until_panel(board, lambda f: True)
                now = time.time_ns() // 1_000_000
                free_before = None
                for k, s in enumerate(SITE.sensors):
                    await bus.publish(
                        KEYS.occupancy_report(s.id),
                        orjson.dumps(
                            {
                                "v": 1,
                                "sensor": s.id,
                                "seq": 1,
                                "ts_ms": now + k,
                                "occupied": False,
                                "battery_v": 3.0,
                            }
                        ),
                    )
                f = await _until_panel(
                    board, lambda f: sum(ln["free"] for ln in f["data"]["lines"]) == 20
                )
                free_before = sum(ln["free"] for ln in f["data"]["lines"])
                await bus.publish(
                    KEYS.occupancy_report("S01"),
                    orjson.dumps(
                        {
                            "v": 1,
                            "sensor": "S01",
                            "seq": 2,
                            "ts_ms": now + 100,
                            "occupied": True,
                            "battery_v": 3.0,
                        }
                    ),
                )
                f = await _until_panel(
                    board, lambda f: sum(ln["free"] for ln in f["data"]["lines"]) == free_before - 1
                )
        finally:
            await bus.close()
        return latencies

    latencies = asyncio.run(scenario())
    assert len(latencies) == 15
    print(
        f"report -> websocket: median {1000 * float(np.median(latencies)):.1f} ms, "
        f"max {1000 * max(latencies):.1f} ms"
    )


async def _until_panel(ws, pred):  # type: ignore[no-untyped-def]
    async with asyncio.timeout(10):
        while True:
            f = orjson.loads(await ws.recv())
            if f["type"] == "panel" and pred(f):
                return f
