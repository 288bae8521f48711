"""The speed benchmark runs and reports what the CLI prints."""

from __future__ import annotations

from bench import speed


def test_speed_bench_smoke() -> None:
    out = speed.run(sizes=(1, 20), steps=2, repeats=1, reference_budget=40, reference_max_steps=2)
    assert out["us_per_step_10000"] > 0.0
    assert out["ratio_vs_filterpy_10000"] > 0.0
    assert 0.0 <= out["max_abs_dx_m"] <= 1e-9
    assert out["headline_n"] == 20.0  # no N = 10000 here: the headline is the largest N
