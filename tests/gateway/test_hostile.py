"""Hostile input: every bad field message refused with its reason, no valid one lost.

The fast tests run the corpus and generated messages of ``bench.hostile``
through an in-process ``FieldValidator``; the storm test runs the full 10,000 through a
real router and gateway process over Zenoh (about 25 s on the 2-core build machine).
"""

from __future__ import annotations

import asyncio
import hashlib
import random
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from bench import hostile
from bench.hostile import (
    Accepted,
    Hostile,
    ValidTraffic,
    classify,
    corpus,
    derive,
    generate,
)
from gateway.service import GatewayService
from gateway.validation import FieldValidator, Reason, Refusal
from services.runtime.bus import MemoryBus, MemoryNetwork
from shared.contracts import Reject, decode
from shared.keys import SiteKeys
from shared.site import Site

ROOT = Path(__file__).resolve().parents[2]
NOW = 1_765_533_600_000


def _check(
    v: FieldValidator, kind: str, source: str, payload: bytes, frame: bool = False
) -> object:
    if frame:  # a whole frame: its refusal, else each item's outcome in turn (the first bad)
        items = v.check_frame(payload, source)
        if isinstance(items, Refusal):
            return items
        outs = [v.check_rssi(bytes(i), NOW, source) for i in items]
        return next((o for o in outs if isinstance(o, Refusal)), outs[-1])
    if kind == "rssi":
        return v.check_rssi(payload, NOW, source)
    return v.check_occupancy(payload, NOW, source)


def _refusals(site: Site, items: list[Hostile]) -> list[tuple[str, str, object]]:
    """Run items through one validator (derived ones after their base); what went wrong."""
    sensors = [s.id for s in site.sensors]
    v = FieldValidator(site)
    traffic = ValidTraffic(sensors, random.Random(1))
    rng = random.Random(2)
    for acc in (traffic.rssi(NOW), traffic.occupancy(NOW)):
        assert not isinstance(_check(v, acc.kind, acc.source, acc.payload), Refusal)
    wrong: list[tuple[str, str, object]] = []
    for item in items:
        if item.derive:
            item = derive(item, traffic.base(item.kind), rng)
        out = _check(v, item.kind, item.source, item.payload, item.frame)
        if not isinstance(out, Refusal) or out.reason != item.expected:
            wrong.append((item.name, str(item.expected), out))
    # nothing refused above left a trace: the next valid reports still pass
    for acc in (traffic.rssi(NOW), traffic.occupancy(NOW)):
        assert not isinstance(_check(v, acc.kind, acc.source, acc.payload), Refusal)
    return wrong


def test_every_corpus_item_is_refused_with_its_reason(site: Site) -> None:
    items = corpus(NOW, [s.id for s in site.sensors])
    names = {i.name.split(":")[0] for i in items}
    assert {"truncated", "literal", "invalid_utf8", "oversized", "top_level", "schema"} <= names
    assert {"too_many_readings", "rssi_out_of_range", "unknown_sensor", "clock_skew"} <= names
    assert {"source_mismatch", "duplicate", "replayed_seq", "replayed_old_seq"} <= names
    assert {i.expected for i in items} == set(Reason)
    assert _refusals(site, items) == []


def test_generated_items_are_refused_with_their_reason_and_reproducible(site: Site) -> None:
    sensors = [s.id for s in site.sensors]
    gen = generate(1_500, 7, NOW, sensors)
    assert len(gen.bad) == 1_500
    assert sum(i.name.startswith("hypothesis:") for i in gen.bad) > 900
    assert _refusals(site, gen.bad) == []
    again = generate(1_500, 7, NOW, sensors)
    assert [(i.name, i.source, i.payload) for i in again.bad] == [
        (i.name, i.source, i.payload) for i in gen.bad
    ]


def _outcomes(v: FieldValidator, items: list[Hostile], sent: list[Accepted]) -> list[object]:
    out: list[object] = []
    for acc in sent:
        r = _check(v, acc.kind, acc.source, acc.payload)
        out.append(("refused", r.reason, r.detail) if isinstance(r, Refusal) else "accepted")
    for item in items:
        r = _check(v, item.kind, item.source, item.payload, item.frame)
        out.append(("refused", r.reason, r.detail) if isinstance(r, Refusal) else "accepted")
    return out


def test_the_fast_path_accepts_exactly_what_the_full_path_accepts(site: Site) -> None:
    """The same messages in the same order through both: the same outcome, reason and detail."""
    sensors = [s.id for s in site.sensors]
    traffic = ValidTraffic(sensors, random.Random(5))
    sent = [traffic.next(NOW) for _ in range(300)] + [e(NOW) for e in traffic.edge_cases()]
    rng = random.Random(6)
    items = [
        derive(i, traffic.base(i.kind), rng) if i.derive else i
        for i in corpus(NOW, sensors) + generate(1_500, 11, NOW, sensors).bad
    ]
    # replays of what was accepted, and of each item, exercise the sequence numbers
    items += [Hostile(a.name, a.kind, a.source, a.payload, Reason.DUPLICATE) for a in sent[:50]]
    fast, full = FieldValidator(site), FieldValidator(site, fast=False)
    got_fast, got_full = _outcomes(fast, items, sent), _outcomes(full, items, sent)
    assert got_fast == got_full
    assert got_fast.count("accepted") >= len(sent)
    assert fast.counters == full.counters


_FINGERPRINT = """
import hashlib, sys
from bench.hostile import generate
n, seed, now = map(int, sys.argv[1:])
gen = generate(n, seed, now, [f"S{i:02d}" for i in range(1, 21)])
h = hashlib.sha256()
for i in gen.bad:
    h.update(repr((i.name, i.kind, i.source, i.payload, str(i.expected))).encode())
print(h.hexdigest())
"""


def test_the_same_seed_gives_the_same_messages_whatever_the_caller_imported() -> None:
    """Hypothesis draws literals from loaded project modules; the generator must not."""
    args = ["800", "5", str(NOW)]
    here = subprocess.run(
        [sys.executable, "-c", _FINGERPRINT, *args], capture_output=True, check=True, cwd=ROOT
    )
    with_cli = subprocess.run(
        [
            sys.executable,
            "-c",
            "import services.cli, services.runtime.bus.router\n" + _FINGERPRINT,
            *args,
        ],
        capture_output=True,
        check=True,
        cwd=ROOT,
    )
    assert here.stdout == with_cli.stdout and len(here.stdout.strip()) == 64
    # and in this process, with the whole test suite loaded
    gen = generate(800, 5, NOW, [f"S{i:02d}" for i in range(1, 21)])
    digest = hashlib.sha256()
    for i in gen.bad:
        digest.update(repr((i.name, i.kind, i.source, i.payload, str(i.expected))).encode())
    assert digest.hexdigest() == here.stdout.decode().strip()


def test_valid_traffic_and_its_edge_cases_are_accepted(site: Site) -> None:
    sensors = [s.id for s in site.sensors]
    v = FieldValidator(site)
    traffic = ValidTraffic(sensors, random.Random(3))
    sent = [traffic.next(NOW) for _ in range(200)] + [e(NOW) for e in traffic.edge_cases()]
    for acc in sent:
        assert classify(acc.kind, acc.source, acc.payload, NOW, frozenset(sensors)).reason is None
        out = _check(v, acc.kind, acc.source, acc.payload)
        assert not isinstance(out, Refusal), (acc.name, out)


def test_the_gateway_publishes_a_reject_for_every_odd_source_item(site: Site) -> None:
    """The items whose Reject names a source that is no identifier (see ODD_SOURCES)."""
    items = [i for i in generate(600, 0, NOW, [s.id for s in site.sensors]).bad if i.odd_source]
    assert len(items) > 20

    async def scenario() -> list[Reject]:
        net = MemoryNetwork()
        field, gw_bus, watcher = MemoryBus(net), MemoryBus(net), MemoryBus(net)
        keys = SiteKeys(site.id)
        gw = GatewayService(site, gw_bus, clock_ms=lambda: NOW)
        rejects = watcher.subscribe(keys.rejects(), queue_size=10_000)
        task = asyncio.create_task(gw.run())
        await asyncio.sleep(0)
        for item in items:
            await field.publish(hostile.field_key(item.kind, item.source), item.payload)
        await asyncio.sleep(0.2)
        task.cancel()
        got = []
        while (s := rejects.get_nowait()) is not None:
            got.append(decode(Reject, s.payload))
        return got

    got = asyncio.run(scenario())
    assert [r.reason for r in got] == [str(i.expected) for i in items]


@pytest.mark.timeout(180)
def test_storm_through_the_real_gateway_refuses_every_bad_message_and_loses_nothing() -> None:
    # twice the bench's default rates: the storm takes 5 s
    f = hostile.run_hostile(
        n_bad=10_000, rate_hz=600.0, bad_rate_hz=2_000.0, seed=0, include_odd_sources=True
    )
    assert f["crashes"] == 0 and f["gateway_alive_after"] and f["gateway_exit_code"] == 0
    assert f["accepts_after_storm"]
    # the bad messages, and the bad reports of the station frames (each refused alone)
    assert f["sent_bad"] == 10_000 + f["frame_bad_items"] and f["frame_bad_items"] > 100
    assert f["frame_valid_items"] > 300  # the good reports of those frames, each delivered
    assert f["refused"] == f["sent_bad"], f["mismatch_examples"]
    assert f["mismatches"] == 0 and f["unrefused"] == 0 and f["unexpected_rejects"] == 0
    assert f["reasons"] == f["expected_reasons"]
    assert set(f["reasons"]) == {str(r) for r in Reason}
    assert f["sent_valid"] > 2_500
    assert f["lost_valid"] == 0 and f["delivered_valid"] == f["sent_valid"], f["lost_examples"]
    assert f["leaked_bad"] == 0 and f["misrouted"] == 0 and f["observer_dropped"] == 0
    assert f["gateway_internal_errors"] == 0 and f["gateway_dropped_queue_full"] == 0
    # messages on keys outside the key space: no Reject, but counted by the gateway
    assert f["gateway_counted_bad_keys"] == {
        k: f["sent_bad_keys"].get(k, 0) for k in ("bad_keys", "ignored_keys")
    }


def test_register_adds_the_bench_command() -> None:
    app = typer.Typer()
    register_into = typer.Typer()
    hostile.register(register_into)
    app.add_typer(register_into, name="bench")
    result = CliRunner().invoke(app, ["bench", "hostile", "--help"])
    assert result.exit_code == 0
    for option in ("--bad", "--seed", "--rate", "--bad-rate", "--odd-sources"):
        assert option in result.output
