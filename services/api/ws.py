"""The WebSocket ``/api/v1/ws``: typed frames, subscriptions, heartbeats, bounded queues.

Connect with ``?token=<bearer JWT>`` (operator, driver) or ``?key=<panel key>``. The server
says ``hello``, then a driver is subscribed to its vehicle and a panel to its panel; an
operator subscribes to what it wants. Client messages (JSON)::

    {"op": "subscribe",   "topic": "vehicle" | "zone" | "panel" | "vehicles" | "rejects" | "all",
     "id": "<vehicle, zone or panel id, for the first three>"}
    {"op": "unsubscribe", "topic": ..., "id": ...}
    {"op": "ping"}

Server frames: ``{"type": T, "data": ...}`` with T one of ``tracks`` (a list of
TrackEstimate: the positions of one tracking tick that the client may see and asked for, in
one frame), ``spot`` (SpotState), ``zone`` (ZoneState), ``panel`` (PanelState), ``reject`` (Reject);
and ``hello``, ``subscribed``, ``unsubscribed``, ``heartbeat`` (every
``ws_heartbeat_s``, with the client's ``dropped`` count), ``pong`` and ``error``. A new
subscription first gets a snapshot (the current state, as the same frames).

Each client has a bounded queue (``ws_queue`` frames): a slow client loses its oldest
frames, counted in its heartbeats and in ``/metrics``, and never slows the others.
Close codes: 4401 bad or missing credentials, 4403 forbidden subscription flood, 1013 too
many clients.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Sequence
from typing import Annotated, Any, Literal

import orjson
from fastapi import APIRouter, FastAPI, Query, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.api.auth import Principal
from services.api.clients import ServiceRefused
from services.api.hub import Client, batch_frame, topic_allowed
from services.api.state import ApiState
from services.runtime.clock import wall_ms
from shared.keys import KeySpaceError, check_chunk

__all__ = ["close_all", "heartbeat", "router", "snapshot"]

log = logging.getLogger("parkwise.api")
router = APIRouter()

Topic = Literal["vehicle", "zone", "panel", "vehicles", "rejects", "all"]
_WITH_ID = frozenset({"vehicle", "zone", "panel"})
WIDE = frozenset({"vehicles", "all"})  # the topics of every vehicle's positions


class ClientMessage(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    op: Literal["subscribe", "unsubscribe", "ping"]
    topic: Topic | None = None
    id: str | None = Field(default=None, max_length=64)


def _frame(kind: str, data: object) -> str:
    return orjson.dumps({"type": kind, "data": data}).decode()


def _topic_name(msg: ClientMessage) -> str:
    if msg.topic is None:
        raise ValueError("topic is required")
    if msg.topic in _WITH_ID:
        if msg.id is None:
            raise ValueError(f"topic {msg.topic} needs an id")
        check_chunk(msg.id, "id")
        return f"{msg.topic}:{msg.id}"
    if msg.id is not None:
        raise ValueError(f"topic {msg.topic} takes no id")
    return msg.topic


async def snapshot(app: FastAPI, client: Client, topic: str) -> None:
    """The current state of a topic, offered to the client as ordinary frames (nothing of
    what the parking service does not answer: the live frames follow anyway)."""
    state = ApiState(app)
    live = state.live
    parking = state.parking()
    kind, _, item = topic.partition(":")

    async def ask(question: Awaitable[Sequence[BaseModel]]) -> list[dict[str, Any]]:
        try:
            return [x.model_dump(mode="json") for x in await question]
        except ServiceRefused:
            return []

    vehicles = [item] if kind == "vehicle" else list(live.vehicles) if kind in WIDE else []
    latest = [e for e in map(live.latest, vehicles) if e is not None]
    if latest:  # every position it may see, in one frame
        client.offer(batch_frame("tracks", [e.payload.decode() for e in latest]))
    if kind == "zone":
        for z in await ask(parking.zones(item)):
            client.offer(_frame("zone", z))
        for s in await ask(parking.spots()):
            if s["zone"] == item:
                client.offer(_frame("spot", s))
    if kind == "panel":
        for p in await ask(parking.panels(item)):
            client.offer(_frame("panel", p))
    if kind == "all":
        for z in await ask(parking.zones()):
            client.offer(_frame("zone", z))
        for p in await ask(parking.panels()):
            client.offer(_frame("panel", p))


async def _pump(ws: WebSocket, client: Client, app: FastAPI) -> None:
    sent_metric = ApiState(app).metrics.ws_frames_sent
    while True:
        frames = await client.next_frames()
        for f in frames:
            await ws.send_text(f)
        client.sent += len(frames)
        sent_metric.inc(len(frames))


@router.websocket("/api/v1/ws")
async def websocket(
    ws: WebSocket,
    token: Annotated[str | None, Query()] = None,
    key: Annotated[str | None, Query()] = None,
) -> None:
    app: FastAPI = ws.app
    state = ApiState(app)
    auth, hub, settings = state.authority, state.hub, state.settings
    await ws.accept()
    who: Principal | None = auth.principal(token, key)
    if who is None:
        await ws.send_text(_frame("error", {"error": "missing or invalid credentials"}))
        await ws.close(code=4401)
        return
    if len(hub.clients) >= settings.ws_max_clients:
        await ws.close(code=1013)
        return
    client = Client(who, settings.ws_queue)
    hub.add(client)
    pump = asyncio.create_task(_pump(ws, client, app))
    client.offer(
        _frame(
            "hello",
            {
                "role": who.role,
                "subject": who.subject,
                "heartbeat_s": settings.ws_heartbeat_s,
                "queue": settings.ws_queue,
                "ts_ms": wall_ms(),
            },
        )
    )
    try:
        if who.role == "driver":
            await _subscribe(app, client, f"vehicle:{who.subject}")
        elif who.role == "panel":
            await _subscribe(app, client, f"panel:{who.subject}")
        while True:
            text = await ws.receive_text()
            await _handle(app, client, text)
            if pump.done():
                break
    except WebSocketDisconnect:
        pass
    finally:
        hub.remove(client)
        pump.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await pump


async def _subscribe(app: FastAPI, client: Client, topic: str) -> None:
    ApiState(app).hub.subscribe(client, topic)
    client.offer(_frame("subscribed", {"topic": topic}))
    await snapshot(app, client, topic)


async def _handle(app: FastAPI, client: Client, text: str) -> None:
    if len(text) > 4096:
        client.offer(_frame("error", {"error": "message over 4096 characters"}))
        return
    try:
        msg = ClientMessage.model_validate(orjson.loads(text))
    except (orjson.JSONDecodeError, ValidationError) as exc:
        client.offer(_frame("error", {"error": f"bad message: {str(exc)[:200]}"}))
        return
    if msg.op == "ping":
        client.offer(_frame("pong", {"ts_ms": wall_ms()}))
        return
    try:
        topic = _topic_name(msg)
    except (ValueError, KeySpaceError) as exc:
        client.offer(_frame("error", {"error": str(exc)}))
        return
    if not topic_allowed(client.principal, topic):
        client.offer(_frame("error", {"error": f"not allowed: {topic}"}))
        return
    if msg.op == "subscribe":
        if len(client.topics) >= 256:
            client.offer(_frame("error", {"error": "at most 256 subscriptions"}))
            return
        await _subscribe(app, client, topic)
    else:
        ApiState(app).hub.unsubscribe(client, topic)
        client.offer(_frame("unsubscribed", {"topic": topic}))


async def heartbeat(app: FastAPI) -> None:
    """Every ``ws_heartbeat_s``: a heartbeat frame to every client; drops into the metrics."""
    state = ApiState(app)
    hub, every = state.hub, state.settings.ws_heartbeat_s
    dropped_metric = state.metrics.ws_frames_dropped
    while True:
        await asyncio.sleep(every)
        now = wall_ms()
        for c in list(hub.clients):
            if c.dropped > c.dropped_reported:
                dropped_metric.inc(c.dropped - c.dropped_reported)
                c.dropped_reported = c.dropped
            c.offer(
                f'{{"type":"heartbeat","data":{{"ts_ms":{now},"dropped":{c.dropped},'
                f'"sent":{c.sent}}}}}'
            )


async def close_all(app: FastAPI) -> None:
    """Nothing to close: each connection ends with the server; clients reconnect."""
    hub = ApiState(app).hub
    log.info("closing websockets", extra={"clients": len(hub.clients)})
