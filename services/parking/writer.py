"""Write-behind to the database: writes queued in order, retried until the database takes them.

``submit(fn)`` queues ``fn(session)`` and returns at once with a future that becomes
``True`` once it is committed (``False`` if it can never be: a bug in the write, logged
and counted). One task writes: it takes every queued write (up to ``batch``) into one
transaction, in submission order, so a later write is never in the database before an
earlier one. When the database cannot be reached (a restart, a dropped connection) the
transaction is rolled back and retried with exponential backoff (``initial_backoff_s``
doubling up to ``max_backoff_s``), the queue keeps growing meanwhile, and once the
database is back everything it held is written. Connections are pre-pinged by the engine,
so the first write after a restart reconnects.

A write that fails for another reason (a constraint, a bug) is retried alone; if it fails
alone it is dropped with its error logged, and the others of its batch still go in.

A write that is a ``Mergeable`` (it has ``merge(later)``) absorbs the next writes of its
own type while it waits in the queue, so a burst, or everything held through an outage,
goes in as a few large statements rather than thousands of small ones.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from sqlalchemy import Engine
from sqlalchemy import exc as sa_exc
from sqlalchemy.orm import Session

__all__ = ["DbWriter", "Mergeable", "is_transient"]

log = logging.getLogger("parkwise.db")

Write = Callable[[Session], object]


@runtime_checkable
class Mergeable(Protocol):
    """A write that can take a later write of its type into itself (order kept)."""

    def __call__(self, session: Session) -> object: ...

    def merge(self, later: Mergeable) -> bool:
        """Absorb ``later`` (written as if both ran in order); False if it cannot."""
        ...


def is_transient(error: BaseException) -> bool:
    """Whether a database error is one to wait out (unreachable, connection lost)."""
    if isinstance(error, sa_exc.DBAPIError) and error.connection_invalidated:
        return True
    transient = (sa_exc.OperationalError, sa_exc.InterfaceError, sa_exc.TimeoutError, OSError)
    return isinstance(error, transient)


class DbWriter:
    """Ordered, batched, retried writes to one engine."""

    def __init__(
        self,
        engine: Engine,
        *,
        name: str = "db",
        batch: int = 500,
        initial_backoff_s: float = 0.1,
        max_backoff_s: float = 1.0,
    ) -> None:
        self.engine = engine
        self.name = name
        self.batch = batch
        self.initial_backoff_s = initial_backoff_s
        self.max_backoff_s = max_backoff_s
        self._queue: deque[tuple[Write, asyncio.Future[bool]]] = deque()
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self._inflight = 0  # writes at the front of the queue being written now
        self.merged = 0
        self.written = 0
        self.dropped = 0
        self.retries = 0
        self.outages = 0
        self.down_since: float | None = None  # monotonic time the database became unreachable
        self.last_error: str | None = None

    @property
    def backlog(self) -> int:
        """Writes queued and not yet committed."""
        return len(self._queue)

    def submit(self, fn: Write) -> asyncio.Future[bool]:
        """Queue a write; the future says whether it was committed."""
        loop = asyncio.get_running_loop()
        if len(self._queue) > self._inflight and isinstance(fn, Mergeable):
            last, last_future = self._queue[-1]
            if type(last) is type(fn) and isinstance(last, Mergeable) and last.merge(fn):
                self.merged += 1
                return last_future
        future: asyncio.Future[bool] = loop.create_future()
        self._queue.append((fn, future))
        if self._wake is None:
            self._wake = asyncio.Event()
        self._wake.set()
        if self._task is None or self._task.done():
            self._task = loop.create_task(self._run(), name=f"{self.name}-writer")
        return future

    async def flush(self) -> None:
        """Wait until everything submitted so far is committed (or dropped)."""
        if self._queue:
            await asyncio.shield(self._queue[-1][1])

    async def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued (for at most ``timeout_s``), then stop."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.flush(), timeout_s)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._queue:
            log.error("writes not committed at stop", extra={"writes": len(self._queue)})

    def stats(self) -> dict[str, object]:
        return {
            "backlog": self.backlog,
            "written": self.written,
            "merged": self.merged,
            "dropped": self.dropped,
            "retries": self.retries,
            "outages": self.outages,
            "down_s": None if self.down_since is None else time.monotonic() - self.down_since,
            "last_error": self.last_error,
        }

    async def _run(self) -> None:
        assert self._wake is not None
        backoff = self.initial_backoff_s
        while True:
            if not self._queue:
                self._wake.clear()
                await self._wake.wait()
                continue
            group = [self._queue[i] for i in range(min(self.batch, len(self._queue)))]
            self._inflight = len(group)
            try:
                await asyncio.to_thread(self._transaction, [fn for fn, _ in group])
            except Exception as error:
                failure = error if is_transient(error) else await self._one_by_one(group)
                if failure is not None:  # unreachable: everything is retried
                    self._inflight = 0  # merged into while it waits
                    self._unreachable(failure)
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, self.max_backoff_s)
                    continue
            else:
                self._done(group, True)
            self._inflight = 0
            backoff = self.initial_backoff_s
            if self.down_since is not None:
                log.info(
                    "database reachable again",
                    extra={"down_s": round(time.monotonic() - self.down_since, 3)},
                )
                self.down_since = None

    def _transaction(self, fns: list[Write]) -> None:
        with Session(self.engine) as session, session.begin():
            for fn in fns:
                fn(session)

    def _unreachable(self, error: BaseException) -> None:
        self.retries += 1
        self.last_error = str(error).splitlines()[0][:300]
        if self.down_since is None:
            self.down_since = time.monotonic()
            self.outages += 1
            log.warning(
                "database unreachable: holding writes and retrying",
                extra={"error": self.last_error, "backlog": len(self._queue)},
            )

    async def _one_by_one(
        self, group: list[tuple[Write, asyncio.Future[bool]]]
    ) -> BaseException | None:
        """Each write of a failed group alone; the error if the database went away."""
        for item in group:
            fn, _ = item
            try:
                await asyncio.to_thread(self._transaction, [fn])
            except Exception as error:
                if is_transient(error):
                    return error
                self.dropped += 1
                log.exception("a database write failed and was dropped")
                self._done([item], False)
            else:
                self._done([item], True)
        return None

    def _done(self, group: list[tuple[Write, asyncio.Future[bool]]], ok: bool) -> None:
        for item in group:
            if self._queue and self._queue[0] is item:  # groups are taken from the front
                self._queue.popleft()
            _, future = item
            if not future.done():
                future.set_result(ok)
            if ok:
                self.written += 1
