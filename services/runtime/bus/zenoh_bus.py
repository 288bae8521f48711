"""Zenoh bus: the ``Bus`` contract over a real Zenoh session, with the asyncio bridge.

Zenoh 1.x has no asyncio API: it calls Python callbacks on its own threads. The bridge
is done here once:

- Every Zenoh callback (subscriber, liveliness subscriber, queryable) only reads the
  sample it was given (key, kind, payload bytes) and hands it to the event loop with
  ``loop.call_soon_threadsafe(...)``; a subscriber's samples go through an inbox, with one
  hand-off per burst (a sample that finds a hand-off pending only joins the inbox), so a
  burst wakes the loop once. It never calls the session, never blocks, never
  touches a queue from the wrong thread. If the loop is already closed the item is
  dropped.
- Samples land in a ``Subscription`` (bounded, drops the oldest and counts it), so a slow
  consumer never blocks Zenoh's receive thread (a full ``FifoChannel`` would).
- Queryable handlers run as tasks on the loop; replies (``reply`` / ``reply_err``) and
  ``Query.drop()`` (which finalises the query for the querier) are sent from the loop.
- ``query`` runs the blocking ``Session.get`` in a worker thread (``asyncio.to_thread``)
  with consolidation off (every reply of every queryable is returned, as in
  ``MemoryBus``) and a ``CancellationToken`` cancelled if the awaiting task is. Zenoh
  reports a timeout as an error reply ``Timeout``, made either by this session (no
  replier id) or by the remote runtime that routed the query (replier entity id 0, not a
  queryable; which one wins is a race). Either marker is removed, and raised as
  ``QueryTimeout`` when nothing else came back. Concurrent queries are bounded by the
  default executor's threads.
- Publishers are declared once per (key, reliability) and reused, up to
  ``max_publishers`` (``BusSettings.max_publishers``). A declared publisher puts in about
  1.5 us, a session's ``put`` on a key takes about 25 us, and declaring costs more the
  more are declared (about 50 us with 1,000, 900 us with 10,000), so a full cache never
  churns: a new key takes the place of the least recently used publisher only if that one
  has been idle for ``publisher_idle_s``, else it is put through the session.
  ``reliable=True`` uses ``CongestionControl.BLOCK``: a full transmit queue blocks
  ``publish`` (back-pressure on the loop, bounded by Zenoh's ``wait_before_close``) instead
  of losing the message; ``reliable=False`` uses ``DROP``.
- ``close()`` undeclares everything and closes the session (in a thread). Zenoh runs
  Python callbacks on non-daemon threads, so a session left open hangs interpreter exit
  (``threading`` joins those threads first). As a safety net for a service that dies
  without closing its bus, sessions still open at exit are closed (and logged) by a hook
  that ``threading`` runs before it joins its threads; ``async with`` remains the rule.

Local delivery: Zenoh delivers a session's own publications to that session's matching
subscribers directly, bypassing the router and its access control, and answers its own
queries from its own queryables. The adapter keeps that behaviour (it is also what
``MemoryBus`` does), because a service that subscribes to what it publishes expects to
see it. ``subscribe(..., local=False)`` declares the subscriber with
``allowed_origin=Locality.REMOTE`` for the cases where only other processes count (and
where ACLs must be the only way in).

Errors: ``zenoh.ZError`` never escapes; it becomes ``BusConnectError`` at open,
``BusConfigError`` for a refused configuration, and ``BusError`` elsewhere.
"""

from __future__ import annotations

import asyncio
import atexit
import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from .base import (
    BaseBus,
    BusConnectError,
    BusError,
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
    parse_selector,
    poll_until,
)
from .settings import BusSettings

__all__ = ["ZenohBus"]

logger = logging.getLogger(__name__)

T = TypeVar("T")

_TIMEOUT_MARKER = b"Timeout"
_open_sessions: set[Any] = set()
_exit_hook_lock = threading.Lock()
_exit_hook_registered = False


def _close_sessions_left_open() -> None:
    """At interpreter exit, before non-daemon threads are joined: close what is open."""
    while _open_sessions:
        session = _open_sessions.pop()
        logger.warning("closing a Zenoh session that was left open at exit")
        with contextlib.suppress(zenoh.ZError):
            session.close()


def _track_session(session: Any) -> None:
    global _exit_hook_registered
    with _exit_hook_lock:
        if not _exit_hook_registered:
            # threading._register_atexit runs before threading joins non-daemon threads
            # (atexit runs after, too late); it is private, so fall back if it goes away.
            register = getattr(threading, "_register_atexit", atexit.register)
            register(_close_sessions_left_open)
            _exit_hook_registered = True
        _open_sessions.add(session)


async def _open_session(config: Any) -> Any:
    """``zenoh.open(config)`` in a daemon thread; a session nobody awaits any more is closed.

    Not ``asyncio.to_thread``: a client waiting for an absent router blocks its thread for
    up to ``open_timeout_s``, and the default executor's threads are joined when the loop
    shuts down, which would hold up a service stopped while it waits.
    """
    loop = asyncio.get_running_loop()
    future: asyncio.Future[Any] = loop.create_future()

    def settle(session: Any, error: BaseException | None) -> None:  # on the loop
        if future.cancelled():
            if session is not None:
                with contextlib.suppress(zenoh.ZError):
                    session.close()
        elif error is not None:
            future.set_exception(error)
        else:
            future.set_result(session)

    def attempt() -> None:  # its own thread
        session: Any = None
        error: BaseException | None = None
        try:
            session = zenoh.open(config)
        except BaseException as exc:  # handed to the awaiting task
            error = exc
        try:
            loop.call_soon_threadsafe(settle, session, error)
        except RuntimeError:  # the loop is closed: nobody will take the session
            if session is not None:
                with contextlib.suppress(zenoh.ZError):
                    session.close()

    threading.Thread(target=attempt, name="zenoh-open", daemon=True).start()
    return await future


def _convert_reply(reply: Any) -> Reply | None:
    """A Zenoh reply as a ``Reply``; None for Zenoh's own timeout marker (worker thread)."""
    ok = reply.ok
    if ok is not None:
        return Reply(str(ok.key_expr), ok.payload.to_bytes())
    err = reply.err
    payload = err.payload.to_bytes() if err is not None else b""
    replier = reply.replier_id
    if payload == _TIMEOUT_MARKER and (replier is None or int(replier.eid) == 0):
        return None
    return Reply(None, payload, ok=False)


def _congestion(reliable: bool) -> Any:
    return zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP


class ZenohBus(BaseBus):
    """The ``Bus`` over one Zenoh session; see the module docstring."""

    def __init__(
        self,
        session: Any,
        loop: asyncio.AbstractEventLoop,
        *,
        queue_size: int = 1024,
        query_timeout_s: float = 3.0,
        max_publishers: int = 8192,
        publisher_idle_s: float = 60.0,
    ) -> None:
        super().__init__(queue_size=queue_size, query_timeout_s=query_timeout_s)
        self._session = session
        self._loop = loop
        _track_session(session)
        self._max_publishers = max_publishers
        self._publisher_idle_s = publisher_idle_s
        # (key, reliable) -> (publisher, last use, monotonic s), least recently used first
        self._publishers: collections.OrderedDict[tuple[str, bool], tuple[Any, float]] = (
            collections.OrderedDict()
        )

    @classmethod
    async def open(cls, settings: BusSettings) -> ZenohBus:
        """Open a session as ``settings`` say (off the loop: it may wait for the router).

        A client waits up to ``open_timeout_s`` for its router, then ``BusConnectError``.
        Cancelling the wait is safe: the session, if it opens after all, is closed.
        """
        config = settings.to_zenoh_config()
        try:
            session = await _open_session(config)
        except zenoh.ZError as exc:
            raise BusConnectError(
                f"cannot open a {settings.mode} session (connect={settings.connect}, "
                f"listen={settings.listen}): {exc}"
            ) from exc
        return cls(
            session,
            asyncio.get_running_loop(),
            queue_size=settings.queue_size,
            query_timeout_s=settings.query_timeout_s,
            max_publishers=settings.max_publishers,
        )

    @property
    def session(self) -> Any:
        """The underlying ``zenoh.Session`` (for diagnostics; prefer the bus API)."""
        return self._session

    def _handoff(self, fn: Callable[..., None], *args: Any) -> None:
        """From a Zenoh thread: schedule ``fn(*args)`` on the loop, and nothing else."""
        with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
            self._loop.call_soon_threadsafe(fn, *args)

    # --- publish ------------------------------------------------------------------------

    def _publisher(self, key: str, reliable: bool) -> Any:
        """The declared publisher of ``key``, or None if the cache is full of busy ones."""
        slot = (key, reliable)
        now = time.monotonic()
        cached = self._publishers.get(slot)
        if cached is not None:
            self._publishers[slot] = (cached[0], now)
            self._publishers.move_to_end(slot)
            return cached[0]
        check_key(key)
        if len(self._publishers) >= self._max_publishers:
            oldest_slot, (oldest, used) = next(iter(self._publishers.items()))
            if now - used < self._publisher_idle_s:
                return None
            del self._publishers[oldest_slot]
            self._undeclare(oldest, "publisher")
        try:
            publisher = self._session.declare_publisher(
                key, congestion_control=_congestion(reliable)
            )
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare a publisher on {key!r}: {exc}") from exc
        self._publishers[slot] = (publisher, now)
        return publisher

    async def publish(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        """Publish on ``key`` through its (cached) publisher, or the session's ``put``."""
        self._check_open()
        publisher = self._publisher(key, reliable)
        try:
            if publisher is not None:
                publisher.put(payload)
            else:
                self._session.put(key, payload, congestion_control=_congestion(reliable))
        except zenoh.ZError as exc:
            raise BusError(f"cannot publish on {key!r}: {exc}") from exc

    # --- subscribe --------------------------------------------------------------------

    def _subscribe(self, key_expr: str, maxsize: int, local: bool) -> Subscription[Sample]:
        origin = None if local else zenoh.Locality.REMOTE

        def declare(subscription: Subscription[Sample]) -> Any:
            deliver = subscription.deliver
            put_kind = zenoh.SampleKind.PUT
            # samples wait here for the loop; one hand-off per burst, not one per sample
            inbox: collections.deque[Sample] = collections.deque()
            scheduled = [False]

            def drain() -> None:  # the loop's thread
                scheduled[0] = False  # before emptying: a sample added meanwhile is taken or
                while inbox:  # schedules a drain of its own
                    deliver(inbox.popleft())

            def on_sample(sample: Any) -> None:  # Zenoh thread
                if sample.kind == put_kind:
                    inbox.append(Sample(str(sample.key_expr), sample.payload.to_bytes()))
                    if not scheduled[0]:
                        scheduled[0] = True
                        self._handoff(drain)

            return self._session.declare_subscriber(key_expr, on_sample, allowed_origin=origin)

        return self._declared_subscription(
            key_expr, maxsize, declare, what="subscriber", failure="cannot subscribe to"
        )

    def _declared_subscription(
        self,
        key_expr: str,
        maxsize: int | None,
        declare: Callable[[Subscription[T]], Any],
        *,
        what: str,
        failure: str,
    ) -> Subscription[T]:
        """A subscription fed by the Zenoh subscriber ``declare(subscription)`` returns,
        undeclared when it closes (``what`` it is, and ``failure`` the error's words)."""
        zsub: Any = None

        def withdraw() -> None:
            if zsub is not None:
                self._undeclare(zsub, what)

        subscription: Subscription[T] = self._subscription(key_expr, maxsize, withdraw)
        try:
            zsub = declare(subscription)
        except zenoh.ZError as exc:
            subscription.close()
            raise BusError(f"{failure} {key_expr!r}: {exc}") from exc
        return subscription

    def _undeclare(self, zobject: Any, what: str) -> None:
        try:
            zobject.undeclare()
        except zenoh.ZError as exc:  # the session is already closed: nothing to withdraw
            logger.debug("undeclaring a %s failed: %s", what, exc)

    # --- query / queryable ----------------------------------------------------------------

    async def _query(
        self, selector: str, query: Query, timeout_s: float
    ) -> tuple[list[Reply], bool]:
        """``Session.get`` in a worker thread; Zenoh's timeout markers are left out."""
        cancel: Any = zenoh.CancellationToken()
        session = self._session

        def blocking_get() -> tuple[list[Reply], bool]:
            replies: list[Reply] = []
            timed_out = False
            for raw in session.get(
                selector,
                payload=query.payload,
                timeout=timeout_s,
                consolidation=zenoh.ConsolidationMode.NONE,
                cancellation_token=cancel,
            ):
                reply = _convert_reply(raw)
                if reply is None:
                    timed_out = True
                else:
                    replies.append(reply)
            return replies, timed_out

        try:
            return await asyncio.to_thread(blocking_get)
        except asyncio.CancelledError:
            cancel.cancel()
            raise
        except zenoh.ZError as exc:
            raise BusError(f"query {selector!r} failed: {exc}") from exc

    def _declare_queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        """Each query runs ``handler`` on the loop."""

        def on_query(zquery: Any) -> None:  # Zenoh thread
            self._handoff(self._start_answer, handler, zquery)

        try:
            zqueryable = self._session.declare_queryable(key_expr, on_query)
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare a queryable on {key_expr!r}: {exc}") from exc
        return self._declaration(
            Queryable, key_expr, lambda: self._undeclare(zqueryable, "queryable")
        )

    def _start_answer(self, handler: QueryHandler, zquery: Any) -> None:
        if self._closed:
            zquery.drop()
            return
        task = self._loop.create_task(self._answer(handler, zquery))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(self, handler: QueryHandler, zquery: Any) -> None:
        try:
            zpayload = zquery.payload
            query = Query(
                key=str(zquery.key_expr),
                params=parse_selector(f"?{zquery.parameters}")[1],
                payload=None if zpayload is None else zpayload.to_bytes(),
            )
            for reply in await answer(handler, query):
                try:
                    if reply.ok:
                        zquery.reply(reply.key, reply.payload)
                    else:
                        zquery.reply_err(reply.payload)
                except zenoh.ZError as exc:
                    logger.warning("cannot reply to %s: %s", query.key, exc)
                    zquery.reply_err(f"reply refused by zenoh: {exc}".encode())
        except zenoh.ZError as exc:
            logger.warning("cannot answer a query: %s", exc)
        finally:
            try:
                zquery.drop()
            except zenoh.ZError as exc:
                logger.debug("dropping a query failed: %s", exc)

    # --- liveliness -----------------------------------------------------------------------

    def _declare_token(self, key: str) -> Token:
        """A token that goes away on ``close()`` or with the process."""
        try:
            ztoken = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare a token on {key!r}: {exc}") from exc
        return self._declaration(Token, key, lambda: self._undeclare(ztoken, "token"))

    def _watch_liveliness(
        self, key_expr: str, history: bool, maxsize: int | None
    ) -> Subscription[LivelinessEvent]:
        def declare(subscription: Subscription[LivelinessEvent]) -> Any:
            deliver = subscription.deliver
            put_kind = zenoh.SampleKind.PUT

            def on_change(sample: Any) -> None:  # Zenoh thread
                event = LivelinessEvent(str(sample.key_expr), sample.kind == put_kind)
                self._handoff(deliver, event)

            return self._session.liveliness().declare_subscriber(
                key_expr, on_change, history=history
            )

        return self._declared_subscription(
            key_expr,
            maxsize,
            declare,
            what="liveliness subscriber",
            failure="cannot watch liveliness of",
        )

    # --- matching ------------------------------------------------------------------------

    async def _wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        """Whether the router (or a peer) came to know a subscriber matching ``key``."""
        publisher = self._publisher(key, True)
        return await poll_until(lambda: bool(publisher.matching_status.matching), timeout_s)

    def _watch_subscribers(self, key_expr: str) -> SubscriberWatch:
        """A publisher declared on ``key_expr`` for its matching status only (nothing is
        put on it): Zenoh tells whether a subscriber of another session matches."""
        try:
            publisher = self._session.declare_publisher(
                key_expr, allowed_destination=zenoh.Locality.REMOTE
            )
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare a publisher on {key_expr!r}: {exc}") from exc
        watch = self._declaration(
            SubscriberWatch, key_expr, lambda: self._undeclare(publisher, "publisher")
        )
        watch.follow(lambda: bool(publisher.matching_status.matching))
        return watch

    async def _wait_for_queryables(self, key_expr: str, timeout_s: float) -> bool:
        """Whether a queryable matching ``key_expr`` came to be known to this session."""
        try:
            querier = self._session.declare_querier(key_expr)
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare a querier on {key_expr!r}: {exc}") from exc
        try:
            return await poll_until(lambda: bool(querier.matching_status.matching), timeout_s)
        finally:
            self._undeclare(querier, "querier")

    # --- close ----------------------------------------------------------------------------

    async def close(self) -> None:
        """Undeclare everything, finish pending answers, close the session."""
        if self.closed:
            return
        await super().close()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        while self._publishers:
            _, (publisher, _used) = self._publishers.popitem()
            self._undeclare(publisher, "publisher")
        _open_sessions.discard(self._session)
        try:
            await asyncio.to_thread(self._session.close)
        except zenoh.ZError as exc:
            raise BusError(f"closing the session failed: {exc}") from exc
