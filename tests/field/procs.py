"""Child processes for the tests that run Parkwise commands over real Zenoh.

``Proc`` runs ``python -m <module> ...`` from the repository root with its stdout and
stderr in log files, a clean environment (no ``PARKWISE_BUS_*`` from the caller, only
what the test gives) and helpers to wait, stop with SIGTERM and read the last JSON line.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import orjson
import pytest

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 20.0


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The caller's environment without bus settings, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARKWISE_BUS_")}
    env["COLUMNS"] = "100"
    env.update(extra or {})
    return env


class Proc:
    """A child process with its output in ``<logs>/<name>.out`` and ``.err``."""

    def __init__(
        self, name: str, args: list[str], logs: Path, env: Mapping[str, str] | None = None
    ) -> None:
        self.name = name
        self.out = logs / f"{name}.out"
        self.err = logs / f"{name}.err"
        with self.out.open("wb") as out, self.err.open("wb") as err:
            self.popen = subprocess.Popen(
                [sys.executable, "-m", *args],
                cwd=ROOT,
                env=child_env(env),
                stdout=out,
                stderr=err,
            )

    def tail(self) -> str:
        """The end of its stderr, for failure messages."""
        return self.err.read_text(errors="replace")[-2000:]

    def wait(self, timeout_s: float = WAIT_S) -> int:
        """Its exit status; fails the test if it does not exit in time."""
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.name} did not exit: {self.tail()}")

    def stop(self) -> int:
        """SIGTERM (if still running), then its exit status."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
        return self.wait(10)

    def kill(self) -> None:
        """Kill it if it is still running (a finalizer, after a failure)."""
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()

    def last_json(self) -> dict[str, object]:
        """The last line of its stdout, parsed."""
        lines = self.out.read_text().strip().splitlines()
        assert lines, f"{self.name} printed nothing: {self.tail()}"
        value = orjson.loads(lines[-1])
        assert isinstance(value, dict)
        return value

    def wait_listening(self, port: int, timeout_s: float = WAIT_S) -> None:
        """Block until something accepts connections on ``127.0.0.1:port``."""
        deadline = time.monotonic() + timeout_s
        while True:
            with socket.socket() as s:
                s.settimeout(0.2)
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return
            assert self.popen.poll() is None, f"{self.name} exited: {self.tail()}"
            assert time.monotonic() < deadline, f"{self.name} did not listen on {port}"
            time.sleep(0.02)
