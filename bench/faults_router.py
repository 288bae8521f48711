"""Fault scenario ``router_restart``: the Zenoh router killed and restarted under traffic.

The router, the gateway, one tracking instance, the parking service and the API each run
as their own process (``python -m services.cli ...``), as in production. The bench
process is the field (an in-vehicle unit sending RSSI reports at ``rate_hz``, a spot
sensor toggling its spot every second) and an operator on the API's WebSocket
(``{"op": "subscribe", "topic": "all"}``). Once track and spot frames flow, the router
is killed with SIGKILL, restarted on the same port ``down_s`` later, and the traffic goes
on for ``after_s``.

Measured, every time from the moment the restarted router accepts TCP connections
("back"):

- ``reconnect_s[service]``: until the service's liveliness token is seen again by the
  bench's own session. An upper bound: the bench's session has to reconnect too.
- ``answer_s[service]``: until its state queryable answers again (gateway, tracking,
  parking), and for the API until ``/readyz`` is 200 again.
- ``recovery_s``: until the first track frame for a report sent after "back" arrives on
  the WebSocket; ``spot_s`` / ``zone_s`` the same for spot and zone frames.
- the WebSocket is never closed by the API: ``ws_disconnects`` counts closes (0 expected),
  ``heartbeats_down`` the heartbeats it received while the router was down.

Counting (``kind="websocket"``), for the RSSI reports sent after "back" only:
``sent`` is every such report; ``accepted`` those the bus could deliver when they were
sent, i.e. while the bench's publisher had a matching subscriber (the gateway's, once it
is re-declared); ``applied`` those whose track frame (same vehicle, same ``ts_ms``)
reached the WebSocket; ``lost = accepted - applied``. Reports sent while the router was
down, or after it was back but before the gateway's subscription reached it, are never
accepted: plain Zenoh put/subscribe drops them without an error, and they are counted in
``detail`` (``sent_down``, ``unrouted_after``), never as accepted. The sensor's reports
are counted the same way in ``detail`` (``occupancy_sent`` / ``_accepted`` / ``_applied``,
applied when a spot frame with the report's ``ts_ms`` arrives). A report that the
gateway took but that tracking's not yet re-declared subscription missed is ``lost``.

``RouterRestartPlatform`` (the processes, the router killable and restartable) and
``run_router_restart`` (the scenario, returning every measurement) are what
``tests/integration/test_router_restart.py`` uses.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import httpx
import orjson
from rich.console import Console
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from bench.faults import ScenarioResult
from bench.procs import ServiceProcess, free_port, wait_port
from services.runtime.bus import BusError, BusSettings, LivelinessEvent, Subscription
from services.runtime.bus.zenoh_bus import ZenohBus
from services.runtime.sites import resolve_site_path
from shared.contracts import encode
from shared.keys import SiteKeys, parse_alive
from shared.site import Site, load_site

__all__ = [
    "RECONNECT_TARGET_S",
    "SERVICES",
    "RouterRestartPlatform",
    "RouterRestartRun",
    "router_restart",
    "run_router_restart",
]

RECONNECT_TARGET_S = 5.0
SERVICES = ("gateway", "tracking", "parking", "api")
VEHICLE = "run-0"
SENSOR_INDEX = 0  # the spot sensor the field toggles


class RouterRestartPlatform:
    """Router, gateway, tracking, parking and API as processes; the router can be killed
    (SIGKILL) and restarted on the same port. Logs and the parking database go in ``work``.
    """

    def __init__(self, work: Path, site: str = "uab-campus", *, heartbeat_s: float = 0.5) -> None:
        self.work = work
        self.site_arg = site
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.api_port = free_port()
        self.api_url = f"http://127.0.0.1:{self.api_port}"
        self.env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("PARKWISE_")},
            "PARKWISE_BUS_CONNECT": f'["{self.endpoint}"]',
            "PARKWISE_API_PORT": str(self.api_port),
            "PARKWISE_API_WS_HEARTBEAT_S": str(heartbeat_s),
            "DATABASE_URL": f"sqlite:///{work / 'parking.db'}",
            "PYTHONUNBUFFERED": "1",
        }
        self.router: ServiceProcess | None = None
        self.router_starts = 0
        self.services: dict[str, ServiceProcess] = {}

    def start_router(self, timeout_s: float = 20.0) -> float:
        """Start the router; the ``time.monotonic()`` at which it accepts connections."""
        self.router_starts += 1
        self.router = ServiceProcess(
            f"router-{self.router_starts}",
            ["router", "--listen", self.endpoint],
            self.work,
            self.env,
        )
        return wait_port(self.port, self.router, timeout_s)

    def kill_router(self) -> float:
        """SIGKILL the router; the ``time.monotonic()`` of the kill."""
        assert self.router is not None
        t = time.monotonic()
        self.router.kill()
        return t

    def start(self) -> None:
        """The router, then every service (not waiting for them: see ``wait_ready``)."""
        self.start_router()
        s = self.site_arg
        for name, args in [
            ("gateway", ["gateway", s]),
            ("tracking", ["tracking", s]),
            ("parking", ["parking", s]),
            ("api", ["api", "--site", s]),
        ]:
            self.services[name] = ServiceProcess(name, args, self.work, self.env)

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Until the API's ``/readyz`` is 200; fails early if a service exits."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.check_running()
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.api_url}/readyz", timeout=1).status_code == 200:
                    return
            if time.monotonic() > deadline:
                raise RuntimeError(f"the API was not ready: {self.services['api'].tail()}")
            time.sleep(0.1)

    def check_running(self) -> None:
        """``RuntimeError`` with its log if a service (or the router) has exited."""
        for proc in [*self.services.values(), *([self.router] if self.router else [])]:
            if not proc.running:
                raise RuntimeError(
                    f"{proc.name} exited with {proc.popen.returncode}: {proc.tail()}"
                )

    def stop(self) -> dict[str, int]:
        """SIGTERM the services, then the router; their exit statuses."""
        codes = {name: p.stop() for name, p in reversed(list(self.services.items()))}
        if self.router is not None:
            codes["router"] = self.router.stop()
        return codes

    def __enter__(self) -> Self:
        try:
            self.start()
            self.wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


@dataclass
class RouterRestartRun:
    """Every measurement of one run (times in seconds from the router being back)."""

    down_s: float
    reconnect_s: dict[str, float | None]
    answer_s: dict[str, float | None]
    recovery_s: float | None
    spot_s: float | None
    zone_s: float | None
    ws_disconnects: int
    heartbeats_down: int
    sent: int
    accepted: int
    applied: int
    sent_down: int
    unrouted_after: int
    occupancy_sent: int
    occupancy_accepted: int
    occupancy_applied: int
    exits: dict[str, int] = field(default_factory=dict)

    @property
    def lost(self) -> int:
        """Reports accepted after the router was back whose frame never came."""
        return self.accepted - self.applied

    def result(self) -> ScenarioResult:
        """As the fault suite reports it."""
        known = [v for v in self.reconnect_s.values() if v is not None]
        return ScenarioResult(
            name="router_restart",
            kind="websocket",
            recovery_s=self.recovery_s,
            sent=self.sent,
            accepted=self.accepted,
            applied=self.applied,
            lost=self.lost,
            detail={
                "reconnect_s": {k: _round(v) for k, v in self.reconnect_s.items()},
                "reconnect_max_s": _round(max(known)) if len(known) == len(SERVICES) else None,
                "answer_s": {k: _round(v) for k, v in self.answer_s.items()},
                "spot_s": _round(self.spot_s),
                "zone_s": _round(self.zone_s),
                "ws_disconnects": self.ws_disconnects,
                "heartbeats_down": self.heartbeats_down,
                "down_s": round(self.down_s, 3),
                "sent_down": self.sent_down,
                "unrouted_after": self.unrouted_after,
                "occupancy_sent": self.occupancy_sent,
                "occupancy_accepted": self.occupancy_accepted,
                "occupancy_applied": self.occupancy_applied,
            },
        )


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 3)


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


class _WsWatch:
    """An operator on the WebSocket: every frame with its arrival time; closes counted."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.frames: list[tuple[float, dict[str, Any]]] = []
        self.closed_at: float | None = None
        self.arrived = asyncio.Event()

    async def run(self) -> None:
        try:
            async for text in self.ws:
                self.frames.append((time.monotonic(), orjson.loads(text)))
                self.arrived.set()
        except ConnectionClosed:
            pass
        self.closed_at = time.monotonic()

    async def until(self, pred: Any, timeout_s: float) -> dict[str, Any]:
        """The first frame (already received or to come) matching ``pred``."""
        seen = 0
        async with asyncio.timeout(timeout_s):
            while True:
                for _, f in self.frames[seen:]:
                    if pred(f):
                        return f
                seen = len(self.frames)
                if self.closed_at is not None:
                    raise ConnectionError("the API closed the WebSocket")
                self.arrived.clear()
                await self.arrived.wait()


class _Field:
    """The field side: RSSI reports of one drive at ``rate_hz`` and a toggling spot sensor."""

    def __init__(self, site: Site, keys: SiteKeys, bus: ZenohBus, rate_hz: float) -> None:
        from bench.accuracy import field_data

        self.site = site
        self.keys = keys
        self.bus = bus
        self.rate_hz = rate_hz
        self.steps = [step[0] for step in field_data(site, 10.0, [400]).reports(site)]
        self.rssi_key = keys.rssi_report(f"obu-{VEHICLE}")
        self.sensor = site.sensors[SENSOR_INDEX]
        # (monotonic time sent, ts_ms, routed: the publisher had a matching subscriber)
        self.rssi: list[tuple[float, int, bool]] = []
        self.occupancy: list[tuple[float, int, bool]] = []
        self.seq = 0
        self.occupied = False

    async def run(self, stop: asyncio.Event) -> None:
        t0 = time.monotonic()
        next_occupancy = t0
        period = 1.0 / self.rate_hz
        while not stop.is_set():
            now = time.monotonic()
            step = self.steps[int(now - t0) % len(self.steps)]
            self.seq += 1
            ts = _now_ms()
            routed = await self.bus.wait_for_subscribers(self.rssi_key, timeout_s=0)
            with contextlib.suppress(BusError):
                await self.bus.publish(
                    self.rssi_key, encode(step.model_copy(update={"seq": self.seq, "ts_ms": ts}))
                )
            self.rssi.append((now, ts, routed))
            if now >= next_occupancy:
                next_occupancy = now + 1.0
                self.occupied = not self.occupied
                report = {
                    "v": 1,
                    "sensor": self.sensor.id,
                    "seq": self.seq,
                    "ts_ms": ts,
                    "occupied": self.occupied,
                    "battery_v": 3.0,
                }
                key = self.keys.occupancy_report(self.sensor.id)
                routed = await self.bus.wait_for_subscribers(key, timeout_s=0)
                with contextlib.suppress(BusError):
                    await self.bus.publish(key, orjson.dumps(report))
                self.occupancy.append((now, ts, routed))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), max(0.0, t0 + self.seq * period - now))


async def _liveliness(
    watch: Subscription[LivelinessEvent], log: list[tuple[float, str, bool]]
) -> None:
    async for event in watch:
        log.append((time.monotonic(), event.key, event.alive))


async def _answers(
    bus: ZenohBus, keys: SiteKeys, api_url: str, since: float, stop: asyncio.Event
) -> dict[str, float | None]:
    """For each service, when its state queryable (the API: /readyz) answers after ``since``."""
    selectors = {
        "gateway": keys.state("rejects"),
        "tracking": keys.state("tracking", "tracking-0"),
        "parking": keys.state("site"),
    }
    out: dict[str, float | None] = dict.fromkeys(SERVICES)

    async def one(name: str) -> None:
        while not stop.is_set():
            if name == "api":
                ok = False
                with contextlib.suppress(httpx.HTTPError):
                    async with httpx.AsyncClient() as http:
                        r = await http.get(f"{api_url}/readyz", timeout=1.0)
                        ok = r.status_code == 200
            else:
                try:
                    ok = any(r.ok for r in await bus.query(selectors[name], timeout_s=0.5))
                except BusError:
                    ok = False
            if ok:
                out[name] = time.monotonic() - since
                return
            await asyncio.sleep(0.05)

    await asyncio.gather(*(one(n) for n in SERVICES))
    return out


async def run_router_restart(
    platform: RouterRestartPlatform,
    site: Site,
    console: Console,
    *,
    down_s: float = 2.0,
    after_s: float = 8.0,
    rate_hz: float = 5.0,
) -> RouterRestartRun:
    """The scenario on a started, ready ``platform``; see the module docstring."""
    from services.api.auth import Authority
    from services.api.settings import DEV_OPERATOR, ApiSettings

    keys = SiteKeys(site.id)
    token, _ = Authority(ApiSettings(), site.id).issue("operator", DEV_OPERATOR, 3600)
    ws_url = platform.api_url.replace("http://", "ws://") + f"/api/v1/ws?token={token}"
    bus = await ZenohBus.open(BusSettings(connect=[platform.endpoint]))
    tasks: list[asyncio.Task[Any]] = []
    stop_field = asyncio.Event()
    try:
        alive_log: list[tuple[float, str, bool]] = []
        tasks.append(
            asyncio.create_task(_liveliness(bus.watch_liveliness(keys.alive_watch()), alive_log))
        )
        async with connect(ws_url, max_queue=None) as ws:
            watch = _WsWatch(ws)
            tasks.append(asyncio.create_task(watch.run()))
            await watch.until(lambda f: f["type"] == "hello", 10)
            await ws.send(orjson.dumps({"op": "subscribe", "topic": "all"}).decode())
            await watch.until(lambda f: f["type"] == "subscribed", 10)
            feed = _Field(site, keys, bus, rate_hz)
            assert await bus.wait_for_subscribers(feed.rssi_key, timeout_s=20)
            tasks.append(asyncio.create_task(feed.run(stop_field)))
            await watch.until(lambda f: f["type"] == "tracks", 30)
            await watch.until(lambda f: f["type"] == "spot", 30)
            console.print("router_restart: frames flow; killing the router")
            await asyncio.sleep(1.0)

            killed = await asyncio.to_thread(platform.kill_router)
            await asyncio.sleep(down_s)
            back = await asyncio.to_thread(platform.start_router)
            back_ms = _now_ms()
            console.print(f"router_restart: router back after {back - killed:.2f} s")
            stop_answers = asyncio.Event()
            answers = asyncio.create_task(_answers(bus, keys, platform.api_url, back, stop_answers))
            tasks.append(answers)
            await asyncio.sleep(after_s)
            stop_field.set()
            stop_answers.set()
            await asyncio.sleep(2.0)  # stragglers of the last reports
            answer_s = await answers
            platform.check_running()
            ws_closed = watch.closed_at is not None
    finally:
        stop_field.set()
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        await bus.close()

    frames = watch.frames
    track_ts = {e["ts_ms"]: t for t, f in frames if f["type"] == "tracks" for e in f["data"]}
    sent_after = [(t, ts, routed) for t, ts, routed in feed.rssi if t >= back]
    applied = [ts for _, ts, routed in sent_after if routed and ts in track_ts]
    fresh_track = [track_ts[ts] - back for _, ts, _ in sent_after if ts in track_ts]
    occ_after = {ts for t, ts, _ in feed.occupancy if t >= back}
    occ_routed = {ts for t, ts, routed in feed.occupancy if t >= back and routed}
    spot_t = [
        t - back for t, f in frames if f["type"] == "spot" and f["data"]["ts_ms"] in occ_after
    ]
    zone_t = [t - back for t, f in frames if f["type"] == "zone" and f["data"]["ts_ms"] >= back_ms]
    reconnect: dict[str, float | None] = dict.fromkeys(SERVICES)
    for t, key, alive in alive_log:
        name = parse_alive(key).service
        if alive and t >= back and name in reconnect and reconnect[name] is None:
            reconnect[name] = t - back
    return RouterRestartRun(
        down_s=back - killed,
        reconnect_s=reconnect,
        answer_s=answer_s,
        recovery_s=min(fresh_track) if fresh_track else None,
        spot_s=min(spot_t) if spot_t else None,
        zone_s=min(zone_t) if zone_t else None,
        ws_disconnects=int(ws_closed),
        heartbeats_down=sum(
            1 for t, f in frames if f["type"] == "heartbeat" and killed <= t < back
        ),
        sent=len(sent_after),
        accepted=sum(1 for _, _, routed in sent_after if routed),
        applied=len(applied),
        sent_down=sum(1 for t, _, _ in feed.rssi if killed <= t < back),
        unrouted_after=sum(1 for _, _, routed in sent_after if not routed),
        occupancy_sent=len(occ_after),
        occupancy_accepted=len(occ_routed),
        occupancy_applied=len(
            occ_routed & {f["data"]["ts_ms"] for _, f in frames if f["type"] == "spot"}
        ),
    )


def router_restart(work: Path, console: Console) -> ScenarioResult:
    """The scenario with its own platform in ``work``; see the module docstring."""
    work.mkdir(parents=True, exist_ok=True)
    site = load_site(resolve_site_path("uab-campus"))
    with RouterRestartPlatform(work) as platform:
        run = asyncio.run(run_router_restart(platform, site, console))
        run.exits = platform.stop()
    result = run.result()
    result.detail["exits"] = run.exits
    return result
