"""Running a service process: logging, the bus session, and a clean stop on SIGINT/SIGTERM.

A service started before its router waits for it: ``open_bus`` tries to open the
session again (each attempt waits up to the bus's ``open_timeout_s``, a warning logged
for each failure) until it opens or the service is stopped (exit status 0, nothing run).
Zenoh reports refused credentials as an unreachable router, so a wrong password also
waits, with the same warning, rather than exiting.
Once open, losing the router is not an error: the session reconnects and re-declares
everything by itself (see ``services.runtime.bus.settings``), and ``main`` never notices.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any

from services.runtime.bus import Bus, BusConnectError, BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus

__all__ = ["JsonFormatter", "configure_logging", "open_bus", "serve"]


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, service, message and the structured fields."""

    _skip = frozenset(vars(logging.makeLogRecord({})))

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "service": self.service,
            "msg": record.getMessage(),
        }
        out.update({k: v for k, v in vars(record).items() if k not in self._skip})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(service: str, level: str = "INFO") -> None:
    """Structured JSON logs on stderr."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter(service))
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)


async def open_bus(
    opener: Callable[[], Awaitable[Bus]],
    stop: asyncio.Event,
    log: logging.Logger,
    *,
    pause_s: float = 0.5,
) -> Bus | None:
    """``await opener()``, again after ``pause_s`` while it raises ``BusConnectError``
    (no router yet); None if ``stop`` is set first (the attempt under way is abandoned)."""
    attempts = 0
    while not stop.is_set():
        attempts += 1
        opening = asyncio.ensure_future(opener())
        stopping = asyncio.ensure_future(stop.wait())
        await asyncio.wait({opening, stopping}, return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
        if not opening.done():
            opening.cancel()
            with contextlib.suppress(asyncio.CancelledError, BusConnectError):
                await opening
            break
        try:
            bus = opening.result()
        except BusConnectError as exc:
            log.warning(
                "cannot reach the router (not up yet, or refusing these credentials): trying again",
                extra={"attempt": attempts, "error": str(exc)},
            )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), pause_s)
            continue
        if attempts > 1:
            log.info("bus open", extra={"attempts": attempts})
        return bus
    return None


def serve(
    service: str, main: Callable[[Bus], Coroutine[Any, Any, None]], settings: BusSettings
) -> int:
    """Open the bus (waiting for the router), run ``main(bus)`` until it ends or a stop
    signal comes; exit status."""
    log = logging.getLogger(f"parkwise.{service}")

    async def runner() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        bus = await open_bus(lambda: ZenohBus.open(settings), stop, log)
        if bus is None:
            log.info("stopped before the bus opened")
            return
        log.info("started", extra={"connect": settings.connect, "mode": settings.mode})
        try:
            task = asyncio.create_task(main(bus))
            waiter = asyncio.create_task(stop.wait())
            done, _ = await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
            for t in (task, waiter):
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            if task in done and task.exception() is not None:
                raise task.exception()  # type: ignore[misc]
        finally:
            await bus.close()
            log.info("stopped")

    try:
        asyncio.run(runner())
    except Exception:
        log.exception("service failed")
        return 1
    return 0
