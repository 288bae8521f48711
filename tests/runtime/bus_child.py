"""Child-process programs for the ZenohBus integration tests (one client session each).

    python -m tests.runtime.bus_child <role> --connect tcp/127.0.0.1:PORT --key KEY [...]

Roles:

- ``publish``: wait for a subscriber of ``--key``, publish ``--count`` RssiReports with
  ``seq`` 0..count-1, print ``SENT <count>``, then stay up until stdin closes (closing the
  session earlier could discard messages still queued for sending).
- ``queryable``: answer queries on ``--key`` with a JSON echo (pid, key, params, payload);
  ``fail=1`` raises, ``refuse=1`` refuses.
- ``token``: hold a liveliness token on ``--key`` until killed.
- ``ticker``: publish an RssiReport every ``--period`` seconds forever, ``seq`` counting.
- ``leak``: open a bus with subscribers and return without closing it (the process must
  still exit).
- ``serve``: a service run by ``services.runtime.serve`` (which waits for the router if it
  is not up yet), holding a token on ``--key`` until SIGTERM; its exit status is serve's.
- ``serve-swallow``: a service that swallows the first cancellation at its stop and serves
  on (the stop must cancel it again);
- ``serve-stuck``: a service whose clean-up blocks for 1.5 s at its stop (the stack dump
  of a hung stop comes after 0.5 s).

Each prints ``READY`` once its declarations are made, and exits 0 when stdin closes.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time

import orjson

from services.runtime.bus.base import Bus, Query, QueryRefused
from services.runtime.bus.settings import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import RssiReading, RssiReport, encode


def report(seq: int) -> bytes:
    """A small, valid RSSI report with sequence number ``seq``."""
    return encode(
        RssiReport(
            station="obu-1",
            vehicle="car-1",
            seq=seq,
            ts_ms=int(time.time() * 1000),
            readings=(RssiReading(sensor="S01", rssi_dbm=-60.0),),
        )
    )


def say(line: str) -> None:
    """Tell the parent test something, one line on stdout."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


async def stdin_closed() -> None:
    """Return when the parent closes our stdin."""
    await asyncio.to_thread(sys.stdin.read)


async def run(args: argparse.Namespace) -> int:
    """Run one role."""
    settings = BusSettings(mode="client", connect=[args.connect], open_timeout_s=10)
    if args.role == "leak":
        leaked = await ZenohBus.open(settings)  # never closed, on purpose
        leaked.subscribe(args.key)
        leaked.watch_liveliness(args.key)
        say("READY")
        return 0
    async with await ZenohBus.open(settings) as bus:
        if args.role == "publish":
            if not await bus.wait_for_subscribers(args.key, timeout_s=10):
                say("NO-SUBSCRIBER")
                return 2
            say("READY")
            for seq in range(args.count):
                await bus.publish(args.key, report(seq))
            say(f"SENT {args.count}")
            await stdin_closed()
        elif args.role == "queryable":

            async def echo(query: Query) -> bytes:
                if query.params.get("fail") == "1":
                    raise RuntimeError("asked to fail")
                if query.params.get("refuse") == "1":
                    raise QueryRefused(b'{"reason":"refused"}')
                body = None if query.payload is None else query.payload.decode()
                return orjson.dumps(
                    {
                        "pid": os.getpid(),
                        "key": query.key,
                        "params": dict(query.params),
                        "payload": body,
                    }
                )

            bus.declare_queryable(args.key, echo)
            say("READY")
            await stdin_closed()
        elif args.role == "token":
            bus.declare_token(args.key)
            say("READY")
            await stdin_closed()
        elif args.role == "ticker":
            say("READY")
            ticking = asyncio.ensure_future(tick(bus, args.key, args.period))
            await stdin_closed()
            ticking.cancel()
    return 0


async def tick(bus: ZenohBus, key: str, period: float) -> None:
    """Publish a report every ``period`` seconds, seq counting from 0."""
    seq = 0
    while True:
        await bus.publish(key, report(seq))
        seq += 1
        await asyncio.sleep(period)


def serve_token(args: argparse.Namespace) -> int:
    """The ``serve`` role: a token held by a service that ``serve`` runs."""
    from services.runtime.logs import configure_logging
    from services.runtime.service import serve

    async def main(bus: Bus) -> None:
        with bus.declare_token(args.key):
            say("READY")
            await asyncio.Event().wait()

    configure_logging("child")
    settings = BusSettings(mode="client", connect=[args.connect], open_timeout_s=1)
    return serve("child", main, settings)


def serve_stuck(args: argparse.Namespace) -> int:
    """The ``serve-stuck`` role: a service whose clean-up blocks for a while at its stop."""
    from services.runtime import service
    from services.runtime.logs import configure_logging

    def stuck_in_cleanup() -> None:
        time.sleep(1.5)

    async def main(bus: Bus) -> None:
        try:
            say("READY")
            await asyncio.Event().wait()
        finally:
            stuck_in_cleanup()  # blocks the loop, as a hung undeclare would

    configure_logging("child")
    service.STOP_DUMP_S = 0.5
    settings = BusSettings(mode="client", connect=[args.connect], open_timeout_s=1)
    return service.serve("child", main, settings)


def serve_swallow(args: argparse.Namespace) -> int:
    """The ``serve-swallow`` role: a service that swallows the first cancellation of its
    stop, as Python 3.11's ``asyncio.wait_for`` does when the future it waits for completes
    just as the cancellation comes, and serves on."""
    from services.runtime.logs import configure_logging
    from services.runtime.service import serve

    async def main(bus: Bus) -> None:
        say("READY")
        swallowed = False
        while True:
            try:
                await asyncio.sleep(0.05)
            except asyncio.CancelledError:
                if swallowed:
                    raise
                swallowed = True
                say("SWALLOWED")

    configure_logging("child")
    settings = BusSettings(mode="client", connect=[args.connect], open_timeout_s=1)
    return serve("child", main, settings)


def main() -> int:
    """Parse the arguments and run the role."""
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "role",
        choices=[
            "publish",
            "queryable",
            "token",
            "ticker",
            "leak",
            "serve",
            "serve-stuck",
            "serve-swallow",
        ],
    )
    parser.add_argument("--connect", required=True)
    parser.add_argument("--key", required=True)
    parser.add_argument("--count", type=int, default=1000)
    parser.add_argument("--period", type=float, default=0.02)
    args = parser.parse_args()
    if args.role == "serve":
        return serve_token(args)
    if args.role == "serve-stuck":
        return serve_stuck(args)
    if args.role == "serve-swallow":
        return serve_swallow(args)
    return asyncio.run(run(args))


if __name__ == "__main__":
    sys.exit(main())
