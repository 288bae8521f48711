"""The site model: loading, refusing bad files with the feature and field named, the frame."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.site import LocalFrame, SiteError, load_site, parse_site

ROOT = Path(__file__).resolve().parents[2]
UAB = ROOT / "deploy" / "sites" / "uab-campus.geojson"


@pytest.fixture
def uab_doc() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(UAB.read_text())
    return doc


def test_uab_campus_is_the_field_layout() -> None:
    site = load_site(UAB)
    assert site.id == "uab-campus"
    assert len(site.sensors) == 20
    xy = site.sensor_xy
    assert np.ptp(xy[:, 0]) <= 80.0 and np.ptp(xy[:, 1]) <= 70.0
    r1 = site.road("R1")
    assert r1.length_m == pytest.approx(np.hypot(80, 70), abs=0.05)
    assert {z.id for z in site.zones} == {"Z1", "Z2"}
    assert len(site.panels) == 1 and site.panels[0].zones[0].zone == "Z1"
    assert site.channel.p0_dbm == -40.0 and site.channel.gamma == 2.7
    assert site.sensor_index["S01"] == 0


def _break(doc: dict[str, Any], i: int, key: str, value: Any) -> dict[str, Any]:
    bad = copy.deepcopy(doc)
    bad["features"][i]["properties"][key] = value
    return bad


def _index(doc: dict[str, Any], kind: str) -> int:
    return next(i for i, f in enumerate(doc["features"]) if f["properties"]["kind"] == kind)


@pytest.mark.parametrize(
    ("kind", "key", "value", "expect"),
    [
        ("sensor", "zone", "Z9", r"sensor S01\): properties.zone: unknown zone 'Z9'"),
        ("sensor", "p0_dbm", "loud", r"sensor S01\): properties.p0_dbm"),
        ("sensor", "kind", "lamp", r"properties.kind: one of"),
        ("road", "oneway", "sometimes", r"road R1\): properties.oneway"),
        (
            "panel",
            "zones",
            [{"zone": "Z1", "arrow": "up"}],
            r"panel P1\): properties.zones.0.arrow",
        ),
        ("sensor", "colour", "red", r"sensor S01\): properties.colour: Extra inputs"),
    ],
)
def test_bad_feature_is_named_with_its_field(
    uab_doc: dict[str, Any], kind: str, key: str, value: Any, expect: str
) -> None:
    with pytest.raises(SiteError, match=expect):
        parse_site(_break(uab_doc, _index(uab_doc, kind), key, value))


def test_bad_geometry_and_header_are_named(uab_doc: dict[str, Any]) -> None:
    bad = copy.deepcopy(uab_doc)
    i = _index(bad, "road")
    bad["features"][i]["geometry"] = {"type": "Point", "coordinates": [2.1, 41.5]}
    with pytest.raises(SiteError, match=r"feature \d+ \(road R1\): geometry.type"):
        parse_site(bad)
    bad = copy.deepcopy(uab_doc)
    bad["site"]["channel"]["gamma"] = -1
    with pytest.raises(SiteError, match=r"site.channel.gamma"):
        parse_site(bad)
    bad = copy.deepcopy(uab_doc)
    bad["features"].append(copy.deepcopy(bad["features"][_index(bad, "sensor")]))
    with pytest.raises(SiteError, match="duplicate sensor id 'S01'"):
        parse_site(bad)


def test_missing_and_unparsable_files(tmp_path: Path) -> None:
    with pytest.raises(SiteError, match="no such site file"):
        load_site(tmp_path / "nope.geojson")
    p = tmp_path / "bad.geojson"
    p.write_text("{not json")
    with pytest.raises(SiteError, match="not valid JSON"):
        load_site(p)


@given(st.floats(-2000, 2000), st.floats(-2000, 2000))
def test_local_frame_round_trip(x: float, y: float) -> None:
    frame = LocalFrame(41.50085, 2.10995)
    lat, lon = frame.to_wgs84(x, y)
    x2, y2 = frame.to_local(lon, lat)
    # PROJ's aeqd snaps points within about 1 mm of the origin onto it; elsewhere ~1e-9 m.
    assert abs(float(x2) - x) < 1e-3 and abs(float(y2) - y) < 1e-3


def test_local_frame_is_east_north_metres() -> None:
    frame = LocalFrame(41.5, 2.1)
    lat, lon = frame.to_wgs84(0.0, 111.0)
    assert float(lat) == pytest.approx(41.5 + 111.0 / 111_080, abs=2e-5)
    assert float(lon) == pytest.approx(2.1, abs=1e-12)
    lat, lon = frame.to_wgs84(100.0, 0.0)
    assert float(lon) > 2.1 and float(lat) == pytest.approx(41.5, abs=1e-6)
