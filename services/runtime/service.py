"""The service skeleton: every Parkwise service process runs the same way.

``run_service(name, settings, build)`` is the whole life of a service process:

1. structured logging (``services.runtime.logs``) at the settings' level;
2. the site loaded from ``settings.site`` (a refusal names the feature and field; exit
   status 2, nothing opened);
3. the bus opened, waiting for the router (``open_bus``, below);
4. the service built on it, ``build(site, bus)``, and started: ``await service.start()``
   restores what it needs (a database, a snapshot) and returns when it can serve;
5. its health token declared, ``alive/<name>/<settings.instance>``: held from then on as
   long as the process is up, whatever role the instance has (a tracking standby holds
   one too), so that a token means a service that answers;
6. ``service.run()`` until it returns or a stop signal (SIGINT, SIGTERM) comes; meanwhile
   ``service.stats()`` is logged every ``settings.stats_interval_s``;
7. a graceful stop: ``run()`` is cancelled (its ``finally`` blocks clean up; cancelled
   again every ``CANCEL_AGAIN_S`` while it runs on, as a swallowed cancellation leaves
   it), the final stats are logged, the token is withdrawn and the bus closed. Exit
   status 0, or 1 when the service failed. A stop that takes longer than ``STOP_DUMP_S``
   writes the stack of every thread to stderr (``faulthandler``), so a hung stop shows
   where it hangs.

A service is anything with ``async start()``, ``async run()`` and ``stats()`` (the
``Service`` protocol); its constructor only stores what it is given: start-up work belongs
in ``start()``.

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
import faulthandler
import logging
import signal
from collections.abc import Awaitable, Callable, Coroutine, Mapping
from typing import Any, Protocol

from services.runtime.bus import Bus, BusConnectError, BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from services.runtime.logs import configure_logging
from services.runtime.settings import ServiceSettings
from services.runtime.sites import resolve_site_path
from shared.keys import SiteKeys
from shared.site import Site, SiteError, load_site

__all__ = ["STOP_DUMP_S", "Service", "open_bus", "run_service", "serve"]

STOP_DUMP_S = 3.0  # a stop still under way after this long dumps every thread's stack
CANCEL_AGAIN_S = 0.25  # a task still running this long after its cancellation is cancelled again


class Service(Protocol):
    """A Parkwise service, built on an open bus and run until it is cancelled."""

    async def start(self) -> None:
        """Get ready to serve (restore state); idempotent. ``run()`` calls it too."""
        ...

    async def run(self) -> None:
        """Serve until cancelled (or until there is nothing left to serve)."""
        ...

    def stats(self) -> Mapping[str, object]:
        """The service's counters, logged periodically and at the stop."""
        ...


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


async def cancel_until_done(task: asyncio.Task[Any], again_s: float = CANCEL_AGAIN_S) -> None:
    """Cancel ``task`` and wait for its end, cancelling it again every ``again_s`` while it
    runs on: a cancellation can be swallowed (Python 3.11's ``asyncio.wait_for`` returns the
    result instead when the future it waits for completes just as the cancellation comes)."""
    while not task.done():
        task.cancel()
        await asyncio.wait({task}, timeout=again_s)


def serve(
    service: str, main: Callable[[Bus], Coroutine[Any, Any, None]], settings: BusSettings
) -> int:
    """Open the bus (waiting for the router), run ``main(bus)`` until it ends or a stop
    signal comes; exit status."""
    log = logging.getLogger(f"parkwise.{service}")

    async def runner() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()

        def on_signal(sig: signal.Signals) -> None:
            if not stop.is_set():
                log.info("stopping", extra={"signal": sig.name})
                faulthandler.dump_traceback_later(STOP_DUMP_S)
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal, sig)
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
                await cancel_until_done(t)
            if task in done and not task.cancelled() and task.exception() is not None:
                raise task.exception()  # type: ignore[misc]
        finally:
            await bus.close()
            log.info("stopped")

    try:
        asyncio.run(runner())
    except Exception:
        log.exception("service failed")
        return 1
    finally:
        faulthandler.cancel_dump_traceback_later()
    return 0


async def _log_stats(service: Service, every_s: float, log: logging.Logger) -> None:
    while True:
        await asyncio.sleep(every_s)
        log.info("stats", extra=dict(service.stats()))


def run_service(
    name: str,
    settings: ServiceSettings,
    build: Callable[[Site, Bus], Service],
    *,
    bus_settings: BusSettings | None = None,
) -> int:
    """Run the service ``name`` built by ``build`` (see the module docstring); exit status."""
    configure_logging(name, settings.log_level)
    log = logging.getLogger(f"parkwise.{name}")
    try:
        site = load_site(resolve_site_path(settings.site))
    except (FileNotFoundError, SiteError) as exc:
        log.error("cannot load the site", extra={"site": settings.site, "error": str(exc)})
        return 2
    token_key = SiteKeys(site.id).alive(name, settings.instance)

    async def main(bus: Bus) -> None:
        service = build(site, bus)
        stats = asyncio.create_task(_log_stats(service, settings.stats_interval_s, log))
        try:
            await service.start()
            with bus.declare_token(token_key):
                await service.run()
        finally:
            stats.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await stats
            log.info("final stats", extra=dict(service.stats()))

    return serve(name, main, bus_settings or BusSettings())
