"""The deployed router's authentication and ACL, over real Zenoh between processes.

The router runs in a child process with ``deploy/zenoh/router.json5`` and
``deploy/zenoh/users.txt`` as shipped (only the listen endpoint moved to a free
loopback port). The test process opens one client session per role with that role's
credentials, as the services do, and an ``operator`` session watches (subscribe-only).

For every role: a put it is allowed (through a declared publisher, as ``ZenohBus``
publishes, after waiting for it to learn of the watcher's subscription) reaches the
watcher, and a put it is not allowed (on a key another role owns) does not. "Does not"
is checked without sleeping: the forbidden put is sent first, on the same session, so
it would have arrived before the permitted one. Also: the queryables of parking, the
gateway and tracking answering the api (and no one answering for another), liveliness
tokens, a station that cannot eavesdrop on tracks, and a wrong or unknown password
refused at ``open()``. Last, the real gateway, tracking and parking run as their own
processes with their own users, fed by the replayer as ``station``: every report is
accepted and tracks and zone counts come out, so the ACL allows what the services do.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from pydantic import SecretStr

from field.replay.demo import write_demo_trace
from field.simulator.trace import read_trace
from services.parking.service import STATE_TOPICS
from services.runtime.bus import BusSettings
from services.runtime.bus.router_config import RouterConfigError, load_router_config
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import TrackEstimate, ZoneState, decode
from shared.frames import MeasurementFrame
from shared.keys import SiteKeys
from tests.field.procs import Proc, free_port

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "deploy" / "zenoh" / "router.json5"
USERS = REPO / "deploy" / "zenoh" / "users.txt"
USERS_ARGS = ["--dictionary-file", str(USERS)]
KEYS = SiteKeys("uab-campus")
WAIT_S = 10.0


def _passwords() -> dict[str, str]:
    lines = USERS.read_text().splitlines()
    pairs = (line.split(":", 1) for line in lines if line.strip() and not line.startswith("#"))
    return {user: password for user, password in pairs}


PASSWORDS = _passwords()


def _wait_for(predicate: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The router with the deployed config in a child process; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = Proc(
        "acl-router",
        [
            "services.runtime.bus.router_config",
            "--config",
            str(CONFIG),
            "--listen",
            endpoint,
            *USERS_ARGS,
        ],
        tmp_path_factory.mktemp("acl-logs"),
    )
    try:
        proc.wait_listening(port)
        yield endpoint
    finally:
        assert proc.stop() == 0, proc.tail()


def _config(endpoint: str, user: str, password: str) -> Any:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return conf


@dataclass
class Inbox:
    """What a callback received, with a condition to wait on (callbacks only append)."""

    items: list[tuple[str, str]] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def add(self, key: str, what: str) -> None:
        with self.cond:
            self.items.append((key, what))
            self.cond.notify_all()

    def wait_count(self, n: int, what: str) -> list[tuple[str, str]]:
        """Block until at least ``n`` items arrived; everything received so far."""
        with self.cond:
            if not self.cond.wait_for(lambda: len(self.items) >= n, WAIT_S):
                pytest.fail(f"timed out waiting for {what}; got {self.items}")
            return list(self.items)

    def wait_for(self, key: str, what: str = "put") -> list[tuple[str, str]]:
        """Block until ``(key, what)`` arrived; everything received so far."""
        with self.cond:
            if not self.cond.wait_for(lambda: (key, what) in self.items, WAIT_S):
                pytest.fail(f"{what} on {key} never arrived; got {self.items}")
            return list(self.items)


@pytest.fixture(scope="module")
def sessions(router: str) -> Iterator[dict[str, Any]]:
    """One open session per user, closed at the end."""
    opened: dict[str, Any] = {}
    try:
        for user, password in PASSWORDS.items():
            opened[user] = zenoh.open(_config(router, user, password))
        yield opened
    finally:
        for s in opened.values():
            s.close()


# every family of the key space, each as narrow as a service subscribes to it
WATCHED = [
    KEYS.field_reports(),
    KEYS.sim_truths(),
    KEYS.measurements(),
    KEYS.occupancy_changes(),
    KEYS.journal_heads(),
    KEYS.snapshot("tracking", "shard-0"),
    KEYS.rejects(),
    KEYS.tracks(),
    KEYS.spots(),
    KEYS.zones(),
    KEYS.panels(),
]


@pytest.fixture(scope="module")
def watcher(sessions: dict[str, Any]) -> Iterator[Inbox]:
    """The operator subscribed to every key family: what reaches the platform."""
    inbox = Inbox()
    subs = [
        sessions["operator"].declare_subscriber(
            expr,
            lambda s: inbox.add(str(s.key_expr), s.payload.to_string()),
            allowed_origin=zenoh.Locality.REMOTE,  # what came through the router only
        )
        for expr in WATCHED
    ]
    # declarations reach the router in order: once the last one is known, all are
    probe = sessions["parking"].declare_publisher(KEYS.panel("P0"))
    _wait_for(lambda: bool(probe.matching_status.matching), "the watcher's subscriptions")
    probe.undeclare()
    yield inbox
    for sub in subs:
        sub.undeclare()


def _put_checked(
    session: Any, inbox: Inbox, permitted: str, forbidden: str, tag: str
) -> list[tuple[str, str]]:
    """Put on ``forbidden`` (plain put), then ``permitted`` (declared publisher)."""
    session.put(forbidden, tag)
    publisher = session.declare_publisher(permitted)
    try:
        _wait_for(lambda: bool(publisher.matching_status.matching), f"a subscriber of {permitted}")
        publisher.put(tag)
        return inbox.wait_for(permitted, tag)
    finally:
        publisher.undeclare()


CASES = [
    # user, permitted put, forbidden put (a key another role owns)
    ("station", KEYS.rssi_report("obu-1"), KEYS.track("car-1")),
    ("station", KEYS.occupancy_report("S01"), KEYS.occupancy_change("S01")),
    ("station", KEYS.sim_truth("car-1"), KEYS.measurement_frame(0)),
    ("station", KEYS.rssi_frame("obu-1"), KEYS.measurement_frame(0)),
    ("gateway", KEYS.measurement_frame(0), KEYS.rssi_report("obu-1")),
    ("gateway", KEYS.measurement_frame(1), KEYS.rssi_frame("obu-1")),
    ("gateway", KEYS.occupancy_change("S01"), KEYS.spot("A01")),
    ("gateway", KEYS.reject("rssi", "schema"), KEYS.track("car-1")),
    ("gateway", KEYS.journal_head("0"), KEYS.zone("Z1")),
    ("tracking", KEYS.track("car-1"), KEYS.journal_head("0")),
    ("tracking", KEYS.snapshot("tracking", "shard-0"), KEYS.zone("Z1")),
    ("parking", KEYS.zone("Z1"), KEYS.snapshot("tracking", "shard-0")),
    ("tracking", KEYS.track("car-1"), KEYS.spot("A01")),
    ("parking", KEYS.spot("A01"), KEYS.occupancy_change("S01")),
    ("parking", KEYS.zone("Z1"), KEYS.track("car-1")),
    ("parking", KEYS.panel("P1"), KEYS.rssi_report("obu-1")),
]


@pytest.mark.parametrize(("user", "permitted", "forbidden"), CASES)
def test_each_role_puts_only_its_own_keys(
    sessions: dict[str, Any], watcher: Inbox, user: str, permitted: str, forbidden: str
) -> None:
    tag = f"{user}->{permitted}"
    got = _put_checked(sessions[user], watcher, permitted, forbidden, tag)
    assert (forbidden, tag) not in got, f"{user} could put on {forbidden}"


@pytest.mark.parametrize("user", ["api", "operator", "recorder"])
def test_readers_cannot_put_anything(sessions: dict[str, Any], watcher: Inbox, user: str) -> None:
    """api, operator and recorder put nothing; a station's put, sent after, arrives."""
    spoof = f"{user}-spoof"
    for key in [KEYS.rssi_report("obu-9"), KEYS.panel("P1"), KEYS.track("car-9")]:
        sessions[user].put(key, spoof)
    station = sessions["station"]
    got = _put_checked(station, watcher, KEYS.rssi_report("obu-9"), KEYS.zone("Z9"), user)
    assert [k for k, t in got if t == spoof] == [], got


def _answers(session: Any, key: str, timeout_s: float = WAIT_S) -> list[bytes]:
    """Every ok reply (no consolidation: two answers on the same key are both kept)."""
    replies = session.get(key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)
    return sorted(r.ok.payload.to_bytes() for r in replies if r.ok)


def _wait_queryable(session: Any, key: str) -> None:
    querier = session.declare_querier(key)
    try:
        _wait_for(lambda: bool(querier.matching_status.matching), f"a queryable of {key}")
    finally:
        querier.undeclare()


def test_each_owner_answers_its_own_queries_only(sessions: dict[str, Any]) -> None:
    """parking, gateway and tracking declare what their services declare; the api asks."""
    parking, gateway, tracking = sessions["parking"], sessions["gateway"], sessions["tracking"]
    api, station = sessions["api"], sessions["station"]

    def answer(owner: str) -> Callable[[Any], None]:
        return lambda q: q.reply(q.key_expr, owner.encode())

    # parking tries to answer for the gateway first: refused, so only the gateway answers
    declared = [parking.declare_queryable(KEYS.state_queryable("rejects"), answer("parking"))]
    declared += [
        parking.declare_queryable(expr, answer("parking"))
        for expr in [
            KEYS.guidance(),
            KEYS.operator(),
            *(KEYS.state_queryable(topic) for topic in STATE_TOPICS),
        ]
    ]
    declared.append(gateway.declare_queryable(KEYS.state_queryable("rejects"), answer("gateway")))
    # parking tries to answer for the gateway's journal: refused too
    spoofed_journal = parking.declare_queryable(KEYS.journal_query("0"), answer("parking"))
    declared.append(gateway.declare_queryable(KEYS.journal_query("0"), answer("gateway")))
    declared.append(
        tracking.declare_queryable(KEYS.state("tracking", "tracking-0"), answer("tracking"))
    )
    try:
        asked = {
            KEYS.guidance(): b"parking",
            KEYS.operator(): b"parking",
            **{KEYS.state(topic): b"parking" for topic in STATE_TOPICS},
            KEYS.state("zones", "Z1"): b"parking",
            KEYS.state("rejects"): b"gateway",
            KEYS.state("tracking", "tracking-0"): b"tracking",
        }
        for key, owner in asked.items():
            _wait_queryable(api, key)
            assert _answers(api, key) == [owner], key
        _wait_queryable(api, KEYS.journal_query("0"))
        assert _answers(api, KEYS.journal_query("0")) == [b"gateway"]
        # parking recovers from the gateway's journal (its own queryable, which would
        # answer its own query locally, gone first)
        spoofed_journal.undeclare()
        _wait_queryable(parking, KEYS.journal_query("0"))
        assert _answers(parking, KEYS.journal_query("0")) == [b"gateway"]
        # a field device must not read the platform's state: its query is dropped
        assert _answers(station, KEYS.state("zones"), timeout_s=1.0) == []
        assert _answers(station, KEYS.journal_query("0"), timeout_s=1.0) == []
    finally:
        for queryable in declared:
            queryable.undeclare()


def _collect_into(inbox: Inbox) -> Callable[[Any], None]:
    return lambda sample: inbox.add(str(sample.key_expr), "put")


def test_liveliness_tokens_only_under_the_own_service(
    sessions: dict[str, Any], watcher: Inbox
) -> None:
    inbox = Inbox()
    # with history, a token is seen even if it reaches the router before this watch does
    watch = (
        sessions["operator"]
        .liveliness()
        .declare_subscriber(
            KEYS.alive_watch(), lambda s: inbox.add(str(s.key_expr), str(s.kind)), history=True
        )
    )
    tokens = []
    try:
        foreign_of = {
            "tracking": KEYS.alive("parking", "7"),
            "parking": KEYS.alive("gateway", "7"),
            "gateway": KEYS.alive("tracking", "shard-9"),
            "api": KEYS.alive("parking", "9"),
        }
        for user, own in [
            ("tracking", KEYS.alive("tracking", "shard-0")),
            ("parking", KEYS.alive("parking", "0")),
            ("gateway", KEYS.alive("gateway", "0")),
            ("api", KEYS.alive("api", "0")),
        ]:
            foreign = foreign_of[user]
            live = sessions[user].liveliness()
            tokens.append(live.declare_token(foreign))
            tokens.append(live.declare_token(own))
            got = inbox.wait_for(own, "SampleKind.PUT")
            assert (foreign, "SampleKind.PUT") not in got, f"{user} declared {foreign}"
        # a late watcher with history (`parkwise health` under each service's own user)
        # sees the tokens that exist, and only the allowed ones
        expected = {
            KEYS.alive("tracking", "shard-0"),
            KEYS.alive("parking", "0"),
            KEYS.alive("gateway", "0"),
            KEYS.alive("api", "0"),
        }
        for user in ["gateway", "tracking", "parking", "api", "recorder"]:
            late = Inbox()
            history = (
                sessions[user]
                .liveliness()
                .declare_subscriber(KEYS.alive_watch(), _collect_into(late), history=True)
            )
            try:
                # a session sees its own tokens locally, the refused one included
                mine = {foreign_of[user]} if user in foreign_of else set()
                got = late.wait_count(len(expected | mine), f"{user} to see the tokens")
                assert {k for k, _ in got} - mine == expected, (user, got)
            finally:
                history.undeclare()
        # a station may not watch: once the router has sent it a later declaration, the
        # history it would have had is not there
        spy = Inbox()
        station_watch = (
            sessions["station"]
            .liveliness()
            .declare_subscriber(
                KEYS.alive_watch(), lambda s: spy.add(str(s.key_expr), "put"), history=True
            )
        )
        try:
            _station_synced(sessions, watcher)
            assert spy.items == []
        finally:
            station_watch.undeclare()
    finally:
        for token in tokens:
            token.undeclare()
        watch.undeclare()


_probes = itertools.count()


def _station_synced(sessions: dict[str, Any], watcher: Inbox) -> None:
    """Return once the router has everything the station sent, and the station everything
    the router sent it, so far.

    A station put reaching the watcher shows the first (one link, in order). Then a new
    field subscription is declared, on a key never used before: the router sends it to
    the station after whatever it sent before, so once the station's publisher matches
    it, everything earlier has been delivered to the station's callbacks.
    """
    n = next(_probes)
    _put_checked(
        sessions["station"],
        watcher,
        KEYS.rssi_report(f"obu-sync-{n}"),
        KEYS.zone("Z9"),
        f"sync-{n}",
    )
    probe = sessions["station"].declare_publisher(KEYS.rssi_report(f"obu-probe-{n}"))
    sub = sessions["operator"].declare_subscriber(
        KEYS.rssi_report(f"obu-probe-{n}"), lambda s: None
    )
    try:
        _wait_for(lambda: bool(probe.matching_status.matching), "the probe subscriber")
    finally:
        sub.undeclare()
        probe.undeclare()


def test_a_station_cannot_eavesdrop_on_tracks(sessions: dict[str, Any], watcher: Inbox) -> None:
    station, tracking = sessions["station"], sessions["tracking"]
    overheard = Inbox()
    spy = station.declare_subscriber(KEYS.tracks(), lambda s: overheard.add(str(s.key_expr), "put"))
    try:
        # the spy's declaration is at the router once a later put of the station is through
        _put_checked(station, watcher, KEYS.rssi_report("obu-3"), KEYS.zone("Z3"), "spy-ready")
        _put_checked(tracking, watcher, KEYS.track("car-2"), KEYS.spot("A02"), "track-car-2")
        # the router forwards a put to each subscriber as it takes it in
        _station_synced(sessions, watcher)
        assert overheard.items == []
    finally:
        spy.undeclare()


@pytest.mark.parametrize(
    ("user", "password"), [("station", "not-the-password"), ("intruder", "anything")]
)
def test_wrong_credentials_are_refused_at_open(router: str, user: str, password: str) -> None:
    with pytest.raises(zenoh.ZError):
        session: Any = zenoh.open(_config(router, user, password))
        session.close()


def test_the_config_refuses_a_missing_credentials_file(tmp_path: Path) -> None:
    with pytest.raises(RouterConfigError, match="no credentials file"):
        load_router_config(CONFIG, dictionary_file=tmp_path / "nope.txt")
    config = load_router_config(CONFIG, listen=["tcp/127.0.0.1:0"], dictionary_file=USERS)
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"


def test_the_platform_runs_under_the_acl(router: str, tmp_path: Path) -> None:
    """gateway, tracking and parking as their own processes with their own users, fed
    by the replayer as ``station`` and watched as ``recorder``: nothing is refused."""
    trace = tmp_path / "short.jsonl"
    write_demo_trace(
        REPO / "deploy" / "sites" / "uab-campus.geojson",
        trace,
        vehicles=3,
        duration_s=20.0,
        seed=13,
    )
    kinds = [kind for _, kind, _ in read_trace(trace)]

    def as_user(user: str, **extra: str) -> dict[str, str]:
        return {"PARKWISE_BUS_USER": user, "PARKWISE_BUS_PASSWORD": PASSWORDS[user], **extra}

    connect = ["--connect", router]
    services = [
        Proc(
            "gateway",
            ["services.cli", "gateway", "uab-campus", *connect],
            tmp_path,
            as_user("gateway"),
        ),
        Proc(
            "tracking",
            ["services.cli", "tracking", "uab-campus", *connect],
            tmp_path,
            as_user("tracking"),
        ),
        Proc(
            "parking",
            ["services.cli", "parking", "uab-campus", *connect],
            tmp_path,
            as_user("parking", DATABASE_URL=f"sqlite:///{tmp_path / 'parking.db'}"),
        ),
    ]

    async def scenario() -> None:
        settings = BusSettings(
            connect=[router], user="recorder", password=SecretStr(PASSWORDS["recorder"])
        )
        async with await ZenohBus.open(settings) as bus:
            meas = bus.subscribe(KEYS.measurements(), queue_size=100_000)
            tracks = bus.subscribe(KEYS.tracks(), queue_size=100_000)
            zones = bus.subscribe(KEYS.zones(), queue_size=100_000)
            rejects = bus.subscribe(KEYS.rejects(), queue_size=100_000)
            alive = bus.watch_liveliness(KEYS.alive_watch())
            up: set[str] = set()
            async with asyncio.timeout(WAIT_S * 2):
                while not {KEYS.alive("tracking", "shard-0"), KEYS.alive("parking", "0")} <= up:
                    event = await alive.recv()
                    if event.alive:
                        up.add(event.key)
            # each container's healthcheck, with that container's user
            checks = [
                Proc(
                    f"health-{name}",
                    ["services.cli", "health", name, *connect],
                    tmp_path,
                    as_user(name),
                )
                for name in ("gateway", "tracking", "parking")
            ]
            for check in checks:
                assert await asyncio.to_thread(check.wait) == 0, (check.name, check.tail())
            replayer = Proc(
                "replay",
                ["field.replay", "replay", str(trace), "--speed", "10", *connect],
                tmp_path,
                as_user("station"),
            )
            assert await asyncio.to_thread(replayer.wait) == 0, replayer.tail()
            summary = replayer.last_json()
            assert summary["stopped"] is False and summary["no_subscriber"] in ([], ["truth"])
            vehicles: set[str] = set()
            zone_ids: set[str] = set()
            accepted = 0
            async with asyncio.timeout(WAIT_S):
                while accepted < kinds.count("rssi") or len(vehicles) < 3 or len(zone_ids) < 2:
                    while (sample := meas.get_nowait()) is not None:
                        accepted += len(decode(MeasurementFrame, sample.payload).reports)
                    while (sample := tracks.get_nowait()) is not None:
                        vehicles.add(decode(TrackEstimate, sample.payload).vehicle)
                    while (sample := zones.get_nowait()) is not None:
                        zone_ids.add(decode(ZoneState, sample.payload).zone)
                    await asyncio.sleep(0.01)
            assert accepted == kinds.count("rssi")
            assert vehicles == {"car-0", "car-1", "car-2"} and zone_ids == {"Z1", "Z2"}
            assert rejects.get_nowait() is None
        # the services' own queryables answer the api (the recorder may not ask)
        api_settings = BusSettings(
            connect=[router], user="api", password=SecretStr(PASSWORDS["api"])
        )
        async with await ZenohBus.open(api_settings) as api:
            for key in [
                KEYS.state("zones"),
                KEYS.state("rejects"),
                KEYS.state("tracking", "tracking-0"),
            ]:
                assert await api.wait_for_queryables(key, timeout_s=WAIT_S), key
                replies = await api.query(key, timeout_s=WAIT_S)
                assert [r.ok for r in replies] == [True], (key, replies)

    try:
        asyncio.run(scenario())
        for proc in services:
            assert proc.stop() == 0, (proc.name, proc.tail())
    finally:
        for proc in services:
            proc.kill()


def test_only_tracking_declares_candidate_tokens(sessions: dict[str, Any]) -> None:
    """A standby's candidate token (tracking shard ownership) is tracking's alone."""
    inbox = Inbox()
    group = KEYS.candidates("tracking", "shard-5")
    watch = (
        sessions["operator"]
        .liveliness()
        .declare_subscriber(group, lambda s: inbox.add(str(s.key_expr), str(s.kind)), history=True)
    )
    spoof = KEYS.candidate("tracking", "shard-5", "from-parking")
    own = KEYS.candidate("tracking", "shard-5", "standby-1")
    tokens = [
        sessions["parking"].liveliness().declare_token(spoof),
        sessions["tracking"].liveliness().declare_token(own),
    ]
    try:
        got = inbox.wait_for(own, "SampleKind.PUT")
        assert (spoof, "SampleKind.PUT") not in got
    finally:
        for token in tokens:
            token.undeclare()
        watch.undeclare()
