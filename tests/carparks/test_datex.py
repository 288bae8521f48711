"""The DATEX II import on the real Stuttgart (2.0 MDM) and Aachen (2.3) publications, and
every refusal: malformed, truncated, DTDs and entities, unknown publications, bad records.

The real files are checked three ways: values read from the XML by hand for a handful of
records (``HAND``), every record against an independent reading of the same files
(``xml.dom.minidom`` for Stuttgart, ``xmlschema`` decoding against the DATEX II 2.3 XSD for
Aachen), and the record counts per file.
"""

from __future__ import annotations

import gzip
import http.client
import io
import json
import math
import re
import time
import urllib.request
import urllib.response
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from xml.dom import minidom

import pytest
import xmlschema
from pyproj import Transformer
from typer.testing import CliRunner

from services.carparks.cli import carparks_app, record_json
from services.carparks.datex import (
    DATEX2_NAMESPACE,
    CarParkRecord,
    CarParkStatus,
    DatexError,
    ImportResult,
    PublicationKind,
    Refusal,
    RefusalCode,
    fetch,
    import_carparks,
    normalise_status,
    read_publication,
)

REPO = Path(__file__).resolve().parents[2]
FEEDS = REPO / "data" / "datex2-feeds"
XSD = REPO / "tests" / "fixtures" / "schemas" / "datex2" / "DATEXIISchema_2_2_3.xsd.gz"
GRID = "EPSG:25832"  # ETRS89 / UTM zone 32N, the grid of the Stuttgart positions
NS = DATEX2_NAMESPACE

runner = CliRunner()


def feed(name: str) -> bytes:
    return (FEEDS / f"{name}.xml").read_bytes()


@pytest.fixture(scope="module")
def stuttgart() -> ImportResult:
    return import_carparks(
        FEEDS / "stuttgart-static.xml", FEEDS / "stuttgart-realtime.xml", grid=GRID
    )


@pytest.fixture(scope="module")
def aachen() -> ImportResult:
    return import_carparks(FEEDS / "aachen-static.xml", FEEDS / "aachen-realtime.xml")


def by_id(result: ImportResult) -> dict[str, CarParkRecord]:
    return {record.id: record for record in result.records}


def refusals(result: ImportResult) -> dict[str | None, Refusal]:
    return {refusal.id: refusal for refusal in result.refused}


def utc(text: str) -> datetime:
    return datetime.fromisoformat(text).astimezone(UTC)


# ------------------------------------------------------------------- read by hand

# (name, capacity, free, occupied, status, status_raw, time, lat, lon), read from the XML;
# the Stuttgart degrees are the file's metres in EPSG:25832 converted once, to 1e-6 degree
# fmt: off
HAND: dict[str, dict[str, tuple[Any, ...]]] = {
    "stuttgart": {
        "12717375": (
            "Kronprinzstraße", 564, 528, 36, "spaces_available", ("spacesAvailable", "open"),
            "2023-10-07T01:45:13+00:00", 48.775336, 9.174055,
        ),
        "12717345": (
            "Friedrichsbau", 141, 0, 141, "full", ("full", "open"),
            "2023-09-23T16:04:00+00:00", 48.780101, 9.175678,
        ),
        "78319431": (
            "Am Bollwerk", 0, None, None, "unknown", ("statusUnknown",),
            "2023-10-07T01:45:31.582+00:00", 48.777108, 9.167501,
        ),
        "78241093": (
            "Neue Brücke", 150, 21, 129, "spaces_available", ("spacesAvailable", "open"),
            "2023-09-23T16:06:00+00:00", 48.775013, 9.175955,
        ),
        "12717450": (
            "Tübinger Carre", 0, 0, 0, "open", ("open",),
            "1970-01-01T00:00:00+00:00", 48.772131, 9.175405,
        ),
        "12717226": (
            "Bohnenviertel", 160, 141, 19, "closed", ("closed", "spacesAvailable"),
            "2023-10-07T01:45:06+00:00", 48.774647, 9.183145,
        ),
        "78280073": (
            "P+R Albstraße", 100, 47, 53, "spaces_available", ("spacesAvailable",),
            "2022-07-27T15:08:00+00:00", 48.745698, 9.161997,
        ),
    },
    "aachen": {
        "P1": (
            "P01-Eurogress", 560, 412, 148, "spaces_available", ("spacesAvailable", "open"),
            "2025-02-07T19:05:34.176+00:00", 50.780552, 6.0927987,
        ),
        "P5": (
            "P05-Rathaus", 0, 0, 0, "closed", ("unknown", "closed"),
            "2025-02-03T07:53:35.533+00:00", 50.777412, 6.083882,
        ),
        "P10": (
            "P10-Seilgraben", 319, 42, 277, "spaces_available", ("spacesAvailable", "open"),
            "2025-02-07T19:08:18.670+00:00", 50.778053, 6.0851154,
        ),
        "P13": (
            "P13-Stiftstrasse", 0, 0, 0, "closed", ("unknown", "closed"),
            "2025-02-03T08:00:03.077+00:00", 50.7759, 6.093653,
        ),
        "P14": (
            "P14-City Center", 180, 180, 0, "closed", ("spacesAvailable", "closed"),
            "2025-02-04T00:11:19.546+00:00", 50.771896, 6.083549,
        ),
        "P17": (
            "P17-EBV Carre", 480, 429, 51, "spaces_available", ("spacesAvailable", "open"),
            "2025-02-07T18:56:15.338+00:00", 50.77732, 6.092144,
        ),
        "P18": (
            "P18-Aquis-Plaza", 569, 518, 51, "closed", ("spacesAvailable", "closed"),
            "2025-02-07T19:09:47.210+00:00", 50.775223, 6.0947275,
        ),
    },
}
# fmt: on


@pytest.mark.parametrize(
    ("city", "record_id"), [(city, rid) for city, rows in HAND.items() for rid in rows]
)
def test_records_read_by_hand(
    city: str, record_id: str, stuttgart: ImportResult, aachen: ImportResult
) -> None:
    result = {"stuttgart": stuttgart, "aachen": aachen}[city]
    name, capacity, free, occupied, status, raw, moment, lat, lon = HAND[city][record_id]
    record = by_id(result)[record_id]
    assert (record.name, record.capacity, record.free, record.occupied) == (
        name,
        capacity,
        free,
        occupied,
    )
    assert (record.status.value, record.status_raw) == (status, raw)
    assert record.time == datetime.fromisoformat(moment)
    assert record.time is not None and record.time.tzinfo is UTC
    assert record.lat == pytest.approx(lat, abs=2e-6)
    assert record.lon == pytest.approx(lon, abs=2e-6)


def test_stuttgart_counts_above_capacity_are_refused_by_hand(stuttgart: ImportResult) -> None:
    """Two closed car parks publish counts beyond their capacity: 457 free of 427, and
    1022 free + 152 occupied of 1104."""
    refused = refusals(stuttgart)
    assert set(refused) == {"12717253", "12718764"}
    assert refused["12717253"].code is RefusalCode.INVALID_COUNTS
    assert "457" in refused["12717253"].reason and "427" in refused["12717253"].reason
    assert refused["12718764"].code is RefusalCode.INVALID_COUNTS
    assert "1022" in refused["12718764"].reason and "1104" in refused["12718764"].reason


def test_aachen_capacity_overrides_by_hand(aachen: ImportResult) -> None:
    """The status's parkingNumberOfSpacesOverride wins; a note says when it differs."""
    notes = {r.id: r.notes for r in aachen.records if r.notes}
    assert notes == {
        "P5": ("capacity 0 from the status (table: 400)",),
        "P10": ("capacity 319 from the status (table: 345)",),
        "P11": ("capacity 348 from the status (table: 349)",),
        "P12": ("capacity 176 from the status (table: 277)",),
        "P18": ("capacity 569 from the status (table: 566)",),
    }


def test_publication_kinds_and_times() -> None:
    expected = {
        "stuttgart-static": (PublicationKind.FACILITY_TABLE, "2023-12-03T01:51:54.549+01:00"),
        "stuttgart-realtime": (PublicationKind.FACILITY_STATUS, "2023-10-07T03:45:31.582+02:00"),
        "aachen-static": (PublicationKind.PARKING_TABLE, "2024-11-15T00:00:00.263+00:00"),
        "aachen-realtime": (PublicationKind.PARKING_STATUS, "2025-02-07T19:11:00.095+00:00"),
    }
    for name, (kind, moment) in expected.items():
        publication = read_publication(FEEDS / f"{name}.xml")
        assert publication.kind is kind
        assert publication.time == datetime.fromisoformat(moment)


# ----------------------------------------------------------- independent readings


@dataclass(frozen=True)
class Expected:
    """One table record as an independent reading of the files sees it."""

    name: str | None
    capacity: int | None
    free: int | None
    occupied: int | None
    status: str
    status_raw: tuple[str, ...]
    time: datetime | None
    lat: float | None
    lon: float | None
    refused: bool


def expected_status(raw: tuple[str, ...]) -> str:
    """The documented precedence, written out as a chain of tests."""
    values = set(raw)
    if values & {"closed", "closedAbnormal"}:
        return "closed"
    if values & {"full", "fullAtEntrance"}:
        return "full"
    if "almostFull" in values:
        return "almost_full"
    if "spacesAvailable" in values:
        return "spaces_available"
    if "open" in values:
        return "open"
    return "unknown"


def counts_refused(capacity: int | None, free: int | None, occupied: int | None) -> bool:
    if capacity is None:
        return False
    return (
        (free or 0) > capacity
        or (occupied or 0) > capacity
        or (free or 0) + (occupied or 0) > capacity
    )


def dom_children(node: minidom.Element, name: str) -> list[minidom.Element]:
    return [
        child
        for child in node.childNodes
        if isinstance(child, minidom.Element)
        and child.namespaceURI == NS
        and child.localName == name
    ]


def dom_text(node: minidom.Element, *path: str) -> str | None:
    for name in path:
        found = dom_children(node, name)
        if not found:
            return None
        node = found[0]
    return "".join(c.data for c in node.childNodes if isinstance(c, minidom.Text)).strip()


def stuttgart_by_dom() -> tuple[dict[str, Expected], int, int]:
    """Every Stuttgart facility, with the numbers of table and status records."""
    to_degrees = Transformer.from_crs(GRID, "EPSG:4326", always_xy=True)
    static = minidom.parse(str(FEEDS / "stuttgart-static.xml"))
    realtime = minidom.parse(str(FEEDS / "stuttgart-realtime.xml"))
    (status_publication,) = realtime.getElementsByTagNameNS(
        NS, "parkingFacilityTableStatusPublication"
    )
    statuses = {}
    status_records = dom_children(status_publication, "parkingFacilityStatus")
    for node in status_records:
        (reference,) = dom_children(node, "parkingFacilityReference")
        assert dom_text(node, "totalParkingCapacityOverride") is None
        statuses[reference.getAttribute("id")] = node
    facilities = static.getElementsByTagNameNS(NS, "parkingFacility")
    expected = {}
    for facility in facilities:
        fid = facility.getAttribute("id")
        node = statuses[fid]
        capacity = int(dom_text(facility, "totalParkingCapacity") or "")
        free_text = dom_text(node, "totalNumberOfVacantParkingSpaces")
        occupied_text = dom_text(node, "totalNumberOfOccupiedParkingSpaces")
        free = None if free_text is None else int(free_text)
        occupied = None if occupied_text is None else int(occupied_text)
        raw = tuple(dom_text(v) or "" for v in dom_children(node, "parkingFacilityStatus"))
        north = float(
            dom_text(facility, "facilityLocation", "locationForDisplay", "latitude") or ""
        )
        east = float(
            dom_text(facility, "facilityLocation", "locationForDisplay", "longitude") or ""
        )
        if abs(north) <= 90 and abs(east) <= 180:
            lat, lon = north, east
        else:
            lon, lat = to_degrees.transform(east, north)
        expected[fid] = Expected(
            name=dom_text(facility, "parkingFacilityName", "values", "value"),
            capacity=capacity,
            free=free,
            occupied=occupied,
            status=expected_status(raw),
            status_raw=raw,
            time=utc(dom_text(node, "parkingFacilityStatusTime") or ""),
            lat=lat,
            lon=lon,
            refused=counts_refused(capacity, free, occupied),
        )
    return expected, len(facilities), len(status_records)


@pytest.fixture(scope="module")
def datex_schema() -> xmlschema.XMLSchema:
    return xmlschema.XMLSchema(gzip.decompress(XSD.read_bytes()).decode("utf-8"))


def aachen_by_xmlschema(schema: xmlschema.XMLSchema) -> tuple[dict[str, Expected], int, int]:
    """Every Aachen parking site from the XSD's own decoding, which validates the files
    (``to_dict`` raises on the first error)."""
    ns = {"d": NS}

    def publication(name: str, element: str) -> Any:
        decoded: Any = schema.to_dict(str(FEEDS / f"{name}.xml"), namespaces=ns)
        assert decoded["@xmlns:ns2"] == NS  # the prefix of the files' xsi:type values
        return decoded["d:payloadPublication"]["d:genericPublicationExtension"][element]

    table = publication("aachen-static", "d:parkingTablePublication")
    status = publication("aachen-realtime", "d:parkingStatusPublication")
    records = [r for t in table["d:parkingTable"] for r in t["d:parkingRecord"]]
    statuses = {s["d:parkingRecordReference"]["@id"]: s for s in status["d:parkingRecordStatus"]}
    expected = {}
    for record in records:
        assert record["@xsi:type"] == "ns2:UrbanParkingSite"
        site = statuses[record["@id"]]
        assert site["@xsi:type"] == "ns2:ParkingSiteStatus"
        occupancy = site["d:parkingOccupancy"]
        capacity = occupancy.get("d:parkingNumberOfSpacesOverride")
        if capacity is None:
            capacity = record.get("d:parkingNumberOfSpaces")
        free = occupancy.get("d:parkingNumberOfVacantSpaces")
        occupied = occupancy.get("d:parkingNumberOfOccupiedSpaces")
        raw = tuple(
            site[key]
            for key in ("d:parkingSiteStatus", "d:parkingSiteOpeningStatus")
            if key in site
        )
        point = record["d:parkingLocation"]["d:pointByCoordinates"]["d:pointCoordinates"]
        expected[record["@id"]] = Expected(
            name=record["d:parkingName"]["d:values"]["d:value"][0]["$"],
            capacity=capacity,
            free=free,
            occupied=occupied,
            status=expected_status(raw),
            status_raw=raw,
            time=utc(site["d:parkingStatusOriginTime"]),
            lat=point["d:latitude"],
            lon=point["d:longitude"],
            refused=counts_refused(capacity, free, occupied),
        )
    return expected, len(records), len(statuses)


def check_every_record(result: ImportResult, expected: dict[str, Expected]) -> None:
    records, refused = by_id(result), refusals(result)
    assert set(records) | set(refused) == set(expected)
    assert not set(records) & set(refused)
    for rid, want in expected.items():
        if want.refused:
            assert refused[rid].code is RefusalCode.INVALID_COUNTS, rid
            continue
        got = records[rid]
        assert (got.name, got.capacity, got.free, got.occupied) == (
            want.name,
            want.capacity,
            want.free,
            want.occupied,
        ), rid
        assert (got.status.value, got.status_raw, got.time) == (
            want.status,
            want.status_raw,
            want.time,
        ), rid
        assert got.time is not None and got.time.tzinfo is UTC, rid
        assert got.lat == pytest.approx(want.lat, abs=1e-9), rid
        assert got.lon == pytest.approx(want.lon, abs=1e-9), rid


def test_every_stuttgart_record_against_a_dom_reading(stuttgart: ImportResult) -> None:
    expected, n_table, n_status = stuttgart_by_dom()
    assert (n_table, n_status) == (49, 49)
    assert len(stuttgart.records) == 47 and len(stuttgart.refused) == 2
    assert sum(e.refused for e in expected.values()) == 2
    check_every_record(stuttgart, expected)


def test_every_aachen_record_against_the_xsd_decoding(
    aachen: ImportResult, datex_schema: xmlschema.XMLSchema
) -> None:
    expected, n_table, n_status = aachen_by_xmlschema(datex_schema)
    assert (n_table, n_status) == (17, 17)
    assert len(aachen.records) == 17 and aachen.refused == ()
    check_every_record(aachen, expected)


def test_the_stuttgart_status_element_count() -> None:
    """135 elements are named parkingFacilityStatus: 49 records and 86 status values."""
    realtime = minidom.parse(str(FEEDS / "stuttgart-realtime.xml"))
    every = realtime.getElementsByTagNameNS(NS, "parkingFacilityStatus")
    parents = [getattr(e.parentNode, "localName", None) for e in every]
    records = [p for p in parents if p == "parkingFacilityTableStatusPublication"]
    values = [p for p in parents if p == "parkingFacilityStatus"]
    assert len(values) == 86
    assert (len(every), len(records)) == (135, 49)


def test_stuttgart_positions_agree_with_the_one_given_in_degrees(
    stuttgart: ImportResult,
) -> None:
    """Neue Brücke is the one Stuttgart position in degrees; every converted position lies
    within 8 km of it (a wrong zone or swapped axes would put them hundreds of km away)."""
    anchor = by_id(stuttgart)["78241093"]
    assert (anchor.lat, anchor.lon) == (48.775013, 9.175955)
    lat0, lon0 = 48.775013, 9.175955
    for record in stuttgart.records:
        assert record.lat is not None and record.lon is not None
        north_m = (record.lat - lat0) * 111_200
        east_m = (record.lon - lon0) * 111_200 * math.cos(math.radians(lat0))
        assert math.hypot(north_m, east_m) < 8_000, record.id


def test_positions_in_metres_without_a_grid_are_left_out() -> None:
    result = import_carparks(FEEDS / "stuttgart-static.xml", FEEDS / "stuttgart-realtime.xml")
    records = by_id(result)
    kronprinz = records["12717375"]
    assert (kronprinz.lat, kronprinz.lon) == (None, None)
    assert kronprinz.notes == (
        "position (5402496.0, 512788.0) is not in degrees and no grid was given",
    )
    assert (records["78241093"].lat, records["78241093"].lon) == (48.775013, 9.175955)
    assert sum(r.lat is None for r in result.records) == 46  # 48 in metres, 2 refused


# --------------------------------------------------------------- whole-document refusals

BILLION_LAUGHS = b"""<?xml version="1.0"?>
<!DOCTYPE d2LogicalModel [
 <!ENTITY lol "lol">
 <!ENTITY lol1 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
 <!ENTITY lol2 "&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;">
 <!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
 <!ENTITY lol4 "&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;">
 <!ENTITY lol5 "&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;">
 <!ENTITY lol6 "&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;">
 <!ENTITY lol7 "&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;">
 <!ENTITY lol8 "&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;">
 <!ENTITY lol9 "&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;">
]>
<d2LogicalModel xmlns="http://datex2.eu/schema/2/2_0">&lol9;</d2LogicalModel>
"""
EXTERNAL_ENTITY = b"""<?xml version="1.0"?>
<!DOCTYPE d2LogicalModel [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>
<d2LogicalModel xmlns="http://datex2.eu/schema/2/2_0"><exchange>&xxe;</exchange></d2LogicalModel>
"""
EXTERNAL_DTD = b"""<?xml version="1.0"?>
<!DOCTYPE d2LogicalModel SYSTEM "http://127.0.0.1:9/datex.dtd">
<d2LogicalModel xmlns="http://datex2.eu/schema/2/2_0"/>
"""
PARAMETER_ENTITY = b"""<?xml version="1.0"?>
<!DOCTYPE d2LogicalModel [<!ENTITY % remote SYSTEM "http://127.0.0.1:9/x.dtd"> %remote;]>
<d2LogicalModel xmlns="http://datex2.eu/schema/2/2_0"/>
"""


@pytest.mark.timeout(10)
@pytest.mark.parametrize(
    "document",
    [BILLION_LAUGHS, EXTERNAL_ENTITY, EXTERNAL_DTD, PARAMETER_ENTITY],
    ids=["billion-laughs", "external-entity", "external-dtd", "parameter-entity"],
)
def test_dtds_and_entities_are_refused(document: bytes) -> None:
    started = time.monotonic()
    with pytest.raises(DatexError) as caught:
        read_publication(document)
    assert caught.value.reason == (
        "a DTD is not allowed (no entity expansion, no external entities)"
    )
    assert time.monotonic() - started < 1.0


@pytest.mark.parametrize(
    ("document", "reason"),
    [
        (b"", "empty document"),
        (b"  \n", "empty document"),
        (b"<d2LogicalModel><payloadPublication></d2LogicalModel>", "malformed or truncated"),
        (b"not xml at all", "malformed or truncated"),
        (b"<a/><b/>", "malformed or truncated"),
        (b"<a>&undefined;</a>", "malformed or truncated"),
        (b"<html><body/></html>", "not a DATEX II document: the root element is 'html'"),
        (
            b'<d2LogicalModel xmlns="http://datex2.eu/schema/3/d2Payload"/>',
            "not DATEX II 2.x: the root is in namespace 'http://datex2.eu/schema/3/d2Payload'",
        ),
        (b"<d2LogicalModel/>", "not DATEX II 2.x: the root is in namespace '(none)'"),
        (
            b'<d2LogicalModel xmlns="http://datex2.eu/schema/2/2_0"/>',
            "expected one payloadPublication, found 0",
        ),
    ],
)
def test_documents_that_are_not_datex_are_refused(document: bytes, reason: str) -> None:
    with pytest.raises(DatexError) as caught:
        read_publication(document)
    assert caught.value.reason.startswith(reason)


@pytest.mark.parametrize("name", ["aachen-static", "aachen-realtime", "stuttgart-static"])
@pytest.mark.parametrize("keep", [0.5, 0.98, -1])
def test_truncated_publications_are_refused(name: str, keep: float) -> None:
    data = feed(name)
    cut = data.rstrip()[:-1] if keep == -1 else data[: int(len(data) * keep)]
    with pytest.raises(DatexError) as caught:
        read_publication(cut)
    assert caught.value.reason.startswith("malformed or truncated XML: ")


def payload(inner: bytes, payload_type: bytes = b"GenericPublication") -> bytes:
    return (
        b'<d2LogicalModel xmlns="http://datex2.eu/schema/2/2_0" '
        b'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" modelBaseVersion="2">'
        b'<payloadPublication xsi:type="' + payload_type + b'" lang="de">'
        b"<publicationTime>2025-01-01T00:00:00Z</publicationTime>"
        + inner
        + b"</payloadPublication></d2LogicalModel>"
    )


@pytest.mark.parametrize(
    ("document", "reason"),
    [
        (
            payload(b"<genericPublicationExtension><situationPublication/>"
                    b"</genericPublicationExtension>"),
            "unknown publication: genericPublicationExtension holds situationPublication",
        ),
        (payload(b""), "unknown publication: genericPublicationExtension holds nothing"),
        (payload(b"", b"SituationPublication"), "unknown publication: payloadPublication type"),
        (payload(b"", b"other:GenericPublication"), "payloadPublication type 'GenericPublication'"
         " is not a DATEX II 2.x type"),
        (
            payload(b"<genericPublicationExtension><parkingTablePublication/>"
                    b"<parkingStatusPublication/></genericPublicationExtension>"),
            "more than one parking publication",
        ),
        (
            payload(b"<genericPublicationExtension><parkingTablePublication/>"
                    b"</genericPublicationExtension>").replace(b"00:00:00Z", b"00:00:00"),
            "publicationTime: time '2025-01-01T00:00:00' has no UTC offset",
        ),
    ],
)  # fmt: skip
def test_unknown_publications_are_refused(document: bytes, reason: str) -> None:
    with pytest.raises(DatexError) as caught:
        read_publication(document)
    assert caught.value.reason.startswith(reason)


def test_a_publication_given_as_the_payload_type_is_read() -> None:
    table = payload(
        b"<parkingTable><parkingRecord id='S1' version='1' xsi:type='UrbanParkingSite'>"
        b"<parkingName><values><value lang='en'> </value><value lang='de'>\n S\xc3\xbcd </value>"
        b"</values></parkingName>"
        b"<parkingNumberOfSpaces>50</parkingNumberOfSpaces></parkingRecord></parkingTable>",
        b"ParkingTablePublication",
    )
    status = payload(
        b"<parkingRecordStatus xsi:type='ParkingSiteStatus'>"
        b"<parkingRecordReference id='S1' targetClass='ParkingRecord' version='1'/>"
        b"<parkingStatusOriginTime>2025-01-01T10:00:00+01:00</parkingStatusOriginTime>"
        b"<parkingOccupancy><parkingNumberOfVacantSpaces>20</parkingNumberOfVacantSpaces>"
        b"</parkingOccupancy><parkingSiteStatus>almostFull</parkingSiteStatus>"
        b"</parkingRecordStatus>",
        b"ParkingStatusPublication",
    )
    result = import_carparks(table, status)
    assert result.kind is PublicationKind.PARKING_TABLE and result.refused == ()
    assert result.records == (
        CarParkRecord(
            id="S1",
            name="Süd",
            capacity=50,
            free=20,
            occupied=30,
            status=CarParkStatus.ALMOST_FULL,
            lat=None,
            lon=None,
            time=datetime(2025, 1, 1, 9, 0, tzinfo=UTC),
            status_raw=("almostFull",),
            notes=("occupied = capacity - free",),
        ),
    )


def test_a_table_and_a_status_must_pair() -> None:
    with pytest.raises(DatexError, match="not a table publication"):
        import_carparks(feed("aachen-realtime"), feed("aachen-static"))
    with pytest.raises(DatexError, match="not a status publication"):
        import_carparks(feed("aachen-static"), feed("stuttgart-static"))
    with pytest.raises(DatexError) as caught:
        import_carparks(feed("stuttgart-static"), feed("aachen-realtime"))
    assert caught.value.reason == (
        "a parkingStatusPublication does not describe the records of a "
        "parkingFacilityTablePublication"
    )


def test_unreadable_and_oversized_input_is_refused(tmp_path: Path) -> None:
    with pytest.raises(DatexError, match="cannot read"):
        read_publication(tmp_path / "missing.xml")
    with pytest.raises(DatexError, match="cannot read"):
        read_publication(tmp_path)
    with pytest.raises(DatexError, match="document larger than 1000 bytes"):
        read_publication(feed("aachen-static"), max_bytes=1000)
    assert read_publication(feed("aachen-static"), max_bytes=22264).kind.is_table


def test_an_unknown_grid_is_refused() -> None:
    with pytest.raises(DatexError, match="unknown grid 'EPSG:0'"):
        import_carparks(feed("stuttgart-static"), feed("stuttgart-realtime"), grid="EPSG:0")


# ------------------------------------------------------------------- record refusals


def edit_record(document: bytes, marker: str, boundary: str, old: str, new: str) -> bytes:
    """Replace the first ``old`` after ``marker`` and before the next ``boundary``."""
    text = document.decode("utf-8")
    assert text.count(marker) == 1, marker
    start = text.index(marker)
    end = text.find(boundary, start + len(marker))
    at = text.index(old, start, len(text) if end == -1 else end)
    return (text[:at] + new + text[at + len(old) :]).encode("utf-8")


def status_edit(document: bytes, rid: str, old: str, new: str) -> bytes:
    """Edit the Aachen status record of ``rid``."""
    reference = "parkingRecordReference id="
    return edit_record(document, f'{reference}"{rid}"', reference, old, new)


def table_edit(document: bytes, rid: str, old: str, new: str) -> bytes:
    """Edit the Aachen table record of ``rid``."""
    record = "<ns2:parkingRecord id="
    return edit_record(document, f'{record}"{rid}"', record, old, new)


def facility_status_edit(document: bytes, rid: str, old: str, new: str) -> bytes:
    """Edit the Stuttgart status record of ``rid``."""
    reference = "parkingFacilityReference id="
    return edit_record(document, f'{reference}"{rid}"', reference, old, new)


def test_bad_records_are_refused_alone(aachen: ImportResult) -> None:
    status = feed("aachen-realtime")
    vacant = "<ns2:parkingNumberOfVacantSpaces>{}</ns2:parkingNumberOfVacantSpaces>"
    status = status_edit(status, "P2", vacant.format(291), vacant.format(-5))
    status = status_edit(status, "P3", vacant.format(143), vacant.format(150))  # 150 + 43 > 186
    status = status_edit(status, "P6", ">375<", ">3x5<")
    status = status_edit(status, "P7", "19:07:35.481Z", "19:07:35.481")
    status = status_edit(status, "P8", ">600<", ">-1<")  # the capacity override
    status = status_edit(status, "P9", ">74<", ">100001<")
    result = import_carparks(feed("aachen-static"), status)
    refused = refusals(result)
    assert {rid: r.code for rid, r in refused.items()} == {
        "P2": RefusalCode.INVALID_COUNTS,
        "P3": RefusalCode.INVALID_COUNTS,
        "P6": RefusalCode.BAD_VALUE,
        "P7": RefusalCode.BAD_VALUE,
        "P8": RefusalCode.INVALID_COUNTS,
        "P9": RefusalCode.INVALID_COUNTS,
    }
    assert refused["P2"].reason == "free -5 is outside 0..100000"
    assert refused["P3"].reason == "free 150 and occupied 43 exceed the capacity 186"
    assert refused["P6"].reason == "status: parkingNumberOfOccupiedSpaces '3x5' is not an integer"
    assert refused["P7"].reason == "status: time '2025-02-07T19:07:35.481' has no UTC offset"
    assert refused["P8"].reason == "capacity -1 is outside 0..100000"
    assert refused["P9"].reason == "free 100001 is outside 0..100000"
    untouched = tuple(r for r in aachen.records if r.id not in refused)
    assert len(untouched) == 11 and result.records == untouched


def test_free_above_capacity_is_refused_in_a_facility_status(stuttgart: ImportResult) -> None:
    status = feed("stuttgart-realtime")
    status = facility_status_edit(status, "12717375", ">528<", ">565<")
    status = facility_status_edit(status, "12717375", ">36<", ">0<")
    result = import_carparks(feed("stuttgart-static"), status, grid=GRID)
    refused = refusals(result)
    assert refused["12717375"] == Refusal(
        "12717375", RefusalCode.INVALID_COUNTS, "free 565 and occupied 0 exceed the capacity 564"
    )
    assert result.records == tuple(r for r in stuttgart.records if r.id != "12717375")


def test_a_missing_count_is_derived_only_from_a_known_capacity(aachen: ImportResult) -> None:
    status = feed("aachen-realtime")
    occupied = "<ns2:parkingNumberOfOccupiedSpaces>{}</ns2:parkingNumberOfOccupiedSpaces>"
    vacant = "<ns2:parkingNumberOfVacantSpaces>{}</ns2:parkingNumberOfVacantSpaces>"
    override = "<ns2:parkingNumberOfSpacesOverride>{}</ns2:parkingNumberOfSpacesOverride>"
    status = status_edit(status, "P1", occupied.format(148), "")
    status = status_edit(status, "P2", vacant.format(291), "")
    status = status_edit(status, "P17", override.format(480), "")  # no capacity in the table
    status = status_edit(status, "P17", occupied.format(51), "")
    records = by_id(import_carparks(feed("aachen-static"), status))
    before = by_id(aachen)
    assert records["P1"] == replace(before["P1"], notes=("occupied = capacity - free",))
    assert records["P2"] == replace(before["P2"], notes=("free = capacity - occupied",))
    assert (records["P17"].capacity, records["P17"].free, records["P17"].occupied) == (
        None,
        429,
        None,
    )
    assert records["P17"].notes == ()


def test_ids_that_do_not_match_are_refused(aachen: ImportResult) -> None:
    status = status_edit(feed("aachen-realtime"), "P1", 'id="P1"', 'id="P99"')
    result = import_carparks(feed("aachen-static"), status)
    refused = refusals(result)
    assert refused == {
        "P99": Refusal(
            "P99",
            RefusalCode.UNKNOWN_RECORD,
            "status for id 'P99', which is not in the table publication",
        )
    }
    alone = by_id(result)["P1"]
    assert (alone.free, alone.occupied, alone.status, alone.time) == (
        None,
        None,
        CarParkStatus.UNKNOWN,
        None,
    )
    assert (alone.name, alone.capacity, alone.notes) == (
        "P01-Eurogress",
        560,
        ("no status record",),
    )


def test_missing_and_duplicate_ids_are_refused() -> None:
    static = feed("aachen-static").decode()
    start = static.index('<ns2:parkingRecord id="P1"')
    end = static.index("</ns2:parkingRecord>", start) + len("</ns2:parkingRecord>")
    p1 = static[start:end]
    doubled = static[:end] + p1 + static[end:]
    result = import_carparks(doubled.encode(), feed("aachen-realtime"))
    assert refusals(result)["P1"].code is RefusalCode.DUPLICATE_ID
    assert len(result.records) == 16

    anonymous = static.replace('<ns2:parkingRecord id="P2" ', "<ns2:parkingRecord ", 1)
    result = import_carparks(anonymous.encode(), feed("aachen-realtime"))
    refused = refusals(result)
    assert refused[None] == Refusal(None, RefusalCode.MISSING_ID, "table record 2 has no id")
    assert refused["P2"].code is RefusalCode.UNKNOWN_RECORD  # its status has no table record
    assert len(result.records) == 16


@pytest.mark.parametrize(
    ("record_type", "reason"),
    [
        ('xsi:type="ns2:GroupOfParkingSites"', "table: xsi:type 'GroupOfParkingSites' is not one"),
        ('xsi:type="UrbanParkingSite"', "table: xsi:type 'UrbanParkingSite' is in no namespace"),
        (
            'xmlns:o="urn:other" xsi:type="o:UrbanParkingSite"',
            "table: xsi:type 'UrbanParkingSite' is of namespace 'urn:other'",
        ),
        (
            'xsi:type="nope:UrbanParkingSite"',
            "table: xsi:type 'UrbanParkingSite' has an undeclared",
        ),
        ("", "table: no xsi:type"),
    ],
)
def test_records_that_are_not_a_parking_site_are_refused(record_type: str, reason: str) -> None:
    """``xsi:type`` is a QName: its prefix is resolved where it appears, not compared."""
    static = feed("aachen-static").decode()
    marker = '<ns2:parkingRecord id="P2" version="784947584" xsi:type="ns2:UrbanParkingSite">'
    assert static.count(marker) == 1
    changed = static.replace(
        marker, f'<ns2:parkingRecord id="P2" version="784947584" {record_type}>'.replace("  ", " ")
    )
    result = import_carparks(changed.encode(), feed("aachen-realtime"))
    refused = refusals(result)
    assert refused["P2"].code is RefusalCode.NOT_A_CAR_PARK
    assert refused["P2"].reason.startswith(reason)
    assert len(result.records) == 16


@pytest.mark.parametrize("prefix", ["d2", ""])
def test_the_namespace_prefix_does_not_matter(prefix: str, aachen: ImportResult) -> None:
    """The same documents with another prefix, or none (an unprefixed ``xsi:type`` is then
    in the default namespace), read the same."""

    def reprefix(document: bytes) -> bytes:
        text = document.decode()
        if prefix:
            text = text.replace("ns2:", f"{prefix}:").replace("xmlns:ns2=", f"xmlns:{prefix}=")
        else:
            text = text.replace("ns2:", "").replace("xmlns:ns2=", "xmlns=")
        assert "ns2" not in text
        return text.encode()

    result = import_carparks(reprefix(feed("aachen-static")), reprefix(feed("aachen-realtime")))
    assert result == aachen


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("2025-02-07T19:05:34.176Z", "2025-02-07T19:05:34.176+00:00"),
        ("2023-10-07T03:45:31.582+02:00", "2023-10-07T01:45:31.582+00:00"),
        ("2023-10-06T22:15:00-05:30", "2023-10-07T03:45:00+00:00"),
        ("2024-12-31T24:00:00Z", "2025-01-01T00:00:00+00:00"),
        ("2025-01-01T00:00:00.123456789Z", "2025-01-01T00:00:00.123456+00:00"),
        (" 2025-01-01T00:00:00Z\n", "2025-01-01T00:00:00+00:00"),
    ],
)
def test_status_times_become_utc(text: str, expected: str) -> None:
    status = status_edit(feed("aachen-realtime"), "P1", "2025-02-07T19:05:34.176Z", text)
    record = by_id(import_carparks(feed("aachen-static"), status))["P1"]
    assert record.time == datetime.fromisoformat(expected)
    assert record.time is not None and record.time.tzinfo is UTC


@pytest.mark.parametrize(
    "text", ["2025-02-07 19:05:34Z", "2025-02-30T10:00:00Z", "2025-02-07T25:00:00Z", "yesterday"]
)
def test_bad_times_refuse_their_record(text: str) -> None:
    status = status_edit(feed("aachen-realtime"), "P1", "2025-02-07T19:05:34.176Z", text)
    result = import_carparks(feed("aachen-static"), status)
    assert refusals(result)["P1"].code is RefusalCode.BAD_VALUE
    assert len(result.records) == 16


@pytest.mark.parametrize("text", ["50,775692", "1e999", "NaN", "INF", ""])
def test_a_bad_coordinate_refuses_its_record(text: str) -> None:
    static = table_edit(feed("aachen-static"), "P3", "50.775692", text)
    result = import_carparks(static, feed("aachen-realtime"))
    if not text:  # no latitude: no position, nothing refused
        assert (by_id(result)["P3"].lat, by_id(result)["P3"].lon) == (None, None)
        return
    assert refusals(result)["P3"] == Refusal(
        "P3", RefusalCode.BAD_VALUE, f"table: latitude {text!r} is not a finite number"
    )


@pytest.mark.parametrize(
    ("raw", "status"),
    [
        ((), CarParkStatus.UNKNOWN),
        (("statusUnknown",), CarParkStatus.UNKNOWN),
        (("other", "unknown"), CarParkStatus.UNKNOWN),
        (("open",), CarParkStatus.OPEN),
        (("open", "spacesAvailable"), CarParkStatus.SPACES_AVAILABLE),
        (("almostFull", "open"), CarParkStatus.ALMOST_FULL),
        (("spacesAvailable", "fullAtEntrance"), CarParkStatus.FULL),
        (("full", "closedAbnormal"), CarParkStatus.CLOSED),
    ],
)
def test_status_precedence(raw: tuple[str, ...], status: CarParkStatus) -> None:
    assert normalise_status(raw) is status
    assert expected_status(raw) == status.value


# ---------------------------------------------------------------------------- fetch


class FakeHTTP(urllib.request.HTTPHandler):
    """Answers http:// requests from a table of (status, headers, body) by URL."""

    def __init__(self, routes: dict[str, tuple[int, str, Any]]) -> None:
        super().__init__()
        self.routes = routes
        self.timeouts: list[float | None] = []

    def http_open(self, req: urllib.request.Request) -> Any:
        self.timeouts.append(req.timeout)  # type: ignore[attr-defined]
        code, headers, body = self.routes[req.full_url]
        message = http.client.parse_headers(io.BytesIO(headers.encode() + b"\r\n"))
        stream = io.BytesIO(body) if isinstance(body, bytes) else body
        response = urllib.response.addinfourl(stream, message, req.full_url, code)
        response.msg = http.client.responses[code]  # type: ignore[attr-defined]
        return response


class SlowBody(io.RawIOBase):
    """A body that gives a chunk every 50 ms, forever."""

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        time.sleep(0.05)
        buffer[:1024] = b"x" * 1024
        return 1024


def test_fetch_reads_a_publication() -> None:
    body = feed("aachen-realtime")
    handler = FakeHTTP({"http://feeds.test/a.xml": (200, "Content-Type: text/xml\r\n", body)})
    data = fetch("http://feeds.test/a.xml", 2.5, handlers=[handler])
    assert data == body and handler.timeouts == [2.5]
    assert read_publication(data).kind is PublicationKind.PARKING_STATUS


@pytest.mark.parametrize(
    ("route", "reason"),
    [
        ((500, "", b"oops"), "HTTP 500 Internal Server Error"),
        ((404, "", b""), "HTTP 404 Not Found"),
        ((200, "", b"x" * 5000), "more than 4096 bytes"),
        ((200, "Content-Length: 99999\r\n", b"x"), "99999 bytes announced, more than 4096"),
        ((200, "Content-Encoding: gzip\r\n", b"x"), "unsupported Content-Encoding 'gzip'"),
        ((302, "Location: ftp://feeds.test/x.xml\r\n", b""), "HTTP 302 redirect to a non-HTTP URL"),
        ((200, "", SlowBody()), "not read within 0.12 s"),
    ],
)
def test_fetch_refuses(route: tuple[int, str, Any], reason: str) -> None:
    url = "http://feeds.test/x.xml"
    with pytest.raises(DatexError) as caught:
        fetch(url, 0.12, max_bytes=4096, handlers=[FakeHTTP({url: route})])
    assert caught.value.reason == f"{url}: {reason}"


@pytest.mark.parametrize("url", ["file:///etc/passwd", "ftp://example.test/x", "data:,x", "x"])
def test_fetch_takes_http_urls_only(url: str) -> None:
    with pytest.raises(DatexError, match="only http and https URLs are fetched"):
        fetch(url, 1.0)


# ------------------------------------------------------------------------------ CLI


def cli(*args: str | Path) -> Any:
    return runner.invoke(carparks_app, ["import-datex", *map(str, args)])


def test_cli_json_lines(aachen: ImportResult) -> None:
    result = cli(FEEDS / "aachen-static.xml", FEEDS / "aachen-realtime.xml", "--json")
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert lines == [record_json(r) for r in aachen.records]
    assert lines[0] == {
        "id": "P1",
        "name": "P01-Eurogress",
        "capacity": 560,
        "free": 412,
        "occupied": 148,
        "status": "spaces_available",
        "lat": 50.780552,
        "lon": 6.0927987,
        "time": "2025-02-07T19:05:34.176000Z",
    }
    assert "refused" not in result.stderr
    assert "note P10: capacity 319 from the status (table: 345)" in result.stderr


def test_parkwise_carparks_is_the_same_command(aachen: ImportResult) -> None:
    from services.cli import app

    args = ["carparks", "import-datex", str(FEEDS / "aachen-static.xml")]
    result = runner.invoke(app, [*args, str(FEEDS / "aachen-realtime.xml"), "--json"])
    assert result.exit_code == 0, result.output
    ids = [json.loads(line)["id"] for line in result.stdout.splitlines()]
    assert ids == [r.id for r in aachen.records] and len(ids) == 17


def test_cli_reports_refusals_on_stderr(stuttgart: ImportResult) -> None:
    result = cli(
        FEEDS / "stuttgart-static.xml", FEEDS / "stuttgart-realtime.xml", "--json", "--grid", GRID
    )
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(lines) == 47 and lines == [record_json(r) for r in stuttgart.records]
    refused = [line for line in result.stderr.splitlines() if line.startswith("refused")]
    assert refused == [
        "refused 12717253: invalid_counts: free 457 and occupied 25 exceed the capacity 427",
        "refused 12718764: invalid_counts: free 1022 and occupied 152 exceed the capacity 1104",
    ]
    assert all(re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z", x["time"]) for x in lines)


def test_cli_table() -> None:
    result = cli(FEEDS / "aachen-static.xml", FEEDS / "aachen-realtime.xml")
    assert result.exit_code == 0, result.output
    assert "parkingTablePublication: 17 car parks, 0 refused" in result.stdout
    assert "P1 " in result.stdout and "spaces_available" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("missing.xml", FEEDS / "aachen-realtime.xml"), "refused: STATIC missing.xml: cannot"),
        ((FEEDS / "aachen-static.xml", "broken"), "malformed or truncated XML"),
        ((FEEDS / "aachen-realtime.xml", FEEDS / "aachen-static.xml"), "not a table publication"),
        (
            (FEEDS / "stuttgart-static.xml", FEEDS / "stuttgart-realtime.xml", "--grid", "EPSG:0"),
            "unknown grid 'EPSG:0'",
        ),
    ],
)
def test_cli_exits_2_on_unreadable_input(
    args: tuple[str | Path, ...], message: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "broken").write_bytes(feed("aachen-realtime")[:5000])
    result = cli(*args)
    assert result.exit_code == 2
    assert message in result.stderr
    assert result.stdout == ""
