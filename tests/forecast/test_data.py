"""Reading META.csv and FREE.csv (plain and gzip) into arrays, and refusing broken files."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from services.forecast.data import (
    CarparkData,
    ForecastDataError,
    format_utc,
    load_carparks,
    parse_utc,
    write_carparks,
)
from tests.forecast.conftest import carparks

META = 'place_id,name,capacity,lat,lon\na,Alpha,10,51.0,13.7\nb,"Beta, west",5,,\n'
FREE = "slot_utc,a,b\n2026-01-05T00:00Z,3,\n2026-01-05T00:15Z,,5\n2026-01-05T00:30Z,4,0\n"


def _files(
    tmp_path: Path, meta: str = META, free: str = FREE, gz: bool = False
) -> tuple[Path, Path]:
    meta_path = tmp_path / "meta.csv"
    meta_path.write_text(meta)
    free_path = tmp_path / ("free.csv.gz" if gz else "free.csv")
    free_path.write_bytes(gzip.compress(free.encode()) if gz else free.encode())
    return meta_path, free_path


@pytest.mark.parametrize("gz", [False, True])
def test_loads_plain_and_gzip(tmp_path: Path, gz: bool) -> None:
    data = load_carparks(*_files(tmp_path, gz=gz))
    assert data.place_ids == ("a", "b")
    assert data.names == ("Alpha", "Beta, west")
    assert data.capacity.tolist() == [10.0, 5.0]
    assert data.step_s == 900
    assert [format_utc(t) for t in data.slots] == [
        "2026-01-05T00:00Z",
        "2026-01-05T00:15Z",
        "2026-01-05T00:30Z",
    ]
    np.testing.assert_array_equal(data.free, [[3, np.nan], [np.nan, 5], [4, 0]])


def test_places_are_chosen_and_ordered(tmp_path: Path) -> None:
    data = load_carparks(*_files(tmp_path), places=["b", "a"])
    assert data.place_ids == ("b", "a")
    assert data.capacity.tolist() == [5.0, 10.0]
    np.testing.assert_array_equal(data.free[:, 0], [np.nan, 5, 0])


@pytest.mark.parametrize(
    ("meta", "free", "message"),
    [
        ("id,name\n", FREE, "header"),
        (META, "time,a,b\n2026-01-05T00:00Z,1,1\n", "slot_utc"),
        (META, "slot_utc,a,b\n2026-01-05T00:00Z,1,1\n2026-01-05T00:15Z,1\n", "fields"),
        (
            META,
            "slot_utc,a,b\n2026-01-05T00:00Z,1,1\n2026-01-05T00:45Z,1,1\n2026-01-05T01:00Z,1,1\n",
            "regular",
        ),
        (META, "slot_utc,a,b\n2026-01-05T00:00Z,1,-2\n2026-01-05T00:15Z,1,1\n", "negative"),
        (META, "slot_utc,a,b\n2026-01-05T00:00Z,1,x\n2026-01-05T00:15Z,1,1\n", "number"),
        (META, "slot_utc,a,c\n2026-01-05T00:00Z,1,1\n2026-01-05T00:15Z,1,1\n", "META row"),
        ("place_id,name,capacity,lat,lon\na,A,0,,\n", FREE, "capacity"),
        (META, "slot_utc,a,b\n2026-01-05T00:00+01:00,1,1\n2026-01-05T00:15+01:00,1,1\n", "UTC"),
    ],
)
def test_broken_files_are_refused(tmp_path: Path, meta: str, free: str, message: str) -> None:
    with pytest.raises(ForecastDataError, match=message):
        load_carparks(*_files(tmp_path, meta, free))


def test_write_then_load_is_identity(tmp_path: Path) -> None:
    free = np.array([[1, np.nan], [2, 3.5], [np.nan, 0]])
    data = carparks(free, [10, 5])
    for name in ("free.csv", "free.csv.gz"):
        write_carparks(data, tmp_path / "meta.csv", tmp_path / name)
        back = load_carparks(tmp_path / "meta.csv", tmp_path / name)
        np.testing.assert_array_equal(back.free, data.free)
        np.testing.assert_array_equal(back.slots, data.slots)
        assert back.place_ids == data.place_ids


def test_utc_times() -> None:
    assert parse_utc("2026-04-06T00:15Z") == np.datetime64("2026-04-06T00:15:00")
    assert parse_utc("2026-04-06T00:15+00:00") == parse_utc("2026-04-06T00:15")
    assert format_utc(parse_utc("2026-04-06T00:15Z")) == "2026-04-06T00:15Z"
    with pytest.raises(ForecastDataError):
        parse_utc("yesterday")


def test_the_dresden_archive(dresden: CarparkData) -> None:
    assert dresden.n_places == 33
    assert dresden.step_s == 900
    assert format_utc(dresden.slots[0]) == "2025-03-01T00:00Z"
    assert format_utc(dresden.slots[-1]) == "2026-05-31T23:45Z"
    assert dresden.n_slots == 457 * 96
    assert np.all(dresden.capacity > 0)
