"""Running a service process: logging, the bus session, and a clean stop on SIGINT/SIGTERM."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from collections.abc import Callable, Coroutine
from typing import Any

from services.bus import Bus, BusSettings
from services.bus.zenoh_bus import ZenohBus

__all__ = ["JsonFormatter", "configure_logging", "serve"]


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


def serve(
    service: str, main: Callable[[Bus], Coroutine[Any, Any, None]], settings: BusSettings
) -> int:
    """Open the bus, run ``main(bus)`` until it ends or a stop signal comes; exit status."""
    log = logging.getLogger(f"parkwise.{service}")

    async def runner() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        bus = await ZenohBus.open(settings)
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
