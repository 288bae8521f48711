"""The WebSocket with a real client (``websockets``) against a real uvicorn server."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import orjson
import pytest
import uvicorn
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed

from tests.api.conftest import (
    KEYS,
    PANEL_KEY,
    SITE,
    TRACKS,
    Stack,
    estimate,
    frame_of,
    occupancy,
    stack,
)

pytestmark = pytest.mark.anyio


def connect(url: str, **kwargs: Any) -> Any:
    """A client that buffers what it has not read yet (so closing never waits on it)."""
    return ws_connect(url, max_queue=kwargs.pop("max_queue", None), close_timeout=2, **kwargs)


def slow_socket(url: str) -> socket.socket:
    """A connected socket with a tiny receive buffer: a client on a bad mobile link."""
    host, port = url.split("//", 1)[1].split("/", 1)[0].split(":")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    sock.setblocking(False)
    return sock


@contextlib.asynccontextmanager
async def served(tmp_path: Path) -> AsyncIterator[tuple[Stack, str]]:
    async with stack(tmp_path) as s:
        config = uvicorn.Config(s.app, host="127.0.0.1", port=0, lifespan="off", log_config=None)
        server = uvicorn.Server(config)
        task = asyncio.create_task(server.serve())
        while not server.started:
            await asyncio.sleep(0.01)
        port = server.servers[0].sockets[0].getsockname()[1]
        try:
            yield s, f"ws://127.0.0.1:{port}/api/v1/ws"
        finally:
            server.should_exit = True
            await task


async def frames_until(ws: ClientConnection, pred: Any, timeout: float = 3.0) -> list[dict]:
    """Frames up to the first that ``pred`` accepts; heartbeats (they come any time) apart."""
    got: list[dict] = []
    async with asyncio.timeout(timeout):
        while True:
            f = orjson.loads(await ws.recv())
            if pred(f):
                got.append(f)
                return got
            if f["type"] != "heartbeat":
                got.append(f)


def _now() -> int:
    return time.time_ns() // 1_000_000


async def test_operator_subscribes_and_gets_typed_frames_and_heartbeats(tmp_path: Path) -> None:
    async with served(tmp_path) as (s, url):
        await s.field.publish(KEYS.occupancy_report("S01"), occupancy("S01", 1, False, _now()))
        async with asyncio.timeout(3):
            while s.parking.counters["changes"] < 1:  # applied before the client connects
                await asyncio.sleep(0.01)
        async with connect(f"{url}?token={s.token_of(s.operator)}") as ws:
            hello = orjson.loads(await ws.recv())
            assert hello["type"] == "hello" and hello["data"]["role"] == "operator"
            await ws.send(orjson.dumps({"op": "subscribe", "topic": "all"}).decode())
            snap = await frames_until(ws, lambda f: f["type"] == "panel")
            assert snap[0] == {"type": "subscribed", "data": {"topic": "all"}}
            assert {f["data"]["zone"] for f in snap if f["type"] == "zone"} == {"Z1", "Z2"}
            await s.field.publish(TRACKS, frame_of(estimate("car-9", _now(), 3.0, 4.0)))
            (tracks,) = [f for f in await frames_until(ws, lambda f: f["type"] == "tracks")]
            ((vehicle, x),) = [(t["vehicle"], t["x_m"]) for t in tracks["data"]]
            assert (vehicle, x) == ("car-9", 3.0)
            # one tick's positions in one frame, a bad estimate left out alone
            batch = [estimate(f"car-{i}", _now(), float(i), 1.0) for i in range(3)]
            bad = (
                b'{"vehicle": 5}',
                b"[1]",
                b'{"vehicle": "car-x", "ts_ms": 1, "lat": 200.0, "lon": 2.0}',
                b'{"vehicle": "car-y", "ts_ms": 1, "lon": 2.0}',
            )
            await s.field.publish(TRACKS, frame_of(batch[0], *bad, *batch[1:]))
            (tracks,) = [f for f in await frames_until(ws, lambda f: f["type"] == "tracks")]
            assert [t["vehicle"] for t in tracks["data"]] == ["car-0", "car-1", "car-2"]
            await s.field.publish(KEYS.occupancy_report("S01"), occupancy("S01", 2, True, _now()))
            got = await frames_until(
                ws, lambda f: f["type"] == "spot" and f["data"]["status"] == "occupied"
            )
            got += await frames_until(ws, lambda f: f["type"] == "panel")
            kinds = [f["type"] for f in got]
            assert "spot" in kinds and "zone" in kinds
            spot = next(f for f in got if f["type"] == "spot")["data"]
            assert spot["spot"] == "A01" and spot["status"] == "occupied"
            await s.field.publish(KEYS.rssi_report("obu-1"), b"{nope")
            rej = await frames_until(ws, lambda f: f["type"] == "reject")
            assert rej[-1]["data"]["reason"] == "malformed_json"
            beat = await frames_until(ws, lambda f: f["type"] == "heartbeat", timeout=2.0)
            assert beat[-1]["data"]["dropped"] == 0
            await ws.send("not json")
            err = await frames_until(ws, lambda f: f["type"] == "error")
            assert "bad message" in err[-1]["data"]["error"]
            await ws.send(orjson.dumps({"op": "ping"}).decode())
            await frames_until(ws, lambda f: f["type"] == "pong")


async def test_driver_gets_only_its_vehicle_and_panel_only_its_panel(tmp_path: Path) -> None:
    async with served(tmp_path) as (s, url):
        now = _now()
        await s.field.publish(TRACKS, frame_of(estimate("car-1", now - 10, 1.0, 1.0)))
        driver = s.token_of(s.driver("car-1"))
        async with (
            connect(f"{url}?token={driver}") as d,
            connect(f"{url}?key={PANEL_KEY}") as p,
        ):
            first = await frames_until(d, lambda f: f["type"] == "tracks")
            assert [f["type"] for f in first] == ["hello", "subscribed", "tracks"]  # snapshot
            await frames_until(p, lambda f: f["type"] == "panel")  # its snapshot
            await s.field.publish(TRACKS, frame_of(estimate("car-2", now, 5.0, 5.0)))
            await s.field.publish(
                TRACKS, frame_of(estimate("car-2", now + 1, 5.0, 5.0), estimate("car-1", now, 2, 2))
            )
            nxt = await frames_until(d, lambda f: f["type"] == "tracks")
            mine = [t["vehicle"] for f in nxt if f["type"] == "tracks" for t in f["data"]]
            assert mine == ["car-1"]  # what it may see of the tick, nothing of car-2
            await d.send(
                orjson.dumps({"op": "subscribe", "topic": "vehicle", "id": "car-2"}).decode()
            )
            err = await frames_until(d, lambda f: f["type"] == "error")
            assert "not allowed" in err[-1]["data"]["error"]
            await p.send(orjson.dumps({"op": "subscribe", "topic": "all"}).decode())
            assert (
                "not allowed"
                in (await frames_until(p, lambda f: f["type"] == "error"))[-1]["data"]["error"]
            )
            for k, sensor in enumerate(SITE.sensors):
                await s.field.publish(
                    KEYS.occupancy_report(sensor.id), occupancy(sensor.id, 1, True, now + k)
                )
            full = await frames_until(
                p,
                lambda f: (
                    f["type"] == "panel" and all(ln["free"] == 0 for ln in f["data"]["lines"])
                ),
            )
            assert {f["type"] for f in full} <= {"panel", "heartbeat"}


async def test_bad_credentials_close_with_4401(tmp_path: Path) -> None:
    async with served(tmp_path) as (_, url):
        for query in ("", "?token=garbage", "?key=wrong"):
            async with connect(url + query) as ws:
                first = orjson.loads(await ws.recv())
                assert first["type"] == "error"
                with pytest.raises(ConnectionClosed) as info:
                    await ws.recv()
                assert info.value.rcvd is not None and info.value.rcvd.code == 4401


async def test_a_slow_client_loses_its_oldest_frames_and_stalls_no_one(tmp_path: Path) -> None:
    async with served(tmp_path) as (s, url):
        token = s.token_of(s.operator)
        sub = orjson.dumps({"op": "subscribe", "topic": "vehicles"}).decode()
        # the slow client reads nothing after subscribing: its socket fills, then its queue
        async with (
            connect(
                f"{url}?token={token}", max_queue=1, compression=None, sock=slow_socket(url)
            ) as slow,
            connect(f"{url}?token={token}") as fast,
        ):
            for ws in (slow, fast):
                await ws.send(sub)
                await frames_until(ws, lambda f: f["type"] == "subscribed")
            n = 15000
            now = _now()
            received = 0

            async def read_fast() -> None:
                nonlocal received
                while received < n:
                    f = orjson.loads(await fast.recv())
                    if f["type"] == "tracks":
                        received += len(f["data"])

            reader = asyncio.create_task(read_fast())
            pad = 0.0
            for k in range(n):
                pad += 1e-3
                await s.field.publish(
                    TRACKS, frame_of(estimate(f"car-{k % 50}", now + k, pad, 1.0))
                )
                if k % 25 == 24:
                    await asyncio.sleep(0.002)
            await asyncio.wait_for(reader, 30)
            assert received == n  # every frame reached the client that keeps up
            clients = s.app.state.hub.clients
            stats = [(c.offered, c.sent, c.dropped) for c in clients]
            slow_client = max(clients, key=lambda c: c.dropped)
            assert slow_client.dropped > 0, stats
            assert slow_client.dropped > 0 and len(slow_client.queue) <= slow_client.queue.maxlen
            metrics = (await s.client.get("/metrics")).text
            await asyncio.sleep(0.3)  # one heartbeat: the drops reach the metrics
            metrics = (await s.client.get("/metrics")).text
            line = next(
                ln
                for ln in metrics.splitlines()
                if ln.startswith("parkwise_api_ws_frames_dropped_total ")
            )
            assert float(line.split()[1]) >= slow_client.dropped - 1
