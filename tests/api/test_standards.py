"""Standards encodings: NGSI-LD entities against the published Smart Data Models schemas,
the DATEX II ParkingStatusPublication against the DATEX II 2.3 XSD, and counts preserved.

The Smart Data Models JSON Schemas describe the keyValues shape (plain attribute values;
the published ``*.example-normalized.json`` fail them as they are and pass once collapsed
to their values), so the keyValues form is validated against the schemas and the
normalized form is checked structurally: the attribute type each schema names in its
descriptions ("Property." / "GeoProperty." / "Relationship."), the examples' geometry and
timestamped attributes, and normalized collapsing exactly to keyValues. The examples are
NGSI-v2 normalized (``Text`` / ``geo:json`` / ``metadata.timestamp``), not NGSI-LD.
"""

from __future__ import annotations

import gzip
import json
import math
import re
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from functools import cache
from pathlib import Path
from typing import Any

import pytest
import xmlschema
from hypothesis import given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator, FormatChecker
from referencing import Registry, Resource

from services.api import standards as sd
from services.parking.occupancy import ChangeCause, SpotChange
from services.parking.occupancy import SpotState as Book
from services.parking.zones import ZoneCounter
from shared.contracts import SpotState, ZoneState
from shared.site import Site

SCHEMAS = Path(__file__).resolve().parents[1] / "fixtures" / "schemas"  # see its README
SDM = SCHEMAS / "smart-data-models"
XSD = SCHEMAS / "datex2" / "DATEXIISchema_2_2_3.xsd.gz"
NS = {"d": sd.DATEX_NAMESPACE}
XSI_TYPE = "{http://www.w3.org/2001/XMLSchema-instance}type"
TYPES = ("ParkingSpot", "ParkingGroup", "OffStreetParking")
T0 = 1_765_533_600_000
KV = sd.Representation(key_values=True, ld_json=False)
KV_LD = sd.Representation(key_values=True, ld_json=True)
NORM = sd.Representation(key_values=False, ld_json=False)
NORM_LD = sd.Representation(key_values=False, ld_json=True)

# ----------------------------------------------------------------------- schemas


def _load(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


_formats = FormatChecker()


@_formats.checks("date-time", raises=ValueError)  # type: ignore[untyped-decorator]
def _date_time(value: object) -> bool:
    if not isinstance(value, str):
        return True
    if not re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)", value):
        return False
    return datetime.fromisoformat(value).tzinfo is not None


@_formats.checks("uri")  # type: ignore[untyped-decorator]
def _uri(value: object) -> bool:
    return (
        not isinstance(value, str)
        or re.fullmatch(r"[A-Za-z][A-Za-z0-9+.-]*:\S+", value) is not None
    )


@cache
def schema(kind: str) -> dict[str, Any]:
    doc: dict[str, Any] = _load(SDM / f"{kind}.schema.json")
    return doc


@cache
def validator(kind: str) -> Draft202012Validator:
    """The published schema, its common-schema ``$ref``s resolved locally (no network)."""
    common = _load(SDM / "common-schema.json")
    registry: Registry[Any] = Registry().with_resource(
        common["$id"], Resource.from_contents(common)
    )
    return Draft202012Validator(schema(kind), registry=registry, format_checker=_formats)


@cache
def offstreet_property(name: str) -> Draft202012Validator:
    """OffStreetParking's definition of one attribute (for ParkingGroup's extra ones)."""
    props = schema("OffStreetParking")["allOf"][-1]["properties"]
    return Draft202012Validator(props[name], format_checker=_formats)


def _description(kind: str, attr: str) -> str | None:
    """The description the schema gives an attribute, from its own part or the commons."""
    doc = schema(kind)
    common = _load(SDM / "common-schema.json")["definitions"]
    for part in doc["allOf"]:
        if "$ref" in part:
            part = common[part["$ref"].rsplit("/", 1)[-1]]
        prop = part.get("properties", {}).get(attr)
        if prop is not None:
            if "description" not in prop and "oneOf" in prop:
                prop = prop["oneOf"][0]
            text: str = prop.get("description", "")
            return text
    return None


def ngsi_type_in_schema(kind: str, attr: str) -> str | None:
    """``Property`` / ``GeoProperty`` / ``Relationship`` as the schema's description says."""
    text = _description(kind, attr)
    if text is None and kind == "ParkingGroup":
        text = _description("OffStreetParking", attr)
    if text is None:
        return None
    m = re.match(r"\s*(Property|GeoProperty|Relationship)\.", text)
    return m.group(1) if m else None


@cache
def datex() -> xmlschema.XMLSchema:
    return xmlschema.XMLSchema(gzip.decompress(XSD.read_bytes()).decode("utf-8"))


def errors(kind: str, entity: dict[str, Any]) -> list[str]:
    out = [
        f"{'/'.join(map(str, e.path))}: {e.message}" for e in validator(kind).iter_errors(entity)
    ]
    if kind == "ParkingGroup":
        # not in ParkingGroup's schema: carried as OffStreetParking defines them
        for name in ("status", "occupancy", "occupiedSpotNumber"):
            if name in entity:
                out += [
                    f"{name}: {e.message}"
                    for e in offstreet_property(name).iter_errors(entity[name])
                ]
    return out


# ----------------------------------------------------------------------- scenarios


@dataclass(frozen=True)
class Scenario:
    spots: list[SpotState]
    zones: list[ZoneState]


def _scenario(site: Site, plan: dict[str, tuple[str, list[str | None]]], now: int) -> Scenario:
    """Spot states by zone (``None``: no state yet) and the zone states the real counter
    gives when every spot with a state arrived from the zone's ``start`` state."""
    spot_states: list[SpotState] = []
    start: dict[str, Book] = {}
    changes: list[SpotChange] = []
    by_zone: dict[str, list[str]] = {}
    for sensor in site.sensors:
        by_zone.setdefault(sensor.zone, []).append(sensor.spot)
    for zone, (first, targets) in plan.items():
        for i, (spot, target) in enumerate(zip(by_zone[zone], targets, strict=True)):
            start[spot] = Book(first)
            if target is None:
                start[spot] = Book.UNKNOWN
                continue
            ts = now - 60_000 + 1_000 * i
            spot_states.append(
                SpotState.model_validate(
                    {"spot": spot, "zone": zone, "status": target, "ts_ms": ts, "cause": "report"}
                )
            )
            if target != first:
                changes.append(
                    SpotChange(spot, zone, Book(first), Book(target), ts, ChangeCause.REPORT)
                )
    counter = ZoneCounter.from_site(
        site, {s.spot: start.get(s.spot, Book.UNKNOWN) for s in site.sensors}
    )
    counter.apply_many(changes)
    zone_states = []
    for zone in plan:
        c = counter.counts(zone, now)
        zone_states.append(
            ZoneState(
                zone=zone,
                total=c.total,
                free=c.free,
                occupied=c.occupied,
                unknown=c.unknown,
                closed=c.closed,
                occupancy=c.occupancy,
                status=c.status.value,
                trend=c.trend.value,
                ts_ms=now,
            )
        )
    return Scenario(spot_states, zone_states)


F, OCC, C, U = "free", "occupied", "closed", "unknown"
PLANS: dict[str, dict[str, tuple[str, list[str | None]]]] = {
    # Z1 spacesAvailable (cars arriving), Z2 full with a closed and an unknown spot
    "mixed": {
        "Z1": (F, [F, F, F, F, OCC, OCC, OCC, C, U, None]),
        "Z2": (F, [OCC, OCC, OCC, OCC, OCC, OCC, OCC, OCC, C, U]),
    },
    # Z1 almostFull (9 of 10), Z2 emptying out (cars leaving) with a closed spot
    "busy": {
        "Z1": (F, [OCC, OCC, OCC, OCC, OCC, OCC, OCC, OCC, OCC, F]),
        "Z2": (OCC, [F, F, F, F, F, F, OCC, OCC, C, OCC]),
    },
    # Z1 all closed by the operator; Z2 has no state at all yet
    "closed": {"Z1": (F, [C] * 10)},
}


def scenarios(site: Site) -> Iterator[tuple[str, Scenario]]:
    for name, plan in PLANS.items():
        yield name, _scenario(site, plan, T0)
    yield "fresh", Scenario([], [])  # nothing reported yet


def views(site: Site, sc: Scenario) -> tuple[sd.SiteView, list[sd.SpotView], list[sd.ZoneView]]:
    return sd.site_view(site), sd.spot_views(site, sc.spots), sd.zone_views(site, sc.zones)


def test_the_scenarios_cover_every_status_and_trend(site: Site) -> None:
    zone_states = [z for _, sc in scenarios(site) for z in sc.zones]
    assert {z.status for z in zone_states} == {"spacesAvailable", "almostFull", "full"}
    assert {z.trend for z in zone_states} == {"increasing", "decreasing", "stable"}
    spot_states = {s.status for _, sc in scenarios(site) for s in sc.spots}
    assert spot_states == {"free", "occupied", "closed", "unknown"}


# ----------------------------------------------------------------------- NGSI-LD


def _all_entities(site: Site, rep: sd.Representation) -> Iterator[tuple[str, dict[str, Any]]]:
    for name, sc in scenarios(site):
        s, spots, zones = views(site, sc)
        for entity in sd.ngsi_ld_entities(s, spots, zones, rep):
            yield name, entity


@pytest.mark.parametrize("rep", [KV, KV_LD], ids=["json", "ld+json"])
def test_keyvalues_entities_validate_against_the_published_schemas(
    site: Site, rep: sd.Representation
) -> None:
    seen: dict[str, int] = {}
    for name, entity in _all_entities(site, rep):
        kind = entity["type"]
        assert kind in TYPES
        assert errors(kind, entity) == [], (name, entity["id"])
        seen[kind] = seen.get(kind, 0) + 1
    assert seen == {"OffStreetParking": 4, "ParkingGroup": 8, "ParkingSpot": 80}


def test_the_schemas_describe_keyvalues_not_the_published_normalized_examples() -> None:
    for kind in TYPES:
        example = _load(SDM / f"{kind}.example-normalized.json")
        assert errors(kind, example), kind  # as published (normalized): refused
        collapsed = {k: v["value"] if k not in ("id", "type") else v for k, v in example.items()}
        assert errors(kind, collapsed) == [], kind


def test_a_schema_violation_is_caught(site: Site) -> None:
    _, sc = next(scenarios(site))
    s, spots, zones = views(site, sc)
    spot = sd.parking_spot(s.site, spots[0], KV)
    assert errors("ParkingSpot", {**spot, "status": "vacant"})
    assert errors("ParkingSpot", {k: v for k, v in spot.items() if k != "refParkingSite"})
    group = sd.parking_group(s.site, zones[0], KV)
    assert errors("ParkingGroup", {**group, "availableSpotNumber": -1})
    assert errors("ParkingGroup", {**group, "status": ["nearlyFull"]})
    site_entity = sd.offstreet_parking(s, zones, KV)
    assert errors("OffStreetParking", {**site_entity, "occupancy": 62.5})


def _collapse(entity: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in entity.items():
        if k in ("id", "type", "@context"):
            out[k] = v
        elif v["type"] == "Relationship":
            out[k] = v["object"]
        else:
            out[k] = v["value"]
    return out


def _iso(value: str) -> datetime:
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", value), value
    return datetime.fromisoformat(value)


def test_normalized_entities_have_the_attribute_types_the_schemas_name(site: Site) -> None:
    examples = {k: _load(SDM / f"{k}.example-normalized.json") for k in TYPES}
    for name, sc in scenarios(site):
        s, spots, zones = views(site, sc)
        entities = sd.ngsi_ld_entities(s, spots, zones, NORM)
        ids = {e["id"] for e in entities}
        for entity, kv in zip(entities, sd.ngsi_ld_entities(s, spots, zones, KV), strict=True):
            kind = entity["type"]
            assert _collapse(entity) == kv, (name, entity["id"])
            example = examples[kind]
            has_time = any("observedAt" in v for v in entity.values() if isinstance(v, dict))
            for attr, value in entity.items():
                if attr in ("id", "type"):
                    continue
                expected = ngsi_type_in_schema(kind, attr)
                assert expected is not None, (kind, attr)  # every attribute is a defined one
                assert value["type"] == expected, (kind, attr)
                assert set(value) <= {"type", "value", "object", "observedAt"}
                if expected == "Relationship":
                    assert set(value) == {"type", "object"}
                    assert value["object"] in ids  # every reference resolves
                elif expected == "GeoProperty":
                    assert value["value"]["type"] in ("Point", "Polygon")
                else:
                    assert "value" in value and "object" not in value
                if "observedAt" in value:
                    _iso(value["observedAt"])
                if attr in example and example[attr]["type"] == "geo:json":
                    assert expected == "GeoProperty"
                # what the published example timestamps, ours observes (once it has a time)
                timestamped = "timestamp" in example.get(attr, {}).get("metadata", {})
                if timestamped and has_time:
                    assert "observedAt" in value, (kind, attr)


def test_spot_status_is_observed_at_its_change_and_omitted_without_state(site: Site) -> None:
    _, sc = next(scenarios(site))
    s, spots, _ = views(site, sc)
    by_spot = {x.spot: x for x in sc.spots}
    assert len(spots) == len(site.sensors) == 20
    for view in spots:
        status = sd.parking_spot(s.site, view, NORM)["status"]
        state = by_spot.get(view.spot)
        if state is None:
            assert view.status == "unknown" and view.ts_ms is None
            assert status == {"type": "Property", "value": "unknown"}
        else:
            assert status["value"] == state.status
            when = _iso(status["observedAt"])
            assert round(when.timestamp() * 1000) == state.ts_ms


def test_ids_locations_and_links(site: Site) -> None:
    _, sc = next(scenarios(site))
    s, spots, zones = views(site, sc)
    spot = sd.parking_spot(s.site, spots[0], KV)
    sensor = site.sensors[0]
    assert spot["id"] == f"urn:ngsi-ld:ParkingSpot:uab-campus:{sensor.spot}"
    assert spot["location"] == {"type": "Point", "coordinates": [sensor.lon, sensor.lat]}
    assert spot["refParkingSite"] == "urn:ngsi-ld:OffStreetParking:uab-campus"
    assert spot["refParkingGroup"] == f"urn:ngsi-ld:ParkingGroup:uab-campus:{sensor.zone}"
    raw = {
        f["properties"]["id"]: f["geometry"]["coordinates"][0]
        for f in site.raw["features"]
        if f["properties"]["kind"] == "zone"
    }
    for z in zones:
        group = sd.parking_group(s.site, z, KV)
        assert group["location"]["type"] == "Polygon"
        ring = group["location"]["coordinates"][0]
        assert len(ring) == len(raw[z.zone])
        for got, want in zip(ring, raw[z.zone], strict=True):
            assert got == pytest.approx(want, abs=1e-8)
    site_entity = sd.offstreet_parking(s, zones, KV)
    hull = site_entity["location"]["coordinates"][0]
    assert hull[0] == hull[-1]
    every = [p for ring in raw.values() for p in ring]
    lons, lats = [p[0] for p in every], [p[1] for p in every]
    assert min(p[0] for p in hull) == pytest.approx(min(lons))
    assert max(p[1] for p in hull) == pytest.approx(max(lats))
    # without zones: the site origin
    alone = sd.offstreet_parking(s, [], KV)
    assert alone["location"] == {"type": "Point", "coordinates": [site.frame.lon, site.frame.lat]}
    assert errors("OffStreetParking", alone) == []


def test_context_in_ld_json_and_link_header_for_json(site: Site) -> None:
    _, sc = next(scenarios(site))
    s, spots, zones = views(site, sc)
    for rep in (NORM_LD, KV_LD):
        for e in sd.ngsi_ld_entities(s, spots[:2], zones, rep):
            assert e["@context"] == [sd.PARKING_CONTEXT, sd.CORE_CONTEXT]
        assert rep.media_type == "application/ld+json" and rep.headers() == {}
    for rep in (NORM, KV):
        assert all("@context" not in e for e in sd.ngsi_ld_entities(s, spots[:2], zones, rep))
        assert rep.media_type == "application/json"
        assert rep.headers() == {"Link": sd.link_header()}
    assert sd.link_header() == (
        f'<{sd.PARKING_CONTEXT}>; rel="http://www.w3.org/ns/json-ld#context"; '
        'type="application/ld+json"'
    )
    assert sd.context() == [sd.PARKING_CONTEXT, sd.CORE_CONTEXT]


@pytest.mark.parametrize(
    ("accept", "options", "fmt", "expected"),
    [
        (None, None, None, NORM),
        ("application/ld+json", None, None, NORM_LD),
        ("application/json", "keyValues", None, KV),
        ("*/*", None, None, NORM),
        ("application/ld+json", "sysAttrs,keyValues", None, KV_LD),
        ("application/json;q=0.5, application/ld+json", None, None, NORM_LD),
        ("application/ld+json;q=0.2, application/json", None, None, NORM),
        ("application/json", None, "simplified", KV),
        ("application/json", "keyValues", "normalized", NORM),
    ],
)
def test_negotiate(
    accept: str | None, options: str | None, fmt: str | None, expected: sd.Representation
) -> None:
    assert sd.negotiate(accept, options, fmt) == expected


def test_negotiate_refuses_what_it_does_not_serve() -> None:
    with pytest.raises(sd.RepresentationError) as e:
        sd.negotiate("application/geo+json")
    assert e.value.reason == "not_acceptable"
    with pytest.raises(sd.RepresentationError) as e:
        sd.negotiate("application/ld+json;q=0")
    assert e.value.reason == "not_acceptable"
    with pytest.raises(sd.RepresentationError) as e:
        sd.negotiate(None, None, "concise")
    assert e.value.reason == "bad_format"


def test_status_mapping(site: Site) -> None:
    by_name = {name: views(site, sc)[2] for name, sc in scenarios(site)}
    groups = {
        name: {z.zone: sd.parking_group("uab-campus", z, KV) for z in zones}
        for name, zones in by_name.items()
    }
    assert groups["mixed"]["Z1"]["status"] == ["spacesAvailable"]
    assert groups["mixed"]["Z2"]["status"] == ["full"]
    assert groups["busy"]["Z1"]["status"] == ["almostFull"]
    assert groups["closed"]["Z1"]["status"] == ["closed"]
    # no spot known: no status and no occupancy rather than "full"
    for name in ("closed", "fresh"):
        z2 = groups[name]["Z2"]
        assert "status" not in z2 and "occupancy" not in z2
        assert z2["availableSpotNumber"] == 0 and z2["totalSpotNumber"] == 10
    s = sd.site_view(site)
    # the site's status is the parking service's to give, never recomputed here
    assert "status" not in sd.offstreet_parking(s, by_name["mixed"], KV)
    assert sd.offstreet_parking(s, by_name["mixed"], KV, status="almostFull")["status"] == [
        "almostFull"
    ]


def test_rendering_thousands_of_spots_is_fast() -> None:
    views_ = [
        sd.SpotView(f"P{i}", f"Z{i % 50}", "free", T0 + i, 41.5 + i * 1e-6, 2.1)
        for i in range(5000)
    ]
    start = time.process_time()  # CPU time: the machine's other load does not count
    for rep in (NORM_LD, KV):
        out = [sd.parking_spot("city", v, rep) for v in views_]
    elapsed = time.process_time() - start
    assert len(out) == 5000
    assert elapsed < 1.0, elapsed  # about 0.1 s of CPU here


# ----------------------------------------------------------------------- DATEX II


def _records(doc: bytes) -> list[ET.Element]:
    root = ET.fromstring(doc)
    payload = root.find("d:payloadPublication", NS)
    assert payload is not None
    assert payload.get(XSI_TYPE) == "GenericPublication"
    assert payload.findtext("d:genericPublicationName", namespaces=NS) == "ParkingStatusPublication"
    return payload.findall(
        "d:genericPublicationExtension/d:parkingStatusPublication/d:parkingRecordStatus", NS
    )


def _int(rec: ET.Element, path: str) -> int | None:
    text = rec.findtext(path, namespaces=NS)
    return None if text is None else int(text)


def test_datex_publication_validates_against_the_xsd(site: Site) -> None:
    for name, sc in scenarios(site):
        _, _, zones = views(site, sc)
        doc = sd.datex_parking_status(site.id, site.name, zones, T0 + 5_000)
        assert doc.startswith(b'<?xml version="1.0" encoding="UTF-8"?>')
        assert [e.reason for e in datex().iter_errors(doc)] == [], name
        records = _records(doc)
        assert len(records) == len(zones)
        for rec, z in zip(records, zones, strict=True):
            assert rec.get(XSI_TYPE) == "ParkingSiteStatus"
            ref = rec.find("d:parkingRecordReference", NS)
            assert ref is not None and ref.get("id") == f"uab-campus:{z.zone}"
            assert _int(rec, "d:parkingOccupancy/d:parkingNumberOfVacantSpaces") == z.free
            assert _int(rec, "d:parkingOccupancy/d:parkingNumberOfOccupiedSpaces") == z.occupied
            assert _int(rec, "d:parkingOccupancy/d:parkingNumberOfSpacesOverride") == z.total
            trend = rec.findtext("d:parkingOccupancy/d:parkingOccupancyTrend", namespaces=NS)
            assert trend == (z.trend or "unknown")
            origin = rec.findtext("d:parkingStatusOriginTime", namespaces=NS)
            assert origin == sd.iso_utc(z.ts_ms if z.ts_ms is not None else T0 + 5_000)
            status = rec.findtext("d:parkingSiteStatus", namespaces=NS)
            opening = rec.findtext("d:parkingSiteOpeningStatus", namespaces=NS)
            if z.closed == z.total:
                assert (status, opening) == (None, "closed")
            elif z.free + z.occupied == 0:
                assert (status, opening) == ("unknown", "statusUnknown")
            else:
                assert (status, opening) == (z.status, "open")
                pct = rec.findtext("d:parkingOccupancy/d:parkingOccupancy", namespaces=NS)
                assert pct is not None and float(pct) == pytest.approx(100 * z.occupancy, abs=0.01)


def _break(doc: bytes, old: bytes, new: bytes) -> bytes:
    assert old in doc
    return doc.replace(old, new, 1)


def test_the_xsd_refuses_a_broken_publication(site: Site) -> None:
    _, sc = next(scenarios(site))
    _, _, zones = views(site, sc)
    good = sd.datex_parking_status(site.id, site.name, zones, T0)
    assert datex().is_valid(good)
    vacant = f"<parkingNumberOfVacantSpaces>{zones[0].free}<".encode()
    broken = {
        "negative vacant count": _break(good, vacant, b"<parkingNumberOfVacantSpaces>-3<"),
        "wrong status enum": _break(
            good, b"<parkingSiteStatus>spacesAvailable<", b"<parkingSiteStatus>nearlyFull<"
        ),
        "wrong trend enum": _break(
            good, b"<parkingOccupancyTrend>increasing<", b"<parkingOccupancyTrend>rising<"
        ),
        "missing origin time": re.sub(
            rb"<parkingStatusOriginTime>[^<]*</parkingStatusOriginTime>", b"", good, count=1
        ),
        # ParkingStatusPublication directly as the payload: not a PayloadPublication in 2.3
        "ParkingStatusPublication as payload": re.sub(
            rb"<genericPublicationName>.*?<parkingStatusPublication>", b"", good
        )
        .replace(b"</parkingStatusPublication></genericPublicationExtension>", b"")
        .replace(b'xsi:type="GenericPublication"', b'xsi:type="ParkingStatusPublication"'),
    }
    for name, doc in broken.items():
        assert not datex().is_valid(doc), name


def test_datex_needs_a_zone(site: Site) -> None:
    with pytest.raises(ValueError, match="at least one zone"):
        sd.datex_parking_status(site.id, site.name, [], T0)


def test_datex_identifiers(site: Site) -> None:
    _, sc = next(scenarios(site))
    _, _, zones = views(site, sc)
    doc = sd.datex_parking_status(
        site.id, site.name, zones, T0, national_identifier="uab", supplier="acme", country="fr"
    )
    assert datex().is_valid(doc)
    root = ET.fromstring(doc)
    assert (
        root.findtext("d:exchange/d:supplierIdentification/d:nationalIdentifier", namespaces=NS)
        == "acme"
    )
    creator = "d:payloadPublication/d:publicationCreator/"
    assert root.findtext(creator + "d:nationalIdentifier", namespaces=NS) == "uab"
    assert root.findtext(creator + "d:country", namespaces=NS) == "fr"
    assert root.findtext("d:payloadPublication/d:publicationTime", namespaces=NS) == sd.iso_utc(T0)


# ----------------------------------------------------------------------- properties


@st.composite
def zone_view(draw: st.DrawFn, i: int) -> sd.ZoneView:
    free, occupied, unknown, closed = (draw(st.integers(0, 40)) for _ in range(4))
    known = free + occupied
    status: Any = draw(st.sampled_from(["spacesAvailable", "almostFull", "full", None]))
    trend: Any = draw(st.sampled_from(["increasing", "decreasing", "stable", None]))
    ts = None if status is None else draw(st.integers(0, 2**41))
    x0, y0 = 2.1 + i * 0.001, 41.5
    ring = ((y0, x0), (y0 + 0.0005, x0), (y0 + 0.0005, x0 + 0.0008), (y0, x0))
    return sd.ZoneView(
        f"Z{i}",
        f"zone {i}",
        ring,
        free + occupied + unknown + closed,
        free,
        occupied,
        unknown,
        closed,
        occupied / known if known else 0.0,
        status,
        trend,
        ts,
    )


zone_lists = st.integers(1, 6).flatmap(lambda n: st.tuples(*(zone_view(i) for i in range(n))))
SITE = sd.SiteView("city", "City", 41.5, 2.1)


@settings(max_examples=150, deadline=None)
@given(zones=zone_lists)
def test_counts_are_preserved_and_add_up(zones: tuple[sd.ZoneView, ...]) -> None:
    for z in zones:
        group = sd.parking_group("city", z, KV)
        assert group["availableSpotNumber"] == z.free
        assert group["occupiedSpotNumber"] == z.occupied
        assert group.get("totalSpotNumber", 0) == z.total
        assert errors("ParkingGroup", group) == []
        assert _collapse(sd.parking_group("city", z, NORM)) == group
    whole = sd.offstreet_parking(SITE, zones, KV, status="full")
    assert errors("OffStreetParking", whole) == []
    assert whole["availableSpotNumber"] == sum(z.free for z in zones)
    assert whole["occupiedSpotNumber"] == sum(z.occupied for z in zones)
    assert whole.get("totalSpotNumber", 0) == sum(z.total for z in zones)
    known = whole["availableSpotNumber"] + whole["occupiedSpotNumber"]
    if known:
        assert math.isclose(whole["occupancy"], whole["occupiedSpotNumber"] / known)
        assert whole["status"] == ["full"]  # as given
    normalized = sd.offstreet_parking(SITE, zones, NORM, status="full")
    assert _collapse(normalized) == whole
    times = [z.ts_ms for z in zones if z.ts_ms is not None]
    if times:
        assert normalized["availableSpotNumber"]["observedAt"] == sd.iso_utc(max(times))


@settings(max_examples=40, deadline=None)
@given(zones=zone_lists, publication=st.integers(0, 2**41))
def test_datex_counts_are_preserved_and_valid(
    zones: tuple[sd.ZoneView, ...], publication: int
) -> None:
    doc = sd.datex_parking_status("city", "City & <Co>", zones, publication)
    assert datex().is_valid(doc)
    records = _records(doc)
    assert [_int(r, "d:parkingOccupancy/d:parkingNumberOfVacantSpaces") for r in records] == [
        z.free for z in zones
    ]
    assert [_int(r, "d:parkingOccupancy/d:parkingNumberOfOccupiedSpaces") for r in records] == [
        z.occupied for z in zones
    ]


@settings(max_examples=100, deadline=None)
@given(
    status=st.sampled_from(["free", "occupied", "closed", "unknown"]),
    ts=st.one_of(st.none(), st.integers(0, 2**41)),
    lat=st.floats(-90, 90),
    lon=st.floats(-180, 180),
)
def test_any_spot_validates(status: Any, ts: int | None, lat: float, lon: float) -> None:
    view = sd.SpotView("P-1.a", "Z_1", status, ts, lat, lon)
    kv = sd.parking_spot("city", view, KV_LD)
    assert errors("ParkingSpot", kv) == []
    norm = sd.parking_spot("city", view, NORM_LD)
    assert _collapse(norm) == kv
    assert ("observedAt" in norm["status"]) == (ts is not None)
    if ts is not None:
        assert round(_iso(norm["status"]["observedAt"]).timestamp() * 1000) == ts
