"""``bench.forecast.run`` on a slice of the archive: its figures, its causality check and
its plots (the full run is ``parkwise bench forecast``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench import forecast
from services.forecast.data import CarparkData, write_carparks
from tests.forecast.conftest import STEADY, window


def test_a_short_bench_run(dresden: CarparkData, tmp_path: Path) -> None:
    piece = window(dresden.select(STEADY), "2026-01-12T00:00", "2026-03-02T00:00")
    meta, free = tmp_path / "meta.csv", tmp_path / "free.csv.gz"
    write_carparks(piece, meta, free)
    out = forecast.run(meta, free, test_weeks=1, stride=2, out_dir=tmp_path / "docs")
    assert out["bench"] == "forecast"
    assert out["test_from_utc"] == "2026-02-23T00:00Z"
    assert out["origins"] == 7 * 48
    for h in (15, 30, 60, 120):
        assert 0 < out[f"ratio_vs_best_baseline_{h}"] < 1
        assert out["mae"]["model"][h] == out[f"mae_{h}"]
    assert out["mae_60"] < out["mae"]["persistence"][60]
    assert 0.6 < out["interval_coverage"] < 0.95
    assert out["causal"] is True
    assert out["causality"]["origins_checked"] == 96 + 38 + 1
    assert set(out["faults"]) == {"gap", "above_capacity", "stuck", "closed", "stuck_zero"}
    for name in ("forecast_mae.png", "forecast_week.png"):
        png = (tmp_path / "docs" / name).read_bytes()
        assert png.startswith(b"\x89PNG") and len(png) > 10_000
    assert np.isfinite(out["mae_pct_60"])
