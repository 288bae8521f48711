"""DATEX II car-park counts: a static table and a status publication, read into records.

Four publications are read, two families of a table and its status snapshot:

- DATEX II 2.0, German MDM profile: ``parkingFacilityTablePublication`` (``parkingFacility``
  records) and ``parkingFacilityTableStatusPublication`` (``parkingFacilityStatus``);
- DATEX II 2.3 parking extension: ``parkingTablePublication`` (``parkingRecord``, a
  ``ParkingSite`` subtype by ``xsi:type``) and ``parkingStatusPublication``
  (``parkingRecordStatus``, ``xsi:type="ParkingSiteStatus"``).

Every DATEX II 2.x version uses the one namespace ``http://datex2.eu/schema/2/2_0``; 2.0
and 2.3 differ in their publication elements, which decide the family. Elements are
matched by namespace and local name, whatever the prefix; ``xsi:type`` values are QNames
resolved against the namespace declarations in scope where they appear. A publication is
found as ``payloadPublication xsi:type="GenericPublication"`` with the publication in its
``genericPublicationExtension`` (how both feeds carry it), or as a ``payloadPublication``
whose ``xsi:type`` is the publication's own type.

Matching: a status record refers to its table record by id (``parkingFacilityReference``
or ``parkingRecordReference``; the reference's version is not compared, tables and status
snapshots are versioned apart). Every table record gives one ``CarParkRecord`` or one
``Refusal``; a status record whose id is not in the table is refused.

Fields and rules:

- ``name``: the first non-empty ``values/value`` of the multilingual name.
- ``capacity``: the status record's override (``totalParkingCapacityOverride`` in 2.0,
  ``parkingNumberOfSpacesOverride`` in 2.3) when given, else the table's
  ``totalParkingCapacity`` / ``parkingNumberOfSpaces``; a note says when the override
  differs from the table.
- ``free`` / ``occupied``: the status's vacant and occupied counts. Where exactly one of
  them is given and the capacity is known, the other is ``capacity - given`` (and a note
  says so); nothing else is derived, a missing value stays ``None``.
- Counts are refused (``RefusalCode.INVALID_COUNTS``) when negative, above ``MAX_COUNT``,
  or when ``free``, ``occupied`` or ``free + occupied`` exceeds a known capacity. Fewer
  than the capacity is accepted (spaces out of service or not counted).
- ``status``: every raw status value of the record (2.0: the ``parkingFacilityStatus``
  values; 2.3: ``parkingSiteStatus`` and ``parkingSiteOpeningStatus``) maps to a
  ``CarParkStatus`` and the first of closed, full, almost full, spaces available, open
  that occurs wins; none of them (``statusUnknown``, ``unknown``, ``other``) is unknown.
  The raw values are kept in ``status_raw``.
- ``time``: the status record's own time (``parkingFacilityStatusTime``,
  ``parkingStatusOriginTime``) in UTC; a time without a UTC offset is refused. The
  publications' own times are on ``ImportResult``.
- ``lat`` / ``lon``: the point of a ``Point`` location (``pointByCoordinates``), else the
  location's ``locationForDisplay``, in WGS 84 degrees. A pair outside the range of
  degrees is a grid position in metres (northing in ``latitude``, easting in
  ``longitude``): it is converted when the caller names the grid (``grid``, a CRS such as
  ``EPSG:25832``), else ``lat`` and ``lon`` are ``None`` with a note.

A value that is not what the schema types it as (an integer, a float, an ``xs:dateTime``)
refuses its record (``RefusalCode.BAD_VALUE``); the other records still go through.

Hardening: documents are parsed by ``defusedxml`` with DTDs, entity declarations and
external references forbidden, so entity expansion and external entities never happen;
input is capped at ``MAX_DOCUMENT_BYTES``. Errors:

    DatexError            the whole document is refused, with ``reason``:
                          unreadable, too large, malformed or truncated XML, a DTD or an
                          entity, not DATEX II 2.x, an unknown publication, a table and a
                          status publication that do not pair, a failed fetch
"""

from __future__ import annotations

import http.client
import io
import math
import re
import time as _time
import urllib.error
import urllib.parse
import urllib.request
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta, timezone
from enum import StrEnum
from functools import lru_cache
from pathlib import Path
from typing import IO, Any, Generic, TypeVar
from xml.etree.ElementTree import Element

__all__ = [
    "DATEX2_NAMESPACE",
    "MAX_COUNT",
    "MAX_DOCUMENT_BYTES",
    "CarParkRecord",
    "CarParkStatus",
    "DatexError",
    "ImportResult",
    "Publication",
    "PublicationKind",
    "Refusal",
    "RefusalCode",
    "fetch",
    "import_carparks",
    "match_publications",
    "normalise_status",
    "read_publication",
]

DATEX2_NAMESPACE = "http://datex2.eu/schema/2/2_0"
XSI_NAMESPACE = "http://www.w3.org/2001/XMLSchema-instance"
XML_NAMESPACE = "http://www.w3.org/XML/1998/namespace"
MAX_DOCUMENT_BYTES = 16 * 1024 * 1024
MAX_COUNT = 100_000  # spaces; the largest car parks hold a few thousand

_NS = "{" + DATEX2_NAMESPACE + "}"
_XSI_TYPE = "{" + XSI_NAMESPACE + "}type"
_READ_CHUNK = 64 * 1024


class DatexError(Exception):
    """A DATEX II document refused as a whole; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class PublicationKind(StrEnum):
    """The publications read, named by their element in ``genericPublicationExtension``."""

    FACILITY_TABLE = "parkingFacilityTablePublication"
    FACILITY_STATUS = "parkingFacilityTableStatusPublication"
    PARKING_TABLE = "parkingTablePublication"
    PARKING_STATUS = "parkingStatusPublication"

    @property
    def is_table(self) -> bool:
        return self in (PublicationKind.FACILITY_TABLE, PublicationKind.PARKING_TABLE)


# the table kind each status kind pairs with
_PAIRS = {
    PublicationKind.FACILITY_STATUS: PublicationKind.FACILITY_TABLE,
    PublicationKind.PARKING_STATUS: PublicationKind.PARKING_TABLE,
}
# the publications' elements (in genericPublicationExtension), and the xsi:type of a
# payloadPublication that is the publication itself
_KINDS = {_NS + kind.value: kind for kind in PublicationKind}
_PAYLOAD_TYPES = {kind.value[0].upper() + kind.value[1:]: kind for kind in PublicationKind}


class CarParkStatus(StrEnum):
    """A car park's state, normalised from the DATEX II status values."""

    OPEN = "open"
    CLOSED = "closed"
    FULL = "full"
    ALMOST_FULL = "almost_full"
    SPACES_AVAILABLE = "spaces_available"
    UNKNOWN = "unknown"


_STATUS_VALUES = {
    "closed": CarParkStatus.CLOSED,
    "closedAbnormal": CarParkStatus.CLOSED,
    "full": CarParkStatus.FULL,
    "fullAtEntrance": CarParkStatus.FULL,
    "almostFull": CarParkStatus.ALMOST_FULL,
    "spacesAvailable": CarParkStatus.SPACES_AVAILABLE,
    "open": CarParkStatus.OPEN,
}
_STATUS_PRECEDENCE = (
    CarParkStatus.CLOSED,
    CarParkStatus.FULL,
    CarParkStatus.ALMOST_FULL,
    CarParkStatus.SPACES_AVAILABLE,
    CarParkStatus.OPEN,
)
# ParkingRecord subtypes (2.3) that are one car park; GroupOfParkingSites is not
_SITE_TYPES = frozenset({"UrbanParkingSite", "InterUrbanParkingSite", "SpecialLocationParkingSite"})


class RefusalCode(StrEnum):
    """Why one record was refused while the rest of the publication went through."""

    BAD_VALUE = "bad_value"
    INVALID_COUNTS = "invalid_counts"
    MISSING_ID = "missing_id"
    DUPLICATE_ID = "duplicate_id"
    UNKNOWN_RECORD = "unknown_record"
    NOT_A_CAR_PARK = "not_a_car_park"


@dataclass(frozen=True, slots=True)
class Refusal:
    """One refused record: its id (``None`` when it has none), a code and a reason."""

    id: str | None
    code: RefusalCode
    reason: str


@dataclass(frozen=True, slots=True)
class CarParkRecord:
    """One car park as the two publications give it; ``None`` where they do not."""

    id: str
    name: str | None
    capacity: int | None
    free: int | None
    occupied: int | None
    status: CarParkStatus
    lat: float | None
    lon: float | None
    time: datetime | None
    status_raw: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class ImportResult:
    """The records of a table and status pair, the refusals, and the publication times."""

    kind: PublicationKind
    records: tuple[CarParkRecord, ...]
    refused: tuple[Refusal, ...]
    table_time: datetime | None
    status_time: datetime | None


@dataclass(frozen=True, eq=False)
class Publication:
    """A parsed publication: its kind, time and element, with the resolved ``xsi:type``s."""

    kind: PublicationKind
    time: datetime | None
    element: Element
    types: Mapping[Element, tuple[str | None, str]]

    def type_of(self, element: Element) -> tuple[str | None, str] | None:
        """``(namespace, local name)`` of an element's ``xsi:type`` (namespace ``None`` when
        its prefix is not declared, ``""`` when it is in no namespace), ``None`` without
        one."""
        return self.types.get(element)

    def has_datex_type(self, element: Element, names: frozenset[str] | set[str]) -> bool:
        found = self.types.get(element)
        return found is not None and found[0] == DATEX2_NAMESPACE and found[1] in names


# ---------------------------------------------------------------------------- reading


def read_publication(source: bytes | Path, *, max_bytes: int = MAX_DOCUMENT_BYTES) -> Publication:
    """Parse one DATEX II document (bytes, or a file path) into its parking publication."""
    data = _read_bytes(source, max_bytes)
    root, types = _parse_xml(data)
    if root.tag != _NS + "d2LogicalModel":
        namespace, _, local = (
            root.tag[1:].rpartition("}") if root.tag[:1] == "{" else ("", "", root.tag)
        )
        if local == "d2LogicalModel":
            raise DatexError(
                f"not DATEX II 2.x: the root is in namespace {namespace or '(none)'!r}, "
                f"not {DATEX2_NAMESPACE!r}"
            )
        raise DatexError(f"not a DATEX II document: the root element is {local!r}")
    payloads = root.findall(_NS + "payloadPublication")
    if len(payloads) != 1:
        raise DatexError(f"expected one payloadPublication, found {len(payloads)}")
    payload = payloads[0]
    kind, element = _find_publication(payload, types.get(payload))
    time_text = _text(payload, "publicationTime")
    try:
        published = None if time_text is None else _parse_time(time_text)
    except _BadValueError as exc:
        raise DatexError(f"publicationTime: {exc}") from exc
    return Publication(kind=kind, time=published, element=element, types=types)


def _read_bytes(source: bytes | Path, max_bytes: int) -> bytes:
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
    else:
        try:
            with Path(source).open("rb") as handle:
                data = handle.read(max_bytes + 1)
        except OSError as exc:
            raise DatexError(f"cannot read {source}: {exc.strerror or exc}") from exc
    if len(data) > max_bytes:
        raise DatexError(f"document larger than {max_bytes} bytes")
    if not data.strip():
        raise DatexError("empty document")
    return data


def _parse_xml(data: bytes) -> tuple[Element, dict[Element, tuple[str | None, str]]]:
    """The tree, and every ``xsi:type`` resolved in the namespace scope of its element."""
    import defusedxml
    import defusedxml.ElementTree as DefusedElementTree

    scopes: list[dict[str, str]] = [{"xml": XML_NAMESPACE}]
    declared: dict[str, str] = {}
    types: dict[Element, tuple[str | None, str]] = {}
    root: Element | None = None
    events = DefusedElementTree.iterparse(
        io.BytesIO(data),
        events=("start-ns", "start", "end"),
        forbid_dtd=True,
        forbid_entities=True,
        forbid_external=True,
    )
    try:
        for event, item in events:
            if event == "start-ns":
                prefix, uri = item
                declared[prefix] = uri
            elif event == "start":
                scope = {**scopes[-1], **declared} if declared else scopes[-1]
                declared = {}
                scopes.append(scope)
                raw_type = item.get(_XSI_TYPE)
                if raw_type is not None:
                    types[item] = _resolve_qname(raw_type, scope)
                if root is None:
                    root = item
            else:
                scopes.pop()
    except defusedxml.DTDForbidden as exc:
        raise DatexError(
            "a DTD is not allowed (no entity expansion, no external entities)"
        ) from exc
    except defusedxml.EntitiesForbidden as exc:
        raise DatexError("entity declarations are not allowed") from exc
    except defusedxml.ExternalReferenceForbidden as exc:
        raise DatexError("external references are not allowed") from exc
    except defusedxml.DefusedXmlException as exc:
        raise DatexError(f"forbidden XML construct: {type(exc).__name__}") from exc
    except (SyntaxError, ValueError, LookupError) as exc:  # ParseError is a SyntaxError
        raise DatexError(f"malformed or truncated XML: {exc}") from exc
    if root is None:
        raise DatexError("malformed XML: no root element")
    return root, types


def _resolve_qname(raw: str, scope: Mapping[str, str]) -> tuple[str | None, str]:
    prefix, sep, local = raw.strip().rpartition(":")
    if not sep:
        return scope.get("", ""), local  # "": in no namespace
    return scope.get(prefix), local


def _find_publication(
    payload: Element, payload_type: tuple[str | None, str] | None
) -> tuple[PublicationKind, Element]:
    if payload_type is None:
        raise DatexError("payloadPublication has no xsi:type")
    namespace, local = payload_type
    if namespace != DATEX2_NAMESPACE:
        raise DatexError(f"payloadPublication type {local!r} is not a DATEX II 2.x type")
    if local in _PAYLOAD_TYPES:
        return _PAYLOAD_TYPES[local], payload
    if local != "GenericPublication":
        raise DatexError(f"unknown publication: payloadPublication type {local!r}")
    extension = payload.find(_NS + "genericPublicationExtension")
    children = [] if extension is None else list(extension)
    found = [(_KINDS[child.tag], child) for child in children if child.tag in _KINDS]
    if len(found) == 1:
        return found[0]
    if found:
        raise DatexError(f"more than one parking publication in one document ({len(found)})")
    names = ", ".join(child.tag.rpartition("}")[2] for child in children) or "nothing"
    raise DatexError(f"unknown publication: genericPublicationExtension holds {names}")


# ----------------------------------------------------------------------- record values


class _BadValueError(Exception):
    """A value that is not what the schema types it as."""


@dataclass(frozen=True, slots=True)
class _TableEntry:
    id: str
    name: str | None
    capacity: int | None
    point: tuple[float, float] | None  # (latitude, longitude) as given


@dataclass(frozen=True, slots=True)
class _StatusEntry:
    id: str
    capacity: int | None
    free: int | None
    occupied: int | None
    status_raw: tuple[str, ...]
    time: datetime | None


def _text(element: Element, *path: str) -> str | None:
    found = element.find("/".join(_NS + name for name in path))
    if found is None or found.text is None:
        return None
    text = found.text.strip()
    return text or None


_INTEGER = re.compile(r"[+-]?[0-9]{1,12}")
_FLOAT = re.compile(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]{1,3})?")
_DATETIME = re.compile(
    r"([0-9]{4})-([0-9]{2})-([0-9]{2})T([0-9]{2}):([0-9]{2}):([0-9]{2})(\.[0-9]+)?"
    r"(Z|[+-][0-9]{2}:[0-9]{2})?"
)


def _integer(element: Element, *path: str) -> int | None:
    text = _text(element, *path)
    if text is None:
        return None
    if not _INTEGER.fullmatch(text):
        raise _BadValueError(f"{path[-1]} {text!r} is not an integer")
    return int(text)


def _float(element: Element, *path: str) -> float | None:
    text = _text(element, *path)
    if text is None:
        return None
    if not _FLOAT.fullmatch(text) or not math.isfinite(value := float(text)):
        raise _BadValueError(f"{path[-1]} {text!r} is not a finite number")
    return value


def _parse_time(text: str) -> datetime:
    """An ``xs:dateTime`` with a UTC offset, as an aware UTC datetime."""
    match = _DATETIME.fullmatch(text)
    if match is None:
        raise _BadValueError(f"time {text!r} is not an xs:dateTime")
    year, month, day, hour, minute, second = (int(g) for g in match.groups()[:6])
    fraction, offset = match.group(7), match.group(8)
    if offset is None:
        raise _BadValueError(f"time {text!r} has no UTC offset")
    micro = int((fraction[1:] + "000000")[:6]) if fraction else 0
    end_of_day = hour == 24 and minute == 0 and second == 0 and micro == 0
    try:
        if offset == "Z":
            tz = UTC
        else:
            sign = -1 if offset[0] == "-" else 1
            tz = timezone(sign * timedelta(hours=int(offset[1:3]), minutes=int(offset[4:6])))
        parsed = datetime(year, month, day, 0 if end_of_day else hour, minute, second, micro, tz)
    except ValueError as exc:
        raise _BadValueError(f"time {text!r}: {exc}") from exc
    if end_of_day:
        parsed += timedelta(days=1)
    return parsed.astimezone(UTC)


def _time_at(element: Element, name: str) -> datetime | None:
    text = _text(element, name)
    return None if text is None else _parse_time(text)


def _multilingual(element: Element, name: str) -> str | None:
    holder = element.find(_NS + name)
    if holder is None:
        return None
    for value in holder.iterfind(f"{_NS}values/{_NS}value"):
        if value.text and value.text.strip():
            return value.text.strip()
    return None


def _point(publication: Publication, location: Element | None) -> tuple[float, float] | None:
    """(latitude, longitude) of a location as given: a Point's own coordinates, else its
    ``locationForDisplay``."""
    if location is None:
        return None
    candidates = ["locationForDisplay"]
    if publication.has_datex_type(location, {"Point"}):
        candidates.insert(0, "pointByCoordinates/pointCoordinates")
    for candidate in candidates:
        holder = location.find("/".join(_NS + name for name in candidate.split("/")))
        if holder is None:
            continue
        lat, lon = _float(holder, "latitude"), _float(holder, "longitude")
        if lat is not None and lon is not None:
            return lat, lon
    return None


class _MissingIdError(Exception):
    """A record without an id (or without a reference to one)."""


class _NotACarParkError(Exception):
    """A record of a type that is not one car park (a group of sites, an unknown type)."""


_E = TypeVar("_E", _TableEntry, _StatusEntry)


@dataclass(frozen=True, slots=True)
class _Reader(Generic[_E]):
    """How one publication kind lists its records, names them and reads one."""

    records: Callable[[Element], Iterable[Element]]
    id_of: Callable[[Element], str]
    entry: Callable[[Publication, Element, str], _E]


def _require_type(publication: Publication, element: Element, names: frozenset[str]) -> None:
    if publication.has_datex_type(element, names):
        return
    found = publication.type_of(element)
    if found is None:
        raise _NotACarParkError("no xsi:type")
    namespace, local = found
    if namespace is None:
        raise _NotACarParkError(f"xsi:type {local!r} has an undeclared prefix")
    if not namespace:
        raise _NotACarParkError(f"xsi:type {local!r} is in no namespace")
    if namespace != DATEX2_NAMESPACE:
        raise _NotACarParkError(f"xsi:type {local!r} is of namespace {namespace!r}")
    raise _NotACarParkError(f"xsi:type {local!r} is not one of {', '.join(sorted(names))}")


def _children(*path: str) -> Callable[[Element], Iterable[Element]]:
    """The elements at ``path`` below the publication (direct children at each step)."""
    query = "/".join(_NS + name for name in path)
    return lambda element: element.iterfind(query)


def _own_id(element: Element) -> str:
    return _checked_id(element.get("id"))


def _reference_id(reference: str) -> Callable[[Element], str]:
    def read(element: Element) -> str:
        holder = element.find(_NS + reference)
        return _checked_id(None if holder is None else holder.get("id"))

    return read


def _checked_id(value: str | None) -> str:
    if value is None or not value.strip():
        raise _MissingIdError
    return value.strip()


def _facility(publication: Publication, facility: Element, record_id: str) -> _TableEntry:
    return _TableEntry(
        id=record_id,
        name=_multilingual(facility, "parkingFacilityName"),
        capacity=_integer(facility, "totalParkingCapacity"),
        point=_point(publication, facility.find(_NS + "facilityLocation")),
    )


def _parking_record(publication: Publication, record: Element, record_id: str) -> _TableEntry:
    _require_type(publication, record, _SITE_TYPES)
    return _TableEntry(
        id=record_id,
        name=_multilingual(record, "parkingName"),
        capacity=_integer(record, "parkingNumberOfSpaces"),
        point=_point(publication, record.find(_NS + "parkingLocation")),
    )


def _facility_status(publication: Publication, status: Element, record_id: str) -> _StatusEntry:
    # the status values use the record's own element name: direct children only
    values = (
        value.text.strip() for value in status.iterfind(_NS + "parkingFacilityStatus") if value.text
    )
    return _StatusEntry(
        id=record_id,
        capacity=_integer(status, "totalParkingCapacityOverride"),
        free=_integer(status, "totalNumberOfVacantParkingSpaces"),
        occupied=_integer(status, "totalNumberOfOccupiedParkingSpaces"),
        status_raw=tuple(value for value in values if value),
        time=_time_at(status, "parkingFacilityStatusTime"),
    )


def _parking_status(publication: Publication, status: Element, record_id: str) -> _StatusEntry:
    _require_type(publication, status, frozenset({"ParkingSiteStatus"}))
    raw = (_text(status, "parkingSiteStatus"), _text(status, "parkingSiteOpeningStatus"))
    return _StatusEntry(
        id=record_id,
        capacity=_integer(status, "parkingOccupancy", "parkingNumberOfSpacesOverride"),
        free=_integer(status, "parkingOccupancy", "parkingNumberOfVacantSpaces"),
        occupied=_integer(status, "parkingOccupancy", "parkingNumberOfOccupiedSpaces"),
        status_raw=tuple(value for value in raw if value is not None),
        time=_time_at(status, "parkingStatusOriginTime"),
    )


_TABLE_READERS: dict[PublicationKind, _Reader[_TableEntry]] = {
    PublicationKind.FACILITY_TABLE: _Reader(
        _children("parkingFacilityTable", "parkingFacility"), _own_id, _facility
    ),
    PublicationKind.PARKING_TABLE: _Reader(
        _children("parkingTable", "parkingRecord"), _own_id, _parking_record
    ),
}
_STATUS_READERS: dict[PublicationKind, _Reader[_StatusEntry]] = {
    PublicationKind.FACILITY_STATUS: _Reader(
        _children("parkingFacilityStatus"),
        _reference_id("parkingFacilityReference"),
        _facility_status,
    ),
    PublicationKind.PARKING_STATUS: _Reader(
        _children("parkingRecordStatus"), _reference_id("parkingRecordReference"), _parking_status
    ),
}


def _read_entries(
    publication: Publication, reader: _Reader[_E], what: str
) -> tuple[list[_E], list[Refusal]]:
    """Every record of a publication read on its own: an entry, or a refusal."""
    entries: list[_E] = []
    refused: list[Refusal] = []
    for index, element in enumerate(reader.records(publication.element), start=1):
        try:
            record_id = reader.id_of(element)
        except _MissingIdError:
            refused.append(
                Refusal(None, RefusalCode.MISSING_ID, f"{what} record {index} has no id")
            )
            continue
        try:
            entries.append(reader.entry(publication, element, record_id))
        except _BadValueError as exc:
            refused.append(Refusal(record_id, RefusalCode.BAD_VALUE, f"{what}: {exc}"))
        except _NotACarParkError as exc:
            refused.append(Refusal(record_id, RefusalCode.NOT_A_CAR_PARK, f"{what}: {exc}"))
    return entries, refused


# -------------------------------------------------------------------------- matching


def import_carparks(
    table: bytes | Path,
    status: bytes | Path,
    *,
    grid: str | None = None,
    max_bytes: int = MAX_DOCUMENT_BYTES,
) -> ImportResult:
    """Read a table and a status publication (bytes or file paths) and match them."""
    return match_publications(
        read_publication(table, max_bytes=max_bytes),
        read_publication(status, max_bytes=max_bytes),
        grid=grid,
    )


def match_publications(
    table: Publication, status: Publication, *, grid: str | None = None
) -> ImportResult:
    """Car-park records from a table and its status publication, matched by record id.

    ``grid`` names the CRS of positions given in metres (see the module docstring)."""
    if not table.kind.is_table:
        raise DatexError(f"the table document is a {table.kind.value}, not a table publication")
    if status.kind.is_table:
        raise DatexError(f"the status document is a {status.kind.value}, not a status publication")
    if _PAIRS[status.kind] is not table.kind:
        raise DatexError(
            f"a {status.kind.value} does not describe the records of a {table.kind.value}"
        )
    if grid is not None:
        _grid_transformer(grid)
    table_entries, table_refused = _read_entries(table, _TABLE_READERS[table.kind], "table")
    status_entries, status_refused = _read_entries(status, _STATUS_READERS[status.kind], "status")

    refused: dict[str, Refusal] = {}
    anonymous: list[Refusal] = []
    for refusal in (*table_refused, *status_refused):
        if refusal.id is None:
            anonymous.append(refusal)
        else:
            refused.setdefault(refusal.id, refusal)
    for what, ids in (
        ("table", [entry.id for entry in table_entries]),
        ("status", [entry.id for entry in status_entries]),
    ):
        for record_id in sorted(i for i, n in Counter(ids).items() if n > 1):
            reason = f"{what}: id {record_id!r} is given by more than one record"
            refused.setdefault(record_id, Refusal(record_id, RefusalCode.DUPLICATE_ID, reason))

    statuses = {entry.id: entry for entry in status_entries}
    table_ids = {entry.id for entry in table_entries} | {
        r.id for r in table_refused if r.id is not None
    }
    for status_entry in status_entries:
        if status_entry.id not in table_ids:
            sid = status_entry.id
            reason = f"status for id {sid!r}, which is not in the table publication"
            refused.setdefault(sid, Refusal(sid, RefusalCode.UNKNOWN_RECORD, reason))

    records: list[CarParkRecord] = []
    for entry in table_entries:
        if entry.id in refused:
            continue
        try:
            records.append(_combine(entry, statuses.get(entry.id), grid))
        except _InvalidCountsError as exc:
            refused[entry.id] = Refusal(entry.id, RefusalCode.INVALID_COUNTS, str(exc))
    return ImportResult(
        kind=table.kind,
        records=tuple(records),
        refused=(*anonymous, *refused.values()),
        table_time=table.time,
        status_time=status.time,
    )


class _InvalidCountsError(Exception):
    """Counts that cannot be: negative, too large, or above the capacity."""


def _combine(table: _TableEntry, status: _StatusEntry | None, grid: str | None) -> CarParkRecord:
    notes: list[str] = []
    capacity = table.capacity
    free = occupied = None
    if status is None:
        notes.append("no status record")
    else:
        free, occupied = status.free, status.occupied
        if status.capacity is not None:
            if table.capacity is not None and status.capacity != table.capacity:
                notes.append(
                    f"capacity {status.capacity} from the status (table: {table.capacity})"
                )
            capacity = status.capacity
    for label, value in (
        ("table capacity", table.capacity),
        ("capacity", capacity),
        ("free", free),
        ("occupied", occupied),
    ):
        if value is not None and not 0 <= value <= MAX_COUNT:
            raise _InvalidCountsError(f"{label} {value} is outside 0..{MAX_COUNT}")
    if capacity is not None:
        if free is not None and occupied is None and free <= capacity:
            occupied = capacity - free
            notes.append("occupied = capacity - free")
        elif occupied is not None and free is None and occupied <= capacity:
            free = capacity - occupied
            notes.append("free = capacity - occupied")
        if (free or 0) + (occupied or 0) > capacity:
            raise _InvalidCountsError(
                f"free {free} and occupied {occupied} exceed the capacity {capacity}"
            )
    lat, lon, note = _position(table.point, grid)
    if note is not None:
        notes.append(note)
    status_raw = () if status is None else status.status_raw
    return CarParkRecord(
        id=table.id,
        name=table.name,
        capacity=capacity,
        free=free,
        occupied=occupied,
        status=normalise_status(status_raw),
        lat=lat,
        lon=lon,
        time=None if status is None else status.time,
        status_raw=status_raw,
        notes=tuple(notes),
    )


def normalise_status(raw: Iterable[str]) -> CarParkStatus:
    """The one status of a set of DATEX II status values (precedence in the module doc)."""
    found = {_STATUS_VALUES.get(value, CarParkStatus.UNKNOWN) for value in raw}
    return next((s for s in _STATUS_PRECEDENCE if s in found), CarParkStatus.UNKNOWN)


def _position(
    point: tuple[float, float] | None, grid: str | None
) -> tuple[float | None, float | None, str | None]:
    if point is None:
        return None, None, None
    lat, lon = point
    if _in_degrees(lat, lon):
        return lat, lon, None
    if grid is None:
        return None, None, f"position ({lat}, {lon}) is not in degrees and no grid was given"
    lon_deg, lat_deg = _grid_transformer(grid).transform(lon, lat)
    if not _in_degrees(lat_deg, lon_deg):
        return None, None, f"position ({lat}, {lon}) is outside the grid {grid}"
    return float(lat_deg), float(lon_deg), None


def _in_degrees(lat: float, lon: float) -> bool:
    return math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180


@lru_cache(maxsize=8)
def _grid_transformer(grid: str) -> Any:
    """A transformer from the grid's (easting, northing) to WGS 84 (longitude, latitude)."""
    from pyproj import Transformer
    from pyproj.exceptions import CRSError

    try:
        return Transformer.from_crs(grid, "EPSG:4326", always_xy=True)
    except CRSError as exc:
        raise DatexError(f"unknown grid {grid!r}: {exc}") from exc


# --------------------------------------------------------------------------- polling


class _HttpOnlyRedirects(urllib.request.HTTPRedirectHandler):
    """Redirects followed to http and https URLs only."""

    def redirect_request(
        self,
        req: urllib.request.Request,
        fp: IO[bytes],
        code: int,
        msg: str,
        headers: http.client.HTTPMessage,
        newurl: str,
    ) -> urllib.request.Request | None:
        if urllib.parse.urlsplit(newurl).scheme.lower() not in ("http", "https"):
            raise urllib.error.HTTPError(newurl, code, "redirect to a non-HTTP URL", headers, fp)
        return super().redirect_request(req, fp, code, msg, headers, newurl)


def fetch(
    url: str,
    timeout_s: float,
    *,
    max_bytes: int = MAX_DOCUMENT_BYTES,
    handlers: Sequence[urllib.request.BaseHandler] = (),
) -> bytes:
    """The body of an http(s) URL, read within about ``timeout_s`` and at most ``max_bytes``.

    ``timeout_s`` bounds each network wait and the whole read (checked between chunks);
    redirects are followed to http and https URLs only. ``handlers`` are added to (or
    replace) urllib's defaults, as ``urllib.request.build_opener`` takes them."""
    if urllib.parse.urlsplit(url).scheme.lower() not in ("http", "https"):
        raise DatexError(f"{url}: only http and https URLs are fetched")
    if not timeout_s > 0:
        raise DatexError(f"{url}: the timeout must be positive, not {timeout_s}")
    request = urllib.request.Request(
        url, headers={"Accept": "application/xml, text/xml", "User-Agent": "parkwise-carparks"}
    )
    deadline = _time.monotonic() + timeout_s
    opener = urllib.request.build_opener(_HttpOnlyRedirects, *handlers)
    try:
        with opener.open(request, timeout=timeout_s) as response:
            encoding = (response.headers.get("Content-Encoding") or "identity").strip().lower()
            if encoding != "identity":
                raise DatexError(f"{url}: unsupported Content-Encoding {encoding!r}")
            declared = response.headers.get("Content-Length")
            if declared is not None and declared.strip().isdigit() and int(declared) > max_bytes:
                raise DatexError(f"{url}: {declared} bytes announced, more than {max_bytes}")
            chunks: list[bytes] = []
            size = 0
            while chunk := response.read(_READ_CHUNK):
                size += len(chunk)
                if size > max_bytes:
                    raise DatexError(f"{url}: more than {max_bytes} bytes")
                if _time.monotonic() > deadline:
                    raise DatexError(f"{url}: not read within {timeout_s} s")
                chunks.append(chunk)
    except urllib.error.HTTPError as exc:
        raise DatexError(f"{url}: HTTP {exc.code} {exc.reason}") from exc
    except urllib.error.URLError as exc:
        raise DatexError(f"{url}: {exc.reason}") from exc
    except TimeoutError as exc:
        raise DatexError(f"{url}: timed out after {timeout_s} s") from exc
    except (OSError, http.client.HTTPException) as exc:
        raise DatexError(f"{url}: {type(exc).__name__}: {exc}") from exc
    return b"".join(chunks)
