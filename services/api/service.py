"""The API process as a service: the FastAPI application on an embedded uvicorn server,
on the bus the service runner opened (``services.runtime.service``).

The runner owns the process's signals and its stop: uvicorn's own signal handlers are not
installed, and when the runner cancels ``run()`` the server is asked to exit and given
``timeout_graceful_shutdown`` to close its connections (WebSocket clients get a close
frame from the application's shutdown).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Generator

import uvicorn

from services.api.app import create_app
from services.api.settings import ApiSettings
from services.runtime.bus import Bus
from shared.site import Site

__all__ = ["ApiService"]


class _EmbeddedServer(uvicorn.Server):
    """A uvicorn server that leaves the process's signals to the service runner."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        yield


class ApiService:
    """Serves the API of one site on ``settings.host:settings.port``."""

    def __init__(self, site: Site, bus: Bus, settings: ApiSettings) -> None:
        self.settings = settings
        self.app = create_app(settings, site=site, bus=bus)
        self.config = uvicorn.Config(
            self.app,
            host=settings.host,
            port=settings.port,
            log_config=None,
            access_log=False,
            ws_max_size=64 * 1024,
            ws_per_message_deflate=settings.ws_compression,
            ws_ping_interval=20.0,
            ws_ping_timeout=20.0,
            timeout_graceful_shutdown=5,
        )

    async def start(self) -> None:
        """Nothing to restore before serving (the service runner's start step)."""

    async def run(self) -> None:
        """Serve until cancelled; then shut the server down gracefully."""
        server = _EmbeddedServer(self.config)
        serving = asyncio.ensure_future(server.serve())
        try:
            await asyncio.shield(serving)
        except asyncio.CancelledError:
            server.should_exit = True
            await serving
            raise
        if not server.started:
            raise RuntimeError(
                f"the API could not listen on {self.settings.host}:{self.settings.port}"
            )

    def stats(self) -> dict[str, object]:
        """The WebSocket clients connected and the live vehicles known."""
        hub = self.app.state.hub
        live = getattr(self.app.state, "live", None)
        return {
            "ws_clients": len(hub.clients),
            "vehicles": len(live.vehicles) if live is not None else 0,
        }
