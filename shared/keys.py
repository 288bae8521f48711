"""The Parkwise key space: every Zenoh key expression, built here and nowhere else.

Every key lives under ``parkwise/<site>/``::

    field/rssi/<station>              RssiReport from a vehicle's base station (gateway input)
    field/rssi-frame/<station>        StationFrame: several reports of one station at once
    field/occupancy/<sensor>          OccupancyReport from a spot sensor (gateway input)
    meas/<shard>                      MeasurementFrame: accepted reports of the shard's
                                      vehicles (shard = shard_of(vehicle, n)), one a tick
    occupancy/<sensor>                an accepted occupancy report (OccupancyEntry)
    journal/<gateway>                 a gateway's journal head (JournalHead heartbeat)
    reject/<source>/<reason>          a refused field message; source is rssi or occupancy
    tracks/shard-<k>                  TrackFrame: the estimates of one tracking shard's tick
    track/<vehicle>                   TrackEstimate, one vehicle's (published while someone
                                      outside the platform subscribes to it)
    spot/<spot>                       spot state
    zone/<zone>                       zone state (counts, status, trend)
    panel/<panel>                     what a guidance panel shows
    alive/<service>/<instance>        liveliness token of one service instance
    alive/<service>-candidate/<group>/<candidate>
                                      token of an instance wanting to own a group
    snapshot/<service>/<group>        the group owner's state snapshot (tracking shards)
    query/state/<topic>[/<item>]      queryable: current state (e.g. zone/Z1, spot/*)
    query/guidance                    queryable: guidance (parameters in the selector)
    query/operator                    queryable: operator actions (close / reopen a spot)
    query/journal/<gateway>           queryable: a gateway's journal (entries after n)

Concrete keys are built by ``SiteKeys`` methods named after the thing; subscription
expressions by the plural methods (``tracks()``, ``shard_measurements(k)``, ...). Parsers
(``parse_meas`` and friends) take a received key back to its parts and refuse anything else.

Every variable chunk is made of identifier characters (``shared.ids.ID_CHARS``: ASCII
letters, digits and ``_ . : -``), at least one. That set excludes the Zenoh metacharacters
``/ * $ # ?``, so an id taken from a field message can never widen a key into a wildcard or
split it into two chunks.

The shard of a vehicle is ``crc32(utf8(vehicle)) mod n``: stable across processes, runs
and machines (Python's ``hash()`` is salted per process and must never be used for this).

This module is pure: no zenoh import, so the gateway, the tracking core and the tests can
all use it.
"""

from __future__ import annotations

import math
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

from shared.ids import ID_CHARS

__all__ = [
    "ROOT",
    "AliveKey",
    "CandidateKey",
    "KeySpaceError",
    "MeasKey",
    "PanelKey",
    "RejectKey",
    "SensorKey",
    "SiteKeys",
    "SpotKey",
    "StateKey",
    "StationKey",
    "VehicleKey",
    "ZoneKey",
    "check_chunk",
    "parse_alive",
    "parse_candidate",
    "parse_meas",
    "parse_occupancy_change",
    "parse_occupancy_report",
    "parse_panel",
    "parse_reject",
    "parse_rssi_frame",
    "parse_rssi_report",
    "parse_sim_truth",
    "parse_spot",
    "parse_state_query",
    "parse_track",
    "parse_zone",
    "selector",
    "shard_of",
]

ROOT = "parkwise"

_CHUNK = re.compile(f"[{ID_CHARS}]+")
_PARAM_VALUE_FORBIDDEN = frozenset(";#")


class KeySpaceError(ValueError):
    """A chunk, key or selector does not belong to the Parkwise key space."""


def check_chunk(value: str, what: str = "chunk") -> str:
    """Return ``value`` if it is a valid key chunk, else raise ``KeySpaceError``."""
    if not isinstance(value, str):
        raise KeySpaceError(f"{what} must be a str, got {type(value).__name__}")
    if not value:
        raise KeySpaceError(f"{what} is empty")
    if _CHUNK.fullmatch(value) is None:
        bad = sorted({c for c in value if _CHUNK.fullmatch(c) is None})
        raise KeySpaceError(
            f"{what} {value!r} has characters outside [{ID_CHARS}]: {''.join(bad)!r}"
        )
    return value


def shard_of(vehicle_id: str, n_shards: int) -> int:
    """The shard in ``[0, n_shards)`` that owns a vehicle: crc32 of its UTF-8 id, mod n."""
    check_chunk(vehicle_id, "vehicle id")
    if isinstance(n_shards, bool) or not isinstance(n_shards, int) or n_shards < 1:
        raise KeySpaceError(f"n_shards must be an int >= 1, got {n_shards!r}")
    return zlib.crc32(vehicle_id.encode("utf-8")) % n_shards


def _check_shard(shard: int) -> str:
    if isinstance(shard, bool) or not isinstance(shard, int) or shard < 0:
        raise KeySpaceError(f"shard must be an int >= 0, got {shard!r}")
    return str(shard)


@dataclass(frozen=True, slots=True)
class SiteKeys:
    """Builder of every key and subscription expression of one site."""

    site: str

    def __post_init__(self) -> None:
        check_chunk(self.site, "site")

    def _key(self, *chunks: str) -> str:
        return "/".join((ROOT, self.site, *chunks))

    # --- everything ------------------------------------------------------------------

    def everything(self) -> str:
        """Every key of the site (``parkwise/<site>/**``)."""
        return self._key("**")

    # --- field input (what the gateway subscribes to) --------------------------------

    def rssi_report(self, station: str) -> str:
        """Where a base station publishes its RSSI reports."""
        return self._key("field", "rssi", check_chunk(station, "station"))

    def rssi_reports(self) -> str:
        """Every station's RSSI reports."""
        return self._key("field", "rssi", "*")

    def rssi_frame(self, station: str) -> str:
        """Where a base station publishes a frame of several RSSI reports."""
        return self._key("field", "rssi-frame", check_chunk(station, "station"))

    def rssi_frames(self) -> str:
        """Every station's RSSI frames."""
        return self._key("field", "rssi-frame", "*")

    def occupancy_report(self, sensor: str) -> str:
        """Where a spot sensor's occupancy reports arrive."""
        return self._key("field", "occupancy", check_chunk(sensor, "sensor"))

    def occupancy_reports(self) -> str:
        """Every sensor's occupancy reports."""
        return self._key("field", "occupancy", "*")

    def field_reports(self) -> str:
        """All field input, RSSI and occupancy."""
        return self._key("field", "*", "*")

    # --- gateway output ---------------------------------------------------------------

    def measurement(self, vehicle: str, n_shards: int) -> str:
        """The measurement key of the tracking shard that owns ``vehicle``."""
        return self.measurement_frame(shard_of(vehicle, n_shards))

    def measurement_frame(self, shard: int) -> str:
        """Where the gateway publishes the measurement frames of one tracking shard."""
        return self._key("meas", _check_shard(shard))

    def shard_measurements(self, shard: int) -> str:
        """What one tracking instance subscribes to: its shard's measurement frames."""
        return self.measurement_frame(shard)

    def measurements(self) -> str:
        """Every measurement frame of every shard."""
        return self._key("meas", "*")

    def occupancy_change(self, sensor: str) -> str:
        """Where the gateway publishes an accepted occupancy report of ``sensor``."""
        return self._key("occupancy", check_chunk(sensor, "sensor"))

    def occupancy_changes(self) -> str:
        """Every accepted occupancy change."""
        return self._key("occupancy", "*")

    def journal_head(self, gateway: str) -> str:
        """Where a gateway publishes the head of its occupancy journal (a heartbeat)."""
        return self._key("journal", check_chunk(gateway, "gateway"))

    def journal_heads(self) -> str:
        """The journal heads of every gateway."""
        return self._key("journal", "*")

    def journal_query(self, gateway: str) -> str:
        """The queryable of a gateway's journal (``after``, ``epoch``, ``limit``, ``latest``)."""
        return self._key("query", "journal", check_chunk(gateway, "gateway"))

    def reject(self, source: str, reason: str) -> str:
        """Where the gateway publishes a refused message (source: rssi or occupancy)."""
        return self._key("reject", check_chunk(source, "source"), check_chunk(reason, "reason"))

    def rejects(self, source: str | None = None) -> str:
        """Every reject, or every reject of one source."""
        first = "*" if source is None else check_chunk(source, "source")
        return self._key("reject", first, "*")

    # --- tracking, parking, panels --------------------------------------------------

    def track(self, vehicle: str) -> str:
        """Where the tracking service publishes a vehicle's estimates."""
        return self._key("track", check_chunk(vehicle, "vehicle"))

    def tracks(self) -> str:
        """Every vehicle's estimates."""
        return self._key("track", "*")

    def track_frame(self, shard: int) -> str:
        """Where a tracking shard publishes the frame of estimates of each tick."""
        return self._key("tracks", f"shard-{int(shard)}")

    def track_frames(self) -> str:
        """Every tracking shard's frames of estimates."""
        return self._key("tracks", "*")

    def sim_truth(self, vehicle: str) -> str:
        """Where a simulated feed publishes a vehicle's ground truth (tests, dashboard)."""
        return self._key("sim", "truth", check_chunk(vehicle, "vehicle"))

    def sim_truths(self) -> str:
        """Every simulated vehicle's ground truth."""
        return self._key("sim", "truth", "*")

    def spot(self, spot: str) -> str:
        """Where the parking service publishes a spot's state."""
        return self._key("spot", check_chunk(spot, "spot"))

    def spots(self) -> str:
        """Every spot's state."""
        return self._key("spot", "*")

    def zone(self, zone: str) -> str:
        """Where the parking service publishes a zone's state."""
        return self._key("zone", check_chunk(zone, "zone"))

    def zones(self) -> str:
        """Every zone's state."""
        return self._key("zone", "*")

    def panel(self, panel: str) -> str:
        """Where the parking service publishes what a guidance panel shows."""
        return self._key("panel", check_chunk(panel, "panel"))

    def panels(self) -> str:
        """Every panel's content."""
        return self._key("panel", "*")

    # --- liveliness -------------------------------------------------------------------

    def alive(self, service: str, instance: str) -> str:
        """The liveliness token of one instance of a service (e.g. tracking, shard-0)."""
        return self._key(
            "alive", check_chunk(service, "service"), check_chunk(instance, "instance")
        )

    def alive_watch(self, service: str | None = None) -> str:
        """Every liveliness token of the site, or of one service."""
        first = "*" if service is None else check_chunk(service, "service")
        return self._key("alive", first, "*")

    def candidate(self, service: str, group: str, candidate: str) -> str:
        """The token of an instance that wants to own a group (tracking, shard-0, its id).

        ``alive/<service>-candidate/<group>/<candidate>``: outside ``alive_watch(service)``,
        so a standby is not taken for an owner.
        """
        return self._key(
            "alive",
            check_chunk(f"{check_chunk(service, 'service')}-candidate", "service"),
            check_chunk(group, "group"),
            check_chunk(candidate, "candidate"),
        )

    def candidates(self, service: str, group: str) -> str:
        """Every candidate token of one group of a service."""
        return self._key(
            "alive",
            check_chunk(f"{check_chunk(service, 'service')}-candidate", "service"),
            check_chunk(group, "group"),
            "*",
        )

    def snapshot(self, service: str, group: str) -> str:
        """Where the owner of a group publishes its state snapshot (tracking, shard-0)."""
        return self._key("snapshot", check_chunk(service, "service"), check_chunk(group, "group"))

    # --- queryables -------------------------------------------------------------------

    def state(self, topic: str, item: str | None = None) -> str:
        """A current-state query: a whole topic (``zone``) or one item (``zone``, ``Z1``)."""
        chunks = ["query", "state", check_chunk(topic, "topic")]
        if item is not None:
            chunks.append(check_chunk(item, "item"))
        return self._key(*chunks)

    def state_queryable(self, topic: str | None = None) -> str:
        """What a state owner declares: every state query, or those of one topic."""
        if topic is None:
            return self._key("query", "state", "**")
        return self._key("query", "state", check_chunk(topic, "topic"), "**")

    def guidance(self) -> str:
        """The guidance queryable (and the key a guidance query is sent to)."""
        return self._key("query", "guidance")

    def operator(self) -> str:
        """The operator-action queryable (close and reopen a spot), owned by parking."""
        return self._key("query", "operator")


# --- selectors ------------------------------------------------------------------------


def selector(key_expr: str, params: Mapping[str, str | int | float]) -> str:
    """A Zenoh selector ``key?name=value;...`` with checked parameter names and values."""
    if "?" in key_expr:
        raise KeySpaceError(f"key expression {key_expr!r} already has parameters")
    parts: list[str] = []
    for name, value in params.items():
        check_chunk(name, "parameter name")
        if isinstance(value, bool):
            raise KeySpaceError(f"parameter {name!r}: use a str, not a bool")
        if isinstance(value, float) and not math.isfinite(value):
            raise KeySpaceError(f"parameter {name!r} is not finite: {value!r}")
        text = value if isinstance(value, str) else repr(value)
        bad = _PARAM_VALUE_FORBIDDEN.intersection(text)
        if bad:
            raise KeySpaceError(f"parameter {name!r} value {text!r} contains {sorted(bad)}")
        parts.append(f"{name}={text}")
    return key_expr if not parts else f"{key_expr}?{';'.join(parts)}"


# --- parsers ----------------------------------------------------------------------------


class StationKey(NamedTuple):
    """The parts of a field RSSI key."""

    site: str
    station: str


class SensorKey(NamedTuple):
    """The parts of a field occupancy key or an occupancy-change key."""

    site: str
    sensor: str


class MeasKey(NamedTuple):
    """The parts of a measurement key."""

    site: str
    shard: int


class RejectKey(NamedTuple):
    """The parts of a reject key."""

    site: str
    source: str
    reason: str


class VehicleKey(NamedTuple):
    """The parts of a track key."""

    site: str
    vehicle: str


class SpotKey(NamedTuple):
    """The parts of a spot-state key."""

    site: str
    spot: str


class ZoneKey(NamedTuple):
    """The parts of a zone-state key."""

    site: str
    zone: str


class PanelKey(NamedTuple):
    """The parts of a panel key."""

    site: str
    panel: str


class AliveKey(NamedTuple):
    """The parts of a liveliness key."""

    site: str
    service: str
    instance: str


class StateKey(NamedTuple):
    """The parts of a current-state query key (``item`` is None for a whole topic)."""

    site: str
    topic: str
    item: str | None


def _split(key: str, what: str, fixed: tuple[str | None, ...]) -> list[str]:
    """Check ``parkwise/<site>/<fixed...>`` (None marks a variable chunk); return variables."""
    chunks = key.split("/") if isinstance(key, str) else []
    if len(chunks) != 2 + len(fixed) or chunks[0] != ROOT:
        raise KeySpaceError(f"not a {what} key: {key!r}")
    variables = [check_chunk(chunks[1], "site")]
    for expected, chunk in zip(fixed, chunks[2:], strict=True):
        if expected is None:
            variables.append(check_chunk(chunk, what))
        elif chunk != expected:
            raise KeySpaceError(f"not a {what} key: {key!r}")
    return variables


def parse_meas(key: str) -> MeasKey:
    """Take a measurement key back to ``(site, shard)``."""
    site, shard_text = _split(key, "measurement", ("meas", None))
    if not shard_text.isdigit() or str(int(shard_text)) != shard_text:
        raise KeySpaceError(f"shard {shard_text!r} is not a canonical non-negative int: {key!r}")
    return MeasKey(site, int(shard_text))


def parse_state_query(key: str) -> StateKey:
    """Take a state query key back to ``(site, topic, item)``."""
    chunks = key.split("/") if isinstance(key, str) else []
    if len(chunks) == 5:
        site, topic = _split(key, "state query", ("query", "state", None))
        return StateKey(site, topic, None)
    site, topic, item = _split(key, "state query", ("query", "state", None, None))
    return StateKey(site, topic, item)


def parse_rssi_report(key: str) -> StationKey:
    """Take a field RSSI key back to ``(site, station)``."""
    return StationKey(*_split(key, "rssi report", ("field", "rssi", None)))


def parse_rssi_frame(key: str) -> StationKey:
    """Take a field RSSI frame key back to ``(site, station)``."""
    return StationKey(*_split(key, "rssi frame", ("field", "rssi-frame", None)))


def parse_occupancy_report(key: str) -> SensorKey:
    """Take a field occupancy key back to ``(site, sensor)``."""
    return SensorKey(*_split(key, "occupancy report", ("field", "occupancy", None)))


def parse_occupancy_change(key: str) -> SensorKey:
    """Take an occupancy-change key back to ``(site, sensor)``."""
    return SensorKey(*_split(key, "occupancy change", ("occupancy", None)))


def parse_reject(key: str) -> RejectKey:
    """Take a reject key back to ``(site, source, reason)``."""
    return RejectKey(*_split(key, "reject", ("reject", None, None)))


def parse_track(key: str) -> VehicleKey:
    """Take a track key back to ``(site, vehicle)``."""
    return VehicleKey(*_split(key, "track", ("track", None)))


def parse_sim_truth(key: str) -> VehicleKey:
    """Take a simulated ground-truth key back to ``(site, vehicle)``."""
    return VehicleKey(*_split(key, "sim truth", ("sim", "truth", None)))


def parse_spot(key: str) -> SpotKey:
    """Take a spot-state key back to ``(site, spot)``."""
    return SpotKey(*_split(key, "spot", ("spot", None)))


def parse_zone(key: str) -> ZoneKey:
    """Take a zone-state key back to ``(site, zone)``."""
    return ZoneKey(*_split(key, "zone", ("zone", None)))


def parse_panel(key: str) -> PanelKey:
    """Take a panel key back to ``(site, panel)``."""
    return PanelKey(*_split(key, "panel", ("panel", None)))


def parse_alive(key: str) -> AliveKey:
    """Take a liveliness key back to ``(site, service, instance)``."""
    return AliveKey(*_split(key, "liveliness", ("alive", None, None)))


class CandidateKey(NamedTuple):
    """The parts of a candidate token's key (``service`` without ``-candidate``)."""

    site: str
    service: str
    group: str
    candidate: str


def parse_candidate(key: str) -> CandidateKey:
    """Take a candidate token's key back to ``(site, service, group, candidate)``."""
    chunks = key.split("/") if isinstance(key, str) else []
    if len(chunks) != 6 or not chunks[3].endswith("-candidate"):
        raise KeySpaceError(f"not a candidate key: {key!r}")
    site, service, group, candidate = _split(key, "candidate", ("alive", None, None, None))
    return CandidateKey(site, service.removesuffix("-candidate"), group, candidate)
