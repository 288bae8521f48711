"""An API on the in-memory bus, with a real parking service (SQLite) and gateway behind it."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import orjson
import pytest
from argon2 import PasswordHasher
from fastapi import FastAPI

from gateway.service import GatewayService
from services.api.app import create_app
from services.api.auth import Authority
from services.api.settings import ApiSettings
from services.parking.service import ParkingService
from services.parking.store import make_engine, migrate
from services.runtime.bus import MemoryBus, MemoryNetwork
from shared.frames import track_frame_bytes
from shared.keys import SiteKeys
from shared.site import load_site

ROOT = Path(__file__).resolve().parents[2]
SITE = load_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")
KEYS = SiteKeys(SITE.id)
TRACKS = KEYS.track_frame(0)
PASSWORD = "correct horse battery staple"
PANEL_KEY = "panel-key-P1-0123456789"
HASH = PasswordHasher().hash(PASSWORD)


def api_settings(**extra: Any) -> ApiSettings:
    return ApiSettings(
        operators={"alice": HASH},
        panel_keys={"P1": PANEL_KEY},
        ws_heartbeat_s=0.2,
        query_timeout_s=1.0,
        **extra,
    )


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@dataclass
class Stack:
    app: FastAPI
    client: httpx.AsyncClient
    field: MemoryBus  # publishes as field devices / tracking would
    parking: ParkingService
    gateway: GatewayService
    authority: Authority
    operator: dict[str, str]  # auth headers
    panel: dict[str, str]

    def driver(self, vehicle: str) -> dict[str, str]:
        token, _ = self.authority.issue("driver", vehicle, 600)
        return {"Authorization": f"Bearer {token}"}

    def token_of(self, headers: dict[str, str]) -> str:
        return headers["Authorization"].removeprefix("Bearer ")


@contextlib.asynccontextmanager
async def stack(tmp_path: Path, settings: ApiSettings | None = None) -> AsyncIterator[Stack]:
    net = MemoryNetwork()
    engine = make_engine(f"sqlite:///{tmp_path / 'parking.db'}")
    migrate(engine)
    parking = ParkingService(SITE, MemoryBus(net), engine)
    gateway = GatewayService(SITE, MemoryBus(net))
    app = create_app(settings or api_settings(), site=SITE, bus=MemoryBus(net))
    tasks = [asyncio.create_task(parking.run()), asyncio.create_task(gateway.run())]
    await asyncio.sleep(0)
    try:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://api") as client:
                r = await client.post(
                    "/api/v1/auth/token", data={"username": "alice", "password": PASSWORD}
                )
                assert r.status_code == 200, r.text
                yield Stack(
                    app=app,
                    client=client,
                    field=MemoryBus(net),
                    parking=parking,
                    gateway=gateway,
                    authority=app.state.authority,
                    operator={"Authorization": f"Bearer {r.json()['access_token']}"},
                    panel={"X-API-Key": PANEL_KEY},
                )
    finally:
        for t in tasks:
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await t
        engine.dispose()


def occupancy(sensor: str, seq: int, occupied: bool, ts_ms: int, battery: float = 3.1) -> bytes:
    return orjson.dumps(
        {
            "v": 1,
            "sensor": sensor,
            "seq": seq,
            "ts_ms": ts_ms,
            "occupied": occupied,
            "battery_v": battery,
        }
    )


def frame_of(*estimates: bytes) -> bytes:
    """Estimates as the frame tracking shard 0 publishes on ``TRACKS``."""
    return track_frame_bytes(0, int(time.time() * 1000), estimates)


def estimate(vehicle: str, ts_ms: int, x: float, y: float) -> bytes:
    lat, lon = SITE.frame.to_wgs84(x, y)
    return orjson.dumps(
        {
            "v": 1,
            "vehicle": vehicle,
            "ts_ms": ts_ms,
            "lat": float(lat),
            "lon": float(lon),
            "x_m": x,
            "y_m": y,
            "vx_mps": 2.0,
            "vy_mps": 2.0,
            "cov_xy_m2": [[1.0, 0.0], [0.0, 1.0]],
            "model_probs": {"cv": 0.9, "ct": 0.1},
            "status": "confirmed",
            "road": "R1",
            "along_m": 1.0,
            "speed_mps": 2.83,
            "heading_deg": 45.0,
            "fix_method": "ml",
        }
    )
