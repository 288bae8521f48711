"""`parkwise bench accuracy` end to end at a small size: tables, plots, the last JSON line."""

from __future__ import annotations

from pathlib import Path

import orjson
from typer.testing import CliRunner

from services.cli import app


def test_accuracy_bench_writes_its_report_and_ends_with_json(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["bench", "accuracy", "--runs", "8", "--out", str(tmp_path), "--seed", "5"]
    )
    assert res.exit_code == 0, res.output
    last = orjson.loads(res.output.strip().splitlines()[-1])
    assert set(last) == {
        "bench",
        "field_10kmh_mean_m",
        "field_20kmh_mean_m",
        "mismatch_10kmh_mean_m",
        "mismatch_20kmh_mean_m",
        "sim_imm_over_raw",
        "sim_imm_over_best_single",
    }
    assert last["bench"] == "accuracy"
    # even on a handful of runs the tracker is far better than the raw fixes
    assert 0 < last["field_10kmh_mean_m"] < 2.0 and 0 < last["field_20kmh_mean_m"] < 2.0
    assert 0 < last["sim_imm_over_raw"] < 0.8
    report = (tmp_path / "accuracy.md").read_text()
    for heading in ("## (a)", "## (b)", "## (c)", "## (d)"):
        assert heading in report
    for png in ("sim_study.png", "field.png", "consistency.png"):
        assert (tmp_path / png).stat().st_size > 10_000
