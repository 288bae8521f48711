"""Child processes for the fault scenarios: Parkwise commands and a router, with logs.

``ServiceProcess`` runs ``python -m services.cli <args>`` from the repository root in a
session of its own, its output in ``<logs>/<name>.log``; ``kill()`` is a SIGKILL (no
handler runs, nothing is withdrawn by the process itself), ``stop()`` a SIGTERM with a
SIGKILL after a timeout. ``start_router`` starts ``parkwise router`` on a loopback port
and returns once it accepts connections.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["ROOT", "ServiceProcess", "free_port", "port_open", "start_router", "wait_port"]

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_open(port: int) -> bool:
    """Whether something accepts TCP connections on ``127.0.0.1:port``."""
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


class ServiceProcess:
    """One ``python -m services.cli <args>`` child, its output in ``<logs>/<name>.log``."""

    def __init__(
        self,
        name: str,
        args: Sequence[str],
        logs: Path,
        env: Mapping[str, str] | None = None,
    ) -> None:
        self.name = name
        self.log_path = logs / f"{name}.log"
        with self.log_path.open("ab") as log:
            self.popen = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *args],
                cwd=ROOT,
                env=None if env is None else dict(env),
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    @property
    def running(self) -> bool:
        """Whether it has not exited."""
        return self.popen.poll() is None

    def tail(self, chars: int = 3000) -> str:
        """The end of its log, for failure messages."""
        return self.log_path.read_text(errors="replace")[-chars:]

    def kill(self) -> None:
        """SIGKILL, and reap it."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGKILL)
        self.popen.wait()

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL if it is still up after ``timeout_s``; its exit status."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                return self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.popen.wait()


def wait_port(port: int, proc: ServiceProcess, timeout_s: float = 20.0) -> float:
    """Until ``proc`` accepts connections on ``port``; the ``time.monotonic()`` then."""
    deadline = time.monotonic() + timeout_s
    while not port_open(port):
        if not proc.running:
            raise RuntimeError(f"{proc.name} exited: {proc.tail()}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{proc.name} did not listen on port {port}")
        time.sleep(0.01)
    return time.monotonic()


def start_router(
    logs: Path,
    port: int | None = None,
    *,
    name: str = "router",
    env: Mapping[str, str] | None = None,
    timeout_s: float = 20.0,
) -> tuple[ServiceProcess, str]:
    """``parkwise router`` on ``port`` (a free one by default), once it accepts
    connections; the process and its endpoint."""
    port = free_port() if port is None else port
    endpoint = f"tcp/127.0.0.1:{port}"
    router = ServiceProcess(name, ["router", "--listen", endpoint], logs, env)
    wait_port(port, router, timeout_s)
    return router, endpoint
