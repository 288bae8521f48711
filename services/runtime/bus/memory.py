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
from typing import Generic, TypeVar

from .base import (
    BaseBus,
    LivelinessEvent,
    Query,
    Queryable,
    QueryHandler,
    Reply,
    Sample,
    SubscriberWatch,
    Subscription,
    Token,
    answer,
    check_key,
    intersects,
    poll_until,
)

__all__ = ["MemoryBus", "MemoryNetwork"]

DEFAULT_QUEUE_SIZE = 1024
DEFAULT_QUERY_TIMEOUT_S = 3.0

T = TypeVar("T")


@dataclass(eq=False, slots=True)
class _Sub(Generic[T]):
    """A subscription as the network lists it: publications (``T`` a ``Sample``) reach it
    from its own bus only if ``local``; liveliness watches are always local."""

    owner: MemoryBus
    subscription: Subscription[T]
    local: bool = True


class MemoryNetwork:
    """What connects ``MemoryBus`` sessions: subscriptions, queryables and tokens."""

    def __init__(self) -> None:
        self._subs: list[_Sub[Sample]] = []
        self._queryables: dict[Queryable, QueryHandler] = {}
        self._watches: list[_Sub[LivelinessEvent]] = []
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


class MemoryBus(BaseBus):
    """One in-memory session; see the module docstring."""

    def __init__(
        self,
        network: MemoryNetwork | None = None,
        *,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        query_timeout_s: float = DEFAULT_QUERY_TIMEOUT_S,
    ) -> None:
        super().__init__(queue_size=queue_size, query_timeout_s=query_timeout_s)
        self.network = network if network is not None else MemoryNetwork()

    async def publish(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        """Deliver ``payload`` to every matching subscription now."""
        self._check_open()
        check_key(key)
        self.network._publish(self, key, bytes(payload))

    def _listed(
        self, entries: list[_Sub[T]], key_expr: str, maxsize: int | None, *, local: bool = True
    ) -> Subscription[T]:
        """A subscription of this bus, in the network's ``entries`` until it is closed."""
        entry: _Sub[T]
        subscription: Subscription[T] = self._subscription(
            key_expr, maxsize, lambda: entries.remove(entry)
        )
        entry = _Sub(self, subscription, local)
        entries.append(entry)
        return subscription

    def _subscribe(self, key_expr: str, maxsize: int, local: bool) -> Subscription[Sample]:
        return self._listed(self.network._subs, key_expr, maxsize, local=local)

    async def _query(
        self, selector: str, query: Query, timeout_s: float
    ) -> tuple[list[Reply], bool]:
        """Run every matching queryable's handler concurrently; cancel the late ones."""
        matching = [
            handler
            for queryable, handler in self.network._queryables.items()
            if intersects(queryable.key_expr, query.key)
        ]
        if not matching:
            return [], False
        tasks = [asyncio.ensure_future(answer(handler, query)) for handler in matching]
        for task in tasks:
            task.add_done_callback(self._tasks.discard)
        self._tasks.update(tasks)
        _, pending = await asyncio.wait(tasks, timeout=timeout_s)
        for task in pending:
            task.cancel()
        replies = list(
            itertools.chain.from_iterable(
                t.result() for t in tasks if t not in pending and not t.cancelled()
            )
        )
        return replies, bool(pending)

    def _declare_queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        queryables = self.network._queryables
        queryable = self._declaration(Queryable, key_expr, lambda: queryables.pop(queryable))
        queryables[queryable] = handler
        return queryable

    def _declare_token(self, key: str) -> Token:
        token = self._declaration(Token, key, lambda: self.network._token_down(key))
        self.network._token_up(key)
        return token

    def _watch_liveliness(
        self, key_expr: str, history: bool, maxsize: int | None
    ) -> Subscription[LivelinessEvent]:
        subscription: Subscription[LivelinessEvent] = self._listed(
            self.network._watches, key_expr, maxsize
        )
        if history:
            for key in list(self.network._tokens):
                if intersects(key_expr, key):
                    subscription.deliver(LivelinessEvent(key, True))
        return subscription

    async def _wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        """Any subscription of any bus on the network that ``key`` would reach."""
        return await poll_until(
            lambda: any(
                (s.local or s.owner is not self) and intersects(s.subscription.key_expr, key)
                for s in self.network._subs
            ),
            timeout_s,
        )

    def _watch_subscribers(self, key_expr: str) -> SubscriberWatch:
        """Any subscription of another bus on the network that intersects ``key_expr``."""

        def matching() -> bool:
            return any(
                s.owner is not self and intersects(s.subscription.key_expr, key_expr)
                for s in self.network._subs
            )

        watch = self._declaration(SubscriberWatch, key_expr, lambda: None)
        watch.follow(matching)
        return watch

    async def _wait_for_queryables(self, key_expr: str, timeout_s: float) -> bool:
        """Any queryable of any bus on the network."""
        return await poll_until(
            lambda: any(intersects(q.key_expr, key_expr) for q in self.network._queryables),
            timeout_s,
        )
