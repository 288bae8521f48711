"""The load side of ``parkwise bench api``, run as its own process.

    python -m bench.api_load http --url U --token T --vehicles car-0,car-1 ...
    python -m bench.api_load ws --url U --token T --clients 1000 --duration 10

``http``: ``--concurrency`` workers loop for ``--duration`` seconds over the vehicles, each
request alternating between the vehicle-position and the guidance endpoint, and print one
JSON line with every latency (ms) per endpoint and the status counts. ``sink``: one
operator client on every estimate (``parkwise bench e2e``). ``ws``: opens
``--clients`` WebSocket connections subscribed to ``vehicle:<probe>``, then records, for
every track frame, its delivery delay (receive wall clock minus the frame's ``ts_ms``,
which the publisher stamps at publish time) and prints one JSON line.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import threading
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from typing import Any

import orjson
from websockets.asyncio.client import ClientConnection, connect

__all__ = ["main"]


def _ws_url(args: argparse.Namespace) -> str:
    return f"{args.url.replace('http://', 'ws://')}/api/v1/ws?token={args.token}"


async def _frames(
    ws: ClientConnection, running: Callable[[], bool]
) -> AsyncIterator[tuple[float, dict[str, Any]]]:
    """Each frame received while ``running()`` (asked at least every 0.5 s), with the wall
    clock (epoch ms) it arrived at."""
    while running():
        try:
            text = await asyncio.wait_for(ws.recv(), 0.5)
        except TimeoutError:
            continue
        yield time.time_ns() / 1e6, orjson.loads(text)


async def http_load(args: argparse.Namespace) -> dict[str, Any]:
    """``--concurrency`` clients on one keep-alive connection each (aiohttp: a load side
    light enough that the server, not the client, is what is measured)."""
    import aiohttp

    vehicles = args.vehicles.split(",")
    headers = {"Authorization": f"Bearer {args.token}"}
    lat: dict[str, list[float]] = {"position": [], "guidance": []}
    status: Counter[str] = Counter()
    connector = aiohttp.TCPConnector(limit=args.concurrency)
    timeout = aiohttp.ClientTimeout(total=10)
    async with aiohttp.ClientSession(
        args.url, headers=headers, connector=connector, timeout=timeout
    ) as c:
        stop_at = time.perf_counter() + args.duration

        async def worker(w: int) -> None:
            k = w
            while time.perf_counter() < stop_at:
                v = vehicles[k % len(vehicles)]
                kind = "position" if k % 2 == 0 else "guidance"
                t0 = time.perf_counter()
                if kind == "position":
                    r = await c.get(f"/api/v1/vehicles/{v}")
                else:
                    r = await c.post(f"/api/v1/vehicles/{v}/guidance")
                await r.read()
                lat[kind].append((time.perf_counter() - t0) * 1000.0)
                status[f"{kind}_{r.status}"] += 1
                k += args.concurrency

        t0 = time.perf_counter()
        await asyncio.gather(*(worker(w) for w in range(args.concurrency)))
        elapsed = time.perf_counter() - t0
    return {"latency_ms": lat, "status": dict(status), "elapsed_s": elapsed}


async def ws_load(args: argparse.Namespace) -> dict[str, Any]:
    url = _ws_url(args)
    sub = orjson.dumps({"op": "subscribe", "topic": "vehicle", "id": args.probe}).decode()
    delays: list[float] = []
    frames = Counter[str]()
    dropped: dict[int, int] = {}
    ready = 0
    all_ready = asyncio.Event()
    stop = asyncio.Event()

    async def client(i: int) -> None:
        nonlocal ready
        async with connect(url, max_queue=None, compression=None, open_timeout=60) as ws:
            await ws.send(sub)
            while True:
                f = orjson.loads(await ws.recv())
                if f["type"] == "subscribed":
                    break
            ready += 1
            if ready == args.clients:
                all_ready.set()
            async for now_ms, f in _frames(ws, lambda: not stop.is_set()):
                kind = f["type"]
                frames[kind] += 1
                if kind == "tracks" and all_ready.is_set():
                    delays.extend(now_ms - d["ts_ms"] for d in f["data"])
                elif kind == "heartbeat":
                    dropped[i] = f["data"]["dropped"]

    tasks = []
    for i in range(args.clients):  # connect in waves: the server accepts a burst at a time
        tasks.append(asyncio.create_task(client(i)))
        if i % 50 == 49:
            await asyncio.sleep(0.05)
    await asyncio.wait_for(all_ready.wait(), 120)
    sys.stdout.write(orjson.dumps({"ready": args.clients}).decode() + "\n")
    sys.stdout.flush()
    await asyncio.sleep(args.duration)
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    return {"delays_ms": delays, "frames": dict(frames), "dropped": sum(dropped.values())}


async def sink(args: argparse.Namespace) -> dict[str, Any]:
    """One operator client on every vehicle's estimates, until ``--duration`` or stdin closes.

    For each track frame: its delay (receive wall clock minus ``ts_ms``, which the feeder
    stamps at publish) and its ``(vehicle, ts_ms)``, to count distinct deliveries.
    """
    url = _ws_url(args)
    delays: list[float] = []
    seen: set[tuple[str, int]] = set()
    dropped = 0
    coasting = 0
    async with connect(url, max_queue=None, compression=None, max_size=None) as ws:
        await ws.send(orjson.dumps({"op": "subscribe", "topic": "vehicles"}).decode())
        while orjson.loads(await ws.recv())["type"] != "subscribed":
            pass
        sys.stdout.write(orjson.dumps({"ready": 1}).decode() + "\n")
        sys.stdout.flush()
        stop_at = time.monotonic() + args.duration
        closed = threading.Event()  # the bench closes our stdin when it has seen enough

        def watch_stdin() -> None:
            sys.stdin.read()
            closed.set()

        threading.Thread(target=watch_stdin, daemon=True).start()
        async for now_ms, f in _frames(
            ws, lambda: time.monotonic() < stop_at and not closed.is_set()
        ):
            if f["type"] == "tracks":
                for d in f["data"]:
                    if d["status"] == "coasting":
                        coasting += 1
                        continue
                    key = (d["vehicle"], d["ts_ms"])
                    if key not in seen:
                        seen.add(key)
                        delays.append(now_ms - d["ts_ms"])
            elif f["type"] == "heartbeat":
                dropped = f["data"]["dropped"]
    return {"delays_ms": delays, "delivered": len(seen), "dropped": dropped, "coasting": coasting}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="api_load")
    p.add_argument("mode", choices=["http", "ws", "sink"])
    p.add_argument("--url", required=True)
    p.add_argument("--token", required=True)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--vehicles", default="")
    p.add_argument("--concurrency", type=int, default=16)
    p.add_argument("--clients", type=int, default=1000)
    p.add_argument("--probe", default="probe-0")
    args = p.parse_args(argv)
    runner = {"http": http_load, "ws": ws_load, "sink": sink}[args.mode]
    out = asyncio.run(runner(args))
    sys.stdout.write(orjson.dumps(out).decode() + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
