"""Hostile input against the real gateway: a storm of bad field messages in valid traffic.

A router and the gateway (``parkwise gateway``) run as their own processes. This process
is the field: a plain Zenoh client session publishing valid RSSI and occupancy reports of
simulated stations and of the spot sensors of ``uab-campus`` at a steady rate, with bad
messages mixed in; and a second session (a ``ZenohBus``) watching what comes out:
accepted reports in the measurement frames of ``meas/<shard>`` (each frame's items taken
back as they were sent) and on ``occupancy/<sensor>``, refusals on
``reject/<kind>/<reason>``.

The bad messages are

- a corpus of known nasties (``corpus()``): truncated JSON, NaN/Infinity literals,
  ``1e309``, ``2**64``, ``-0``, deep nesting, invalid UTF-8, ids with RTL / zero-width /
  emoji / NUL / Zenoh metacharacters, 65 and 10,000 readings, payloads over 16 KiB, wrong
  types, bools for numbers, missing and extra fields, duplicate keys, JSON arrays,
  strings and numbers at the top level, future and ancient timestamps, a station or
  sensor that is not the one of the key, re-sent (duplicate) and replayed sequence
  numbers;
- Hypothesis-generated mutations of valid reports (``hypothesis_items()``), seeded;
- station frames (``field/rssi-frame/<station>``): bad as a whole in the corpus (not JSON,
  not a frame, too many reports, too large, another station's), and, in the storm, about
  one message in 50 a frame of valid reports with one or two bad ones among them
  (``ValidTraffic.frame``): each bad report must be refused alone, the others delivered.

Every bad message carries the reason the gateway must give. A corpus item's reason is
known by construction (and checked against ``classify``); a generated one is *classified*
by ``classify()``, an independent implementation of the rules of
``gateway/validation.py`` over the wire contracts (``shared/contracts.py``) and the site.
A generated message that could be accepted (a mutation that happened to stay valid, or a
timestamp too close to gateway time to call) is discarded, never counted as bad. A bad
message goes on a key of its own (``.../field/rssi/hc-042``) where the rules allow, so
its ``Reject`` (which echoes the key and the payload size) is matched to it exactly; the
others (duplicates, replays, reports of real sensors) are matched as a multiset per
``(kind, key, size)``. Valid reports, edge cases among them (64 readings, exactly 16 KiB,
RSSI at the bounds, ...), are matched by their bytes on the output keys.

Messages on keys outside the key space (``field/rssi/obu é``, ``field/rssi/*``, ...) are
sent too; the gateway counts them (``bad_keys``, ``ignored_keys``) and publishes no
``Reject`` for them, so they are reported apart, against the gateway's final stats.

Odd sources (``ODD_SOURCES``): a bad message whose station or sensor (in its payload or
its key) is not an identifier must still get a ``Reject``, one that names no source or
the other, valid one. Such messages are flagged ``odd_source``; ``include_odd_sources=False``
leaves them out.

    python -m bench.hostile --bad 10000 --seed 0 --rate 300
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random
import sys
import tempfile
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Protocol
from unittest import mock

import msgspec
import orjson
import typer
from rich.console import Console
from rich.table import Table

from bench.procs import ServiceProcess, start_router
from gateway.journal import report_bytes
from gateway.validation import GatewayLimits, Reason
from services.console import phase
from services.runtime.bus import BusSettings, Sample, Subscription
from services.runtime.clock import wall_ms
from shared.contracts import (
    ContractError,
    OccupancyEntry,
    OccupancyReport,
    Reject,
    RssiReport,
    validate,
)
from shared.ids import is_identifier as shared_is_identifier
from shared.keys import SiteKeys, parse_meas, parse_occupancy_change, shard_of
from shared.site import load_site

if TYPE_CHECKING:
    from hypothesis.strategies import SearchStrategy

__all__ = [
    "ODD_SOURCES",
    "Accepted",
    "BadKey",
    "Generated",
    "Hostile",
    "ValidTraffic",
    "Verdict",
    "bad_keys",
    "classify",
    "corpus",
    "derive",
    "generate",
    "hypothesis_items",
    "register",
    "run_hostile",
    "summary",
]

ROOT = Path(__file__).resolve().parents[1]
SITE_ID = "uab-campus"
SITE_PATH = ROOT / "deploy" / "sites" / f"{SITE_ID}.geojson"
LIMITS = GatewayLimits()  # what `parkwise gateway` runs with
SHARDS = 4
SEQ_BASE = 1_000_000  # valid traffic numbers from here: lower numbers are "too old" replays
HORIZON_MS = 900_000  # the gateway's clock reads within [t0, t0 + this] for messages of t0
ODD_SOURCES = {
    "reject_source": (
        "a Reject names its source only when that is an Identifier: a payload station or "
        "sensor outside [A-Za-z0-9_.:-], or a key chunk that starts with _ . : - or is "
        "longer than 64, must still be refused with a Reject (naming the other source, or none)"
    ),
}

Kind = Literal["rssi", "occupancy"]
KINDS: tuple[Kind, ...] = ("rssi", "occupancy")
Made = tuple[Kind, str, bytes]  # the key's kind, the key's station/sensor chunk, the payload
_PH = "@@PH@@"  # a placeholder string, replaced by raw JSON text after serialisation
_PH_BYTES = b'"' + _PH.encode() + b'"'


def _dumps(obj: object) -> bytes:
    return orjson.dumps(obj)


def is_identifier(value: object) -> bool:
    """Whether ``value`` is a valid ``Identifier`` of the wire contracts."""
    return shared_is_identifier(value)


def field_key(kind: Kind | Literal["rssi-frame"], source: str) -> str:
    """The field key of a station or sensor chunk, unchecked (hostile chunks included)."""
    return f"parkwise/{SITE_ID}/field/{kind}/{source}"


# --- messages -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Hostile:
    """One bad field message: where it goes, its bytes and the reason it must be refused with.

    ``derive`` names a message made at send time from a report accepted shortly before
    (``duplicate``, ``duplicate_respaced``, ``replayed_seq``, ``replayed_old_seq``); its
    ``source`` and ``payload`` are filled in then by ``derive()``.
    """

    name: str
    kind: Kind
    source: str
    payload: bytes
    expected: Reason
    derive: str = ""
    odd_source: bool = False
    frame: bool = False  # published on field/rssi-frame/<source>: a frame or one of its items

    @property
    def key(self) -> str:
        """The field key it is published on."""
        return field_key("rssi-frame" if self.frame else self.kind, self.source)


@dataclass(frozen=True, slots=True)
class BadKey:
    """A field message on a key outside the Parkwise key space (counted, never refused)."""

    name: str
    key: str
    payload: bytes
    counter: str  # the gateway counter it lands in: bad_keys or ignored_keys


@dataclass(frozen=True, slots=True)
class Accepted:
    """A valid report: where it goes, the object and its bytes."""

    kind: Kind
    source: str
    obj: dict[str, Any]
    payload: bytes
    name: str = "valid"


@dataclass(frozen=True, slots=True)
class Verdict:
    """What the gateway must do with a message: refuse it with ``reason``, or maybe accept it.

    ``reject_source`` is the source the gateway names in the ``Reject``; when it is no
    identifier the ``Reject`` names another source or none (``ODD_SOURCES``).
    """

    reason: Reason | None
    reject_source: str | None = None

    @property
    def odd_source(self) -> bool:
        return self.reason is not None and not is_identifier(self.reject_source)


def _json_object(source: str, payload: bytes, max_bytes: int) -> dict[str, Any] | Verdict:
    """The payload as a JSON object, or the refusal of its size, its JSON or its shape."""
    if len(payload) > max_bytes:
        return Verdict(Reason.OVERSIZED, source)
    try:
        raw = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return Verdict(Reason.MALFORMED_JSON, source)
    if not isinstance(raw, dict):
        return Verdict(Reason.NOT_AN_OBJECT, source)
    return raw


def classify_frame(source: str, payload: bytes, *, limits: GatewayLimits = LIMITS) -> Verdict:
    """The refusal a whole station frame on ``field/rssi-frame/<source>`` must get, or
    ``Verdict(None)`` when it is a frame (its items are then each a report, ``classify``).
    """
    raw = _json_object(source, payload, limits.max_frame_bytes)
    if isinstance(raw, Verdict):
        return raw
    station, reports = raw.get("station"), raw.get("reports")
    if (
        set(raw) != {"v", "station", "reports"}
        or type(raw["v"]) is not int
        or raw["v"] != 1
        or not is_identifier(station)
        or not isinstance(reports, list)
    ):
        return Verdict(Reason.NOT_A_FRAME, source)
    if station != source:
        return Verdict(Reason.SOURCE_MISMATCH, source)
    if len(reports) > limits.max_frame_reports:
        return Verdict(Reason.TOO_MANY_REPORTS, source)
    if not reports:
        return Verdict(Reason.NOT_A_FRAME, source)
    return Verdict(None)


def classify(
    kind: Kind,
    source: str,
    payload: bytes,
    now_ms: int,
    sensors: frozenset[str],
    *,
    limits: GatewayLimits = LIMITS,
    horizon_ms: int = HORIZON_MS,
) -> Verdict:
    """The refusal a message published on ``field/<kind>/<source>`` must get, if certain.

    The stateless rules of the gateway, in its order, re-implemented over the wire
    contracts and the site. ``Verdict(None)`` means the message could be accepted: it
    passes every stateless rule and its timestamp is not certainly off for a gateway
    clock anywhere in ``[now_ms, now_ms + horizon_ms]`` (whether it is accepted then
    depends on the sequence numbers seen before: no hostile message).
    """
    raw = _json_object(source, payload, limits.max_payload_bytes)
    if isinstance(raw, Verdict):
        return raw
    try:
        model = validate(RssiReport if kind == "rssi" else OccupancyReport, raw)
    except ContractError:
        named = raw.get("station", raw.get("sensor"))  # what the gateway names as the source
        picked = named if isinstance(named, str) and len(named) <= 64 else None
        return Verdict(Reason.SCHEMA, picked or source)
    if isinstance(model, RssiReport):
        who = model.station
        if who != source:
            return Verdict(Reason.SOURCE_MISMATCH, source)
        if len(model.readings) > limits.max_readings:
            return Verdict(Reason.TOO_MANY_READINGS, who)
        for r in model.readings:
            if not limits.rssi_min_dbm <= r.rssi_dbm <= limits.rssi_max_dbm:
                return Verdict(Reason.RSSI_OUT_OF_RANGE, who)
            if r.sensor not in sensors:
                return Verdict(Reason.UNKNOWN_SENSOR, who)
    else:
        assert isinstance(model, OccupancyReport)
        who = model.sensor
        if who != source:
            return Verdict(Reason.SOURCE_MISMATCH, source)
        if who not in sensors:
            return Verdict(Reason.UNKNOWN_SENSOR, who)
    too_old = model.ts_ms < now_ms - limits.max_past_skew_ms
    too_new = model.ts_ms > now_ms + horizon_ms + limits.max_future_skew_ms
    if too_old or too_new:
        return Verdict(Reason.CLOCK_SKEW, who)
    return Verdict(None)


# --- valid traffic ---------------------------------------------------------------------------


def _rssi_obj(
    station: str, seq: int, ts_ms: int, readings: Sequence[tuple[str, float]]
) -> dict[str, Any]:
    return {
        "v": 1,
        "station": station,
        "vehicle": f"car-{station}",
        "seq": seq,
        "ts_ms": ts_ms,
        "readings": [{"sensor": s, "rssi_dbm": r} for s, r in readings],
    }


def _occ_obj(sensor: str, seq: int, ts_ms: int, occupied: bool = True) -> dict[str, Any]:
    return {
        "v": 1,
        "sensor": sensor,
        "seq": seq,
        "ts_ms": ts_ms,
        "occupied": occupied,
        "battery_v": 3.02,
    }


Edit = Callable[[dict[str, Any]], bytes]  # a valid report object -> the bytes sent


def _pad_to_limit(obj: dict[str, Any]) -> bytes:
    body = _dumps(obj)
    return body + b" " * (LIMITS.max_payload_bytes - len(body))


def _escape_sensor(obj: dict[str, Any]) -> bytes:
    sensor = obj["readings"][0]["sensor"]
    escaped = "".join(f"\\u{ord(c):04x}" for c in sensor)
    return _dumps(obj).replace(f'"{sensor}"'.encode(), f'"{escaped}"'.encode(), 1)


def _set(**over: Any) -> Edit:
    return lambda obj: _dumps({**obj, **over})


def _drop(field: str) -> Edit:
    return lambda obj: _dumps({k: v for k, v in obj.items() if k != field})


def _readings(readings: list[tuple[str, float | int]]) -> Edit:
    return lambda obj: _dumps(
        {**obj, "readings": [{"sensor": s, "rssi_dbm": r} for s, r in readings]}
    )


def _ts_shift(ms: int) -> Edit:
    return lambda obj: _dumps({**obj, "ts_ms": obj["ts_ms"] + ms})


class ValidTraffic:
    """Valid reports of simulated stations (one per vehicle) and of the site's spot sensors.

    Each source numbers its reports from ``SEQ_BASE`` up; the latest reports of each kind
    are kept, for the duplicates and replays made from them.
    """

    def __init__(self, sensors: Sequence[str], rng: random.Random, stations: int = 24) -> None:
        self.sensors = list(sensors)
        self.rng = rng
        self.stations = [f"obu-{i}" for i in range(stations)]
        self.seq: Counter[str] = Counter()
        self.recent: dict[Kind, deque[Accepted]] = {k: deque(maxlen=64) for k in KINDS}

    def _next_seq(self, source: str) -> int:
        self.seq[source] += 1
        return SEQ_BASE + self.seq[source]

    def _rssi_obj(self, now_ms: int) -> dict[str, Any]:
        station = self.rng.choice(self.stations)
        picked = self.rng.sample(self.sensors, self.rng.randint(3, 12))
        readings = [(s, round(self.rng.uniform(-95.0, -40.0), 1)) for s in picked]
        return _rssi_obj(station, self._next_seq(station), now_ms, readings)

    def _occ_obj(self, now_ms: int) -> dict[str, Any]:
        sensor = self.rng.choice(self.sensors)
        obj = _occ_obj(sensor, self._next_seq(sensor), now_ms, self.rng.random() < 0.5)
        obj["battery_v"] = round(self.rng.uniform(2.8, 3.3), 2)
        return obj

    def _accept(
        self, kind: Kind, obj: dict[str, Any], edit: Edit = _dumps, name: str = "valid"
    ) -> Accepted:
        payload = edit(obj)
        source = obj["station"] if kind == "rssi" else obj["sensor"]
        acc = Accepted(kind, source, orjson.loads(payload), payload, name)
        self.recent[kind].append(acc)
        return acc

    def rssi(self, now_ms: int) -> Accepted:
        return self._accept("rssi", self._rssi_obj(now_ms))

    def occupancy(self, now_ms: int) -> Accepted:
        return self._accept("occupancy", self._occ_obj(now_ms))

    def frame(self, now_ms: int) -> tuple[str, bytes, list[Accepted], list[Hostile]]:
        """A station frame of valid reports with a bad one or two among them: the station,
        the frame, its valid reports (each delivered) and its bad ones (each refused)."""
        station = self.rng.choice(self.stations)
        good: list[Accepted] = []
        for _ in range(self.rng.randint(2, 6)):
            obj = self._rssi_obj(now_ms)
            obj = {**obj, "station": station, "seq": self._next_seq(station)}
            good.append(self._accept("rssi", obj, name="frame item"))
        s0 = self.sensors[0]
        bad_objs: dict[Reason, dict[str, Any]] = {
            Reason.UNKNOWN_SENSOR: _rssi_obj(
                station, self._next_seq(station), now_ms, [("S99", -60.0)]
            ),
            Reason.RSSI_OUT_OF_RANGE: _rssi_obj(
                station, self._next_seq(station), now_ms, [(s0, -200.0)]
            ),
            Reason.SOURCE_MISMATCH: _rssi_obj("obu-x", 1, now_ms, [(s0, -60.0)]),
            Reason.CLOCK_SKEW: _rssi_obj(station, self._next_seq(station), 0, [(s0, -60.0)]),
        }
        bad_objs[Reason.SCHEMA] = {**bad_objs[Reason.UNKNOWN_SENSOR], "seq": "7"}
        bad = [
            Hostile(f"frame item:{reason}", "rssi", station, _dumps(obj), reason, frame=True)
            for reason, obj in self.rng.sample(sorted(bad_objs.items()), self.rng.randint(1, 2))
        ]
        items = [a.payload for a in good] + [b.payload for b in bad]
        self.rng.shuffle(items)
        return station, station_frame_of({"v": 1, "station": station}, items), good, bad

    def next(self, now_ms: int) -> Accepted:
        """Two RSSI reports for one occupancy report, on average."""
        return self.rssi(now_ms) if self.rng.random() < 2 / 3 else self.occupancy(now_ms)

    def base(self, kind: Kind) -> Accepted:
        """A report of ``kind`` sent a little while ago, to duplicate or replay."""
        recent = self.recent[kind]
        if not recent:
            raise LookupError(f"no {kind} report sent yet")
        return recent[-1 - self.rng.randrange(min(len(recent), 16))]

    def edge_cases(self) -> list[Callable[[int], Accepted]]:
        """Valid reports at the edges of the rules: each must be accepted like any other."""
        s = self.sensors
        edits: list[tuple[Kind, str, Edit]] = [
            (
                "rssi",
                "64_readings",
                _readings([(s[k % len(s)], -60.0 - k % 30) for k in range(64)]),
            ),
            ("rssi", "16384_bytes", _pad_to_limit),
            ("rssi", "rssi_bounds", _readings([(s[0], -130.0), (s[1], 0.0), (s[2], -0.0)])),
            ("rssi", "rssi_integer", _readings([(s[3], -60)])),
            ("rssi", "rssi_tiny", _readings([(s[3], -1e-300)])),
            ("rssi", "no_readings", _readings([])),
            ("rssi", "no_version", _drop("v")),
            (
                "rssi",
                "pretty_sorted",
                lambda o: orjson.dumps(o, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS),
            ),
            ("rssi", "whitespace", lambda o: b" \t\r\n" + _dumps(o) + b"\n "),
            ("rssi", "recent_past_ts", _ts_shift(-20_000)),
            ("rssi", "near_future_ts", _ts_shift(2_000)),
            (
                "rssi",
                "duplicate_key_last_valid",
                lambda o: b'{"seq":"not a number",' + _dumps(o)[1:],
            ),
            ("rssi", "escaped_ascii_sensor", _escape_sensor),
            ("rssi", "vehicle_64_chars", _set(vehicle=("V" + "_.:-9" * 13)[:64])),
            ("occupancy", "battery_0", _set(battery_v=0.0)),
            ("occupancy", "battery_10", _set(battery_v=10.0)),
            ("occupancy", "battery_null", _set(battery_v=None)),
            ("occupancy", "battery_integer", _set(battery_v=3)),
            ("occupancy", "battery_absent", _drop("battery_v")),
        ]

        def edge(kind: Kind, name: str, edit: Edit) -> Callable[[int], Accepted]:
            def make(now_ms: int) -> Accepted:
                obj = self._rssi_obj(now_ms) if kind == "rssi" else self._occ_obj(now_ms)
                return self._accept(kind, obj, edit, f"edge:{name}")

            return make

        def fresh(name: str, station: str, seq: int) -> Callable[[int], Accepted]:
            def make(now_ms: int) -> Accepted:  # a station of its own: not remembered
                obj = {**_rssi_obj(station, seq, now_ms, [(s[0], -70.0)]), "vehicle": "car-edge"}
                return Accepted("rssi", station, obj, _dumps(obj), f"edge:{name}")

            return make

        return [edge(*e) for e in edits] + [
            fresh("station_64_chars", ("A" + "_.:-9" * 13)[:64], SEQ_BASE),
            fresh("seq_zero", "obu-edge-zero", 0),
            fresh("seq_max", "obu-edge-max", 2**63 - 1),
        ]


def derive(item: Hostile, base: Accepted, rng: random.Random) -> Hostile:
    """A duplicate or replay of the accepted report ``base``, as ``item.derive`` asks."""
    obj = dict(base.obj)
    if item.derive == "duplicate":
        payload = base.payload
    elif item.derive == "duplicate_respaced":  # the same message, other spacing and key order
        payload = orjson.dumps(obj, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS)
    elif item.derive == "replayed_seq":  # the same seq, other content (1 ms later)
        obj["ts_ms"] += 1
        payload = _dumps(obj)
    elif item.derive == "replayed_old_seq":  # below the window the gateway remembers
        obj["seq"] = rng.randrange(0, SEQ_BASE - LIMITS.seq_window)
        payload = _dumps(obj)
    else:
        raise ValueError(f"unknown derivation {item.derive!r}")
    return replace(item, kind=base.kind, source=base.source, payload=payload)


# --- the corpus -----------------------------------------------------------------------------

Make = Callable[[str], bytes]  # a payload for a tag (the key chunk it goes on)

_TOP_LEVEL = {
    "empty": b"",
    "blank": b" \n",
    "null": b"null",
    "array": b"[]",
    "array_of_object": b'[{"v":1}]',
    "string": b'"a string"',
    "number": b"42",
    "minus_zero": b"-0",
    "bool": b"true",
}
_NASTY_IDS = {
    "rtl": "obu\u202e1-ubo",
    "rtl_mark": "\u200fobu-1",
    "zero_width": "obu\u200b-1",
    "zero_width_joiner": "obu-1\u200d",
    "bom": "\ufeffobu-1",
    "emoji": "obu-\U0001f697",
    "nul": "obu\x00-1",
    "newline": "obu-1\n",
    "homoglyph": "\u043ebu-1",
    "combining": "obu-1\u0301",
    "slash": "obu/1",
    "dotdot_slash": "../obu-1",
    "star": "obu*",
    "double_star": "**",
    "dollar_star": "obu$*",
    "question": "obu?x=1",
    "hash": "obu#1",
    "space": "obu 1",
    "leading_dash": "-obu-1",
    "leading_dot": ".obu",
    "percent": "obu%2F1",
    "quote": 'obu"1',
    "backslash": "obu\\1",
}
_BAD_LITERALS = ("NaN", "Infinity", "-Infinity", "nan", "1e309", "-1e309", "1E400", "0x10", "+1",
                 ".5", "01", "1.", "-", "1e")  # fmt: skip
_INVALID_UTF8 = {
    "ff": b"\xff",
    "overlong_nul": b"\xc0\x80",
    "surrogate": b"\xed\xa0\x80",
    "continuation": b"\x80",
    "cut_sequence": b"\xe2\x82",
    "five_bytes": b"\xf8\x88\x80\x80\x80",
}


def station_frame_of(head: dict[str, Any], reports: Sequence[bytes]) -> bytes:
    """A station frame of the fields ``head`` and the raw JSON ``reports``, unchecked."""
    return _dumps(head)[:-1] + b',"reports":[' + b",".join(reports) + b"]}"


def _with_raw(obj: dict[str, Any], path: str, raw: bytes) -> bytes:
    """``obj`` serialised with the value at ``path`` replaced by the raw JSON text ``raw``."""
    doc: dict[str, Any] = orjson.loads(orjson.dumps(obj))
    _set_path(doc, path, _PH)
    return _dumps(doc).replace(_PH_BYTES, raw, 1)


def _parent(doc: dict[str, Any], path: str) -> tuple[Any, str | int]:
    parts = path.split(".")
    node: Any = doc
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    last = parts[-1]
    return node, int(last) if isinstance(node, list) else last


def _set_path(doc: dict[str, Any], path: str, value: object) -> None:
    node, last = _parent(doc, path)
    node[last] = value


def _del_path(doc: dict[str, Any], path: str) -> None:
    node, last = _parent(doc, path)
    del node[last]


def corpus(now_ms: int, sensors: Sequence[str]) -> list[Hostile]:
    """The known nasties, each with the reason it must be refused with (by construction).

    Most go on a key of their own (``field/<kind>/hc-NNN``, the payload's station or
    sensor being that tag where the rules need it); the others on the key of a real
    station or sensor. Derived items (``derive``) are completed at send time.
    """
    s0, s1 = sensors[0], sensors[1]
    numbers = iter(range(1_000_000))

    def rssi(station: str, /, **over: Any) -> dict[str, Any]:
        return {**_rssi_obj(station, 1, now_ms, [(s0, -61.5), (s1, -70.0)]), **over}

    def occ(sensor: str, /, **over: Any) -> dict[str, Any]:
        return {**_occ_obj(sensor, 1, now_ms), **over}

    def whole(t: str) -> bytes:
        return _dumps(rssi(t))

    def const(raw: bytes) -> Make:
        return lambda _t: raw

    def obj(**over: Any) -> Make:
        return lambda t: _dumps(rssi(t, **over))

    def occ_obj(**over: Any) -> Make:
        return lambda t: _dumps(occ(t, **over))

    def at(path: str, raw: bytes) -> Make:
        return lambda t: _with_raw(rssi(t), path, raw)

    def occ_at(path: str, raw: bytes) -> Make:
        return lambda t: _with_raw(occ(t), path, raw)

    def without(field: str, kind: Kind = "rssi") -> Make:
        return lambda t: _dumps(
            {k: v for k, v in (rssi(t) if kind == "rssi" else occ(t)).items() if k != field}
        )

    def one(sensor: object, rssi_dbm: object) -> list[dict[str, Any]]:
        return [{"sensor": sensor, "rssi_dbm": rssi_dbm}]

    M, N, S, OV = Reason.MALFORMED_JSON, Reason.NOT_AN_OBJECT, Reason.SCHEMA, Reason.OVERSIZED
    TM, RG, US = Reason.TOO_MANY_READINGS, Reason.RSSI_OUT_OF_RANGE, Reason.UNKNOWN_SENSOR
    CS, SM = Reason.CLOCK_SKEW, Reason.SOURCE_MISMATCH
    rssi_items: list[tuple[Reason, str, Make]] = [
        (M, "truncated:open_brace", const(b"{")),
        (M, "truncated:half", lambda t: whole(t)[: len(whole(t)) // 2]),
        (M, "truncated:last_byte", lambda t: whole(t)[:-1]),
        (M, "trailing_garbage", lambda t: whole(t) + b"x"),
        (M, "two_documents", lambda t: whole(t) * 2),
        (M, "comment", lambda t: whole(t) + b"/* hi */"),
        (M, "single_quotes", lambda t: whole(t).replace(b'"', b"'")),
        (M, "trailing_comma", lambda t: whole(t)[:-1] + b",}"),
        (M, "utf8_bom", lambda t: b"\xef\xbb\xbf" + whole(t)),
        (M, "utf16", lambda t: whole(t).decode().encode("utf-16")),
        (M, "lone_surrogate_escape", at("vehicle", b'"car\\ud800"')),
        (M, "raw_nul_in_string", at("vehicle", b'"car\x00"')),
        (M, "raw_newline_in_string", at("vehicle", b'"car\n"')),
        (M, "deep_nesting:1025_arrays", const(b"[" * 1025 + b"]" * 1025)),
        (M, "deep_nesting:2000_in_field", at("vehicle", b"[" * 2000 + b"]" * 2000)),
        (OV, "oversized:16385_whitespace", lambda t: whole(t).ljust(LIMITS.max_payload_bytes + 1)),
        (OV, "oversized:10000_readings", obj(readings=one(s0, -60.0) * 10_000)),
        (OV, "oversized:1MiB_garbage", const(b"\xff" * (1 << 20))),
        (OV, "oversized:long_vehicle", obj(vehicle="c" * 20_000)),
        (OV, "oversized:deep_nesting", const(b"[" * 20_000 + b"]" * 20_000)),
        (S, "schema:seq_string", obj(seq="7")),
        (S, "schema:seq_bool", obj(seq=True)),
        (S, "schema:seq_float", obj(seq=1.0)),
        (S, "schema:seq_minus_zero_float", obj(seq=-0.0)),
        (S, "schema:seq_negative", obj(seq=-1)),
        (S, "schema:seq_2**63", obj(seq=2**63)),
        (S, "schema:seq_null", obj(seq=None)),
        (S, "schema:seq_2**64", at("seq", b"18446744073709551616")),
        (S, "schema:seq_huge_int", at("seq", b"123456789012345678901234567890")),
        (S, "schema:seq_1e2", at("seq", b"1e2")),
        (S, "schema:ts_bool", obj(ts_ms=False)),
        (S, "schema:ts_string", obj(ts_ms=str(now_ms))),
        (S, "schema:ts_negative", obj(ts_ms=-1)),
        (S, "schema:ts_2**53", obj(ts_ms=2**53)),
        (S, "schema:ts_float", obj(ts_ms=float(now_ms))),
        (S, "schema:ts_huge_int", at("ts_ms", b"1" + b"0" * 40)),
        (S, "schema:rssi_bool", obj(readings=one(s0, True))),
        (S, "schema:rssi_string", obj(readings=one(s0, "-60"))),
        (S, "schema:rssi_null", obj(readings=one(s0, None))),
        (S, "schema:reading_missing_rssi", obj(readings=[{"sensor": s0}])),
        (S, "schema:reading_missing_sensor", obj(readings=[{"rssi_dbm": -60.0}])),
        (S, "schema:reading_extra", obj(readings=[{"sensor": s0, "rssi_dbm": -6.0, "snr": 3}])),
        (S, "schema:reading_as_list", obj(readings=[[s0, -60.0]])),
        (S, "schema:reading_sensor_int", obj(readings=one(1, -60.0))),
        (S, "schema:readings_object", obj(readings={"sensor": s0, "rssi_dbm": -60.0})),
        (S, "schema:readings_string", obj(readings=s0)),
        (S, "schema:readings_null", obj(readings=None)),
        (S, "schema:readings_numbers", obj(readings=[1, 2, 3])),
        (S, "schema:readings_deep_nesting", at("readings", b"[" * 1000 + b"]" * 1000)),
        (S, "schema:v2", obj(v=2)),
        (S, "schema:v_string", obj(v="1")),
        (S, "schema:v_null", obj(v=None)),
        (S, "schema:station_int", obj(station=17)),
        (S, "schema:station_empty", obj(station="")),
        (S, "schema:station_65_chars", obj(station="s" * 65)),
        (S, "schema:station_list", obj(station=["obu-1"])),
        (S, "schema:station_deep_objects", at("station", b'{"a":' * 500 + b"1" + b"}" * 500)),
        (S, "schema:vehicle_null", obj(vehicle=None)),
        (S, "schema:vehicle_empty", obj(vehicle="")),
        (S, "schema:extra_field", obj(extra=1)),
        (S, "schema:extra_proto", obj(__proto__={"admin": True})),
        (S, "schema:extra_case", obj(Seq=1)),
        (S, "schema:extra_deep_nesting", at("deep", b"[" * 1000 + b"]" * 1000)),
        (S, "schema:missing_station", without("station")),
        (S, "schema:missing_vehicle", without("vehicle")),
        (S, "schema:missing_seq", without("seq")),
        (S, "schema:missing_ts_ms", without("ts_ms")),
        (S, "schema:missing_readings", without("readings")),
        (S, "schema:empty_object", const(b"{}")),
        (S, "schema:occupancy_on_rssi_key", lambda t: _dumps(occ(t))),
        (S, "schema:duplicate_key_last_bad", lambda t: whole(t)[:-1] + b',"seq":"x"}'),
        (SM, "source_mismatch:duplicate_key", lambda t: whole(t)[:-1] + b',"station":"obu-0"}'),
        (SM, "source_mismatch:real_station", lambda t: whole("obu-0")),
        (SM, "source_mismatch:case", lambda t: whole(t.upper())),
        (
            SM,
            "source_mismatch:before_too_many",
            lambda t: _dumps(rssi("obu-1", readings=one("S99", 50.0) * 65)),
        ),
        (TM, "too_many_readings:65", obj(readings=one(s0, -60.0) * 65)),
        (TM, "too_many_readings:400", obj(readings=one(s0, -6.0) * 400)),
        (TM, "too_many_readings:65_unknown_out_of_range", obj(readings=one("S99", 9.0) * 65)),
        (RG, "rssi_out_of_range:12", obj(readings=one(s0, 12.0))),
        (RG, "rssi_out_of_range:0.0001", obj(readings=one(s0, 0.0001))),
        (RG, "rssi_out_of_range:-130.0001", obj(readings=one(s0, -130.0001))),
        (RG, "rssi_out_of_range:-300", obj(readings=one(s0, -300.0))),
        (RG, "rssi_out_of_range:1e308", obj(readings=one(s0, 1e308))),
        (RG, "rssi_out_of_range:-1e308", obj(readings=one(s0, -1e308))),
        (RG, "rssi_out_of_range:int_1", obj(readings=one(s0, 1))),
        (RG, "rssi_out_of_range:2**64", at("readings.0.rssi_dbm", b"18446744073709551616")),
        (RG, "rssi_out_of_range:huge_negative_int", at("readings.0.rssi_dbm", b"-" + b"9" * 30)),
        (RG, "rssi_out_of_range:before_unknown_sensor", obj(readings=one("S99", 5.0))),
        (US, "unknown_sensor:after_a_known_one", obj(readings=one(s0, -6.0) + one("S99", -6.0))),
    ]
    occ_items: list[tuple[Reason, str, Make]] = [
        (M, "truncated:occupancy", lambda t: _dumps(occ(t))[:-7]),
        (M, "literal:battery_v=NaN", occ_at("battery_v", b"NaN")),
        (M, "literal:battery_v=Infinity", occ_at("battery_v", b"Infinity")),
        (M, "literal:occupied=True", occ_at("occupied", b"True")),
        (M, "invalid_utf8:occupancy", occ_at("sensor", b'"S\xff"')),
        (OV, "oversized:occupancy", occ_obj(pad="x" * 17_000)),
        (S, "schema:occupancy_occupied_int", occ_obj(occupied=1)),
        (S, "schema:occupancy_occupied_string", occ_obj(occupied="true")),
        (S, "schema:occupancy_occupied_null", occ_obj(occupied=None)),
        (S, "schema:occupancy_battery_bool", occ_obj(battery_v=True)),
        (S, "schema:occupancy_battery_string", occ_obj(battery_v="3.0")),
        (S, "schema:occupancy_battery_over_10", occ_obj(battery_v=10.0001)),
        (S, "schema:occupancy_battery_negative", occ_obj(battery_v=-0.1)),
        (S, "schema:occupancy_battery_1e308", occ_obj(battery_v=1e308)),
        (S, "schema:occupancy_seq_bool", occ_obj(seq=False)),
        (S, "schema:occupancy_extra_station", occ_obj(station="obu-1")),
        (S, "schema:occupancy_v2", occ_obj(v=2)),
        (S, "schema:occupancy_missing_occupied", without("occupied", "occupancy")),
        (S, "schema:rssi_on_occupancy_key", whole),
    ]
    for name in _BAD_LITERALS:
        raw = name.encode()
        rssi_items.append((M, f"literal:rssi_dbm={name}", at("readings.0.rssi_dbm", raw)))
        rssi_items.append((M, f"literal:seq={name}", at("seq", raw)))
    for name, raw in _INVALID_UTF8.items():
        rssi_items.append((M, f"invalid_utf8:{name}", at("vehicle", b'"car' + raw + b'"')))
    for name, ident in _NASTY_IDS.items():
        rssi_items.append((S, f"schema:vehicle_{name}", obj(vehicle=ident)))
        rssi_items.append((S, f"schema:sensor_{name}", obj(readings=one(ident, -60.0))))
        # a bad station or sensor id: the Reject names it as its source (ODD_SOURCES)
        rssi_items.append((S, f"schema:station_{name}", obj(station=ident)))
        occ_items.append((S, f"schema:occupancy_sensor_{name}", const(_dumps(occ(ident)))))
    for name, ts in {
        "zero": 0,
        "one": 1,
        "year_2000": 946_684_800_000,
        "past_10_min": now_ms - 600_000,
        "past_61_s": now_ms - LIMITS.max_past_skew_ms - 1_000,
        "future_1_h": now_ms + 3_600_000,
        "future_1_day": now_ms + 86_400_000,
        "future_2**53-1": 2**53 - 1,
    }.items():
        rssi_items.append((CS, f"clock_skew:{name}", obj(ts_ms=ts)))
    # (reason, name, make, kind, the key's station or sensor)
    keyed: list[tuple[Reason, str, Make, Kind, str]] = [
        (SM, "source_mismatch:between_stations", const(whole("obu-2")), "rssi", "obu-3"),
        (SM, "source_mismatch:occupancy", const(_dumps(occ(s1))), "occupancy", s0),
        (SM, "source_mismatch:occupancy_unknown", const(_dumps(occ("S99"))), "occupancy", s0),
        (SM, "source_mismatch:occupancy_ts_0", const(_dumps(occ(s0, ts_ms=0))), "occupancy", s1),
    ]
    for i, ts in enumerate((0, now_ms - 600_000, now_ms + 86_400_000, 2**53 - 1)):
        s = sensors[(2 + i) % len(sensors)]
        keyed.append(
            (CS, f"clock_skew:occupancy_{i}", const(_dumps(occ(s, ts_ms=ts))), "occupancy", s)
        )
    for u in ("S99", "S00", "S21", "s01", "S1", "S001", "sensor:S01"):
        rssi_items.append((US, f"unknown_sensor:{u}", obj(readings=one(u, -60.0))))
        keyed.append((US, f"unknown_sensor:occupancy_{u}", const(_dumps(occ(u))), "occupancy", u))
    # valid key chunks that are no identifiers (ODD_SOURCES: no Reject can name them)
    for name, chunk in {
        "-dash": "-hc-key",
        "_underscore": "_hc-key",
        "65": "k" * 65,
        "300": "k" * 300,
    }.items():
        keyed.append((M, f"key:{name}_malformed", const(b"{"), "rssi", chunk))
        keyed.append((SM, f"key:{name}_mismatch", const(whole("obu-1")), "rssi", chunk))
        keyed.append((N, f"key:{name}_occupancy", const(b"[]"), "occupancy", chunk))

    # whole station frames refused as such (on field/rssi-frame/<tag>)
    def frame(reports: Sequence[bytes], station: str | None = None, **over: Any) -> Make:
        def make(t: str) -> bytes:
            head = {"v": 1, "station": station or t, **over}
            return station_frame_of(head, reports)

        return make

    one_report = [whole("obu-1")]
    lim = LIMITS
    framed: list[tuple[Reason, str, Make]] = [
        (Reason.OVERSIZED, "frame:oversized", frame([b'"' + b"x" * lim.max_frame_bytes + b'"'])),
        (M, "frame:truncated", lambda t: frame(one_report)(t)[:-2]),
        (M, "frame:nan", frame([b"NaN"])),
        (N, "frame:array", const(b"[" + one_report[0] + b"]")),
        (N, "frame:string", const(b'"frame"')),
        (Reason.NOT_A_FRAME, "frame:empty", frame([])),
        (Reason.NOT_A_FRAME, "frame:v2", frame(one_report, v=2)),
        (Reason.NOT_A_FRAME, "frame:v_true", frame(one_report, v=True)),
        (Reason.NOT_A_FRAME, "frame:extra_field", frame(one_report, extra=1)),
        (Reason.NOT_A_FRAME, "frame:no_reports", const(b'{"v": 1, "station": "x"}')),
        (
            Reason.NOT_A_FRAME,
            "frame:reports_object",
            lambda t: _dumps({"v": 1, "station": t, "reports": {}}),
        ),
        (Reason.NOT_A_FRAME, "frame:station_nasty", frame(one_report, station="obu 1")),
        (Reason.SOURCE_MISMATCH, "frame:other_station", frame(one_report, station="obu-2")),
        (
            Reason.TOO_MANY_REPORTS,
            "frame:too_many_reports",
            frame([b"1"] * (lim.max_frame_reports + 1)),
        ),
    ]

    out: list[Hostile] = []

    def add(reason: Reason, name: str, make: Make, kind: Kind, source: str = "") -> None:
        tag = source or f"hc-{next(numbers):03d}"
        out.append(Hostile(name, kind, tag, make(tag), reason))

    for reason, name, make in framed:
        tag = f"hc-{next(numbers):03d}"
        out.append(Hostile(name, "rssi", tag, make(tag), reason, frame=True))

    for kind in KINDS:
        for name, raw in _TOP_LEVEL.items():
            add(N if raw.strip() else M, f"top_level:{name}", const(raw), kind)
    for reason, name, make in rssi_items:
        add(reason, name, make, "rssi")
    for reason, name, make in occ_items:
        add(reason, name, make, "occupancy")
    for reason, name, make, kind, source in keyed:
        add(reason, name, make, kind, source)
    # stateful: made at send time from an accepted report
    for kind in KINDS:
        for how, reason in _DERIVED.items():
            out.append(Hostile(f"{how}:{kind}", kind, "", b"", reason, derive=how))
    return out


_DERIVED = {
    "duplicate": Reason.DUPLICATE,
    "duplicate_respaced": Reason.DUPLICATE,
    "replayed_seq": Reason.REPLAYED_SEQ,
    "replayed_old_seq": Reason.REPLAYED_SEQ,
}


def bad_keys(now_ms: int) -> list[BadKey]:
    """Field messages on keys outside the key space: the gateway must survive and count them."""
    root = f"parkwise/{SITE_ID}/field"
    payload = _dumps(_rssi_obj("obu-0", 1, now_ms, [("S01", -60.0)]))
    chunks = {
        "unicode": "obu \u00e9",
        "rtl": "obu\u202e1",
        "emoji": "\U0001f697",
        "nul": "obu\x00",
        "space": " ",
        "star": "*",
        "double_star": "**",
        "dollar_star": "a$*b",
    }
    out = [BadKey(f"chunk:{n}", f"{root}/rssi/{c}", payload, "bad_keys") for n, c in chunks.items()]
    return [
        *out,
        BadKey("occupancy:star", f"{root}/occupancy/*", payload, "bad_keys"),
        BadKey("occupancy:zero_width", f"{root}/occupancy/S0\u200b1", payload, "bad_keys"),
        BadKey("site:star", "parkwise/*/field/rssi/obu-0", payload, "bad_keys"),
        BadKey("kind:unknown", f"{root}/telemetry/obu-0", payload, "ignored_keys"),
        BadKey("kind:star", f"{root}/*/obu-0", payload, "ignored_keys"),
        BadKey("kind:double_star", f"{root}/**", payload, "ignored_keys"),
    ]


# --- Hypothesis -------------------------------------------------------------------------------


class Recipe(Protocol):
    """A drawn mutation: builds a message for a tag (a key chunk of its own) at a time."""

    def build(self, tag: str, now_ms: int) -> Made: ...


@dataclass(frozen=True)
class _Mutation:
    """A valid report of ``kind`` for the tag (its station or sensor), then ``how`` to it."""

    kind: Kind
    how: str
    path: str = ""
    value: Any = None
    n: int = 0
    data: bytes = b""

    def build(self, tag: str, now_ms: int) -> Made:
        obj = _base(self.kind, tag, now_ms)
        how, path, value = self.how, self.path, self.value
        if how == "replace":
            _set_path(obj, path, value)
        elif how == "literal":
            return self.kind, tag, _with_raw(obj, path, str(value).encode())
        elif how == "drop":
            _del_path(obj, path)
        elif how == "extra":
            obj[path] = value
        elif how == "truncate":
            payload = _dumps(obj)
            return self.kind, tag, payload[: self.n % len(payload)]
        elif how == "inject":
            payload = _dumps(obj)
            i = self.n % (len(payload) + 1)
            return self.kind, tag, payload[:i] + self.data + payload[i:]
        elif how == "raw":
            return self.kind, tag, self.data
        elif how == "readings":  # n readings of value dBm
            obj["readings"] = [
                {"sensor": _SENSORS[k % 20], "rssi_dbm": value} for k in range(self.n)
            ]
        elif how == "reading":  # one reading (sensor path, value dBm) inserted at n
            obj["readings"].insert(self.n % 3, {"sensor": path, "rssi_dbm": value})
        elif how == "oversized":
            body = _dumps(obj)
            if path == "whitespace":
                return self.kind, tag, body + b" " * max(0, self.n - len(body))
            if path == "garbage":
                return self.kind, tag, b"\x00" * self.n
            obj["pad"] = "x" * self.n
        elif how == "clock":  # a relative offset, or an absolute time when value is None
            obj["ts_ms"] = self.n if value is None else now_ms + value
            if self.kind == "occupancy":  # a real sensor, on its own key
                obj["sensor"] = path
                return self.kind, path, _dumps(obj)
        elif how == "mismatch":
            obj["station" if self.kind == "rssi" else "sensor"] = value
        elif how == "duplicate_key":  # path twice: value first, then data (JSON text) last
            obj.pop(path, None)
            name = _dumps(path)
            inner = _dumps(obj)[1:-1]
            first, last = name + b":" + _dumps(value), name + b":" + self.data
            return self.kind, tag, b"{" + first + b"," + inner + b"," + last + b"}"
        elif how == "deep":
            d = self.n
            raw = b"[" * d + b"]" * d if value == "[" else b'{"a":' * d + b"0" + b"}" * d
            return self.kind, tag, _with_raw(obj, path, raw)
        elif how == "cross_kind":  # a report of the other kind on this kind's key
            other: Kind = "occupancy" if self.kind == "rssi" else "rssi"
            return self.kind, tag, _dumps(_base(other, tag, now_ms))
        else:
            raise ValueError(f"unknown mutation {how!r}")
        return self.kind, tag, _dumps(obj)


_SENSORS = [f"S{i:02d}" for i in range(1, 21)]  # uab-campus (checked in hypothesis_items)


def _base(kind: Kind, tag: str, now_ms: int) -> dict[str, Any]:
    if kind == "rssi":
        return _rssi_obj(tag, 1, now_ms, [(_SENSORS[0], -61.5), (_SENSORS[-1], -70.25)])
    return _occ_obj(tag, 1, now_ms)


_FIELDS: dict[Kind, tuple[str, ...]] = {
    "rssi": ("v", "station", "vehicle", "seq", "ts_ms", "readings", "readings.0",
             "readings.0.sensor", "readings.0.rssi_dbm"),
    "occupancy": ("v", "sensor", "seq", "ts_ms", "occupied", "battery_v"),
}  # fmt: skip
_NUMERIC: dict[Kind, tuple[str, ...]] = {
    "rssi": ("v", "seq", "ts_ms", "readings.0.rssi_dbm"),
    "occupancy": ("v", "seq", "ts_ms", "battery_v"),
}
_ID_FIELDS: dict[Kind, tuple[str, ...]] = {
    "rssi": ("station", "vehicle", "readings.0.sensor"),
    "occupancy": ("sensor",),
}
_NUMBER_LITERALS = (
    "NaN", "Infinity", "-Infinity", "nan", "inf", "1e309", "-1e309", "1E400", "1e-400", "-0",
    "-0.0", "0x10", "+1", ".5", "1.", "01", "1e", "-", "18446744073709551616",
    "18446744073709551615", "9223372036854775808", "9223372036854775807",
    "-9223372036854775809", "123456789012345678901234567890", "9007199254740992",
    "9007199254740991", "true", "false", "null", '"1"', "[]", "{}",
)  # fmt: skip
_NASTY_CHARS = (
    "\u202e", "\u200f", "\u200b", "\u200d", "\ufeff", "\x00", "\U0001f697", "\u00e9", "/",
    "*", "$", "#", "?", "**", "$*", " ", "\n", "\t", "\\", '"', "'", "%2F", "..", "\u0301",
    "\U000e0067", "\u043e", ";", "=", "&", "@",
)  # fmt: skip


# names and ids of the contracts and the site, for keys and strings
_WORDS = (
    "v", "station", "vehicle", "seq", "ts_ms", "readings", "sensor", "rssi_dbm", "occupied",
    "battery_v", "kind", "reason", "__proto__", "constructor", "parkwise", SITE_ID, "S01",
    "S20", "S99", "obu-0", "car-0", "", "1", "true", "null",
)  # fmt: skip


def _float_literal(x: float) -> str:
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    return repr(x)


def _strategy() -> SearchStrategy[Recipe]:
    """Every family of mutation, as one Hypothesis strategy of recipes."""
    from hypothesis import strategies as st

    words = st.sampled_from(_WORDS)
    leaves = st.one_of(
        st.none(),
        st.booleans(),
        st.integers(min_value=-(2**63), max_value=2**64 - 1),
        st.floats(allow_nan=False, allow_infinity=False),
        st.text(max_size=24),
        words,
    )
    json_values = st.recursive(
        leaves,
        lambda inner: (
            st.lists(inner, max_size=4)
            | st.dictionaries(st.text(max_size=8) | words, inner, max_size=4)
        ),
        max_leaves=8,
    )
    identifiers = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,15}", fullmatch=True)
    nasty_ids = st.one_of(
        st.text(max_size=80),
        st.sampled_from(list(_NASTY_IDS.values())),
        st.tuples(identifiers, st.sampled_from(_NASTY_CHARS), st.integers(0, 16)).map(
            lambda t: t[0][: t[2]] + t[1] + t[0][t[2] :]
        ),
    )
    numbers = st.one_of(
        st.sampled_from(_NUMBER_LITERALS),
        st.integers(min_value=-(2**100), max_value=2**100).map(str),
        st.floats().map(_float_literal),
    )
    dbm = st.one_of(
        st.floats(allow_nan=False, allow_infinity=False),
        st.floats(min_value=1e-9, max_value=200.0),
        st.floats(min_value=-1e6, max_value=-130.000001),
    )
    limit = LIMITS.max_payload_bytes
    ms = (LIMITS.max_past_skew_ms, HORIZON_MS + LIMITS.max_future_skew_ms)
    offsets = st.one_of(
        st.none(), st.integers(-(10**12), -ms[0] - 1), st.integers(ms[1] + 1, 10**12)
    )

    def of(kind: Kind) -> SearchStrategy[Recipe]:
        k = st.just(kind)
        fields, numeric, ids = (st.sampled_from(t[kind]) for t in (_FIELDS, _NUMERIC, _ID_FIELDS))
        top = st.sampled_from(_FIELDS[kind][:5])
        families = [
            st.builds(_Mutation, k, st.just("replace"), fields, json_values),
            st.builds(_Mutation, k, st.just("literal"), numeric, numbers),
            st.builds(_Mutation, k, st.just("drop"), fields),
            st.builds(_Mutation, k, st.just("extra"), st.text(max_size=12) | words, json_values),
            st.builds(_Mutation, k, st.just("replace"), ids, nasty_ids),
            st.builds(_Mutation, k, st.just("truncate"), n=st.integers(0, 10_000)),
            st.builds(
                _Mutation,
                k,
                st.just("inject"),
                n=st.integers(0, 10_000),
                data=st.binary(min_size=1, max_size=8),
            ),
            st.builds(_Mutation, k, st.just("raw"), data=st.binary(max_size=300)),
            st.builds(
                _Mutation,
                k,
                st.just("raw"),
                data=json_values.filter(lambda v: not isinstance(v, dict)).map(_dumps),
            ),
            st.builds(
                _Mutation,
                k,
                st.just("oversized"),
                st.sampled_from(("whitespace", "string", "garbage")),
                n=st.integers(limit + 1, 4 * limit),
            ),
            st.builds(
                _Mutation,
                k,
                st.just("clock"),
                st.sampled_from(_SENSORS),
                offsets,
                n=st.integers(0, 2**53 - 1),
            ),
            st.builds(
                _Mutation,
                k,
                st.just("duplicate_key"),
                top,
                json_values,
                data=json_values.map(_dumps),
            ),
            st.builds(
                _Mutation,
                k,
                st.just("deep"),
                fields,
                st.sampled_from("[{"),
                n=st.integers(1, 1_100),
            ),
            st.builds(_Mutation, k, st.just("cross_kind")),
        ]
        if kind == "rssi":
            families += [
                st.builds(
                    _Mutation,
                    k,
                    st.just("readings"),
                    value=st.floats(-130.0, 0.0),
                    n=st.integers(65, 1_200),
                ),
                st.builds(
                    _Mutation,
                    k,
                    st.just("reading"),
                    st.one_of(st.sampled_from(_SENSORS), identifiers),
                    dbm,
                    n=st.integers(0, 2),
                ),
                st.builds(_Mutation, k, st.just("mismatch"), value=identifiers),
            ]
        else:
            families.append(
                st.builds(_Mutation, k, st.just("mismatch"), value=st.sampled_from(_SENSORS))
            )
        return st.one_of(families)

    return st.one_of(of("rssi"), of("occupancy"))


_PER_EXAMPLE = 8


@contextlib.contextmanager
def _without_local_constants() -> Iterator[None]:
    """Draw without the literals Hypothesis collects from the project's loaded modules.

    Hypothesis (6.13x and later) mixes the string and number constants of every local
    module loaded at the time into its draws, so the same seed would give other messages
    under pytest, ``parkwise bench`` and ``python -m`` (which load other modules). The
    hook is private: where it is missing, nothing is changed.
    """
    try:
        from hypothesis.internal.conjecture import providers
    except ImportError:  # pragma: no cover - another Hypothesis layout
        yield
        return
    make = getattr(providers, "Constants", None)
    cache = getattr(getattr(providers, "CONSTANTS_CACHE", None), "cache", None)
    if not hasattr(providers, "_get_local_constants") or make is None or cache is None:
        yield  # pragma: no cover
        return
    empty = make()
    cache.clear()  # constants chosen before, with or without local ones
    try:
        with mock.patch.object(providers, "_get_local_constants", lambda: empty):
            yield
    finally:
        cache.clear()


def _collect(strategy: SearchStrategy[Recipe], n: int, seed: int) -> list[Recipe]:
    """About ``n`` draws of ``strategy``, the same ones for the same seed.

    Drawn 8 to an example: Hypothesis spends most of its time per example, not per draw.
    """
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hypothesis_seed
    from hypothesis import strategies as st

    drawn: list[Recipe] = []

    @hypothesis_seed(seed)
    @settings(
        max_examples=max(1, math.ceil(n / _PER_EXAMPLE)),
        database=None,
        phases=[Phase.generate],
        deadline=None,
        suppress_health_check=list(HealthCheck),
        print_blob=False,
    )
    @given(st.lists(strategy, min_size=_PER_EXAMPLE, max_size=_PER_EXAMPLE))
    def draw(recipes: list[Recipe]) -> None:
        drawn.extend(recipes)

    with _without_local_constants():
        draw()
    return drawn


def hypothesis_items(
    n: int, seed: int, now_ms: int, sensors: Sequence[str], *, include_odd_sources: bool = True
) -> tuple[list[Hostile], Counter[str]]:
    """``n`` Hypothesis-generated bad messages, each classified; and how many were discarded."""
    if list(sensors) != _SENSORS:
        raise ValueError(f"the generated mutations are written for the sensors of {SITE_ID}")
    strategy = _strategy()
    known = frozenset(sensors)
    out: list[Hostile] = []
    discarded: Counter[str] = Counter()
    tag_no = batch = 0
    while len(out) < n:
        if batch == 20:
            raise RuntimeError("Hypothesis keeps drawing messages that could be valid")
        recipes = _collect(strategy, max(50, math.ceil((n - len(out)) * 1.3)), seed * 1_000 + batch)
        batch += 1
        for recipe in recipes:
            tag = f"hh-{tag_no:05d}"
            tag_no += 1
            kind, source, payload = recipe.build(tag, now_ms)
            verdict = classify(kind, source, payload, now_ms, known)
            if verdict.reason is None:
                discarded["could_be_valid"] += 1
            elif verdict.odd_source and not include_odd_sources:
                discarded["odd_source"] += 1
            else:
                name = f"hypothesis:{getattr(recipe, 'how', type(recipe).__name__)}"
                out.append(
                    Hostile(
                        name, kind, source, payload, verdict.reason, odd_source=verdict.odd_source
                    )
                )
                if len(out) == n:
                    break
    return out, discarded


@dataclass
class Generated:
    """The bad messages of one run, in sending order, and the bookkeeping of their making."""

    bad: list[Hostile]
    keys: list[BadKey]
    discarded: Counter[str]
    now_ms: int
    seconds: float


def generate(
    n_bad: int, seed: int, now_ms: int, sensors: Sequence[str], *, include_odd_sources: bool = True
) -> Generated:
    """The corpus, more duplicates and replays, and Hypothesis items: ``n_bad``, shuffled.

    Every corpus item is checked against ``classify``: an item whose reason by
    construction disagrees is a bug of this harness (``AssertionError``).
    """
    t = time.perf_counter()
    rng = random.Random(seed)
    known = frozenset(sensors)
    items: list[Hostile] = []
    discarded: Counter[str] = Counter()
    for item in corpus(now_ms, sensors):
        if not item.derive:
            if item.frame:
                verdict = classify_frame(item.source, item.payload)
            else:
                verdict = classify(item.kind, item.source, item.payload, now_ms, known)
            assert verdict.reason == item.expected, (item.name, verdict, item.payload[:200])
            item = replace(item, odd_source=verdict.odd_source)
            if item.odd_source and not include_odd_sources:
                discarded["odd_source"] += 1
                continue
        items.append(item)
    rng.shuffle(items)
    items = items[:n_bad]
    hows = list(_DERIVED)
    for _ in range(min(n_bad - len(items), n_bad // 25)):
        how, kind = rng.choice(hows), rng.choice(KINDS)
        items.append(Hostile(f"{how}:{kind}", kind, "", b"", _DERIVED[how], derive=how))
    more, dropped = hypothesis_items(
        n_bad - len(items), seed, now_ms, sensors, include_odd_sources=include_odd_sources
    )
    discarded.update(dropped)
    items += more
    rng.shuffle(items)
    keys = bad_keys(now_ms)
    keys = (keys * (1 + n_bad // (100 * len(keys))))[: max(len(keys), n_bad // 100)]
    return Generated(items, keys, discarded, now_ms, time.perf_counter() - t)


# --- processes ----------------------------------------------------------------------------


def _final_stats(log: Path) -> dict[str, int]:
    """The gateway's counters, from the ``final stats`` line of its JSON log."""
    stats: dict[str, int] = {}
    with contextlib.suppress(OSError):
        for line in log.read_bytes().splitlines():
            if b'"final stats"' not in line:
                continue
            with contextlib.suppress(orjson.JSONDecodeError):
                rec = orjson.loads(line)
                if isinstance(rec, dict) and rec.get("msg") == "final stats":
                    stats = {
                        k: v
                        for k, v in rec.items()
                        if isinstance(v, int) and not isinstance(v, bool)
                    }
    return stats


# --- the storm ----------------------------------------------------------------------------

VALID, BAD, BADKEY, EDGE, FRAME = 0, 1, 2, 3, 4


@dataclass
class _Outcome:
    sent_bad: list[Hostile]
    sent_valid: list[Accepted]
    sent_keys: list[BadKey]
    rejects: list[Reject]
    outputs: list[Sample]
    observer_dropped: int
    accepts_after: bool
    gateway_died: bool
    storm_s: float


async def _storm(
    endpoint: str,
    gen: Generated,
    traffic: ValidTraffic,
    rng: random.Random,
    rate_hz: float,
    bad_rate_hz: float,
    gateway: ServiceProcess,
    settle_s: float,
) -> _Outcome:
    import zenoh

    from services.runtime.bus.zenoh_bus import ZenohBus

    keys = SiteKeys(SITE_ID)
    n_bad = len(gen.bad)
    storm_s = n_bad / bad_rate_hz
    n_valid = max(1, round(storm_s * rate_hz))
    edges = traffic.edge_cases()
    # the schedule: (time, what, index)
    events: list[tuple[float, int, int]] = [(j / bad_rate_hz, BAD, j) for j in range(n_bad)]
    events += [(i / rate_hz, VALID, i) for i in range(n_valid)]
    events += [(rng.uniform(0, storm_s), EDGE, i) for i in range(len(edges))]
    events += [(rng.uniform(0, storm_s), BADKEY, i) for i in range(len(gen.keys))]
    # station frames of valid reports with bad ones among them, about one in 50 messages
    events += [(rng.uniform(0, storm_s), FRAME, i) for i in range(max(1, n_bad // 50))]
    events.sort()

    observer = await ZenohBus.open(BusSettings(connect=[endpoint]))
    field_session: Any = None  # the field: a plain client session, any key it likes
    block = zenoh.CongestionControl.BLOCK
    sent_bad: list[Hostile] = []
    sent_valid: list[Accepted] = []
    sent_keys: list[BadKey] = []

    def put(key: str, payload: bytes) -> None:
        field_session.put(key, payload, congestion_control=block)

    def send_valid(acc: Accepted) -> None:
        put(field_key(acc.kind, acc.source), acc.payload)
        sent_valid.append(acc)

    try:
        field_session = await asyncio.to_thread(
            zenoh.open, BusSettings(connect=[endpoint]).to_zenoh_config()
        )
        rejects: Subscription[Sample] = observer.subscribe(
            keys.rejects(), queue_size=10 * n_bad + 10_000
        )
        meas = observer.subscribe(keys.measurements(), queue_size=10 * n_valid + 10_000)
        occs = observer.subscribe(keys.occupancy_changes(), queue_size=10 * n_valid + 10_000)
        outs: list[Sample] = []  # one a report: a frame's items apart, each on its frame's key

        def out_count() -> int:
            while (s := meas.get_nowait()) is not None:
                outs.extend(Sample(s.key, item) for item in _frame_items(s.payload))
            while (s := occs.get_nowait()) is not None:
                outs.append(s)
            return len(outs)

        if not await observer.wait_for_subscribers(keys.rssi_report("probe"), timeout_s=30):
            raise RuntimeError("the gateway did not subscribe to the field keys within 30 s")
        # warm-up: one report of each kind through, which also seeds the replays
        for acc in (traffic.rssi(wall_ms()), traffic.occupancy(wall_ms())):
            send_valid(acc)
        deadline = time.monotonic() + 20
        while out_count() < 2:
            if time.monotonic() > deadline:
                raise RuntimeError("the gateway does not pass valid reports on")
            await asyncio.sleep(0.01)

        t0 = time.perf_counter()
        died = False
        with phase("storm: bad messages in valid traffic", total=len(events)) as advance:
            for n, (at, what, idx) in enumerate(events):
                ahead = at - (time.perf_counter() - t0)
                if ahead > 0.002:
                    await asyncio.sleep(ahead)
                elif n % 64 == 0:
                    await asyncio.sleep(0)
                if n % 512 == 0:
                    advance(completed=n)
                if n % 512 == 0 and not gateway.running:
                    died = True
                    break
                now = wall_ms()
                if what == VALID:
                    send_valid(traffic.next(now))
                elif what == EDGE:
                    send_valid(edges[idx](now))
                elif what == FRAME:
                    station, frame, good, bad = traffic.frame(now)
                    put(field_key("rssi-frame", station), frame)
                    sent_valid.extend(good)
                    sent_bad.extend(bad)
                elif what == BADKEY:
                    bk = gen.keys[idx]
                    put(bk.key, bk.payload)
                    sent_keys.append(bk)
                else:
                    item = gen.bad[idx]
                    if item.derive:
                        item = derive(item, traffic.base(item.kind), rng)
                    put(item.key, item.payload)
                    sent_bad.append(item)
        storm = time.perf_counter() - t0

        # settle: until everything is back, or nothing more comes for settle_s
        want_rejects, want_out = len(sent_bad), len(sent_valid)
        last = (-1, -1)
        quiet_since = time.monotonic()
        hard = time.monotonic() + 120
        while time.monotonic() < hard:
            got = (rejects.received, out_count())
            if got[0] >= want_rejects and got[1] >= want_out:
                await asyncio.sleep(0.3)  # anything extra (a leak) has a moment to show
                break
            if got != last:
                last, quiet_since = got, time.monotonic()
            elif time.monotonic() - quiet_since > settle_s:
                break
            await asyncio.sleep(0.05)

        # after the storm: a fresh valid report of each kind still goes through
        accepts_after = False
        if gateway.running:
            probe = [traffic.rssi(wall_ms()), traffic.occupancy(wall_ms())]
            before = out_count()
            for acc in probe:
                send_valid(acc)
            deadline = time.monotonic() + 10
            while out_count() < before + 2 and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.2)
            accepts_after = out_count() >= before + 2

        out_count()
        outputs = outs
        got_rejects: list[Reject] = []
        while (s := rejects.get_nowait()) is not None:
            got_rejects.append(Reject.model_validate_json(s.payload))
        dropped = rejects.dropped + meas.dropped + occs.dropped
        if accepts_after:  # the probes must be among the outputs, as valid reports
            payloads = {
                o.payload if "/meas/" in o.key else report_bytes(o.payload) for o in outputs
            }
            accepts_after = all(_out_bytes(p) in payloads for p in probe)
        return _Outcome(
            sent_bad,
            sent_valid,
            sent_keys,
            got_rejects,
            outputs,
            dropped,
            accepts_after,
            died or not gateway.running,
            storm,
        )
    finally:
        if field_session is not None:
            await asyncio.to_thread(field_session.close)
        await observer.close()


class _FrameItems(msgspec.Struct):
    reports: list[msgspec.Raw]


_FRAME_ITEMS = msgspec.json.Decoder(_FrameItems)


def _frame_items(payload: bytes) -> list[bytes]:
    """The items of a measurement frame, each as its bytes; a broken frame as one item."""
    try:
        return [bytes(r) for r in _FRAME_ITEMS.decode(payload).reports]
    except msgspec.DecodeError:
        return [payload]  # counted misrouted: not a report


def _out_bytes(acc: Accepted) -> bytes:
    """The bytes a valid report comes out as: an RSSI report as a frame item (the JSON
    value without the whitespace around it), an occupancy report as sent."""
    return acc.payload.strip(b" \t\r\n") if acc.kind == "rssi" else acc.payload


def _tally(out: _Outcome) -> dict[str, Any]:
    """Sent against received: refusals matched to bad messages, reports to valid ones."""
    expected: dict[tuple[str, str, int], Counter[str]] = {}
    names: dict[tuple[str, str, int], list[str]] = {}
    for item in out.sent_bad:
        g: tuple[str, str, int] = (item.kind, item.key, len(item.payload))
        expected.setdefault(g, Counter())[str(item.expected)] += 1
        names.setdefault(g, []).append(item.name)
    received: dict[tuple[str, str, int], Counter[str]] = {}
    for r in out.rejects:
        received.setdefault((r.kind, r.key, r.size_bytes), Counter())[r.reason] += 1
    mismatches = unrefused = unexpected = 0
    examples: list[dict[str, Any]] = []
    for g in expected.keys() | received.keys():
        exp, rec = expected.get(g, Counter()), received.get(g, Counter())
        short, extra = exp - rec, rec - exp
        n_short, n_extra = sum(short.values()), sum(extra.values())
        wrong = min(n_short, n_extra)
        mismatches += wrong
        unrefused += n_short - wrong
        unexpected += n_extra - wrong
        if (n_short or n_extra) and len(examples) < 20:
            examples.append(
                {
                    "key": g[1][-80:],
                    "size": g[2],
                    "expected": dict(short),
                    "got": dict(extra),
                    "items": names.get(g, [])[:3],
                }
            )
    delivered: Counter[bytes] = Counter()
    misrouted = 0
    for s in out.outputs:
        try:
            if "/meas/" in s.key:
                _, shard = parse_meas(s.key)
                report = RssiReport.model_validate_json(s.payload)
                misrouted += shard != shard_of(report.vehicle, SHARDS)
                delivered[s.payload] += 1
            else:
                sensor = parse_occupancy_change(s.key).sensor
                entry = OccupancyEntry.model_validate_json(s.payload)
                misrouted += entry.report.sensor != sensor
                delivered[report_bytes(s.payload)] += 1
        except ValueError:
            misrouted += 1
    valid_payloads = Counter(_out_bytes(a) for a in out.sent_valid)
    lost = [a for a in out.sent_valid if delivered[_out_bytes(a)] < 1]
    leaked = sum(max(0, n - valid_payloads[p]) for p, n in delivered.items())
    return {
        "expected_reasons": dict(sorted(Counter(str(i.expected) for i in out.sent_bad).items())),
        "reasons": dict(sorted(Counter(r.reason for r in out.rejects).items())),
        "mismatches": mismatches,
        "unrefused": unrefused,
        "unexpected_rejects": unexpected,
        "mismatch_examples": examples,
        "lost_valid": len(lost),
        "lost_examples": [
            a.name + " " + a.payload[:120].decode("utf-8", "replace") for a in lost[:5]
        ],
        "delivered_valid": len(out.sent_valid) - len(lost),
        "leaked_bad": leaked,
        "misrouted": misrouted,
    }


def run_hostile(
    n_bad: int = 10_000,
    rate_hz: float = 300.0,
    seed: int = 0,
    *,
    bad_rate_hz: float = 1_000.0,
    include_odd_sources: bool = True,
    settle_s: float = 5.0,
    console: Console | None = None,
) -> dict[str, Any]:
    """Router and gateway as processes, the storm through them; the figures.

    ``rate_hz`` valid reports a second (two RSSI for one occupancy) for as long as the
    ``n_bad`` bad messages take at ``bad_rate_hz``, plus the valid edge cases.
    """
    if n_bad / bad_rate_hz > HORIZON_MS / 1000 - 300:
        raise ValueError("the storm would outlast the clock horizon of the classification")
    console = console or Console()
    t_start = time.perf_counter()
    sensors = [s.id for s in load_site(SITE_PATH).sensors]
    now_ms = wall_ms()
    gen = generate(n_bad, seed, now_ms, sensors, include_odd_sources=include_odd_sources)
    rng = random.Random(seed + 1)
    traffic = ValidTraffic(sensors, random.Random(seed + 2))
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARKWISE_BUS_")}
    with tempfile.TemporaryDirectory(prefix="parkwise-hostile-") as tmp:
        logs = Path(tmp)
        router, endpoint = start_router(logs, env=env, timeout_s=15)
        gateway = ServiceProcess(
            "gateway",
            ["gateway", SITE_ID, "--shards", str(SHARDS), "--connect", endpoint],
            logs,
            env,
        )
        try:
            out = asyncio.run(
                _storm(endpoint, gen, traffic, rng, rate_hz, bad_rate_hz, gateway, settle_s)
            )
            alive_after = gateway.running
            exit_code = gateway.stop(15)
        finally:
            gateway.stop(15)
            router.stop(15)
        stats = _final_stats(logs / "gateway.log")
        log_tail = (logs / "gateway.log").read_bytes()[-3000:].decode("utf-8", "replace")
    tally = _tally(out)
    crashes = int(out.gateway_died or not alive_after or exit_code != 0)
    key_counters = Counter(k.counter for k in out.sent_keys)
    figures: dict[str, Any] = {
        "bench": "hostile",
        "seed": seed,
        "sent_bad": len(out.sent_bad),
        "frame_bad_items": sum(i.name.startswith("frame item:") for i in out.sent_bad),
        "frame_valid_items": sum(a.name == "frame item" for a in out.sent_valid),
        "refused": len(out.rejects),
        "reasons": tally["reasons"],
        "expected_reasons": tally["expected_reasons"],
        "mismatches": tally["mismatches"],
        "unrefused": tally["unrefused"],
        "unexpected_rejects": tally["unexpected_rejects"],
        "sent_valid": len(out.sent_valid),
        "delivered_valid": tally["delivered_valid"],
        "lost_valid": tally["lost_valid"],
        "leaked_bad": tally["leaked_bad"],
        "misrouted": tally["misrouted"],
        "crashes": crashes,
        "gateway_alive_after": alive_after,
        "gateway_exit_code": exit_code,
        "accepts_after_storm": out.accepts_after,
        "sent_bad_keys": dict(key_counters),
        "gateway_counted_bad_keys": {k: stats.get(k, 0) for k in ("bad_keys", "ignored_keys")},
        "gateway_internal_errors": stats.get("internal_errors", 0),
        "gateway_dropped_queue_full": stats.get("dropped_queue_full", 0),
        "observer_dropped": out.observer_dropped,
        "include_odd_sources": include_odd_sources,
        "odd_source_sent": sum(i.odd_source for i in out.sent_bad),
        "discarded": dict(gen.discarded),
        "origins": dict(Counter(i.name.split(":")[0] for i in out.sent_bad).most_common()),
        "generation_s": round(gen.seconds, 2),
        "storm_s": round(out.storm_s, 2),
        "duration_s": round(time.perf_counter() - t_start, 2),
        "rate_hz": rate_hz,
        "bad_rate_hz": bad_rate_hz,
        "mismatch_examples": tally["mismatch_examples"],
        "lost_examples": tally["lost_examples"],
    }
    if crashes or tally["mismatches"] or tally["unrefused"]:
        figures["gateway_log_tail"] = log_tail
    _print_table(figures, console)
    return figures


def _print_table(f: dict[str, Any], console: Console) -> None:
    reasons = Table(
        title=f"hostile input: {f['sent_bad']:,} bad messages in {f['sent_valid']:,} valid reports"
    )
    for col in ("reason", "expected", "refused", ""):
        reasons.add_column(col, justify="right" if col in ("expected", "refused") else "left")
    for r in sorted(set(f["expected_reasons"]) | set(f["reasons"])):
        e, g = f["expected_reasons"].get(r, 0), f["reasons"].get(r, 0)
        reasons.add_row(r, f"{e:,}", f"{g:,}", "" if e == g else "[red]differs[/]")
    reasons.add_row(
        "[b]total[/]",
        f"{f['sent_bad']:,}",
        f"{f['refused']:,}",
        "" if f["sent_bad"] == f["refused"] else "[red]differs[/]",
    )
    console.print(reasons)
    figures = Table(title="figures")
    figures.add_column("figure")
    figures.add_column("value", justify="right")
    for name in (
        "sent_bad",
        "refused",
        "mismatches",
        "unrefused",
        "unexpected_rejects",
        "sent_valid",
        "delivered_valid",
        "lost_valid",
        "leaked_bad",
        "misrouted",
        "crashes",
        "gateway_alive_after",
        "gateway_exit_code",
        "accepts_after_storm",
        "sent_bad_keys",
        "gateway_counted_bad_keys",
        "gateway_internal_errors",
        "gateway_dropped_queue_full",
        "observer_dropped",
        "include_odd_sources",
        "odd_source_sent",
        "discarded",
        "generation_s",
        "storm_s",
        "duration_s",
    ):
        figures.add_row(name, str(f[name]))
    console.print(figures)
    for ex in f["mismatch_examples"][:10]:
        console.print(f"[yellow]unmatched[/] {ex}")


def summary(figures: dict[str, Any]) -> dict[str, Any]:
    """The JSON line of the bench."""
    return {
        "bench": "hostile",
        "bad": figures["sent_bad"],
        "refused": figures["refused"],
        "valid": figures["sent_valid"],
        "lost_valid": figures["lost_valid"],
        "crashes": figures["crashes"],
        "mismatches": figures["mismatches"],
        "reasons": figures["reasons"],
    }


def register(bench_app: typer.Typer) -> None:
    """Add ``hostile`` to the bench sub-app (``parkwise bench hostile``)."""

    @bench_app.command("hostile")
    def bench_hostile(
        bad: Annotated[int, typer.Option("--bad", min=1, help="Bad messages to send")] = 10_000,
        seed: Annotated[int, typer.Option(help="Random seed (corpus order, Hypothesis)")] = 0,
        rate: Annotated[float, typer.Option(min=1.0, help="Valid reports per second")] = 300.0,
        bad_rate: Annotated[float, typer.Option(min=1.0, help="Bad messages per second")] = 1_000.0,
        odd_sources: Annotated[
            bool,
            typer.Option(
                "--odd-sources/--no-odd-sources",
                help="Send the messages whose source is no identifier (ODD_SOURCES) too",
            ),
        ] = True,
    ) -> None:
        """Hostile input: bad field messages mixed into valid traffic, through the gateway."""
        figures = run_hostile(
            n_bad=bad,
            rate_hz=rate,
            seed=seed,
            bad_rate_hz=bad_rate,
            include_odd_sources=odd_sources,
            console=Console(),
        )
        sys.stdout.write(orjson.dumps(summary(figures)).decode() + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    register(app)
    app()
