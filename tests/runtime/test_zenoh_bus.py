"""ZenohBus over real Zenoh between separate processes, the router, and the settings.

Topology, as on the one-machine platform: ``python -m services.runtime.bus.router`` in a child
process on a free loopback port, the test process as a client session, and the other
end (publisher, queryable, token holder, ticker) in another child process
(``tests/runtime/bus_child.py``). Multicast scouting is off everywhere. Every wait is on an
event (a line from a child, a received sample, an open port) with a deadline; every child
is killed by a fixture finalizer, so a failure cannot leave processes or hang the run.
"""

from __future__ import annotations

import asyncio
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import IO, Any

import orjson
import pytest
import zenoh
from pydantic import SecretStr, ValidationError

from bench.procs import free_port, port_open
from services.runtime.bus.base import BusConfigError, BusConnectError, BusError, Sample
from services.runtime.bus.router import run_router
from services.runtime.bus.settings import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import RssiReport, decode
from shared.keys import SiteKeys, selector

REPO = Path(__file__).resolve().parents[2]
KEYS = SiteKeys("itest")
WAIT_S = 10.0


@pytest.fixture(autouse=True)
def _hermetic_bus_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Settings come from the tests, not from a PARKWISE_BUS_* left in the environment."""
    for name in list(os.environ):
        if name.startswith("PARKWISE_BUS_"):
            monkeypatch.delenv(name)


def run(coro: Coroutine[Any, Any, None], timeout_s: float = 45.0) -> None:
    """Run an async test body with an overall deadline."""
    asyncio.run(asyncio.wait_for(coro, timeout_s))


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Block until ``predicate()`` holds, or fail the test naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


class Child:
    """A child process whose stdout lines are read by a thread into a queue."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        self._log_file = log.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log_file,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        threading.Thread(target=self._read, args=(self.proc.stdout,), daemon=True).start()

    def _read(self, stream: IO[bytes]) -> None:
        for raw in stream:
            self.lines.put(raw.decode().rstrip("\n"))

    def expect(self, prefix: str, timeout_s: float = WAIT_S) -> str:
        """The next stdout line, which must start with ``prefix``."""
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            pytest.fail(f"no {prefix!r} from {self.proc.args!r} in {timeout_s} s: {self.stderr()}")
        assert line.startswith(prefix), (line, self.stderr())
        return line

    async def aexpect(self, prefix: str, timeout_s: float = WAIT_S) -> str:
        """``expect`` without blocking the event loop."""
        return await asyncio.to_thread(self.expect, prefix, timeout_s)

    def stderr(self) -> str:
        """What the child logged so far."""
        self._log_file.flush()
        return self.log.read_text(errors="replace")[-4000:]

    def finish(self, timeout_s: float = WAIT_S) -> int:
        """Close stdin (the child's cue to exit cleanly) and return its exit status."""
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        return self.proc.wait(timeout_s)

    def kill(self) -> None:
        """SIGKILL the child and reap it."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(WAIT_S)

    def cleanup(self) -> None:
        """Kill if still running; close files."""
        self.kill()
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                stream.close()
        self._log_file.close()


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., Child]]:
    """Start child processes that are always killed at teardown."""
    children: list[Child] = []

    def start(*args: str) -> Child:
        child = Child(list(args), tmp_path / f"child-{len(children)}.log")
        children.append(child)
        return child

    yield start
    for child in children:
        child.cleanup()


class Router:
    """The router child process on a fixed port, restartable."""

    def __init__(self, spawn: Callable[..., Child]) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._spawn = spawn
        self.child = self.start()

    def start(self) -> Child:
        """Start the router and wait until it accepts connections."""
        self.child = self._spawn("-m", "services.runtime.bus.router", "--listen", self.endpoint)
        wait_for(lambda: port_open(self.port), WAIT_S, f"the router on {self.endpoint}")
        return self.child

    def client(self, **overrides: Any) -> BusSettings:
        """Settings of a client session of this router."""
        return BusSettings(mode="client", connect=[self.endpoint], **overrides)


@pytest.fixture
def router(spawn: Callable[..., Child]) -> Router:
    """A router in its own process."""
    return Router(spawn)


def child_args(role: str, router: Router, key: str, *extra: str) -> list[str]:
    """The command line of one ``bus_child`` role."""
    return [
        "-m",
        "tests.runtime.bus_child",
        role,
        "--connect",
        router.endpoint,
        "--key",
        key,
        *extra,
    ]


# --- between processes -------------------------------------------------------------------


def test_messages_from_another_process_arrive_in_order_none_lost(
    router: Router, spawn: Callable[..., Child]
) -> None:
    n = 5000
    key = KEYS.rssi_report("obu-1")

    async def body() -> None:
        async with await ZenohBus.open(router.client()) as bus:
            sub = bus.subscribe(KEYS.rssi_reports(), queue_size=n)
            publisher = spawn(*child_args("publish", router, key, "--count", str(n)))
            await publisher.aexpect("READY")
            seqs = []
            for _ in range(n):
                sample = await asyncio.wait_for(sub.recv(), WAIT_S)
                assert sample.key == key
                seqs.append(decode(RssiReport, sample.payload).seq)
            assert seqs == list(range(n))
            assert sub.dropped == 0
            await publisher.aexpect(f"SENT {n}")
            assert await asyncio.to_thread(publisher.finish) == 0

    run(body())


def test_a_queryable_in_another_process_answers(
    router: Router, spawn: Callable[..., Child]
) -> None:
    async def body() -> None:
        async with await ZenohBus.open(router.client()) as bus:
            server = spawn(*child_args("queryable", router, KEYS.state_queryable()))
            await server.aexpect("READY")
            assert await bus.wait_for_queryables(KEYS.state("zone"), timeout_s=WAIT_S)
            sel = selector(KEYS.state("zone", "Z1"), {"since_ms": 5, "who": "test"})
            (reply,) = await bus.query(sel, b"hello")
            answer = orjson.loads(reply.unwrap())
            assert answer["pid"] == server.proc.pid != os.getpid()
            assert answer["key"] == KEYS.state("zone", "Z1")
            assert answer["params"] == {"since_ms": "5", "who": "test"}
            assert answer["payload"] == "hello"
            (failed,) = await bus.query(selector(KEYS.state("zone"), {"fail": 1}))
            assert failed.error and failed.payload.startswith(b"handler failed: RuntimeError")
            (refused,) = await bus.query(selector(KEYS.state("zone"), {"refuse": 1}))
            assert refused.error and refused.payload == b'{"reason":"refused"}'
            assert await bus.query(KEYS.guidance()) == []
            assert await asyncio.to_thread(server.finish) == 0

    run(body())


def test_a_token_appears_and_goes_when_its_process_is_killed(
    router: Router, spawn: Callable[..., Child]
) -> None:
    key = KEYS.alive("tracking", "shard-0")

    async def body() -> None:
        async with await ZenohBus.open(router.client()) as bus:
            holder = spawn(*child_args("token", router, key))
            await holder.aexpect("READY")
            early = bus.watch_liveliness(KEYS.alive_watch())
            assert await asyncio.wait_for(early.recv(), WAIT_S) == (key, True)
            late = bus.watch_liveliness(KEYS.alive_watch("tracking"))  # history first
            assert await asyncio.wait_for(late.recv(), WAIT_S) == (key, True)
            started = time.monotonic()
            await asyncio.to_thread(holder.kill)
            assert await asyncio.wait_for(early.recv(), WAIT_S) == (key, False)
            assert await asyncio.wait_for(late.recv(), WAIT_S) == (key, False)
            assert time.monotonic() - started < WAIT_S

    run(body())


def test_a_client_reconnects_after_the_router_restarts(
    router: Router, spawn: Callable[..., Child]
) -> None:
    key = KEYS.rssi_report("obu-1")

    async def seqs(sub: Any, count: int) -> list[int]:
        out = []
        for _ in range(count):
            sample: Sample = await asyncio.wait_for(sub.recv(), WAIT_S)
            out.append(decode(RssiReport, sample.payload).seq)
        return out

    async def body() -> None:
        async with await ZenohBus.open(router.client()) as bus:
            sub = bus.subscribe(KEYS.rssi_reports())
            ticker = spawn(*child_args("ticker", router, key, "--period", "0.02"))
            await ticker.aexpect("READY")
            before = await seqs(sub, 5)
            assert before == list(range(before[0], before[0] + 5))
            await asyncio.to_thread(router.child.kill)
            await asyncio.to_thread(router.start)
            back = time.monotonic()
            # Whatever was queued before the crash comes first; then a gap (what was
            # published while the router was down is lost); then fresh, consecutive seqs.
            last = before[-1]
            while True:
                (seq,) = await seqs(sub, 1)
                assert seq > last
                if seq > last + 1:
                    break
                last = seq
            reconnect_s = time.monotonic() - back
            after = await seqs(sub, 5)
            assert after == list(range(seq + 1, seq + 6))
            assert reconnect_s < WAIT_S
            print(f"fresh messages {reconnect_s:.2f} s after the router was back")
            assert await asyncio.to_thread(ticker.finish) == 0

    run(body())


def test_tokens_queryables_and_subscribers_come_back_after_the_router_restarts(
    router: Router, spawn: Callable[..., Child]
) -> None:
    token_key = KEYS.alive("parking", "0")
    query_key = KEYS.state("site")

    async def answers(bus: ZenohBus) -> bool:
        try:
            return any(r.ok for r in await bus.query(query_key, timeout_s=0.5))
        except BusError:
            return False

    async def body() -> None:
        holder = spawn(*child_args("token", router, token_key))
        answerer = spawn(*child_args("queryable", router, query_key))
        await holder.aexpect("READY")
        await answerer.aexpect("READY")
        async with await ZenohBus.open(router.client()) as bus:
            watch = bus.watch_liveliness(KEYS.alive_watch())
            assert await asyncio.wait_for(watch.recv(), WAIT_S) == (token_key, True)
            assert await answers(bus)
            await asyncio.to_thread(router.child.kill)
            assert await asyncio.wait_for(watch.recv(), WAIT_S) == (token_key, False)
            assert not await answers(bus)
            await asyncio.sleep(1.0)
            await asyncio.to_thread(router.start)
            back = time.monotonic()
            assert await asyncio.wait_for(watch.recv(), 5.0) == (token_key, True)
            token_s = time.monotonic() - back
            while not await answers(bus):
                assert time.monotonic() - back < 5.0, "the queryable did not come back"
                await asyncio.sleep(0.05)
            print(f"token back {token_s:.2f} s, queryable {time.monotonic() - back:.2f} s")

    run(body())


def test_a_service_started_before_its_router_waits_for_it(spawn: Callable[..., Child]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key = KEYS.alive("gateway", "0")
    service = spawn("-m", "tests.runtime.bus_child", "serve", "--connect", endpoint, "--key", key)
    wait_for(lambda: "cannot reach the router" in service.stderr(), WAIT_S, "a retry warning")
    assert service.proc.poll() is None
    spawn("-m", "services.runtime.bus.router", "--listen", endpoint)
    service.expect("READY")

    async def body() -> None:
        async with await ZenohBus.open(BusSettings(connect=[endpoint])) as bus:
            watch = bus.watch_liveliness(KEYS.alive_watch())
            assert await asyncio.wait_for(watch.recv(), WAIT_S) == (key, True)

    run(body())
    service.proc.send_signal(signal.SIGTERM)
    assert service.proc.wait(WAIT_S) == 0, service.stderr()


def test_a_service_waiting_for_its_router_stops_on_a_signal(spawn: Callable[..., Child]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = spawn(
        "-m", "tests.runtime.bus_child", "serve", "--connect", endpoint, "--key", "itest/k"
    )
    wait_for(lambda: "cannot reach the router" in service.stderr(), WAIT_S, "a retry warning")
    stopped = time.monotonic()
    service.proc.send_signal(signal.SIGTERM)
    assert service.proc.wait(WAIT_S) == 0, service.stderr()
    assert time.monotonic() - stopped < 2.0  # not held up by the attempt under way
    assert "stopped before the bus opened" in service.stderr()


def test_a_stop_that_hangs_writes_every_threads_stack(
    router: Router, spawn: Callable[..., Child]
) -> None:
    service = spawn(*child_args("serve-stuck", router, "itest/k"))
    service.expect("READY")
    service.proc.send_signal(signal.SIGTERM)
    assert service.proc.wait(WAIT_S) == 0, service.stderr()
    err = service.stderr()
    assert '"msg": "stopping"' in err and '"signal": "SIGTERM"' in err, err
    # the dump names where the stop hung, and it came before the stop ended
    assert "Timeout (0:00:00.500000)!" in err and "in stuck_in_cleanup" in err, err
    assert err.index("in stuck_in_cleanup") < err.index('"msg": "stopped"'), err


def test_a_service_that_swallows_a_cancellation_still_stops(
    router: Router, spawn: Callable[..., Child]
) -> None:
    service = spawn(*child_args("serve-swallow", router, "itest/k"))
    service.expect("READY")
    service.proc.send_signal(signal.SIGTERM)
    service.expect("SWALLOWED")
    assert service.proc.wait(WAIT_S) == 0, service.stderr()
    assert '"msg": "stopped"' in service.stderr()


def test_a_process_that_leaves_its_bus_open_still_exits(
    router: Router, spawn: Callable[..., Child]
) -> None:
    leaker = spawn(*child_args("leak", router, KEYS.tracks()))
    leaker.expect("READY")
    assert leaker.proc.wait(WAIT_S) == 0
    assert "left open at exit" in leaker.stderr()


# --- the router ------------------------------------------------------------------------------


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_the_router_stops_cleanly_on_a_signal(router: Router, signum: int) -> None:
    router.child.proc.send_signal(signum)
    assert router.child.proc.wait(WAIT_S) == 0, router.child.stderr()
    assert "router stopped" in router.child.stderr()
    assert not port_open(router.port)


def test_an_in_process_router_checks_credentials(tmp_path: Path) -> None:
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("gateway:s3cret\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=run_router,
        args=([endpoint],),
        kwargs={
            "auth_dictionary_file": dictionary,
            "stop": stop,
            "on_ready": lambda _: ready.set(),
        },
        daemon=True,
    )
    thread.start()
    try:
        assert ready.wait(WAIT_S)

        async def body() -> None:
            good = BusSettings(connect=[endpoint], user="gateway", password=SecretStr("s3cret"))
            async with await ZenohBus.open(good) as bus:
                assert not bus.closed
            for user, password in [("gateway", SecretStr("wrong")), (None, None)]:
                bad = BusSettings(
                    connect=[endpoint], user=user, password=password, open_timeout_s=0.5
                )
                with pytest.raises(BusConnectError, match="cannot open a client session"):
                    await ZenohBus.open(bad)

        run(body())
    finally:
        stop.set()
        thread.join(WAIT_S)
    assert not thread.is_alive()


def test_a_client_without_a_router_fails_to_open() -> None:
    async def body() -> None:
        settings = BusSettings(connect=[f"tcp/127.0.0.1:{free_port()}"], open_timeout_s=0.3)
        with pytest.raises(BusConnectError, match="Unable to connect"):
            await ZenohBus.open(settings)

    run(body())


def test_closing_a_subscription_under_load_does_not_deadlock() -> None:
    async def body() -> None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        listen = BusSettings(mode="peer", listen=[endpoint], connect=[])
        async with (
            await ZenohBus.open(listen) as a,
            await ZenohBus.open(BusSettings(connect=[endpoint])) as b,
        ):

            async def flood(rounds: int) -> None:
                for _ in range(rounds):
                    for _ in range(200):
                        await a.publish("load/k", b"x" * 100)
                    await asyncio.sleep(0)

            for _ in range(20):
                sub = b.subscribe("load/*", queue_size=16)
                assert await a.wait_for_subscribers("load/k", timeout_s=WAIT_S)
                task = asyncio.ensure_future(flood(rounds=20))
                await asyncio.wait_for(sub.recv(), WAIT_S)
                sub.close()  # while Zenoh's threads are still delivering
                count = sub.received
                await asyncio.wait_for(task, WAIT_S)
                assert sub.received == count  # nothing is queued after close

    run(body())


def test_publishers_are_declared_once_per_key_and_reused() -> None:
    async def body() -> None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        listen = BusSettings(mode="peer", listen=[endpoint], connect=[])
        async with await ZenohBus.open(listen) as a:
            bus = ZenohBus(
                a.session, asyncio.get_running_loop(), max_publishers=2, publisher_idle_s=0.5
            )
            sub = a.subscribe("pub/*")
            for _ in range(3):
                await bus.publish("pub/a", b"1")
            first = bus._publishers[("pub/a", True)][0]
            await bus.publish("pub/a", b"1")
            assert bus._publishers[("pub/a", True)][0] is first
            await bus.publish("pub/b", b"2", reliable=False)
            drop = bus._publishers[("pub/b", False)][0]
            assert drop.congestion_control == zenoh.CongestionControl.DROP
            assert first.congestion_control == zenoh.CongestionControl.BLOCK
            # full of publishers in use: a new key goes through the session, nothing churns
            await bus.publish("pub/c", b"3")
            assert list(bus._publishers) == [("pub/a", True), ("pub/b", False)]
            await asyncio.sleep(0.6)  # pub/a idle: the next new key takes its place
            await bus.publish("pub/b", b"4", reliable=False)
            await bus.publish("pub/d", b"5")
            assert list(bus._publishers) == [("pub/b", False), ("pub/d", True)]
            await bus.publish("pub/a", b"6")  # through the session, still delivered
            got = [(await asyncio.wait_for(sub.recv(), WAIT_S)).payload for _ in range(9)]
            assert got == [b"1", b"1", b"1", b"1", b"2", b"3", b"4", b"5", b"6"]

    run(body())


# --- settings --------------------------------------------------------------------------------


def test_default_settings_are_a_client_of_the_local_router() -> None:
    s = BusSettings()
    assert (s.mode, s.connect, s.listen, s.multicast_scouting) == (
        "client",
        ["tcp/127.0.0.1:7447"],
        [],
        False,
    )
    conf = s.to_config_dict()
    assert conf["scouting/multicast"] == {"enabled": False}
    assert conf["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert "transport/auth/usrpwd" not in conf


def test_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PARKWISE_BUS_MODE", "peer")
    monkeypatch.setenv("PARKWISE_BUS_LISTEN", "tcp/127.0.0.1:7450, tcp/127.0.0.1:7451")
    monkeypatch.setenv("PARKWISE_BUS_CONNECT", '["tcp/10.0.0.2:7447"]')
    monkeypatch.setenv("PARKWISE_BUS_USER", "tracking")
    monkeypatch.setenv("PARKWISE_BUS_PASSWORD", "hunter2")
    monkeypatch.setenv("PARKWISE_BUS_QUERY_TIMEOUT_S", "1.5")
    s = BusSettings()
    assert s.mode == "peer"
    assert s.listen == ["tcp/127.0.0.1:7450", "tcp/127.0.0.1:7451"]
    assert s.connect == ["tcp/10.0.0.2:7447"]
    assert s.query_timeout_s == 1.5
    assert "hunter2" not in repr(s) and "hunter2" not in str(s.model_dump())
    assert s.to_config_dict()["transport/auth/usrpwd"] == {
        "user": "tracking",
        "password": "hunter2",
    }


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "client", "connect": []}, "a client needs at least one connect endpoint"),
        ({"mode": "client", "listen": ["tcp/127.0.0.1:7447"]}, "a client does not listen"),
        ({"mode": "router", "listen": []}, "a router needs at least one listen endpoint"),
        ({"mode": "peer", "connect": [], "listen": []}, "reaches no one"),
        ({"user": "u"}, "user and password go together"),
        ({"password": "p"}, "user and password go together"),
        ({"connect": ["127.0.0.1:7447"]}, "is not <protocol>/<address>"),
        ({"mode": "server"}, "mode"),
        ({"queue_size": 0}, "queue_size"),
        ({"open_timeout_s": 0}, "open_timeout_s"),
        ({"reconnect_initial_s": 5, "reconnect_max_s": 1}, "must not exceed"),
        ({"lease_s": 0.1}, "lease_s"),
        ({"conect": ["tcp/127.0.0.1:7447"]}, "conect"),
    ],
)
def test_nonsense_settings_are_refused(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        BusSettings(**kwargs)


def test_settings_build_a_zenoh_config() -> None:
    s = BusSettings(
        mode="router",
        listen=["tcp/127.0.0.1:7447"],
        connect=[],
        user="r",
        password=SecretStr("p"),
        open_timeout_s=2,
    )
    config = s.to_zenoh_config()
    assert orjson.loads(config.get_json("mode")) == "router"
    assert orjson.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert orjson.loads(config.get_json("connect/timeout_ms")) == 2000
    assert orjson.loads(config.get_json("scouting/multicast/enabled")) is False
    assert orjson.loads(config.get_json("transport/link/tx/lease")) == 3000
    assert orjson.loads(config.get_json("transport/link/tx/keep_alive")) == 4
    assert orjson.loads(config.get_json("connect/retry")) == {
        "period_init_ms": 250,
        "period_max_ms": 1000,
        "period_increase_factor": 2.0,
    }
    # the rest of the tx block keeps Zenoh's defaults
    assert orjson.loads(config.get_json("transport/link/tx/batch_size")) == 65535
    assert orjson.loads(config.get_json("transport/auth/usrpwd/user")) == "r"


def test_a_config_zenoh_refuses_is_a_bus_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    s = BusSettings()
    monkeypatch.setattr(
        BusSettings, "to_config_dict", lambda self: {"connect/no_such_key": 1}, raising=True
    )
    with pytest.raises(BusConfigError, match="no_such_key"):
        s.to_zenoh_config()
