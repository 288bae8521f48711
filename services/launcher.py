"""The local platform: every service as its own process, logs prefixed, one clean stop.

``parkwise run`` starts a Zenoh router (a Python session in router mode), the gateway,
the tracking service and a live simulated feed of the site, each as a child process
running a ``parkwise`` command. Their output is printed line by line behind the service's
name. Ctrl-C (or SIGTERM) stops them all in reverse order, each given a few seconds to
finish before it is killed. A service that dies on its own is reported with its exit
status, and the platform then stops: nothing is left half running.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from rich.console import Console
from rich.markup import escape

__all__ = ["Platform", "ServiceSpec", "platform_services"]

COLOURS = ["cyan", "magenta", "green", "yellow", "blue", "red"]


@dataclass(frozen=True)
class ServiceSpec:
    """A service of the platform: its name and its ``parkwise`` command line."""

    name: str
    args: tuple[str, ...]


def platform_services(
    site: str,
    endpoint: str,
    *,
    vehicles: int = 5,
    shards: int = 1,
    feed: bool = True,
    speed: float = 1.0,
    api_port: int = 8000,
) -> list[ServiceSpec]:
    """The processes of the local platform, in start order."""
    out = [
        ServiceSpec("router", ("router", "--listen", endpoint)),
        ServiceSpec("gateway", ("gateway", site, "--shards", str(shards))),
    ]
    for k in range(shards):
        out.append(
            ServiceSpec(
                f"tracking-{k}", ("tracking", site, "--shard", str(k), "--shards", str(shards))
            )
        )
    out.append(ServiceSpec("parking", ("parking", site)))
    out.append(ServiceSpec("api", ("api", "--site", site, "--port", str(api_port))))
    if feed:
        out.append(
            ServiceSpec("feed", ("feed", site, "--vehicles", str(vehicles), "--speed", str(speed)))
        )
    return out


@dataclass
class Platform:
    """Starts, watches and stops the service processes."""

    services: Sequence[ServiceSpec]
    endpoint: str
    console: Console = field(default_factory=lambda: Console(highlight=False))
    stop_timeout_s: float = 5.0
    env: dict[str, str] = field(default_factory=dict)  # on top of this process's environment
    router_restarts: int = 5  # a dead router is started again this many times a minute
    procs: dict[str, subprocess.Popen[str]] = field(default_factory=dict)
    _threads: list[threading.Thread] = field(default_factory=list)
    _stopping: bool = False

    def _pump(self, name: str, colour: str, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        width = max(len(s.name) for s in self.services)
        for line in proc.stdout:
            self.console.print(
                f"[{colour}]{name:<{width}}[/] | {escape(line.rstrip())}",
                markup=True,
                soft_wrap=True,
            )

    def _wait_for_router(self, timeout_s: float = 15.0) -> None:
        host, port = self.endpoint.split("/", 1)[1].rsplit(":", 1)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                socket.create_connection((host, int(port)), timeout=0.2).close()
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the router did not listen on {self.endpoint}") from None
                time.sleep(0.05)

    def _spawn(self, i: int, spec: ServiceSpec) -> None:
        env = {
            **os.environ,
            "PARKWISE_BUS_CONNECT": f'["{self.endpoint}"]',
            "PYTHONUNBUFFERED": "1",
            **self.env,
        }
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *spec.args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            start_new_session=True,
        )
        self.procs[spec.name] = proc
        t = threading.Thread(target=self._pump, args=(spec.name, COLOURS[i % 6], proc), daemon=True)
        t.start()
        self._threads.append(t)
        if spec.name == "router":
            self._wait_for_router()

    def start(self) -> None:
        for i, spec in enumerate(self.services):
            self._spawn(i, spec)

    def _restart_router(self, code: int, restarts: list[float]) -> bool:
        """A router that died is started again (the services reconnect by themselves),
        at most ``router_restarts`` times a minute; whether it was."""
        now = time.monotonic()
        restarts[:] = [t for t in restarts if now - t < 60.0]
        if len(restarts) >= self.router_restarts:
            return False
        restarts.append(now)
        self.console.print(
            f"[bold red]router exited with status {code}[/]: starting it again"
            " (the services reconnect by themselves)"
        )
        i, spec = next((i, s) for i, s in enumerate(self.services) if s.name == "router")
        try:
            self._spawn(i, spec)
        except RuntimeError as exc:
            self.console.print(f"[bold red]{exc}[/]")
            return False
        return True

    def watch(self, for_seconds: float | None = None) -> int:
        """Until a stop signal, a service's death or ``for_seconds``; the exit status."""
        stop = threading.Event()
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
        deadline = None if for_seconds is None else time.monotonic() + for_seconds
        status = 0
        router_restarts: list[float] = []
        try:
            while not stop.is_set():
                for name, proc in list(self.procs.items()):
                    code = proc.poll()
                    if code is None or (name == "feed" and code == 0):
                        continue
                    if name == "router" and self._restart_router(code, router_restarts):
                        continue
                    self.console.print(
                        f"[bold red]{name} exited with status {code}[/]: stopping the platform"
                    )
                    status = code or 1
                    stop.set()
                if deadline is not None and time.monotonic() >= deadline:
                    break
                stop.wait(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)
            self.stop()
        return status

    def stop(self) -> None:
        """SIGTERM every service in reverse order; kill whatever is still up after a while."""
        if self._stopping:
            return
        self._stopping = True
        for name in reversed(list(self.procs)):
            proc = self.procs[name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=self.stop_timeout_s)
                except subprocess.TimeoutExpired:
                    self.console.print(f"[red]{name} did not stop in time: killed[/]")
                    proc.kill()
                    proc.wait()
        for t in self._threads:
            t.join(timeout=2)
