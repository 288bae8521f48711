"""The deployed Zenoh router configuration (``deploy/zenoh/router.json5``), in Python.

``load_router_config(path)`` reads the JSON5 file with ``zenoh.Config.from_file`` (the
same file ``zenohd -c`` takes in the container) and can override what differs on a
developer's machine or in a test: the listen endpoints and the path of the credentials
file (``transport/auth/usrpwd/dictionary_file``). A relative ``dictionary_file`` is taken
relative to the config file, so the shipped pair works from any working directory.

``python -m services.runtime.bus.router_config --config deploy/zenoh/router.json5 --listen
tcp/127.0.0.1:7447`` runs a router with it until SIGINT or SIGTERM (exit status 0),
the way ``services.runtime.bus.router`` does: the signals are blocked before the session opens
so that Zenoh's threads inherit the mask, and the main thread takes them with
``sigwait``.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from .router import STOP_SIGNALS, start_logging

__all__ = ["DEFAULT_ROUTER_CONFIG", "RouterConfigError", "load_router_config", "main"]

logger = logging.getLogger(__name__)

DEFAULT_ROUTER_CONFIG = Path(__file__).resolve().parents[3] / "deploy" / "zenoh" / "router.json5"
_DICTIONARY = "transport/auth/usrpwd/dictionary_file"


class RouterConfigError(ValueError):
    """The router configuration cannot be read, or Zenoh refuses it or an override."""


def _get(config: Any, key: str) -> Any:
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def load_router_config(
    path: str | Path = DEFAULT_ROUTER_CONFIG,
    *,
    listen: Sequence[str] | None = None,
    dictionary_file: str | Path | None = None,
) -> Any:
    """A ``zenoh.Config`` from the JSON5 file, with the listen endpoints and the
    credentials file optionally replaced; ``RouterConfigError`` if anything is refused."""
    source = Path(path)
    try:
        config = zenoh.Config.from_file(str(source))
    except (zenoh.ZError, OSError) as exc:
        raise RouterConfigError(f"{source}: {exc}") from exc
    configured = _get(config, _DICTIONARY)
    if dictionary_file is None and isinstance(configured, str) and configured:
        dictionary_file = Path(configured)
        if not dictionary_file.is_absolute():
            dictionary_file = source.resolve().parent / dictionary_file
    if dictionary_file is not None:
        if not Path(dictionary_file).is_file():
            raise RouterConfigError(
                f"no credentials file {dictionary_file}: give its path (--dictionary-file)"
            )
        _insert(config, _DICTIONARY, str(dictionary_file))
    if listen is not None:
        _insert(config, "listen/endpoints", list(listen))
    return config


def _insert(config: Any, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise RouterConfigError(f"zenoh refused {key} = {value!r}: {exc}") from exc


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run a router with the deployed configuration until stopped."""
    parser = argparse.ArgumentParser(
        prog="python -m services.runtime.bus.router_config",
        description="A Zenoh router with the deployed configuration (auth and ACL)",
    )
    parser.add_argument("--config", type=Path, default=DEFAULT_ROUTER_CONFIG)
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="replaces the file's endpoints"
    )
    parser.add_argument(
        "--dictionary-file", type=Path, default=None, help="replaces the credentials file"
    )
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    start_logging(args.log_level)
    try:
        config = load_router_config(
            args.config, listen=args.listen, dictionary_file=args.dictionary_file
        )
    except RouterConfigError as exc:
        logger.error("%s", exc)
        return 2
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        session: Any = zenoh.open(config)
    except zenoh.ZError as exc:
        logger.error("cannot start the router: %s", exc)
        return 1
    try:
        logger.info("router %s listening with %s", session.zid(), args.config)
        received = signal.sigwait(STOP_SIGNALS)
        logger.info("router stopping on %s", signal.Signals(received).name)
    finally:
        session.close()
    logger.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
