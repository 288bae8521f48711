"""``parkwise forecast backtest`` and ``faults`` through typer's runner: the FORECASTS.csv
contract, causality, a place whose feed is down, and refusals."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import orjson
import pytest
from typer.testing import CliRunner

from services.forecast.backtest import run_backtest
from services.forecast.cli import forecast_app
from services.forecast.data import CarparkData, format_utc, write_carparks
from tests.forecast.conftest import window

runner = CliRunner()
PLACES = (
    "dresden-parken-Altmarkt",  # counts above its capacity at night
    "dresden-parken-Kraftwerk-Mitte",  # stuck at zero: never a usable count
    "dresden-parken-Reick",  # 19 spaces
    "dresden-parken-Semperoper",
)
FROM = "2026-02-10T06:00Z"


@pytest.fixture(scope="module")
def piece(dresden: CarparkData) -> CarparkData:
    """Four car parks, 2026-01-06 .. 2026-02-11 (5 weeks of history, then 18 h)."""
    return window(dresden.select(PLACES), "2026-01-06T00:00", "2026-02-11T00:00")


def _write(data: CarparkData, folder: Path) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    meta, free = folder / "meta.csv", folder / "free.csv.gz"
    write_carparks(data, meta, free)
    return meta, free


def _backtest(meta: Path, free: Path, out: Path, *extra: str) -> list[dict[str, str]]:
    args = ["backtest", str(meta), str(free), "--from", FROM, "--every", "60", "--out", str(out)]
    result = runner.invoke(forecast_app, [*args, *extra])
    assert result.exit_code == 0, result.output
    with out.open() as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == [
            "origin_utc",
            "place_id",
            "horizon_min",
            "free_pred",
            "free_lo",
            "free_hi",
        ]
        return list(reader)


def test_one_row_per_origin_place_and_horizon(piece: CarparkData, tmp_path: Path) -> None:
    meta, free = _write(piece, tmp_path)
    rows = _backtest(meta, free, tmp_path / "forecasts.csv", "--horizons", "15,30,60,120")
    origins = sorted({r["origin_utc"] for r in rows})
    start = piece.index_of(np.datetime64(FROM[:-1]))
    assert origins == [format_utc(t) for t in piece.slots[start::4]]
    assert origins[0] == FROM and len(origins) == 18
    keys = [(r["origin_utc"], r["place_id"], int(r["horizon_min"])) for r in rows]
    assert len(keys) == len(set(keys)) == 18 * 4 * 4
    assert {k[1] for k in keys} == set(PLACES)
    assert {k[2] for k in keys} == {15, 30, 60, 120}
    capacity = dict(zip(piece.place_ids, piece.capacity, strict=True))
    for r in rows:
        lo, pred, hi = float(r["free_lo"]), float(r["free_pred"]), float(r["free_hi"])
        assert 0 <= lo <= pred <= hi <= capacity[r["place_id"]]


def test_forecasts_at_an_origin_ignore_what_comes_after_it(
    piece: CarparkData, tmp_path: Path
) -> None:
    meta, free = _write(piece, tmp_path / "as-is")
    before = _backtest(meta, free, tmp_path / "as-is.csv")
    cut = piece.index_of(np.datetime64("2026-02-10T12:00"))
    changed = piece.free.copy()
    changed[cut + 1 :] = np.where(np.isnan(changed[cut + 1 :]), 3.0, np.nan)  # swap gaps and counts
    meta2, free2 = _write(piece.with_free(changed), tmp_path / "changed")
    after = _backtest(meta2, free2, tmp_path / "changed.csv")
    cut_utc = format_utc(piece.slots[cut])
    assert [r for r in after if r["origin_utc"] <= cut_utc] == [
        r for r in before if r["origin_utc"] <= cut_utc
    ]
    # what is changed counts once it is past
    assert [r for r in after if r["origin_utc"] > cut_utc] != [
        r for r in before if r["origin_utc"] > cut_utc
    ]


def test_a_place_without_a_usable_count_still_has_its_rows(
    piece: CarparkData, tmp_path: Path
) -> None:
    meta, free = _write(piece, tmp_path)
    rows = _backtest(meta, free, tmp_path / "forecasts.csv", "--horizons", "60")
    dead = [r for r in rows if r["place_id"] == "dresden-parken-Kraftwerk-Mitte"]
    assert len(dead) == 18
    capacity = float(piece.capacity[PLACES.index("dresden-parken-Kraftwerk-Mitte")])
    # never seen usable: half its capacity, with an interval of the profile's width
    assert {float(r["free_pred"]) for r in dead} == {capacity / 2}
    assert all(float(r["free_hi"]) - float(r["free_lo"]) > 0.2 * capacity for r in dead)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--every", "20"], "multiple of 15"),
        (["--horizons", "20"], "multiples of 15"),
        (["--horizons", "15,x"], "list of minutes"),
        (["--from", "2020-01-01T00:00Z"], "history"),
    ],
)
def test_refusals(piece: CarparkData, tmp_path: Path, extra: list[str], message: str) -> None:
    meta, free = _write(piece, tmp_path)
    args = ["backtest", str(meta), str(free), "--from", FROM, "--out", str(tmp_path / "f.csv")]
    result = runner.invoke(forecast_app, [*args, *extra])
    assert result.exit_code == 2
    assert message in result.output


def test_faults_as_json_lines(piece: CarparkData, tmp_path: Path) -> None:
    meta, free = _write(piece, tmp_path)
    result = runner.invoke(forecast_app, ["faults", str(meta), str(free), "--json"])
    assert result.exit_code == 0, result.output
    records = [orjson.loads(line) for line in result.output.splitlines()]
    assert {r["kind"] for r in records} >= {"gap", "above_capacity", "stuck_zero"}
    stuck = [r for r in records if r["kind"] == "stuck_zero"]
    assert [r["place_id"] for r in stuck] == ["dresden-parken-Kraftwerk-Mitte"]
    table = runner.invoke(forecast_app, ["faults", str(meta), str(free)])
    assert table.exit_code == 0 and "stuck_zero" in table.output


def test_a_backtest_that_fits_again_still_uses_the_past_only(piece: CarparkData) -> None:
    start = piece.index_of(np.datetime64(FROM[:-1]))
    cut = start + 30
    changed = piece.free.copy()
    changed[cut + 1 :] = 0.0
    runs = [
        run_backtest(data, start, 2, [15, 60], refit_every=24)
        for data in (piece, piece.with_free(changed))
    ]
    # fitted again at start + 24 and + 48 on the slots before each
    assert runs[0].model.fitted_until == piece.slots[start + 48]
    n = (cut - start) // 2 + 1
    np.testing.assert_array_equal(runs[1].pred[:n], runs[0].pred[:n])
    np.testing.assert_array_equal(runs[1].hi[:n], runs[0].hi[:n])
    assert not np.array_equal(runs[1].pred[n + 2 :], runs[0].pred[n + 2 :])


def test_parkwise_forecast_is_the_same_command(piece: CarparkData, tmp_path: Path) -> None:
    from services.cli import app

    meta, free = _write(piece, tmp_path)
    out = tmp_path / "via-parkwise.csv"
    args = ["forecast", "backtest", str(meta), str(free), "--from", FROM, "--every", "60"]
    result = runner.invoke(app, [*args, "--horizons", "60", "--out", str(out)])
    assert result.exit_code == 0, result.output
    direct = _backtest(meta, free, tmp_path / "direct.csv", "--horizons", "60")
    with out.open() as f:
        assert list(csv.DictReader(f)) == direct and len(direct) == 18 * 4
