"""Field-message validation: contracts, the site, limits, clocks and sequence numbers.

Every message from a base station (RSSI report) or a spot sensor (occupancy report) is
checked, in this order, and the first failure refuses it with a machine-readable reason:

==================  ==========================================================
reason              refused when
==================  ==========================================================
``oversized``       the payload is larger than ``max_payload_bytes``
``malformed_json``  it is not JSON (NaN and Infinity are not JSON)
``not_an_object``   it is JSON but not an object
``schema``          it does not match its wire contract (types, names, version)
``too_many_readings``  an RSSI report has more than ``max_readings`` readings
``rssi_out_of_range``  a reading is not a finite value in ``[rssi_min, rssi_max]`` dBm
``unknown_sensor``  it names a sensor the site does not have
``clock_skew``      ``ts_ms`` is further than the allowed skew from gateway time
``duplicate``       the same message (same source, seq and content) was seen before
``replayed_seq``    the source already used this ``seq`` for another message, or the
                    ``seq`` is too old to be checked (below the remembered window)
``source_mismatch``  the station or sensor in the payload is not the one of the key it
                    was published on
``not_a_frame``     a station frame is a JSON object but not a ``StationFrame``
``too_many_reports``  a station frame has more than ``max_frame_reports`` reports
==================  ==========================================================

A station frame (``field/rssi-frame/<station>``, ``shared.frames.StationFrame``) is first
checked whole: ``oversized`` (beyond ``max_frame_bytes``), ``malformed_json``,
``not_an_object``, ``not_a_frame``, ``too_many_reports`` and ``source_mismatch`` (its
station is not its key's) refuse all of it, once. Then each of its reports is checked on
its own, exactly as a single report on ``field/rssi/<station>`` (every reason of the
table above): a bad one is refused alone and the others are accepted.

Sequence numbers are per source (station or sensor). Reordering is allowed: a ``seq``
never seen before is accepted even if it is lower than the highest one, as long as it is
within the last ``seq_window`` numbers of that source. Memory is bounded: ``seq_window``
digests per source, and at most ``max_sources`` sources (the least recently heard are
forgotten first).

RSSI reports, the bulk of field traffic, take a fast path first: one msgspec decode into
``AcceptedRssi`` and the site checks on it. The fast path only ever accepts; whatever it
does not accept goes through the full path (orjson, the pydantic contract, the checks in
order above), which gives the reason. Both paths accept exactly the same reports (a test
runs every hostile and generated message through each).

Pure: no I/O; the caller passes the gateway time ``now_ms``.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from enum import StrEnum
from typing import TypeVar

import msgspec
import orjson

from shared.contracts import ContractError, OccupancyReport, RssiReport, validate
from shared.frames import STATION_FRAME_DECODER, AcceptedReading, AcceptedRssi, RawStationFrame
from shared.ids import is_identifier
from shared.site import Site

__all__ = [
    "AcceptedReading",
    "AcceptedRssi",
    "FieldValidator",
    "GatewayLimits",
    "Reason",
    "Refusal",
    "SeqGuard",
]

M = TypeVar("M", RssiReport, OccupancyReport)

_RSSI_DECODER = msgspec.json.Decoder(AcceptedRssi)


class Reason(StrEnum):
    """Why a field message was refused."""

    OVERSIZED = "oversized"
    MALFORMED_JSON = "malformed_json"
    NOT_AN_OBJECT = "not_an_object"
    SCHEMA = "schema"
    TOO_MANY_READINGS = "too_many_readings"
    RSSI_OUT_OF_RANGE = "rssi_out_of_range"
    UNKNOWN_SENSOR = "unknown_sensor"
    CLOCK_SKEW = "clock_skew"
    DUPLICATE = "duplicate"
    REPLAYED_SEQ = "replayed_seq"
    SOURCE_MISMATCH = "source_mismatch"
    NOT_A_FRAME = "not_a_frame"
    TOO_MANY_REPORTS = "too_many_reports"


@dataclass(frozen=True)
class GatewayLimits:
    """What the gateway accepts."""

    max_payload_bytes: int = 16 * 1024
    max_readings: int = 64
    rssi_min_dbm: float = -130.0
    rssi_max_dbm: float = 0.0
    max_past_skew_ms: int = 60_000
    max_future_skew_ms: int = 5_000
    seq_window: int = 4096
    max_sources: int = 200_000
    max_frame_bytes: int = 512 * 1024
    max_frame_reports: int = 256

    def __post_init__(self) -> None:
        if self.max_payload_bytes < 64 or self.max_readings < 1 or self.seq_window < 1:
            raise ValueError("limits must be positive (payload >= 64 bytes)")
        if self.max_frame_bytes < self.max_payload_bytes or self.max_frame_reports < 1:
            raise ValueError("a frame must hold at least one report of the largest size")
        if self.rssi_min_dbm >= self.rssi_max_dbm:
            raise ValueError("rssi_min_dbm must be below rssi_max_dbm")
        if self.max_past_skew_ms < 0 or self.max_future_skew_ms < 0 or self.max_sources < 1:
            raise ValueError("skews must be >= 0 and max_sources >= 1")


@dataclass(frozen=True)
class Refusal:
    """A refused message: the reason, a human-readable detail, and its source if known."""

    reason: Reason
    detail: str
    kind: str
    source: str | None = None

    def as_dict(self) -> dict[str, str | None]:
        return {
            "reason": str(self.reason),
            "detail": self.detail,
            "kind": self.kind,
            "source": self.source,
        }


class _RefusedError(Exception):
    def __init__(self, reason: Reason, detail: str, source: str | None = None) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail
        self.source = source


def _check_source(what: str, named: str, on_key: str | None) -> None:
    """The station or sensor a payload names must be the one of its key (when known)."""
    if on_key is not None and named != on_key:
        raise _RefusedError(
            Reason.SOURCE_MISMATCH, f"{what} {named!r} on the key of {on_key!r}", on_key
        )


class SeqGuard:
    """Per-source sequence numbers seen recently, with the digest of each message.

    A digest is any value equal for the same message (the gateway uses a hash of its
    content): it only tells a duplicate from another message re-using a number, both of
    which are refused, so a collision cannot let a message through.
    """

    def __init__(self, window: int, max_sources: int) -> None:
        self.window = window
        self.max_sources = max_sources
        self._seen: OrderedDict[str, tuple[int, dict[int, Hashable]]] = OrderedDict()

    def check(self, source: str, seq: int, digest: Hashable) -> Reason | None:
        """``None`` and remember the message if it is new; else why it is refused."""
        entry = self._seen.get(source)
        if entry is None:
            self._seen[source] = (seq, {seq: digest})
            while len(self._seen) > self.max_sources:
                self._seen.popitem(last=False)
            return None
        self._seen.move_to_end(source)
        top, recent = entry
        if seq in recent:
            return Reason.DUPLICATE if recent[seq] == digest else Reason.REPLAYED_SEQ
        if seq <= top - self.window:
            return Reason.REPLAYED_SEQ
        recent[seq] = digest
        if seq > top:
            top = seq
            # numbers below the window are refused whatever they say: forget them in one
            # sweep once twice the window is held (amortised O(1) a message, where a sweep
            # at every message once the window is full costs O(window) each)
            if len(recent) > 2 * self.window:
                floor = top - self.window
                recent = {s: d for s, d in recent.items() if s > floor}
        self._seen[source] = (top, recent)
        return None


class FieldValidator:
    """Validates field messages against the contracts, a site and the limits."""

    def __init__(
        self, site: Site, limits: GatewayLimits | None = None, *, fast: bool = True
    ) -> None:
        self.site = site
        self.fast = fast
        self.limits = limits or GatewayLimits()
        self.sensors = frozenset(s.id for s in site.sensors)
        self.counters: Counter[str] = Counter()
        self._stations = SeqGuard(self.limits.seq_window, self.limits.max_sources)
        self._sensors = SeqGuard(self.limits.seq_window, self.limits.max_sources)
        self._canonical = b""

    def check_rssi(
        self, payload: bytes, now_ms: int, station: str | None = None
    ) -> AcceptedRssi | Refusal:
        """The accepted RSSI report, or the refusal; ``station`` is the one its key names."""
        try:
            report = self._fast_rssi(payload, now_ms, station) if self.fast else None
            if report is None:
                report = self._full_rssi(payload, now_ms, station)
            # equal content, whatever its JSON spacing or key order, is an equal (hashable) struct
            self._check_seq(self._stations, report.station, report.seq, hash(report))
        except _RefusedError as exc:
            return self._refuse("rssi", exc)
        self.counters["accepted_rssi"] += 1
        return report

    def _fast_rssi(self, payload: bytes, now_ms: int, station: str | None) -> AcceptedRssi | None:
        """The report if every check but the sequence number passes, else ``None``."""
        lim = self.limits
        if len(payload) > lim.max_payload_bytes:
            return None
        try:
            report = _RSSI_DECODER.decode(payload)
        except msgspec.DecodeError:
            return None
        if (
            (station is not None and report.station != station)
            or len(report.readings) > lim.max_readings
            or not lim.max_past_skew_ms >= now_ms - report.ts_ms >= -lim.max_future_skew_ms
            or not is_identifier(report.station)
            or not is_identifier(report.vehicle)
        ):
            return None
        lo, hi, known = lim.rssi_min_dbm, lim.rssi_max_dbm, self.sensors
        for r in report.readings:
            if not lo <= r.rssi_dbm <= hi or r.sensor not in known:
                return None
        return report

    def _full_rssi(self, payload: bytes, now_ms: int, station: str | None) -> AcceptedRssi:
        """Every check but the sequence number, in order: the report, or the first refusal."""
        report = self._parse(payload, RssiReport)
        _check_source("station", report.station, station)
        lim = self.limits
        if len(report.readings) > lim.max_readings:
            raise _RefusedError(
                Reason.TOO_MANY_READINGS,
                f"{len(report.readings)} readings > {lim.max_readings}",
                report.station,
            )
        lo, hi, known = lim.rssi_min_dbm, lim.rssi_max_dbm, self.sensors
        for r in report.readings:
            # a chained comparison is False for NaN and infinities too
            if not lo <= r.rssi_dbm <= hi:
                raise _RefusedError(
                    Reason.RSSI_OUT_OF_RANGE,
                    f"sensor {r.sensor}: {r.rssi_dbm} dBm",
                    report.station,
                )
            if r.sensor not in known:
                raise _RefusedError(Reason.UNKNOWN_SENSOR, f"sensor {r.sensor!r}", report.station)
        self._check_clock(report.ts_ms, now_ms, report.station)
        return AcceptedRssi.of(report)

    def check_occupancy(
        self, payload: bytes, now_ms: int, sensor: str | None = None
    ) -> OccupancyReport | Refusal:
        """An accepted occupancy report, or the refusal; ``sensor`` is the one its key names."""
        try:
            report = self._parse(payload, OccupancyReport)
            _check_source("sensor", report.sensor, sensor)
            if report.sensor not in self.sensors:
                raise _RefusedError(
                    Reason.UNKNOWN_SENSOR, f"sensor {report.sensor!r}", report.sensor
                )
            self._check_clock(report.ts_ms, now_ms, report.sensor)
            self._check_seq(self._sensors, report.sensor, report.seq, hash(self._canonical))
        except _RefusedError as exc:
            return self._refuse("occupancy", exc)
        self.counters["accepted_occupancy"] += 1
        return report

    def check_frame(
        self, payload: bytes, station: str | None = None
    ) -> list[msgspec.Raw] | Refusal:
        """The undecoded reports of a station frame, or the refusal of the whole frame.

        Each report is then checked with ``check_rssi``, on its own.
        """
        lim = self.limits
        try:
            if len(payload) > lim.max_frame_bytes:
                raise _RefusedError(
                    Reason.OVERSIZED, f"frame of {len(payload)} bytes > {lim.max_frame_bytes}"
                )
            try:
                frame: RawStationFrame = STATION_FRAME_DECODER.decode(payload)
            except msgspec.ValidationError as exc:
                if payload.lstrip()[:1] != b"{":
                    raise _RefusedError(Reason.NOT_AN_OBJECT, f"not a frame: {exc}") from exc
                raise _RefusedError(Reason.NOT_A_FRAME, str(exc)) from exc
            except msgspec.DecodeError as exc:
                raise _RefusedError(Reason.MALFORMED_JSON, str(exc)) from exc
            if not is_identifier(frame.station):
                raise _RefusedError(Reason.NOT_A_FRAME, f"station {frame.station!r}")
            _check_source("station", frame.station, station)
            if len(frame.reports) > lim.max_frame_reports:
                raise _RefusedError(
                    Reason.TOO_MANY_REPORTS,
                    f"{len(frame.reports)} reports > {lim.max_frame_reports}",
                    frame.station,
                )
            if not frame.reports:
                raise _RefusedError(Reason.NOT_A_FRAME, "no reports", frame.station)
        except _RefusedError as exc:
            if exc.source is None:
                exc.source = station
            return self._refuse("rssi", exc)
        self.counters["accepted_frames"] += 1
        return frame.reports

    # -- steps -----------------------------------------------------------------------------

    def _parse(self, payload: bytes, kind: type[M]) -> M:
        """The validated message; its canonical form is kept for the duplicate check."""
        if len(payload) > self.limits.max_payload_bytes:
            raise _RefusedError(
                Reason.OVERSIZED, f"{len(payload)} bytes > {self.limits.max_payload_bytes}"
            )
        try:
            raw = orjson.loads(payload)
        except orjson.JSONDecodeError as exc:
            raise _RefusedError(Reason.MALFORMED_JSON, str(exc)) from exc
        try:
            model = validate(kind, raw)
        except ContractError as exc:
            source = None
            if isinstance(raw, dict):
                s = raw.get("station", raw.get("sensor"))
                source = s if isinstance(s, str) and len(s) <= 64 else None
            raise _RefusedError(Reason(exc.reason), exc.detail, source) from exc
        # the same message re-sent is a duplicate whatever its JSON spacing or key order
        self._canonical = orjson.dumps(raw, option=orjson.OPT_SORT_KEYS)
        return model

    def _check_clock(self, ts_ms: int, now_ms: int, source: str) -> None:
        lim = self.limits
        if ts_ms < now_ms - lim.max_past_skew_ms or ts_ms > now_ms + lim.max_future_skew_ms:
            raise _RefusedError(
                Reason.CLOCK_SKEW,
                f"ts_ms {ts_ms} is {ts_ms - now_ms:+d} ms from gateway time",
                source,
            )

    def _check_seq(self, guard: SeqGuard, source: str, seq: int, digest: Hashable) -> None:
        reason = guard.check(source, seq, digest)
        if reason is not None:
            raise _RefusedError(reason, f"seq {seq} of {source}", source)

    def _refuse(self, kind: str, exc: _RefusedError) -> Refusal:
        self.counters[f"refused_{exc.reason}"] += 1
        return Refusal(exc.reason, exc.detail, kind, exc.source)
