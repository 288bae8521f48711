"""Standards encodings of the public API: NGSI-LD (FIWARE Smart Data Models) and DATEX II.

Pure functions, no web framework: the routes call them and serialise the result.

NGSI-LD entities, following the Smart Data Models of ``dataModel.Parking``:

- ``ParkingSpot`` per spot, ``urn:ngsi-ld:ParkingSpot:<site>:<spot>``: ``status`` (free /
  occupied / closed / unknown, ``observedAt`` the spot's change time), ``location`` (Point),
  ``refParkingSite``, ``refParkingGroup``, ``category``, ``name``;
- ``ParkingGroup`` per zone, ``urn:ngsi-ld:ParkingGroup:<site>:<zone>``: counts,
  ``occupancy``, ``status``, ``location`` (the zone Polygon), ``refParkingSite``;
- ``OffStreetParking`` for the site, ``urn:ngsi-ld:OffStreetParking:<site>``: the sums of
  its zones, ``status``, ``location`` (the convex hull of its zones, else the site origin).

Two representations (``Representation``): normalized (``Property`` / ``GeoProperty`` /
``Relationship`` objects, dynamic values with ``observedAt``) or keyValues (plain values:
what the published JSON Schemas describe); and two media types: ``application/ld+json``
with the ``@context`` in each entity, or ``application/json`` without it and the context
given by the ``Link`` header (``link_header()``). ``negotiate`` maps an ``Accept`` header
and the ``options`` / ``format`` query parameters to a representation.

Choices the schemas force (they are keyValues schemas, their examples NGSI-v2):

- ``status`` of OffStreetParking is an *array* of the DATEX II values (``spacesAvailable``,
  ``almostFull``, ``full``, ``closed``, ...); ParkingGroup has no ``status``, ``occupancy``
  or ``occupiedSpotNumber`` in its schema, so it carries them as OffStreetParking defines
  them. A zone (or site) whose spots are all closed is ``["closed"]``; one with no spot
  known (none free or occupied, not all closed) has no status (and no ``occupancy``)
  rather than the counter's ``full``.
- ``totalSpotNumber`` has ``minimum: 1``: it is left out for a zone without spots.
- ``refParkingGroup`` of OffStreetParking and ``refParkingSpot`` of ParkingGroup are a
  single identifier in the schemas, so the one-to-many links are not listed on the parent;
  every child names its parent (``refParkingSite``, ``refParkingGroup``).
- ``occupancy`` is the parking service's: ``occupied / (free + occupied)``, 0 to 1.

DATEX II 2.3 (``datex_parking_status``): in this schema ``ParkingStatusPublication`` is not
a ``PayloadPublication`` (the parking publications are the level-B extension), so it
travels as ``payloadPublication xsi:type="GenericPublication"`` named
``ParkingStatusPublication`` with the publication in ``genericPublicationExtension``;
``xsi:type="ParkingStatusPublication"`` on ``payloadPublication`` is refused by the XSD.
"""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    from shared.contracts import SpotState, SpotStatus, TrendName, ZoneState, ZoneStatusName
    from shared.site import Site

__all__ = [
    "CORE_CONTEXT",
    "DATEX_NAMESPACE",
    "JSON",
    "JSON_LD",
    "NORMALIZED_LD",
    "PARKING_CONTEXT",
    "Representation",
    "RepresentationError",
    "SiteView",
    "SpotView",
    "ZoneView",
    "context",
    "datex_parking_status",
    "entity_type_list",
    "group_entity_id",
    "iso_utc",
    "link_header",
    "negotiate",
    "ngsi_ld_entities",
    "offstreet_parking",
    "parking_group",
    "parking_spot",
    "site_entity_id",
    "site_view",
    "spot_entity_id",
    "spot_views",
    "zone_views",
]

Entity = dict[str, Any]

PARKING_CONTEXT = (
    "https://raw.githubusercontent.com/smart-data-models/dataModel.Parking/master/context.jsonld"
)
CORE_CONTEXT = "https://uri.etsi.org/ngsi-ld/v1/ngsi-ld-core-context.jsonld"
JSON_LD = "application/ld+json"
JSON = "application/json"
DATEX_NAMESPACE = "http://datex2.eu/schema/2/2_0"
XSI_NAMESPACE = "http://www.w3.org/2001/XMLSchema-instance"

# the core context last, so that its (protected) terms are not redefined
_CONTEXT: tuple[str, ...] = (PARKING_CONTEXT, CORE_CONTEXT)
_LINK = f'<{PARKING_CONTEXT}>; rel="http://www.w3.org/ns/json-ld#context"; type="{JSON_LD}"'

SPOT_CATEGORY: tuple[str, ...] = ("offStreet",)  # the spots of an OffStreetParking site
GROUP_CATEGORY: tuple[str, ...] = ("offStreet",)
SITE_CATEGORY: tuple[str, ...] = ("parkingLot",)
DETECTION: tuple[str, ...] = ("singleSpaceDetection",)  # one sensor under every spot


# ---------------------------------------------------------------------------- inputs


@dataclass(frozen=True, slots=True)
class SpotView:
    """One spot as the API shows it; ``ts_ms`` is None while no state has been seen."""

    spot: str
    zone: str
    status: SpotStatus
    ts_ms: int | None
    lat: float
    lon: float


@dataclass(frozen=True, slots=True)
class ZoneView:
    """One zone's counts and status; ``polygon_latlon`` its closed exterior ring.

    ``status``, ``trend`` and ``ts_ms`` are None while the zone has no state yet.
    """

    zone: str
    name: str
    polygon_latlon: tuple[tuple[float, float], ...]
    total: int
    free: int
    occupied: int
    unknown: int
    closed: int
    occupancy: float
    status: ZoneStatusName | None
    trend: TrendName | None
    ts_ms: int | None


@dataclass(frozen=True, slots=True)
class SiteView:
    """The site: id, name and origin (the fallback location of its OffStreetParking)."""

    site: str
    name: str
    lat: float
    lon: float


def site_view(site: Site) -> SiteView:
    """The site's id, name and origin."""
    return SiteView(site.id, site.name, float(site.frame.lat), float(site.frame.lon))


def spot_views(site: Site, states: Iterable[SpotState]) -> list[SpotView]:
    """Every spot of the site in site order; a spot without a state is ``unknown``.

    States of spots the site does not have are ignored; the zone is the site's.
    """
    latest = {s.spot: s for s in states}
    out: list[SpotView] = []
    append = out.append
    for sensor in site.sensors:
        st = latest.get(sensor.spot)
        if st is None:
            append(SpotView(sensor.spot, sensor.zone, "unknown", None, sensor.lat, sensor.lon))
        else:
            append(SpotView(sensor.spot, sensor.zone, st.status, st.ts_ms, sensor.lat, sensor.lon))
    return out


def _rings_latlon(site: Site) -> list[tuple[tuple[float, float], ...]]:
    """Every zone's exterior ring in WGS84 (one projection call), closed, to 1e-8 degree."""
    if not site.zones:
        return []
    xy = np.concatenate([z.xy for z in site.zones])
    lat, lon = site.frame.to_wgs84(xy[:, 0], xy[:, 1])
    lat_l = np.round(np.atleast_1d(lat), 8).tolist()
    lon_l = np.round(np.atleast_1d(lon), 8).tolist()
    rings: list[tuple[tuple[float, float], ...]] = []
    start = 0
    for z in site.zones:
        n = len(z.xy)
        ring = list(zip(lat_l[start : start + n], lon_l[start : start + n], strict=True))
        start += n
        if ring and ring[0] != ring[-1]:
            ring.append(ring[0])
        rings.append(tuple(ring))
    return rings


def zone_views(site: Site, zone_states: Iterable[ZoneState]) -> list[ZoneView]:
    """Every zone of the site in site order; a zone without a state has all spots unknown.

    States of zones the site does not have are ignored.
    """
    latest = {z.zone: z for z in zone_states}
    spots_in: dict[str, int] = {}
    for sensor in site.sensors:
        spots_in[sensor.zone] = spots_in.get(sensor.zone, 0) + 1
    out: list[ZoneView] = []
    for zone, ring in zip(site.zones, _rings_latlon(site), strict=True):
        st = latest.get(zone.id)
        if st is None:
            n = spots_in.get(zone.id, 0)
            out.append(ZoneView(zone.id, zone.name, ring, n, 0, 0, n, 0, 0.0, None, None, None))
        else:
            out.append(
                ZoneView(
                    zone.id,
                    zone.name,
                    ring,
                    st.total,
                    st.free,
                    st.occupied,
                    st.unknown,
                    st.closed,
                    st.occupancy,
                    st.status,
                    st.trend,
                    st.ts_ms,
                )
            )
    return out


# ---------------------------------------------------------------------------- helpers


def iso_utc(ts_ms: int) -> str:
    """Epoch milliseconds as ISO 8601 UTC with milliseconds: ``2025-12-12T10:00:00.123Z``."""
    sec, ms = divmod(ts_ms, 1000)
    return f"{time.strftime('%Y-%m-%dT%H:%M:%S', time.gmtime(sec))}.{ms:03d}Z"


def spot_entity_id(site: str, spot: str) -> str:
    return f"urn:ngsi-ld:ParkingSpot:{site}:{spot}"


def group_entity_id(site: str, zone: str) -> str:
    return f"urn:ngsi-ld:ParkingGroup:{site}:{zone}"


def site_entity_id(site: str) -> str:
    return f"urn:ngsi-ld:OffStreetParking:{site}"


def context() -> list[str]:
    """The ``@context`` of an ``application/ld+json`` body."""
    return list(_CONTEXT)


def link_header() -> str:
    """The ``Link`` header value of an ``application/json`` response (no ``@context``)."""
    return _LINK


class RepresentationError(ValueError):
    """The request asks for a media type (406) or a format (400) this API does not serve."""

    def __init__(self, reason: Literal["not_acceptable", "bad_format"], detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True, slots=True)
class Representation:
    """How entities are rendered: normalized or keyValues, with ``@context`` or not."""

    key_values: bool = False
    ld_json: bool = True

    @property
    def media_type(self) -> str:
        """The ``Content-Type`` of the response."""
        return JSON_LD if self.ld_json else JSON

    def headers(self) -> dict[str, str]:
        """Headers the response needs besides its content type (the context ``Link``)."""
        return {} if self.ld_json else {"Link": _LINK}


def negotiate(
    accept: str | None, options: str | None = None, format: str | None = None
) -> Representation:
    """The representation an NGSI-LD request asks for.

    ``accept``: ``application/ld+json`` puts the ``@context`` in the body;
    ``application/json``, ``*/*`` or none give plain JSON with a ``Link`` header (the
    NGSI-LD default). Quality values are honoured; a tie goes to ``application/ld+json``.
    ``options`` (comma-separated) with ``keyValues`` / ``simplified``, or ``format`` of
    ``keyValues`` / ``simplified``, asks for keyValues; ``format=normalized`` for
    normalized. Raises ``RepresentationError`` otherwise.
    """
    ld = False
    if accept is not None and accept.strip():
        best_q = 0.0
        chosen: bool | None = None
        for part in accept.split(","):
            fields = [f.strip() for f in part.split(";")]
            mtype = fields[0].lower()
            q = 1.0
            for f in fields[1:]:
                if f[:2].lower() == "q=":
                    try:
                        q = float(f[2:])
                    except ValueError:
                        q = 0.0
            if q <= 0.0:
                continue
            if mtype == JSON_LD:
                cand = True
            elif mtype in (JSON, "application/*", "*/*"):
                cand = False
            else:
                continue
            if q > best_q or (q == best_q and cand and chosen is False):
                best_q, chosen = q, cand
        if chosen is None:
            raise RepresentationError(
                "not_acceptable", f"serves {JSON_LD} and {JSON}, not {accept!r}"
            )
        ld = chosen
    key_values = False
    if options:
        opts = {o.strip() for o in options.split(",")}
        key_values = bool(opts & {"keyValues", "simplified"})
    if format is not None:
        if format in ("keyValues", "simplified"):
            key_values = True
        elif format == "normalized":
            key_values = False
        else:
            raise RepresentationError(
                "bad_format", f"format is normalized, keyValues or simplified, not {format!r}"
            )
    return Representation(key_values=key_values, ld_json=ld)


NORMALIZED_LD = Representation()


def _prop(value: Any, observed_at: str | None = None) -> dict[str, Any]:
    if observed_at is None:
        return {"type": "Property", "value": value}
    return {"type": "Property", "value": value, "observedAt": observed_at}


def _status(
    total: int, free: int, occupied: int, closed: int, status: str | None
) -> list[str] | None:
    """The OffStreetParking-style ``status`` array of a zone or site (None: unknown)."""
    if total > 0 and closed == total:
        return ["closed"]
    if free + occupied == 0 or status is None:
        return None
    return [status]


def _hull_lonlat(points: list[tuple[float, float]]) -> list[list[float]] | None:
    """Convex hull (closed, counter-clockwise) of ``(lon, lat)`` points; None if degenerate."""
    pts = sorted(set(points))
    if len(pts) < 3:
        return None

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    if len(hull) < 3:
        return None
    ring = [[lon, lat] for lon, lat in hull]
    ring.append(ring[0])
    return ring


def _finish(entity: Entity, rep: Representation) -> Entity:
    if rep.ld_json:
        entity["@context"] = list(_CONTEXT)
    return entity


# ---------------------------------------------------------------------------- NGSI-LD


def entity_type_list(site: str, types: Sequence[str], rep: Representation) -> Entity:
    """The ``EntityTypeList`` of ``GET /ngsi-ld/v1/types``: the types this site serves."""
    return _finish(
        {
            "id": f"urn:ngsi-ld:EntityTypeList:{site}",
            "type": "EntityTypeList",
            "typeList": sorted(types),
        },
        rep,
    )


def parking_spot(site: str, spot: SpotView, rep: Representation = NORMALIZED_LD) -> Entity:
    """The ``ParkingSpot`` entity of one spot."""
    location = {"type": "Point", "coordinates": [spot.lon, spot.lat]}
    site_ref = site_entity_id(site)
    group_ref = group_entity_id(site, spot.zone)
    if rep.key_values:
        entity: Entity = {
            "id": spot_entity_id(site, spot.spot),
            "type": "ParkingSpot",
            "name": spot.spot,
            "status": spot.status,
            "category": list(SPOT_CATEGORY),
            "location": location,
            "refParkingSite": site_ref,
            "refParkingGroup": group_ref,
        }
    else:
        status: dict[str, Any] = {"type": "Property", "value": spot.status}
        if spot.ts_ms is not None:
            status["observedAt"] = iso_utc(spot.ts_ms)
        entity = {
            "id": spot_entity_id(site, spot.spot),
            "type": "ParkingSpot",
            "name": {"type": "Property", "value": spot.spot},
            "status": status,
            "category": {"type": "Property", "value": list(SPOT_CATEGORY)},
            "location": {"type": "GeoProperty", "value": location},
            "refParkingSite": {"type": "Relationship", "object": site_ref},
            "refParkingGroup": {"type": "Relationship", "object": group_ref},
        }
    return _finish(entity, rep)


def _counts(
    entity: Entity,
    rep: Representation,
    *,
    total: int,
    free: int,
    occupied: int,
    closed: int,
    occupancy: float,
    status: str | None,
    ts_ms: int | None,
) -> None:
    """Add the dynamic attributes shared by ParkingGroup and OffStreetParking."""
    seen = None if ts_ms is None else iso_utc(ts_ms)
    state = _status(total, free, occupied, closed, status)
    attrs: list[tuple[str, Any, bool]] = []  # name, value, dynamic
    if total > 0:
        attrs.append(("totalSpotNumber", total, False))
    attrs.append(("availableSpotNumber", free, True))
    attrs.append(("occupiedSpotNumber", occupied, True))
    if free + occupied > 0:
        attrs.append(("occupancy", occupancy, True))
    if state is not None:
        attrs.append(("status", state, True))
    for name, value, dynamic in attrs:
        entity[name] = value if rep.key_values else _prop(value, seen if dynamic else None)


def parking_group(site: str, zone: ZoneView, rep: Representation = NORMALIZED_LD) -> Entity:
    """The ``ParkingGroup`` entity of one zone."""
    polygon = {"type": "Polygon", "coordinates": [[[lon, lat] for lat, lon in zone.polygon_latlon]]}
    kv = rep.key_values
    entity: Entity = {
        "id": group_entity_id(site, zone.zone),
        "type": "ParkingGroup",
        "name": zone.name if kv else _prop(zone.name),
        "category": list(GROUP_CATEGORY) if kv else _prop(list(GROUP_CATEGORY)),
        "refParkingSite": site_entity_id(site)
        if kv
        else {"type": "Relationship", "object": site_entity_id(site)},
        "occupancyDetectionType": list(DETECTION) if kv else _prop(list(DETECTION)),
    }
    if len(zone.polygon_latlon) >= 4:
        entity["location"] = polygon if kv else {"type": "GeoProperty", "value": polygon}
    _counts(
        entity,
        rep,
        total=zone.total,
        free=zone.free,
        occupied=zone.occupied,
        closed=zone.closed,
        occupancy=zone.occupancy,
        status=zone.status,
        ts_ms=zone.ts_ms,
    )
    return _finish(entity, rep)


def offstreet_parking(
    site: SiteView,
    zones: Sequence[ZoneView],
    rep: Representation = NORMALIZED_LD,
    *,
    status: ZoneStatusName | None = None,
) -> Entity:
    """The ``OffStreetParking`` entity of the site: the sums of its zones.

    ``status`` is the site's own, as the parking service's site counter gives it (the
    thresholds and hysteresis are parking's rule): without it the entity has no status.
    ``observedAt`` is the latest zone time.
    """
    total = sum(z.total for z in zones)
    free = sum(z.free for z in zones)
    occupied = sum(z.occupied for z in zones)
    closed = sum(z.closed for z in zones)
    site_status: str | None = status
    times = [z.ts_ms for z in zones if z.ts_ms is not None]
    ts_ms = max(times) if times else None
    ring = _hull_lonlat([(lon, lat) for z in zones for lat, lon in z.polygon_latlon])
    location: dict[str, Any] = (
        {"type": "Point", "coordinates": [site.lon, site.lat]}
        if ring is None
        else {"type": "Polygon", "coordinates": [ring]}
    )
    kv = rep.key_values
    entity: Entity = {
        "id": site_entity_id(site.site),
        "type": "OffStreetParking",
        "name": site.name if kv else _prop(site.name),
        "category": list(SITE_CATEGORY) if kv else _prop(list(SITE_CATEGORY)),
        "location": location if kv else {"type": "GeoProperty", "value": location},
        "occupancyDetectionType": list(DETECTION) if kv else _prop(list(DETECTION)),
    }
    _counts(
        entity,
        rep,
        total=total,
        free=free,
        occupied=occupied,
        closed=closed,
        occupancy=occupied / (free + occupied) if free + occupied else 0.0,
        status=site_status,
        ts_ms=ts_ms,
    )
    if ts_ms is not None:
        modified = iso_utc(ts_ms)
        entity["occupancyModified"] = modified if kv else _prop(modified)
    return _finish(entity, rep)


def ngsi_ld_entities(
    site: SiteView,
    spots: Iterable[SpotView],
    zones: Sequence[ZoneView],
    rep: Representation = NORMALIZED_LD,
    *,
    status: ZoneStatusName | None = None,
    types: Collection[str] | None = None,
) -> list[Entity]:
    """The entities of the site of ``types`` (all by default): its OffStreetParking (with
    the site's ``status``), then its groups, then its spots."""
    out: list[Entity] = []
    if types is None or "OffStreetParking" in types:
        out.append(offstreet_parking(site, zones, rep, status=status))
    if types is None or "ParkingGroup" in types:
        out.extend(parking_group(site.site, z, rep) for z in zones)
    if types is None or "ParkingSpot" in types:
        out.extend(parking_spot(site.site, s, rep) for s in spots)
    return out


# ---------------------------------------------------------------------------- DATEX II

# unqualified names with the namespaces declared on the root (ElementTree's
# ``default_namespace`` refuses unqualified attributes such as ``lang`` and ``id``)
_XSI_TYPE = "xsi:type"


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrib: str) -> ET.Element:
    el = ET.SubElement(parent, tag, attrib)
    if text is not None:
        el.text = text
    return el


def _identifier(parent: ET.Element, tag: str, country: str, national: str) -> None:
    ident = _sub(parent, tag)
    _sub(ident, "country", country)
    _sub(ident, "nationalIdentifier", national)


def datex_parking_status(
    site_id: str,
    site_name: str,
    zones: Sequence[ZoneView],
    publication_ms: int,
    *,
    national_identifier: str = "parkwise",
    supplier: str | None = None,
    country: str = "es",
    lang: str = "en",
    record_version: str = "1",
) -> bytes:
    """A DATEX II 2.3 ``ParkingStatusPublication``: one ``ParkingSiteStatus`` per zone.

    UTF-8 XML, ``d2LogicalModel`` with ``exchange`` (supplier ``country`` /
    ``supplier``, by default ``national_identifier``) and the publication (creator
    ``country`` / ``national_identifier``). A zone's record references the parking record
    ``<site_id>:<zone>`` at ``record_version``; its ``parkingStatusOriginTime`` is the
    zone's state time (else the publication time); ``parkingOccupancy`` carries the number
    of spaces, vacant and occupied spaces, the occupancy percentage (when a spot is known)
    and the trend; ``parkingSiteStatus`` the zone status (``unknown`` while no spot is
    known), ``parkingSiteOpeningStatus`` ``open``; a zone whose spots are all closed has
    ``parkingNotAllowed`` and opening status ``closed`` instead of a site status. The
    schema needs at least one record: no zones raises ``ValueError``.
    """
    if not zones:
        raise ValueError("a ParkingStatusPublication needs at least one zone (parking record)")
    root = ET.Element(
        "d2LogicalModel",
        {"xmlns": DATEX_NAMESPACE, "xmlns:xsi": XSI_NAMESPACE, "modelBaseVersion": "2"},
    )
    exchange = _sub(root, "exchange")
    _identifier(exchange, "supplierIdentification", country, supplier or national_identifier)
    payload = _sub(root, "payloadPublication", **{_XSI_TYPE: "GenericPublication", "lang": lang})
    feed = _sub(_sub(payload, "feedDescription"), "values")
    _sub(feed, "value", f"Parking status: {site_name}", lang=lang)
    _sub(payload, "feedType", "parkingStatus")
    _sub(payload, "publicationTime", iso_utc(publication_ms))
    _identifier(payload, "publicationCreator", country, national_identifier)
    _sub(payload, "genericPublicationName", "ParkingStatusPublication")
    publication = _sub(_sub(payload, "genericPublicationExtension"), "parkingStatusPublication")
    for z in zones:
        rec = _sub(publication, "parkingRecordStatus", **{_XSI_TYPE: "ParkingSiteStatus"})
        _sub(
            rec,
            "parkingRecordReference",
            id=f"{site_id}:{z.zone}",
            version=record_version,
            targetClass="ParkingRecord",
        )
        origin = publication_ms if z.ts_ms is None else z.ts_ms
        _sub(rec, "parkingStatusOriginTime", iso_utc(origin))
        occ = _sub(rec, "parkingOccupancy")
        _sub(occ, "parkingNumberOfSpacesOverride", str(z.total))
        _sub(occ, "parkingNumberOfVacantSpaces", str(z.free))
        _sub(occ, "parkingNumberOfOccupiedSpaces", str(z.occupied))
        known = z.free + z.occupied > 0
        if known:
            _sub(occ, "parkingOccupancy", repr(round(100.0 * z.occupancy, 2)))
        _sub(occ, "parkingOccupancyTrend", z.trend or "unknown")
        all_closed = z.total > 0 and z.closed == z.total
        if all_closed:
            _sub(occ, "parkingNotAllowed", "true")
            _sub(rec, "parkingSiteOpeningStatus", "closed")
        else:
            status = z.status if known and z.status is not None else "unknown"
            _sub(rec, "parkingSiteStatus", status)
            _sub(rec, "parkingSiteOpeningStatus", "open" if known else "statusUnknown")
    body: bytes = ET.tostring(root, encoding="utf-8")
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + body
