"""The NGSI-LD and DATEX II endpoints, validated against the published schemas."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.api.conftest import SITE, stack
from tests.api.test_rest import _occupy_all_but
from tests.api.test_standards import datex, errors

pytestmark = pytest.mark.anyio


async def test_ngsi_ld_entities_over_http(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        c, op = s.client, s.operator
        await _occupy_all_but(s, {"S03", "S07"})
        await c.post("/api/v1/spots/A01/close", headers=op)
        r = await c.get("/ngsi-ld/v1/entities", params={"options": "keyValues"}, headers=op)
        assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
        assert "Link" in r.headers  # plain JSON: the context goes in a Link header
        entities = r.json()
        assert int(r.headers["NGSILD-Results-Count"]) == len(entities) == 1 + 2 + 20
        for e in entities:
            assert errors(e["type"], e) == [], e
        by_type: dict[str, list[dict]] = {}
        for e in entities:
            by_type.setdefault(e["type"], []).append(e)
        status = {e["id"].rsplit(":", 1)[1]: e["status"] for e in by_type["ParkingSpot"]}
        assert status["A01"] == "closed" and status["A03"] == status["A07"] == "free"
        assert sum(g["availableSpotNumber"] for g in by_type["ParkingGroup"]) == 2
        (site,) = by_type["OffStreetParking"]
        assert site["availableSpotNumber"] == 2 and site["totalSpotNumber"] == 20
        # the site's status is the parking service's (its thresholds and hysteresis)
        summary = (await c.get(f"/api/v1/sites/{SITE.id}", headers=op)).json()
        assert summary["status"] == "almostFull" and site["status"] == [summary["status"]]
        # normalized, with the @context in the body
        ld = await c.get(
            "/ngsi-ld/v1/entities",
            params={"type": "ParkingSpot"},
            headers={**op, "Accept": "application/ld+json"},
        )
        assert ld.headers["content-type"].startswith("application/ld+json")
        spots = ld.json()
        assert len(spots) == 20 and all("@context" in e for e in spots)
        a01 = next(e for e in spots if e["id"].endswith(":A01"))
        assert a01["status"]["type"] == "Property" and a01["status"]["value"] == "closed"
        assert "observedAt" in a01["status"] and a01["location"]["type"] == "GeoProperty"
        one = await c.get(f"/ngsi-ld/v1/entities/{a01['id']}", headers=op)
        assert one.status_code == 200 and one.json()["id"] == a01["id"]
        missing = await c.get(
            f"/ngsi-ld/v1/entities/urn:ngsi-ld:ParkingSpot:{SITE.id}:ZZ", headers=op
        )
        assert missing.status_code == 404 and missing.json()["type"].endswith("ResourceNotFound")
        bad = await c.get("/ngsi-ld/v1/entities", headers={**op, "Accept": "text/html"})
        assert bad.status_code == 406
        page = await c.get("/ngsi-ld/v1/entities", params={"limit": 5, "offset": 20}, headers=op)
        assert len(page.json()) == 3


async def test_datex_parking_status_validates_against_the_xsd(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        await _occupy_all_but(s, {"S03", "S07", "S15"})
        r = await s.client.get("/api/v1/datex/parking-status", headers=s.operator)
        assert r.status_code == 200 and r.headers["content-type"].startswith("application/xml")
        schema = datex()
        schema.validate(r.content)  # raises on any violation
        doc = schema.to_dict(r.content)
        text = r.text
        assert text.count("parkingRecordStatus") >= 2
        assert "<parkingNumberOfVacantSpaces>" in text and doc is not None
        vacant = sum(
            int(part.split("</parkingNumberOfVacantSpaces>")[0])
            for part in text.split("<parkingNumberOfVacantSpaces>")[1:]
        )
        assert vacant == 3


async def test_ngsi_ld_count_types_and_unsupported_parameters(tmp_path: Path) -> None:
    """What an NGSI-LD client asks first: a count with ``limit=0``, the types, a query by
    ``q``; a parameter the API does not implement is refused with its name, never ignored."""
    async with stack(tmp_path) as s:
        c, op = s.client, s.operator
        count = await c.get(
            "/ngsi-ld/v1/entities",
            params={"type": "ParkingSpot", "limit": 0, "count": "true"},
            headers=op,
        )
        assert count.status_code == 200, count.text
        assert count.json() == [] and count.headers["NGSILD-Results-Count"] == "20"
        # limit=0 asks only for the count: without count=true it is a bad request
        no_count = await c.get("/ngsi-ld/v1/entities", params={"limit": 0}, headers=op)
        assert no_count.status_code == 400
        assert no_count.json()["type"].endswith("BadRequestData")
        for name, value in (
            ("georel", "near;maxDistance==100"),
            ("attrs", "status"),
            ("colour", "red"),
        ):
            r = await c.get(
                "/ngsi-ld/v1/entities", params={"type": "ParkingSpot", name: value}, headers=op
            )
            assert r.status_code == 400, (name, r.text)
            body = r.json()
            assert body["type"].endswith("BadRequestData") and name in body["detail"], body
        # q: the free spots are the ones with status "free", and a q it cannot read is refused
        await _occupy_all_but(s, {"S03", "S07"})
        free = await c.get(
            "/ngsi-ld/v1/entities",
            params={"type": "ParkingSpot", "q": 'status=="free"', "count": "true"},
            headers=op,
        )
        assert free.status_code == 200, free.text
        assert sorted(e["id"].rsplit(":", 1)[1] for e in free.json()) == ["A03", "A07"]
        assert free.headers["NGSILD-Results-Count"] == "2"
        either = await c.get(
            "/ngsi-ld/v1/entities",
            params={"q": 'status=="free"|availableSpotNumber>=2', "options": "keyValues"},
            headers=op,
        )
        got = {(e["type"], e["id"].rsplit(":", 1)[1]) for e in either.json()}
        assert ("ParkingSpot", "A03") in got and ("OffStreetParking", SITE.id) in got
        assert all(t != "ParkingSpot" or i in ("A03", "A07") for t, i in got)
        for unread in ('status~="f.*"', "((status))", 'status<"a","b"'):
            bad_q = await c.get("/ngsi-ld/v1/entities", params={"q": unread}, headers=op)
            assert bad_q.status_code == 400 and "q:" in bad_q.json()["detail"], unread
        types = await c.get("/ngsi-ld/v1/types", headers=op)
        assert types.status_code == 200, types.text
        listed = types.json()
        assert listed["type"] == "EntityTypeList"
        assert sorted(listed["typeList"]) == ["OffStreetParking", "ParkingGroup", "ParkingSpot"]
        assert (await c.get("/ngsi-ld/v1/types")).status_code == 401  # operators only
