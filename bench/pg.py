"""A PostgreSQL server of its own for the fault scenarios, to stop and start at will.

The machine's PostgreSQL serves every test; restarting it would disturb them. A
``PrivatePostgres`` is a real PostgreSQL (the machine's binaries) in a temporary data
directory on a free loopback port: ``start()``, ``stop(mode)`` (``fast`` is a clean
shutdown, ``immediate`` a crash: no checkpoint, recovery from the WAL at the next start),
``restart()``. Run as root, the server runs as the ``postgres`` user (PostgreSQL refuses
root). ``url`` is a SQLAlchemy URL with trust authentication.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Literal, Self

from bench.procs import free_port, port_open

__all__ = ["PostgresUnavailableError", "PrivatePostgres", "find_bindir"]


class PostgresUnavailableError(RuntimeError):
    """No PostgreSQL server binaries on this machine, or the server would not start."""


def find_bindir() -> Path:
    """The directory of ``initdb`` and ``pg_ctl`` (Debian's newest, else on PATH)."""
    for candidate in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if Path(candidate, "initdb").is_file() and Path(candidate, "pg_ctl").is_file():
            return Path(candidate)
    initdb = shutil.which("initdb")
    if initdb and shutil.which("pg_ctl"):
        return Path(initdb).parent
    raise PostgresUnavailableError("no initdb / pg_ctl found (install postgresql)")


class PrivatePostgres:
    """A throwaway PostgreSQL cluster on ``127.0.0.1:<port>``."""

    def __init__(self, root: Path | None = None, port: int | None = None) -> None:
        """``root`` (a new temporary directory by default) must be reachable by the
        ``postgres`` user when run as root: not under a private directory."""
        self.bindir = find_bindir()
        self.port = free_port() if port is None else port
        self._tmp = None if root is not None else tempfile.mkdtemp(prefix="parkwise-pg-")
        self.root = Path(root or self._tmp or ".")
        self.data = self.root / "data"
        self.log = self.root / "postgres.log"
        self._user = "postgres" if os.geteuid() == 0 else None
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        cmd = [str(self.bindir / args[0]), *args[1:]]
        if self._user is not None:
            cmd = ["runuser", "-u", self._user, "--", *cmd]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if check and result.returncode != 0:
            raise PostgresUnavailableError(f"{args[0]} failed: {result.stderr.strip()[-800:]}")
        return result

    def init(self) -> None:
        """Create the cluster (trust authentication, superuser ``postgres``)."""
        self.root.mkdir(parents=True, exist_ok=True)
        if self._user is not None:
            pw = pwd.getpwnam(self._user)
            os.chown(self.root, pw.pw_uid, pw.pw_gid)
        self._run("initdb", "-D", str(self.data), "-A", "trust", "-U", "postgres", "-E", "UTF8")

    def start(self, timeout_s: float = 30.0) -> float:
        """Start the server; the ``time.monotonic()`` once it accepts connections."""
        opts = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", opts, "-w", "start")
        deadline = time.monotonic() + timeout_s
        while not port_open(self.port):
            if time.monotonic() > deadline:
                raise PostgresUnavailableError(f"postgres did not listen: {self.tail()}")
            time.sleep(0.02)
        return time.monotonic()

    def stop(self, mode: Literal["fast", "immediate"] = "fast") -> float:
        """Stop the server; the ``time.monotonic()`` once it is down."""
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "stop", check=False)
        return time.monotonic()

    def tail(self, chars: int = 2000) -> str:
        """The end of the server's log."""
        with contextlib.suppress(OSError):
            return self.log.read_text(errors="replace")[-chars:]
        return ""

    def __enter__(self) -> Self:
        self.init()
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop("immediate")
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
