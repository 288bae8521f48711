"""The FastAPI application: REST under ``/api/v1``, the WebSocket, standards, operations.

``create_app(settings, bus=...)`` builds it on a bus someone else owns (the service
runner in the API process: ``services.api.service``); the lifespan follows the bus
(``LiveState``) and runs the WebSocket heartbeat. The process keeps no state of its own
beyond that cache: reads of spots, zones, panels, sensors, history and guidance are
answered by the parking service's queryables, reject counts by the gateway's, so replicas
behind a load balancer agree.

When the router goes away the WebSocket clients stay connected and keep their
heartbeats; when parking is reachable again (``LiveState.on_parking_back``) each zone,
panel and ``all`` topic gets a fresh snapshot, asked of parking once per topic, so a
client that missed changes meanwhile catches up without waiting for the next one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import orjson
from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from services.api.allow import MethodNotAllowed
from services.api.asgi import ASGIApp, HttpMiddleware, Message, Receive, Scope, Send
from services.api.auth import Authority
from services.api.clients import ServiceRefused
from services.api.deps import refused_response
from services.api.hub import Hub
from services.api.live import LiveState
from services.api.metrics import ApiMetrics
from services.api.settings import ApiSettings
from services.runtime.bus import Bus
from services.runtime.sites import resolve_site_path
from shared.keys import SiteKeys
from shared.site import Site, load_site

__all__ = ["create_app"]

log = logging.getLogger("parkwise.api")


class BodyLimit(HttpMiddleware):
    """Refuse request bodies over ``max_bytes`` with 413, declared or streamed."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        super().__init__(app)
        self.max_bytes = max_bytes

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared < 0 or declared > self.max_bytes:
                    await self._refuse(send, declared < 0)
                    return
        seen = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _TooLarge:
            if not started:
                await self._refuse(send, False)

    async def _refuse(self, send: Send, bad_length: bool) -> None:
        status = 400 if bad_length else 413
        detail = "invalid Content-Length" if bad_length else f"body over {self.max_bytes} bytes"
        body = orjson.dumps({"detail": detail})
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class Timing(HttpMiddleware):
    """Request latency by route template into the metrics (a plain ASGI middleware)."""

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        super().__init__(app)
        self.metrics = metrics

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        t0 = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", "unmatched")
            self.metrics.request_seconds.labels(path, scope["method"], str(status)).observe(
                time.perf_counter() - t0
            )


class _TooLarge(Exception):  # noqa: N818 (internal control flow, not an error type)
    pass


def create_app(
    settings: ApiSettings | None = None,
    *,
    site: Site | None = None,
    bus: Bus,
) -> FastAPI:
    """The API of one site on ``bus`` (opened and closed by whoever owns it: the service
    runner in the API process, a test's fixture)."""
    from services.api import routes, ws

    settings = settings or ApiSettings()
    site = site or load_site(resolve_site_path(settings.site))
    keys = SiteKeys(site.id)
    metrics = ApiMetrics()
    hub = Hub()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        the_bus = bus

        async def refresh_clients() -> None:
            await _refresh_snapshots(app, hub)

        live = LiveState(
            the_bus,
            keys,
            hub,
            metrics,
            settings.vehicle_max_age_s,
            on_parking_back=refresh_clients,
        )
        app.state.bus = the_bus
        app.state.live = live
        live.start()
        heartbeat = asyncio.create_task(ws.heartbeat(app))
        log.info("api started", extra={"site": site.id})
        try:
            yield
        finally:
            heartbeat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await heartbeat
            await ws.close_all(app)
            await live.stop()
            log.info("api stopped")

    app = FastAPI(
        title="Parkwise API",
        version="1.0.0",
        summary="Vehicle positions, parking occupancy and guidance of a Parkwise site.",
        description=(
            "REST under `/api/v1`, live updates on the WebSocket `/api/v1/ws`, NGSI-LD "
            "entities under `/ngsi-ld/v1`, a DATEX II parking status publication, and "
            "operations endpoints. Roles: **operator** (OAuth2 password flow, bearer JWT), "
            "**driver** (bearer JWT from pairing with a vehicle), **panel** (`X-API-Key`)."
        ),
        lifespan=lifespan,
        openapi_tags=[
            {"name": "auth", "description": "Tokens for operators and drivers"},
            {"name": "site", "description": "The site, its zones, spots and sensors"},
            {"name": "vehicles", "description": "Positions, history and guidance"},
            {"name": "panels", "description": "Guidance panel content"},
            {"name": "operator", "description": "Operator actions and the audit trail"},
            {"name": "standards", "description": "NGSI-LD and DATEX II"},
            {"name": "operations", "description": "Health, readiness and metrics"},
        ],
    )
    app.state.settings = settings
    app.state.site = site
    app.state.keys = keys
    app.state.metrics = metrics
    app.state.hub = hub
    app.state.sensor_of_spot = {x.spot: x for x in site.sensors}
    app.state.zone_names = {z.id: z.name for z in site.zones}
    app.state.authority = Authority(settings, site.id, tuple(p.id for p in site.panels))
    for default in app.state.authority.dev_defaults:
        log.warning("development mode default credentials", extra={"credential": default})
    app.state.ready_cache = (0.0, None)

    app.add_middleware(Timing, metrics=metrics)
    app.add_middleware(MethodNotAllowed, spec=app.openapi)
    app.add_exception_handler(ServiceRefused, refused_response)

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "X-API-Key"],
            max_age=600,
        )
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    @app.exception_handler(ValueError)
    async def value_error(_: Request, exc: ValueError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)[:300]}, status_code=400)

    app.include_router(routes.auth_router)
    app.include_router(routes.api_router)
    app.include_router(routes.standards_router)
    app.include_router(routes.ops_router)
    app.include_router(ws.router)
    static = settings.static_dir
    if static is not None and Path(static).is_dir():
        app.mount("/", StaticFiles(directory=static, html=True), name="web")
    return app


async def _refresh_snapshots(app: FastAPI, hub: Hub) -> None:
    """A fresh snapshot of every zone, panel and ``all`` topic to its clients, one ask each."""
    from services.api.hub import Client
    from services.api.ws import snapshot

    topics = {
        t for c in hub.clients for t in c.topics if t.partition(":")[0] in ("zone", "panel", "all")
    }
    for topic in sorted(topics):
        members = hub.subscribers([topic])
        if not members:
            continue
        collector = Client(next(iter(members)).principal, queue_size=1_000_000)
        await snapshot(app, collector, topic)
        frames = list(collector.queue)
        for c in hub.subscribers([topic]):
            for f in frames:
                c.offer(f)
    log.info("snapshots refreshed", extra={"topics": len(topics)})
