"""``parkwise bench localization``: every locator timed at every batch size, a JSON line."""

from __future__ import annotations

import orjson
from typer.testing import CliRunner

from bench.localization import LOCATORS
from services.cli import app


def test_the_localization_bench_times_every_locator_and_prints_its_figures() -> None:
    args = ["bench", "localization", "--spots", "300", "--vehicles", "8", "--duration", "4"]
    args += ["--batch", "1", "--batch", "10", "--repeats", "1", "--budget", "0"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    line = orjson.loads(result.output.strip().splitlines()[-1])
    assert line["bench"] == "localization" and line["spots"] == 300
    assert line["reports"] >= 10 and 0 < line["readings_per_report"] <= 32
    for b in (1, 10):
        assert line[f"us_per_report_batch{b}"] > 0
        assert line[f"readings_us_per_report_batch{b}"] > 0
    names = {"readings", *(name for name, _ in LOCATORS)}
    assert set(line["locators"]) == names
    for row in line["locators"].values():
        assert set(row) == {"batch1", "batch10"} and all(v > 0 for v in row.values())
    assert line["us_per_report_batch10"] == line["locators"][LOCATORS[0][0]]["batch10"]
