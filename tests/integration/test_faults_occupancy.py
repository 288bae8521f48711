"""Occupancy under faults, with real processes, Zenoh and a PostgreSQL server of its own.

Each scenario of ``bench.faults_occupancy`` runs a router, the gateway and the
parking service as processes on a 2,000-spot grid, feeds occupancy changes, injects its
fault mid-stream and compares the database with everything the gateway accepted.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from rich.console import Console

from bench import faults_occupancy
from bench.faults import ScenarioResult


def _check(result: ScenarioResult) -> None:
    assert result.lost == 0, result.to_json()
    assert result.detail["inconsistent_spots"] == 0, result.to_json()
    assert result.applied == result.detail["expected"] == result.accepted > 1_000
    assert result.recovery_s is not None and result.detail["down_s"] > 1.0


@pytest.mark.parametrize(
    "scenario", ["parking_kill", "postgres_restart", "router_restart_occupancy"]
)
def test_no_accepted_occupancy_change_is_lost(tmp_path: Path, scenario: str) -> None:
    # shorter traffic around the fault than the bench's: still > 1,000 changes at 400/s
    result = getattr(faults_occupancy, scenario)(
        tmp_path, Console(width=120), before_s=1.5, after_s=2.0
    )
    _check(result)
    if scenario == "router_restart_occupancy":
        # what the field sent while the router was down never reached the gateway
        assert result.detail["not_accepted"] > 0
        assert result.sent == result.accepted + result.detail["not_accepted"]
    else:
        assert result.sent == result.accepted
    if scenario == "parking_kill":
        logs = sorted(p.name for p in tmp_path.glob("parking-*.log"))
        assert logs == ["parking-1.log", "parking-2.log"]  # killed, then started again
