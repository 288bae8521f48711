"""Tracking survives a crash: kill -9 of a shard's owner, between real processes over Zenoh.

A router, an owner and a hot standby of one shard run as their own processes; this
process feeds RSSI reports on the shard's measurement key and receives the estimates
(``bench.faults_tracking``, the same scenario as ``bench faults``). Then the
instance that took over is killed as well, and a third one, started alone, resumes from
the state directory.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from rich.console import Console

from bench.faults_tracking import tracking_kill


@pytest.mark.timeout(120)
def test_standby_resumes_within_two_seconds_and_a_restart_resumes_from_the_file(
    tmp_path: Path,
) -> None:
    result = tracking_kill(tmp_path, Console(quiet=True), restart=True)
    d = result.detail
    logs = "\n".join(p.read_text()[-1500:] for p in sorted(tmp_path.glob("*.log")))
    assert result.recovery_s is not None and result.recovery_s < 2.0, (result, logs)
    # the same vehicles, confirmed at once (a new track would start tentative), where the
    # track was (a 5 km/h drive: 1.4 m/s, reports every 0.2 s)
    assert d["continued"], (d, logs)
    assert d["max_jump_m"] < 5.0, d
    # one publisher at a time: the standby published nothing before the kill, no poll
    # found two owners, and the owner token went away before it was declared again
    assert d["standby_role_before_kill"] == "standby" and d["owner_role_before_kill"] == "owner"
    assert d["standby_estimates_before_kill"] == 0, d
    assert d["double_owner_polls"] == 0 and d["polls"] > 20, d
    assert d["owner_token_changes"] == [True, False, True], d
    assert d["role_after"] == "owner" and d["takeovers"] == 1, d
    # nothing lost: every report sent after the kill, and in the second before it, estimated
    assert result.lost == 0 and d["lost_before_kill"] == 0, (result, logs)
    assert result.applied == result.sent, result
    restart = d["restart"]
    assert restart["takeovers"] == 1 and restart["resumed_tracks"] == 4, (restart, logs)
    assert restart["continued"] and restart["max_jump_m"] < 10.0, restart
