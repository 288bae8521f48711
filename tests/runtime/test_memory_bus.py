"""The Bus contract, run over MemoryBus and, with the same test bodies, over ZenohBus.

MemoryBus is the fake every service unit test relies on, so its behaviour is checked
against the real thing: each contract test below runs on two MemoryBus sessions of one
MemoryNetwork and on two in-process Zenoh sessions on a loopback port (multicast off).
The matching rule and the key grammar are also checked against Zenoh's own ``KeyExpr``.
Memory-only behaviour (synchronous delivery, handler cancellation) comes last.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import AsyncIterator, Callable, Coroutine
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from typing import Any

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from services.runtime.bus.base import (
    Bus,
    BusClosed,
    KeyExprError,
    LivelinessEvent,
    Query,
    QueryFailed,
    QueryRefused,
    QueryTimeout,
    Sample,
    Subscription,
    check_key_expr,
    intersects,
    poll_until,
)
from services.runtime.bus.memory import MemoryBus, MemoryNetwork
from services.runtime.bus.settings import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus

Pair = tuple[Bus, Bus]
OpenPair = Callable[[], AbstractAsyncContextManager[Pair]]
WAIT_S = 5.0


@pytest.fixture(autouse=True)
def _hermetic_bus_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Settings come from the tests, not from a PARKWISE_BUS_* left in the environment."""
    for name in list(os.environ):
        if name.startswith("PARKWISE_BUS_"):
            monkeypatch.delenv(name)


def run(coro: Coroutine[Any, Any, None], timeout_s: float = 30.0) -> None:
    """Run an async test body with an overall deadline, so a bug cannot hang the run."""
    asyncio.run(asyncio.wait_for(coro, timeout_s))


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@asynccontextmanager
async def memory_pair() -> AsyncIterator[Pair]:
    """Two sessions on one in-memory network."""
    network = MemoryNetwork()
    async with network.bus() as a, network.bus() as b:
        yield a, b


@asynccontextmanager
async def zenoh_pair() -> AsyncIterator[Pair]:
    """Two Zenoh sessions in this process: ``a`` a peer listening on loopback, ``b`` a client.

    ``b`` is a client session, as every service is. ``a`` is a peer rather than a router
    only for speed: opening a router, or a peer that connects, waits out Zenoh's
    ``scouting/delay`` (0.5 s) even with multicast off.
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    async with (
        await ZenohBus.open(BusSettings(mode="peer", listen=[endpoint], connect=[])) as a,
        await ZenohBus.open(BusSettings(mode="client", connect=[endpoint])) as b,
    ):
        yield a, b


@pytest.fixture(params=["memory", "zenoh"])
def open_pair(request: pytest.FixtureRequest) -> OpenPair:
    """The contract runs once per implementation."""
    return memory_pair if request.param == "memory" else zenoh_pair


async def recv(sub: Subscription[Any], timeout_s: float = WAIT_S) -> Any:
    """The next item of a subscription, failing the test after ``timeout_s``."""
    return await asyncio.wait_for(sub.recv(), timeout_s)


# --- publish / subscribe --------------------------------------------------------------------


def test_publications_arrive_in_order_with_their_keys(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            sub = b.subscribe("t/**")
            assert await a.wait_for_subscribers("t/x", timeout_s=WAIT_S)
            for i in range(200):
                await a.publish(f"t/{i % 3}", f"m{i}".encode())
            got = [await recv(sub) for _ in range(200)]
            assert got == [Sample(f"t/{i % 3}", f"m{i}".encode()) for i in range(200)]
            assert sub.dropped == 0 and sub.received == 200

    run(body())


def test_a_subscriber_watch_follows_the_subscribers_of_other_sessions(
    open_pair: OpenPair,
) -> None:
    async def until(predicate: Callable[[], bool]) -> bool:
        deadline = asyncio.get_running_loop().time() + WAIT_S
        while not predicate():
            if asyncio.get_running_loop().time() > deadline:
                return False
            await asyncio.sleep(0.02)
        return True

    async def body() -> None:
        async with open_pair() as (a, b):
            watch = a.watch_subscribers("w/track/*")
            own = a.subscribe("w/track/**")  # a's own subscriber does not count
            elsewhere = b.subscribe("w/other/**")
            await asyncio.sleep(0.3)
            assert not watch.matching
            one = b.subscribe("w/track/v1")
            assert await until(lambda: watch.matching)
            one.close()
            assert await until(lambda: not watch.matching)
            wide = b.subscribe("w/**")
            assert await until(lambda: watch.matching)
            watch.close()
            assert not watch.matching and watch.closed
            for sub in (own, elsewhere, wide):
                sub.close()

    run(body())


KEYS = ["p/a/x", "p/b/x", "p/a/b/x", "p/a", "p/ab/x", "q/a/x", "p/a/x/y"]


@pytest.mark.parametrize(
    ("pattern", "sentinel", "expected"),
    [
        ("p/a/x", "p/a/x", {"p/a/x"}),
        ("p/*/x", "p/z/x", {"p/a/x", "p/b/x", "p/ab/x"}),
        ("p/**", "p/z", {"p/a/x", "p/b/x", "p/a/b/x", "p/a", "p/ab/x", "p/a/x/y"}),
        ("p/a/**", "p/a/z", {"p/a/x", "p/a/b/x", "p/a", "p/a/x/y"}),
        ("p/**/x", "p/z/x", {"p/a/x", "p/b/x", "p/a/b/x", "p/ab/x"}),
        ("p/a$*/x", "p/az/x", {"p/a/x", "p/ab/x"}),
        ("*/a/**", "q/a", {"p/a/x", "p/a/b/x", "p/a", "q/a/x", "p/a/x/y"}),
    ],
)
def test_wildcards_match_as_zenoh_matches_them(
    open_pair: OpenPair, pattern: str, sentinel: str, expected: set[str]
) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            sub = b.subscribe(pattern)
            assert await a.wait_for_subscribers(sentinel, timeout_s=WAIT_S)
            for key in KEYS:
                await a.publish(key, b"data")
            await a.publish(sentinel, b"END")  # same session, same link: arrives last
            got: set[str] = set()
            while (sample := await recv(sub)).payload != b"END":
                got.add(sample.key)
            assert got == expected
            assert {k for k in KEYS if intersects(pattern, k)} == expected

    run(body())


def test_overflow_drops_the_oldest_and_counts(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            sub = b.subscribe("o/k", queue_size=3)
            assert await a.wait_for_subscribers("o/k", timeout_s=WAIT_S)
            for i in range(10):
                await a.publish("o/k", str(i).encode())
            assert await poll_until(lambda: sub.received == 10, WAIT_S)
            assert sub.dropped == 7
            assert [(await recv(sub)).payload for _ in range(3)] == [b"7", b"8", b"9"]
            assert sub.get_nowait() is None

    run(body())


def test_own_publications_are_seen_unless_local_is_false(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            everything = a.subscribe("l/*")
            remote_only = a.subscribe("l/*", local=False)
            assert await b.wait_for_subscribers("l/x", timeout_s=WAIT_S)
            await a.publish("l/own", b"1")
            assert await recv(everything) == Sample("l/own", b"1")
            await b.publish("l/remote", b"2")
            assert await recv(everything) == Sample("l/remote", b"2")
            assert await recv(remote_only) == Sample("l/remote", b"2")
            assert remote_only.received == 1

    run(body())


def test_closing_a_subscription_ends_its_iteration(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            sub = b.subscribe("c/k")
            seen: list[bytes] = []

            async def consume() -> None:
                async for sample in sub:
                    seen.append(sample.payload)

            consumer = asyncio.ensure_future(consume())
            assert await a.wait_for_subscribers("c/k", timeout_s=WAIT_S)
            await a.publish("c/k", b"1")
            assert await poll_until(lambda: seen == [b"1"], WAIT_S)
            sub.close()
            await asyncio.wait_for(consumer, WAIT_S)
            assert sub.closed
            with pytest.raises(BusClosed):
                await sub.recv()

    run(body())


# --- query / queryable --------------------------------------------------------------------


async def echo(query: Query) -> bytes | list[Sample]:
    """A handler that shows what it received, fails, refuses or stalls on request."""
    if query.params.get("fail") == "1":
        raise RuntimeError("asked to fail")
    if query.params.get("refuse") == "1":
        raise QueryRefused(b'{"reason":"no_free_spot"}')
    if query.params.get("slow") == "1":
        await asyncio.sleep(30)
    if query.params.get("many") == "1":
        return [Sample("s/zone/Z1", b"z1"), Sample("s/zone/Z2", b"z2")]
    if query.params.get("stray") == "1":
        return [Sample("elsewhere/k", b"x")]
    return repr((query.key, dict(query.params), query.payload)).encode()


def test_queries_reach_queryables_and_carry_params_and_payload(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            b.declare_queryable("s/**", echo)
            assert await a.wait_for_queryables("s/zone/Z1", timeout_s=WAIT_S)
            replies = await a.query("s/zone/Z1?x=1;who=me", b"body")
            assert len(replies) == 1 and replies[0].ok
            assert replies[0].key == "s/zone/Z1"
            assert (
                replies[0].unwrap()
                == repr(("s/zone/Z1", {"x": "1", "who": "me"}, b"body")).encode()
            )
            many = await a.query("s/zone/*?many=1")
            assert sorted((r.key, r.payload) for r in many) == [
                ("s/zone/Z1", b"z1"),
                ("s/zone/Z2", b"z2"),
            ]
            assert await a.query("nobody/answers") == []

    run(body())


def test_handler_errors_become_error_replies(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            b.declare_queryable("s/**", echo)
            assert await a.wait_for_queryables("s/k", timeout_s=WAIT_S)
            (failed,) = await a.query("s/k?fail=1")
            assert failed.error and failed.key is None
            assert failed.payload == b"handler failed: RuntimeError: asked to fail"
            with pytest.raises(QueryFailed, match="asked to fail"):
                failed.unwrap()
            (refused,) = await a.query("s/k?refuse=1")
            assert refused.error and refused.payload == b'{"reason":"no_free_spot"}'
            (stray,) = await a.query("s/k?stray=1")
            assert stray.error and b"does not match query" in stray.payload
            # The queryable still works after all that.
            (fine,) = await a.query("s/k")
            assert fine.ok

    run(body())


def test_a_query_with_no_reply_in_time_raises_query_timeout(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            b.declare_queryable("s/**", echo)
            assert await a.wait_for_queryables("s/k", timeout_s=WAIT_S)
            started = asyncio.get_running_loop().time()
            with pytest.raises(QueryTimeout):
                await a.query("s/k?slow=1", timeout_s=0.3)
            assert asyncio.get_running_loop().time() - started < 2.0

    run(body())


def test_every_matching_queryable_answers_until_closed(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):

            async def one(query: Query) -> bytes:
                return b"one"

            async def two(query: Query) -> bytes:
                return b"two"

            first = b.declare_queryable("m/k", one)
            b.declare_queryable("m/*", two)
            assert await a.wait_for_queryables("m/k", timeout_s=WAIT_S)

            async def payloads() -> list[bytes]:
                return sorted(r.payload for r in await a.query("m/k"))

            # Declarations propagate one by one: wait until both are known, then one goes.
            assert await eventually(lambda: payloads(), [b"one", b"two"])
            first.close()
            assert await eventually(lambda: payloads(), [b"two"])

    run(body())


async def eventually(
    probe: Callable[[], Coroutine[Any, Any, Any]], expected: Any, timeout_s: float = WAIT_S
) -> bool:
    """Whether ``await probe()`` returns ``expected`` before ``timeout_s``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while loop.time() < deadline:
        if await probe() == expected:
            return True
        await asyncio.sleep(0.01)
    return False


# --- liveliness -----------------------------------------------------------------------------


def test_liveliness_with_history_and_withdrawal(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            watch = a.watch_liveliness("alive/**")
            token = b.declare_token("alive/svc/1")
            assert await recv(watch) == LivelinessEvent("alive/svc/1", True)
            late = a.watch_liveliness("alive/*/*")  # history: the existing token first
            assert await recv(late) == ("alive/svc/1", True)
            other = a.watch_liveliness("alive/other/*")
            token.close()
            assert await recv(watch) == ("alive/svc/1", False)
            assert await recv(late) == ("alive/svc/1", False)
            b.declare_token("alive/svc/2")
            assert await recv(watch) == ("alive/svc/2", True)
            await b.close()  # a process going away withdraws its tokens
            assert await recv(watch) == ("alive/svc/2", False)
            assert other.received == 0

    run(body())


def test_a_watch_without_history_sees_only_changes(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, b):
            first = a.watch_liveliness("alive/**")
            b.declare_token("alive/old")
            assert await recv(first) == ("alive/old", True)
            fresh = a.watch_liveliness("alive/**", history=False)
            b.declare_token("alive/new")
            assert await recv(fresh) == ("alive/new", True)

    run(body())


# --- keys and close -----------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["", "a//b", "a/", "/a", "sh*rd", "a/$b", "a/b?c", "a/#", "@a"])
def test_malformed_key_expressions_are_refused(open_pair: OpenPair, bad: str) -> None:
    async def body() -> None:
        async with open_pair() as (a, _):
            with pytest.raises(KeyExprError):
                a.subscribe(bad)
            with pytest.raises(KeyExprError):
                await a.publish(bad, b"x")
            with pytest.raises(KeyExprError):
                a.declare_queryable(bad, echo)
            with pytest.raises(KeyExprError):
                a.watch_liveliness(bad)

    run(body())


def test_wildcards_are_refused_where_a_concrete_key_is_needed(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, _):
            with pytest.raises(KeyExprError):
                await a.publish("a/*", b"x")
            with pytest.raises(KeyExprError):
                a.declare_token("a/**")
            with pytest.raises(KeyExprError):
                await a.wait_for_subscribers("a/$*b", timeout_s=0.1)

    run(body())


def test_close_closes_everything_and_refuses_further_use(open_pair: OpenPair) -> None:
    async def body() -> None:
        async with open_pair() as (a, _):
            sub = a.subscribe("x/*")
            watch = a.watch_liveliness("x/**")
            token = a.declare_token("x/t")
            queryable = a.declare_queryable("x/q", echo)
            waiting = asyncio.ensure_future(sub.recv())
            await asyncio.sleep(0)
            await a.close()
            await a.close()  # idempotent
            assert a.closed and sub.closed and watch.closed
            assert token.closed and queryable.closed
            with pytest.raises(BusClosed):
                await asyncio.wait_for(waiting, WAIT_S)
            with pytest.raises(BusClosed):
                await a.publish("x/k", b"x")
            with pytest.raises(BusClosed):
                a.subscribe("x/*")
            with pytest.raises(BusClosed):
                await a.query("x/q")
            with pytest.raises(BusClosed):
                a.declare_token("x/t2")

    run(body())


# --- the matching rule and the grammar, against Zenoh's KeyExpr ------------------------------

chunk = st.one_of(
    st.sampled_from(["a", "b", "ab", "*", "**", "a$*", "$*b", "a$*b"]),
    st.from_regex(r"[ab]{1,3}", fullmatch=True),
)


@st.composite
def key_exprs(draw: st.DrawFn) -> str:
    """Canonical key expressions over a tiny alphabet, so that they often intersect."""
    parts = draw(st.lists(chunk, min_size=1, max_size=5))
    canonical: list[str] = []
    for part in parts:
        if canonical and canonical[-1] == "**" and part in ("*", "**"):
            continue
        canonical.append(part)
    return "/".join(canonical)


@settings(max_examples=500)
@given(a=key_exprs(), b=key_exprs())
def test_intersects_agrees_with_zenoh(a: str, b: str) -> None:
    assert check_key_expr(a) == a
    assert intersects(a, b) == zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))
    assert intersects(a, b) == intersects(b, a)


@settings(max_examples=500)
@given(text=st.text(alphabet="ab/*$#?", min_size=1, max_size=8))
def test_the_grammar_accepts_what_zenoh_accepts(text: str) -> None:
    try:
        zenoh.KeyExpr(text)
        zenoh_ok = True
    except zenoh.ZError:
        zenoh_ok = False
    try:
        check_key_expr(text)
        ours_ok = True
    except KeyExprError:
        ours_ok = False
    assert ours_ok == zenoh_ok, text


# --- memory only --------------------------------------------------------------------------


def test_memory_delivery_is_immediate() -> None:
    async def body() -> None:
        async with MemoryBus() as bus:
            sub = bus.subscribe("k/*")
            await bus.publish("k/1", b"x")
            assert sub.get_nowait() == Sample("k/1", b"x")
            assert sub.get_nowait() is None

    run(body())


def test_memory_cancels_a_late_handler_and_returns_partial_replies() -> None:
    async def body() -> None:
        network = MemoryNetwork()
        cancelled = asyncio.Event()

        async def fast(query: Query) -> bytes:
            return b"fast"

        async def stuck(query: Query) -> bytes:
            try:
                await asyncio.sleep(30)
            finally:
                cancelled.set()
            return b"never"

        async with network.bus() as a, network.bus() as b:
            b.declare_queryable("q", fast)
            b.declare_queryable("q", stuck)
            replies = await a.query("q", timeout_s=0.1)
            assert [r.payload for r in replies] == [b"fast"]
            await asyncio.wait_for(cancelled.wait(), WAIT_S)

    run(body())


def test_memory_tokens_are_counted_per_key() -> None:
    async def body() -> None:
        network = MemoryNetwork()
        async with network.bus() as a, network.bus() as b:
            watch = a.watch_liveliness("k/**")
            first, second = a.declare_token("k/x"), b.declare_token("k/x")
            assert watch.get_nowait() == ("k/x", True)
            first.close()
            assert watch.get_nowait() is None  # still held by b
            second.close()
            assert watch.get_nowait() == ("k/x", False)

    run(body())


def test_subscription_queue_semantics() -> None:
    async def body() -> None:
        sub: Subscription[int] = Subscription("k", maxsize=2)
        for i in range(5):
            sub.deliver(i)
        assert (sub.received, sub.dropped, sub.pending) == (5, 3, 2)
        assert [await sub.recv(), await sub.recv()] == [3, 4]
        waiters = [asyncio.ensure_future(sub.recv()) for _ in range(2)]
        await asyncio.sleep(0)
        sub.deliver(10)
        sub.deliver(11)
        assert sorted(await asyncio.gather(*waiters)) == [10, 11]
        unbounded: Subscription[int] = Subscription("k", maxsize=None)
        for i in range(10_000):
            unbounded.deliver(i)
        assert unbounded.dropped == 0 and unbounded.pending == 10_000
        with pytest.raises(ValueError):
            Subscription("k", maxsize=0)

    run(body())
