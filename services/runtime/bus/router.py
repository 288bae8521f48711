"""A Zenoh router in Python: the local platform's bus endpoint, no ``zenohd`` needed.

A Python session opened in ``mode: "router"`` routes for the client sessions of the
other processes on the machine (and can link to other routers with ``--connect``).
Multicast scouting stays off unless asked for: clients connect to the explicit
endpoint.

    python -m services.runtime.bus.router --listen tcp/127.0.0.1:7447

stops cleanly (the session is closed, exit status 0) on SIGINT or SIGTERM. The signals
are blocked before the session is opened, so Zenoh's threads inherit the mask, and the
main thread takes them with ``sigwait``: no Python signal handler races the session.
``run_router(..., stop=event)`` runs it in-process until ``event`` is set instead.

Restarted on the same port after a crash, it needs nothing from before: the clients dial
again by themselves and re-declare their subscribers, queryables and tokens (within a
second of it listening, ``services.runtime.bus.settings``). It announces the lease of
``BusSettings`` (3 s), so a router that hangs without closing its connections is given
up by its clients about 3 s later.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh
from pydantic import ValidationError

from .base import BusConnectError, BusError
from .settings import BusSettings

__all__ = ["DEFAULT_LISTEN", "main", "run_router"]

logger = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def run_router(
    listen: Sequence[str],
    *,
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    auth_dictionary_file: Path | None = None,
    stop: threading.Event | None = None,
    on_ready: Callable[[Any], None] | None = None,
) -> None:
    """Route until ``stop`` is set, or (main thread, no ``stop``) until SIGINT/SIGTERM."""
    settings = BusSettings(
        mode="router",
        listen=list(listen),
        connect=list(connect),
        multicast_scouting=multicast_scouting,
        auth_dictionary_file=auth_dictionary_file,
    )
    config = settings.to_zenoh_config()
    if stop is None:
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        session: Any = zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusConnectError(f"cannot start a router listening on {list(listen)}: {exc}") from exc
    try:
        logger.info("router %s listening on %s", session.zid(), ", ".join(listen))
        if on_ready is not None:
            on_ready(session)
        if stop is None:
            received = signal.sigwait(STOP_SIGNALS)
            logger.info("router stopping on %s", signal.Signals(received).name)
        else:
            stop.wait()
    finally:
        session.close()
    logger.info("router stopped")


def start_logging(level: str) -> None:
    """A router process's logs: Python's and Zenoh's own (``RUST_LOG``)."""
    logging.basicConfig(level=level.upper(), format="%(asctime)s router %(levelname)s %(message)s")
    init_log: Any = zenoh.try_init_log_from_env
    init_log()


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: parse arguments, run the router, return the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m services.runtime.bus.router", description="Parkwise Zenoh router"
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN})",
    )
    parser.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="another router"
    )
    parser.add_argument("--multicast-scouting", action="store_true")
    parser.add_argument("--auth-dictionary-file", type=Path, default=None)
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    start_logging(args.log_level)
    try:
        run_router(
            args.listen or [DEFAULT_LISTEN],
            connect=args.connect,
            multicast_scouting=args.multicast_scouting,
            auth_dictionary_file=args.auth_dictionary_file,
        )
    except (BusError, ValidationError) as exc:
        logger.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
