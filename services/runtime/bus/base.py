"""The bus port: one ``Bus`` protocol, the values that cross it, and its errors.

Services talk to each other only through a ``Bus`` (httpx's transport idea): ``ZenohBus``
in production and integration tests, ``MemoryBus`` in unit tests. Both take and return the
same plain values, and both refuse the same malformed key expressions, so a service
cannot tell them apart except by speed.

The contract, for every implementation:

- ``await publish(key, payload)``: ``key`` is concrete (no wildcard). ``reliable=True``
  (the default) applies back-pressure rather than losing a message; ``reliable=False``
  may drop under congestion, for latest-value streams.
- ``subscribe(key_expr)`` returns a ``Subscription[Sample]``: an async iterator over a
  bounded queue. When the consumer lags and the queue is full, the OLDEST sample is
  dropped and counted in ``subscription.dropped``; the producer is never blocked.
  Wildcards follow Zenoh: ``*`` is exactly one chunk, ``**`` zero or more, ``$*`` any
  part of a chunk. A bus's own publications reach its own matching subscriptions (as in
  Zenoh); ``local=False`` subscribes to other sessions only.
- ``await query(selector)`` returns every reply that arrived before all matching
  queryables finished or ``timeout_s`` passed: ``[]`` when nothing matches, a partial
  list on a timeout after some replies, and ``QueryTimeout`` when the timeout passed
  with no reply at all.
- ``declare_queryable(key_expr, handler)``: ``handler(Query)`` is awaited on the bus's
  event loop and returns the payload of one reply (sent on the query's key expression) or
  a sequence of ``Sample`` (one reply each, keys must intersect the query). An exception
  becomes an error reply (``QueryRefused(payload)`` sets its payload exactly) and never
  reaches the bus.
- ``declare_token(key)`` / ``watch_liveliness(key_expr)``: a token is alive until it is
  closed or its bus (its process) goes away; a watch yields ``LivelinessEvent(key,
  alive)``, existing tokens first when ``history=True``. Tokens are counted per key: a
  key is alive from its first token to the withdrawal of its last. A watch's queue is
  unbounded unless ``queue_size`` is given (every event matters, and they are few).
- ``wait_for_subscribers`` / ``wait_for_queryables``: declarations propagate
  asynchronously in Zenoh, so a publication right after a remote ``subscribe()`` can be
  lost. These wait until a matching subscriber (queryable) is known to this bus.
- ``await close()`` (or ``async with``) closes every subscription, queryable and token;
  afterwards every call raises ``BusClosed`` and iterators stop.

Errors::

    BusError                   anything the bus refuses or cannot do
     +-- BusClosed             the bus (or the subscription, queryable, token) is closed
     +-- BusConfigError        settings that cannot make a session (also a ValueError)
     +-- BusConnectError       the session cannot be opened: no router, refused credentials
     +-- KeyExprError          a malformed key expression or selector (also a ValueError)
     +-- QueryTimeout          no reply at all within the timeout (also a TimeoutError)
     +-- QueryFailed           ``Reply.unwrap()`` on an error reply
     +-- QueryRefused          raised by a queryable handler to send an error reply

Foreign exceptions (``zenoh.ZError``) are translated at the boundary with
``raise BusError(...) from exc``. ``BusSettings`` refuses nonsense at construction with
pydantic's ``ValidationError`` (a ``ValueError``), before any bus exists.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from types import TracebackType
from typing import Any, Generic, NamedTuple, Protocol, Self, TypeVar

__all__ = [
    "BaseBus",
    "Bus",
    "BusClosed",
    "BusConfigError",
    "BusConnectError",
    "BusError",
    "KeyExprError",
    "LivelinessEvent",
    "Query",
    "QueryFailed",
    "QueryHandler",
    "QueryRefused",
    "QueryTimeout",
    "Queryable",
    "Reply",
    "Sample",
    "SubscriberWatch",
    "Subscription",
    "Token",
    "answer",
    "check_key",
    "check_key_expr",
    "intersects",
    "parse_selector",
    "poll_until",
]

logger = logging.getLogger(__name__)

T = TypeVar("T")
D = TypeVar("D", "Token", "Queryable", "SubscriberWatch")


# --- errors -----------------------------------------------------------------------------


class BusError(Exception):
    """Base of every error the bus raises."""


class BusClosed(BusError):  # noqa: N818 (httpx-style names)
    """The bus, or one of its subscriptions, queryables or tokens, is closed."""


class BusConfigError(BusError, ValueError):
    """Bus settings that cannot make a working session."""


class BusConnectError(BusError):
    """A session cannot be opened: the endpoint is unreachable or refuses the credentials."""


class KeyExprError(BusError, ValueError):
    """A malformed key expression or selector."""


class QueryTimeout(BusError, TimeoutError):  # noqa: N818 (httpx-style names)
    """A query's timeout passed with no reply at all."""


class QueryFailed(BusError):  # noqa: N818 (httpx-style names)
    """An error reply was unwrapped; ``reply`` is the reply."""

    def __init__(self, reply: Reply) -> None:
        super().__init__(reply.payload.decode("utf-8", "replace"))
        self.reply = reply


class QueryRefused(BusError):  # noqa: N818 (httpx-style names)
    """Raised by a queryable handler: the query gets an error reply with ``payload``."""

    def __init__(self, payload: bytes | str) -> None:
        self.payload = payload.encode() if isinstance(payload, str) else bytes(payload)
        super().__init__(self.payload.decode("utf-8", "replace"))


# --- values -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Sample:
    """One received publication (or one reply a queryable handler returns)."""

    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Reply:
    """One reply to a query: ``ok`` with its key, or an error (``key`` is None)."""

    key: str | None
    payload: bytes
    ok: bool = True

    @property
    def error(self) -> bool:
        """Whether this is an error reply."""
        return not self.ok

    def unwrap(self) -> bytes:
        """The payload of an ok reply; ``QueryFailed`` for an error reply."""
        if not self.ok:
            raise QueryFailed(self)
        return self.payload


@dataclass(frozen=True, slots=True)
class Query:
    """A query as a queryable handler sees it."""

    key: str
    params: Mapping[str, str] = field(default_factory=dict)
    payload: bytes | None = None


class LivelinessEvent(NamedTuple):
    """A token appeared (``alive``) or went away."""

    key: str
    alive: bool


QueryHandler = Callable[[Query], Awaitable[bytes | Sequence[Sample]]]


# --- key expressions (Zenoh's grammar, canonical form) ------------------------------------


def check_key_expr(expr: str) -> str:
    """Return ``expr`` if it is a canonical Zenoh key expression, else raise KeyExprError."""
    if not isinstance(expr, str) or not expr:
        raise KeyExprError(f"key expression must be a non-empty str, got {expr!r}")
    for bad in "#?":
        if bad in expr:
            raise KeyExprError(f"{expr!r}: {bad!r} is forbidden in a key expression")
    chunks = expr.split("/")
    previous = ""
    for chunk in chunks:
        if not chunk:
            raise KeyExprError(f"{expr!r}: empty chunk (leading, trailing or double '/')")
        if chunk.startswith("@"):
            raise KeyExprError(f"{expr!r}: verbatim chunks ('@...') are not for the bus")
        if chunk in ("*", "**"):
            if previous == "**":
                raise KeyExprError(f"{expr!r}: '**/{chunk}' is not canonical")
        else:
            _check_chunk_glob(expr, chunk)
        previous = chunk
    return expr


def _check_chunk_glob(expr: str, chunk: str) -> None:
    if chunk == "$*":
        raise KeyExprError(f"{expr!r}: write '*' rather than '$*' for a whole chunk")
    i = 0
    while i < len(chunk):
        c = chunk[i]
        if c == "*":
            raise KeyExprError(f"{expr!r}: '*' inside a chunk must be written '$*'")
        if c == "$":
            if chunk[i + 1 : i + 2] != "*":
                raise KeyExprError(f"{expr!r}: '$' is only allowed in '$*'")
            if chunk[i + 2 : i + 3] == "$":
                raise KeyExprError(f"{expr!r}: '$' is not allowed right after '$*'")
            i += 2
            continue
        i += 1


def check_key(key: str) -> str:
    """Return ``key`` if it is a concrete key (a key expression without wildcards)."""
    check_key_expr(key)
    if "*" in key:
        raise KeyExprError(f"{key!r}: a concrete key cannot contain wildcards")
    return key


_STAR = None  # a '$*' (or '*') token inside a chunk


def _chunk_tokens(chunk: str) -> tuple[str | None, ...]:
    if chunk == "*":
        return (_STAR,)
    out: list[str | None] = []
    i = 0
    while i < len(chunk):
        if chunk.startswith("$*", i):
            out.append(_STAR)
            i += 2
        else:
            out.append(chunk[i])
            i += 1
    return tuple(out)


def _globs_intersect(
    a: Sequence[object], b: Sequence[object], star: object, eq: Callable[[object, object], bool]
) -> bool:
    """Whether two token sequences with ``star`` (zero or more tokens) share a match."""
    n, m = len(a), len(b)
    # reach[i][j]: a[i:] and b[j:] can match a common string.
    reach = [[False] * (m + 1) for _ in range(n + 1)]
    reach[n][m] = True
    for i in range(n, -1, -1):
        for j in range(m, -1, -1):
            if i == n and j == m:
                continue
            ok = False
            if i < n and a[i] is star:
                ok = reach[i + 1][j] or (j < m and reach[i][j + 1])
            if not ok and j < m and b[j] is star:
                ok = reach[i][j + 1] or (i < n and reach[i + 1][j])
            if not ok and i < n and j < m and a[i] is not star and b[j] is not star:
                ok = eq(a[i], b[j]) and reach[i + 1][j + 1]
            reach[i][j] = ok
    return reach[0][0]


def _chunks_intersect(a: object, b: object) -> bool:
    assert isinstance(a, str) and isinstance(b, str)
    if a == b:
        return True
    return _globs_intersect(_chunk_tokens(a), _chunk_tokens(b), _STAR, lambda x, y: x == y)


_DOUBLE_STAR = object()


@lru_cache(maxsize=65536)
def intersects(a: str, b: str) -> bool:
    """Whether two key expressions have a key in common (Zenoh's matching rule)."""
    ta = [_DOUBLE_STAR if c == "**" else c for c in a.split("/")]
    tb = [_DOUBLE_STAR if c == "**" else c for c in b.split("/")]
    return _globs_intersect(ta, tb, _DOUBLE_STAR, _chunks_intersect)


# --- handles ------------------------------------------------------------------------------


class _Closing:
    """A handle closed once, by ``close()`` or on the way out of ``with handle:``; the
    bus's ``on_close`` runs then, after what the handle itself does (``_release``)."""

    def __init__(self, on_close: Callable[[], None] | None) -> None:
        self._on_close = on_close
        self._closed = False

    @property
    def closed(self) -> bool:
        """Whether it is closed."""
        return self._closed

    def close(self) -> None:
        """Close it (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._release()
        if self._on_close is not None:
            on_close, self._on_close = self._on_close, None
            on_close()

    def _release(self) -> None:
        """What closing does to the handle itself, before the bus is told."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class Subscription(_Closing, Generic[T]):
    """An async iterator over a bounded queue that drops its oldest item when full.

    Implementations call ``deliver`` on the event loop's thread; consumers ``recv()`` or
    ``async for``. Closing discards what is queued and ends every iteration.
    """

    def __init__(
        self,
        key_expr: str,
        maxsize: int | None,
        on_close: Callable[[], None] | None = None,
    ) -> None:
        if maxsize is not None and maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        super().__init__(on_close)
        self.key_expr = key_expr
        self.maxsize = maxsize
        self.dropped = 0
        self.received = 0
        self._queue: collections.deque[T] = collections.deque()
        self._waiters: collections.deque[asyncio.Future[None]] = collections.deque()

    @property
    def pending(self) -> int:
        """How many items are queued (not a ``__len__``: an empty subscription is truthy)."""
        return len(self._queue)

    def deliver(self, item: T) -> None:
        """Queue one item (event-loop thread only); drops the oldest when full."""
        if self._closed:
            return
        self.received += 1
        if self.maxsize is not None and len(self._queue) >= self.maxsize:
            self._queue.popleft()
            self.dropped += 1
        self._queue.append(item)
        while self._waiters:
            waiter = self._waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)
                break

    def get_nowait(self) -> T | None:
        """The oldest queued item, or None when the queue is empty."""
        if self._closed:
            raise BusClosed(f"subscription to {self.key_expr!r} is closed")
        return self._queue.popleft() if self._queue else None

    async def recv(self) -> T:
        """The oldest queued item, waiting for one; ``BusClosed`` once closed."""
        while not self._queue:
            if self._closed:
                raise BusClosed(f"subscription to {self.key_expr!r} is closed")
            waiter = asyncio.get_running_loop().create_future()
            self._waiters.append(waiter)
            try:
                await waiter
            finally:
                if not waiter.done():
                    waiter.cancel()
        if self._closed:
            raise BusClosed(f"subscription to {self.key_expr!r} is closed")
        return self._queue.popleft()

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> T:
        try:
            return await self.recv()
        except BusClosed:
            raise StopAsyncIteration from None

    def _release(self) -> None:
        """Stop receiving, discard the queue and end every waiting consumer."""
        self._queue.clear()
        while self._waiters:
            waiter = self._waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)


class _Declaration(_Closing):
    """Something declared on a bus until ``close()``."""

    def __init__(self, key_expr: str, on_close: Callable[[], None]) -> None:
        super().__init__(on_close)
        self.key_expr = key_expr


class Token(_Declaration):
    """A liveliness token: alive until closed or until its bus goes away."""


class Queryable(_Declaration):
    """A declared queryable: answers queries until closed."""


class SubscriberWatch(_Declaration):
    """Whether any subscriber elsewhere matches a key expression, until closed: a
    publisher asks ``matching`` before it builds messages nobody would receive."""

    def __init__(self, key_expr: str, on_close: Callable[[], None]) -> None:
        super().__init__(key_expr, on_close)
        self._matching: Callable[[], bool] = lambda: False

    def follow(self, matching: Callable[[], bool]) -> None:
        """For the bus implementations: where ``matching`` is read."""
        self._matching = matching

    @property
    def matching(self) -> bool:
        """Some subscriber (of another session) matches now; False once closed."""
        return not self.closed and self._matching()


# --- selectors ---------------------------------------------------------------------------


def parse_selector(text: str) -> tuple[str, dict[str, str]]:
    """Split a selector into its key expression and parameters (Zenoh's ``;``/``=`` rules)."""
    key_expr, sep, query = text.partition("?")
    params: dict[str, str] = {}
    if sep:
        for item in query.split(";"):
            if not item:
                continue
            name, _, value = item.partition("=")
            params.setdefault(name, value)
    return key_expr, params


# --- the protocol -------------------------------------------------------------------------


class Bus(Protocol):
    """What a service needs from the message bus; see the module docstring."""

    @property
    def closed(self) -> bool:
        """Whether the bus is closed."""
        ...

    async def publish(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        """Publish ``payload`` on the concrete ``key``."""
        ...

    def subscribe(
        self, key_expr: str, *, queue_size: int | None = None, local: bool = True
    ) -> Subscription[Sample]:
        """Receive every publication matching ``key_expr`` into a bounded queue."""
        ...

    async def query(
        self, selector: str, payload: bytes | None = None, *, timeout_s: float | None = None
    ) -> list[Reply]:
        """Ask every matching queryable; see the module docstring for the outcomes."""
        ...

    def declare_queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        """Answer queries matching ``key_expr`` with ``handler``."""
        ...

    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token on the concrete ``key``."""
        ...

    def watch_liveliness(
        self, key_expr: str, *, history: bool = True, queue_size: int | None = None
    ) -> Subscription[LivelinessEvent]:
        """Follow tokens matching ``key_expr`` (existing ones first when ``history``)."""
        ...

    async def wait_for_subscribers(self, key: str, *, timeout_s: float) -> bool:
        """Wait until some subscriber matches ``key``; False on timeout."""
        ...

    def watch_subscribers(self, key_expr: str) -> SubscriberWatch:
        """Follow whether any subscriber of another session matches ``key_expr``."""
        ...

    async def wait_for_queryables(self, key_expr: str, *, timeout_s: float) -> bool:
        """Wait until some queryable matches ``key_expr``; False on timeout."""
        ...

    async def close(self) -> None:
        """Close everything declared on the bus, then the bus itself."""
        ...

    async def __aenter__(self) -> Self:
        """Use the bus as an async context manager."""
        ...

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close the bus."""
        ...


# --- shared by implementations --------------------------------------------------------------


class BaseBus(ABC):
    """The part of the contract every implementation shares, written once: the checks (the bus
    is open, keys and key expressions are well formed), the defaults, the ``QueryTimeout``
    rule, the subscriptions, declarations and answering tasks the bus closes with itself, and
    ``async with``. An implementation adds ``publish`` and the transport behind each
    ``_`` method, which is called with checked arguments."""

    def __init__(self, *, queue_size: int, query_timeout_s: float) -> None:
        self.queue_size = queue_size
        self.query_timeout_s = query_timeout_s
        self._closed = False
        self._subs: set[Subscription[Any]] = set()
        self._declarations: set[Token | Queryable | SubscriberWatch] = set()
        self._tasks: set[asyncio.Task[Any]] = set()

    @property
    def closed(self) -> bool:
        """Whether the bus is closed."""
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosed("the bus is closed")

    def subscribe(
        self, key_expr: str, *, queue_size: int | None = None, local: bool = True
    ) -> Subscription[Sample]:
        """Receive every publication matching ``key_expr`` into a bounded queue."""
        self._check_open()
        check_key_expr(key_expr)
        size = self.queue_size if queue_size is None else queue_size
        return self._subscribe(key_expr, size, local)

    async def query(
        self, selector: str, payload: bytes | None = None, *, timeout_s: float | None = None
    ) -> list[Reply]:
        """Ask every matching queryable; see the module docstring for the outcomes."""
        self._check_open()
        key_expr, params = parse_selector(selector)
        check_key_expr(key_expr)
        timeout = self.query_timeout_s if timeout_s is None else timeout_s
        query = Query(key_expr, params, None if payload is None else bytes(payload))
        replies, timed_out = await self._query(selector, query, timeout)
        if timed_out and not replies:
            raise QueryTimeout(f"no reply to {selector!r} within {timeout} s")
        return replies

    def declare_queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        """Answer queries matching ``key_expr`` with ``handler``."""
        self._check_open()
        check_key_expr(key_expr)
        return self._declare_queryable(key_expr, handler)

    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token on the concrete ``key``."""
        self._check_open()
        check_key(key)
        return self._declare_token(key)

    def watch_liveliness(
        self, key_expr: str, *, history: bool = True, queue_size: int | None = None
    ) -> Subscription[LivelinessEvent]:
        """Follow tokens matching ``key_expr`` (existing ones first when ``history``)."""
        self._check_open()
        check_key_expr(key_expr)
        return self._watch_liveliness(key_expr, history, queue_size)

    async def wait_for_subscribers(self, key: str, *, timeout_s: float) -> bool:
        """Wait until some subscriber matches ``key``; False on timeout."""
        self._check_open()
        check_key(key)
        return await self._wait_for_subscribers(key, timeout_s)

    def watch_subscribers(self, key_expr: str) -> SubscriberWatch:
        """Follow whether any subscriber of another session matches ``key_expr``."""
        self._check_open()
        check_key_expr(key_expr)
        return self._watch_subscribers(key_expr)

    async def wait_for_queryables(self, key_expr: str, *, timeout_s: float) -> bool:
        """Wait until some queryable matches ``key_expr``; False on timeout."""
        self._check_open()
        check_key_expr(key_expr)
        return await self._wait_for_queryables(key_expr, timeout_s)

    async def close(self) -> None:
        """Close every subscription, queryable and token and cancel the answering tasks."""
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

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    # --- for the implementations ----------------------------------------------------------

    def _subscription(
        self, key_expr: str, maxsize: int | None, withdraw: Callable[[], object]
    ) -> Subscription[T]:
        """A subscription kept until it or the bus is closed; closing it calls ``withdraw``."""

        def on_close() -> None:
            self._subs.discard(subscription)
            withdraw()

        subscription: Subscription[T] = Subscription(key_expr, maxsize, on_close)
        self._subs.add(subscription)
        return subscription

    def _declaration(self, kind: type[D], key_expr: str, withdraw: Callable[[], object]) -> D:
        """A token or queryable kept until it or the bus is closed; closing it calls
        ``withdraw``."""
        declaration: D

        def on_close() -> None:
            self._declarations.discard(declaration)
            withdraw()

        declaration = kind(key_expr, on_close)
        self._declarations.add(declaration)
        return declaration

    @abstractmethod
    def _subscribe(self, key_expr: str, maxsize: int, local: bool) -> Subscription[Sample]:
        """The subscription of ``subscribe`` (``local``: this bus's publications too)."""

    @abstractmethod
    async def _query(
        self, selector: str, query: Query, timeout_s: float
    ) -> tuple[list[Reply], bool]:
        """The replies to ``query``, and whether ``timeout_s`` passed before every matching
        queryable had answered."""

    @abstractmethod
    def _declare_queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        """The queryable of ``declare_queryable``."""

    @abstractmethod
    def _declare_token(self, key: str) -> Token:
        """The token of ``declare_token``."""

    @abstractmethod
    def _watch_liveliness(
        self, key_expr: str, history: bool, maxsize: int | None
    ) -> Subscription[LivelinessEvent]:
        """The subscription of ``watch_liveliness``."""

    @abstractmethod
    async def _wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        """Whether a subscriber matching ``key`` became known within ``timeout_s``."""

    @abstractmethod
    def _watch_subscribers(self, key_expr: str) -> SubscriberWatch:
        """The watch of ``watch_subscribers``."""

    @abstractmethod
    async def _wait_for_queryables(self, key_expr: str, timeout_s: float) -> bool:
        """Whether a queryable matching ``key_expr`` became known within ``timeout_s``."""


async def answer(handler: QueryHandler, query: Query) -> list[Reply]:
    """Run a queryable handler and turn its result, or its failure, into replies."""
    try:
        result = await handler(query)
    except QueryRefused as exc:
        logger.debug("query %s refused: %s", query.key, exc)
        return [Reply(None, exc.payload, ok=False)]
    except Exception as exc:
        logger.exception("queryable handler failed for %s", query.key)
        return [Reply(None, f"handler failed: {type(exc).__name__}: {exc}".encode(), ok=False)]
    if isinstance(result, bytes | bytearray | memoryview):
        return [Reply(query.key, bytes(result))]
    replies: list[Reply] = []
    for item in result:
        if not isinstance(item, Sample):
            text = f"handler returned {type(item).__name__}, expected bytes or Sample"
            replies.append(Reply(None, text.encode(), ok=False))
            continue
        try:
            check_key(item.key)
        except KeyExprError as exc:
            replies.append(Reply(None, f"bad reply key: {exc}".encode(), ok=False))
            continue
        if not intersects(item.key, query.key):
            text = f"reply key {item.key!r} does not match query {query.key!r}"
            replies.append(Reply(None, text.encode(), ok=False))
            continue
        replies.append(Reply(item.key, bytes(item.payload)))
    return replies


async def poll_until(
    predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.005
) -> bool:
    """Await ``predicate()`` becoming true, checking every ``interval_s``; False on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        await asyncio.sleep(min(interval_s, remaining))
