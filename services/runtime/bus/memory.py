"""In-memory bus: the ``Bus`` contract without sockets, for unit tests of services.

A ``MemoryNetwork`` plays the role of the Zenoh network; each ``MemoryBus`` attached to
it plays one session (one process). A ``MemoryBus()`` made without a network gets a
private one. Everything runs on the caller's event loop:

- ``publish`` delivers at once into every matching subscription's queue (subscriptions
  of the publishing bus too, unless they were made with ``local=False``), so a test can
  assert right after ``await bus.publish(...)``;
- ``query`` runs the handler of every matching queryable concurrently as tasks and waits
  for them up to ``timeout_s``; late handlers are cancelled;
- liveliness is reference counted per key, like Zenoh's: a watch sees a key go alive
  when its first token appears and dead when its last token is closed or its bus is
  closed (which is what a crashed process looks like).

Matching uses ``intersects`` from ``base``, the same rule Zenoh applies, and keys are
checked with the same grammar as ``ZenohBus``, so a test that passes here does not fail
on Zenoh for a malformed key.
"""

from __future__ import annotations

import asyncio
import itertools
from collections import Counter
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from .base import (
    BusClosed,
    LivelinessEvent,
    Query,
    Queryable,
    QueryHandler,
    QueryTimeout,
    Reply,
    Sample,
    Subscription,
    Token,
    answer,
    check_key,
    check_key_expr,
    intersects,
    parse_selector,
    poll_until,
)

__all__ = ["MemoryBus", "MemoryNetwork"]

DEFAULT_QUEUE_SIZE = 1024
DEFAULT_QUERY_TIMEOUT_S = 3.0


@dataclass(eq=False, slots=True)
class _Sub:
    owner: MemoryBus
    subscription: Subscription[Sample]
    local: bool


@dataclass(eq=False, slots=True)
class _Queryable:
    owner: MemoryBus
    key_expr: str
    handler: QueryHandler


@dataclass(eq=False, slots=True)
class _Watch:
    owner: MemoryBus
    subscription: Subscription[LivelinessEvent]


class MemoryNetwork:
    """What connects ``MemoryBus`` sessions: subscriptions, queryables and tokens."""

    def __init__(self) -> None:
        self._subs: list[_Sub] = []
        self._queryables: list[_Queryable] = []
        self._watches: list[_Watch] = []
        self._tokens: Counter[str] = Counter()

    def bus(
        self,
        *,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        query_timeout_s: float = DEFAULT_QUERY_TIMEOUT_S,
    ) -> MemoryBus:
        """A new session on this network."""
        return MemoryBus(self, queue_size=queue_size, query_timeout_s=query_timeout_s)

    def _publish(self, sender: MemoryBus, key: str, payload: bytes) -> None:
        sample = Sample(key, payload)
        for sub in list(self._subs):
            if (sub.local or sub.owner is not sender) and intersects(
                sub.subscription.key_expr, key
            ):
                sub.subscription.deliver(sample)

    def _token_up(self, key: str) -> None:
        self._tokens[key] += 1
        if self._tokens[key] == 1:
            self._notify(key, alive=True)

    def _token_down(self, key: str) -> None:
        self._tokens[key] -= 1
        if self._tokens[key] <= 0:
            del self._tokens[key]
            self._notify(key, alive=False)

    def _notify(self, key: str, *, alive: bool) -> None:
        for watch in list(self._watches):
            if intersects(watch.subscription.key_expr, key):
                watch.subscription.deliver(LivelinessEvent(key, alive))


class MemoryBus:
    """One in-memory session; see the module docstring."""

    def __init__(
        self,
        network: MemoryNetwork | None = None,
        *,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        query_timeout_s: float = DEFAULT_QUERY_TIMEOUT_S,
    ) -> None:
        self.network = network if network is not None else MemoryNetwork()
        self.queue_size = queue_size
        self.query_timeout_s = query_timeout_s
        self._closed = False
        self._subs: set[Subscription[Sample] | Subscription[LivelinessEvent]] = set()
        self._declarations: set[Token | Queryable] = set()
        self._tasks: set[asyncio.Task[list[Reply]]] = set()

    @property
    def closed(self) -> bool:
        """Whether the bus is closed."""
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosed("the bus is closed")

    async def publish(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        """Deliver ``payload`` to every matching subscription now."""
        self._check_open()
        check_key(key)
        self.network._publish(self, key, bytes(payload))

    def subscribe(
        self, key_expr: str, *, queue_size: int | None = None, local: bool = True
    ) -> Subscription[Sample]:
        """Receive every publication matching ``key_expr``."""
        self._check_open()
        check_key_expr(key_expr)
        entry: _Sub

        def on_close() -> None:
            self.network._subs.remove(entry)
            self._subs.discard(subscription)

        size = self.queue_size if queue_size is None else queue_size
        subscription: Subscription[Sample] = Subscription(key_expr, size, on_close)
        entry = _Sub(self, subscription, local)
        self.network._subs.append(entry)
        self._subs.add(subscription)
        return subscription

    async def query(
        self, selector: str, payload: bytes | None = None, *, timeout_s: float | None = None
    ) -> list[Reply]:
        """Run every matching queryable's handler; see ``base`` for the outcomes."""
        self._check_open()
        key_expr, params = parse_selector(selector)
        check_key_expr(key_expr)
        timeout = self.query_timeout_s if timeout_s is None else timeout_s
        query = Query(key_expr, params, None if payload is None else bytes(payload))
        matching = [q for q in self.network._queryables if intersects(q.key_expr, key_expr)]
        if not matching:
            return []
        tasks = [asyncio.ensure_future(answer(q.handler, query)) for q in matching]
        for task in tasks:
            task.add_done_callback(self._tasks.discard)
        self._tasks.update(tasks)
        _, pending = await asyncio.wait(tasks, timeout=timeout)
        for task in pending:
            task.cancel()
        replies = list(
            itertools.chain.from_iterable(
                t.result() for t in tasks if t not in pending and not t.cancelled()
            )
        )
        if pending and not replies:
            raise QueryTimeout(f"no reply to {selector!r} within {timeout} s")
        return replies

    def declare_queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        """Answer queries matching ``key_expr`` with ``handler``."""
        self._check_open()
        check_key_expr(key_expr)
        entry = _Queryable(self, key_expr, handler)

        def on_close() -> None:
            self.network._queryables.remove(entry)
            self._declarations.discard(queryable)

        queryable = Queryable(key_expr, on_close)
        self.network._queryables.append(entry)
        self._declarations.add(queryable)
        return queryable

    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token on ``key``."""
        self._check_open()
        check_key(key)

        def on_close() -> None:
            self._declarations.discard(token)
            self.network._token_down(key)

        token = Token(key, on_close)
        self._declarations.add(token)
        self.network._token_up(key)
        return token

    def watch_liveliness(
        self, key_expr: str, *, history: bool = True, queue_size: int | None = None
    ) -> Subscription[LivelinessEvent]:
        """Follow tokens matching ``key_expr`` (existing ones first when ``history``)."""
        self._check_open()
        check_key_expr(key_expr)
        entry: _Watch

        def on_close() -> None:
            self.network._watches.remove(entry)
            self._subs.discard(subscription)

        subscription: Subscription[LivelinessEvent] = Subscription(key_expr, queue_size, on_close)
        entry = _Watch(self, subscription)
        if history:
            for key in list(self.network._tokens):
                if intersects(key_expr, key):
                    subscription.deliver(LivelinessEvent(key, True))
        self.network._watches.append(entry)
        self._subs.add(subscription)
        return subscription

    async def wait_for_subscribers(self, key: str, *, timeout_s: float) -> bool:
        """Wait until a subscription (of any bus on the network) matches ``key``."""
        self._check_open()
        check_key(key)
        return await poll_until(
            lambda: any(
                (s.local or s.owner is not self) and intersects(s.subscription.key_expr, key)
                for s in self.network._subs
            ),
            timeout_s,
        )

    async def wait_for_queryables(self, key_expr: str, *, timeout_s: float) -> bool:
        """Wait until a queryable (of any bus on the network) matches ``key_expr``."""
        self._check_open()
        check_key_expr(key_expr)
        return await poll_until(
            lambda: any(intersects(q.key_expr, key_expr) for q in self.network._queryables),
            timeout_s,
        )

    async def close(self) -> None:
        """Close every subscription, queryable and token, then the bus."""
        if self._closed:
            return
        self._closed = True
        for subscription in list(self._subs):
            subscription.close()
        for declaration in list(self._declarations):
            declaration.close()
        for task in list(self._tasks):
            task.cancel()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()
