"""``parkwise bench gateway``: real router, relay and gateway processes, every report out."""

from __future__ import annotations

import orjson
from typer.testing import CliRunner

from services.cli import app


def test_the_gateway_bench_relays_every_report_through_both_and_prints_its_figures() -> None:
    result = CliRunner().invoke(app, ["bench", "gateway", "--reports", "2000", "--rounds", "1"])
    assert result.exit_code == 0, result.output
    line = orjson.loads(result.output.strip().splitlines()[-1])
    assert line["bench"] == "gateway" and line["lost"] == 0
    assert line["accepted_per_s"] > 0 and line["bare_relay_per_s"] > 0
    assert line["ratio"] == round(line["accepted_per_s"] / line["bare_relay_per_s"], 3)
    # the relaying processes' CPU time was read (in clock ticks of 10 ms: 2,000 reports
    # of at least a few us each take several)
    assert line["cpu_us_per_report"] > 0 and line["bare_relay_cpu_us_per_report"] > 0


def test_the_gateway_bench_takes_station_frames_from_the_field() -> None:
    result = CliRunner().invoke(
        app, ["bench", "gateway", "--reports", "2000", "--rounds", "1", "--frame", "25"]
    )
    assert result.exit_code == 0, result.output
    line = orjson.loads(result.output.strip().splitlines()[-1])
    assert line["station_frame"] == 25 and line["lost"] == 0
    assert line["accepted_per_s"] > 0 and line["bare_relay_per_s"] > 0
