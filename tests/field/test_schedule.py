"""The replayer's pure parts: loop offsets, fresh seq per source, pacing and slips.

Last, the law that matters: two loops of a trace, rewritten as the replayer rewrites
them and checked by the gateway's validator at their send time, are all accepted.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import orjson
import pytest
from hypothesis import given
from hypothesis import strategies as st

from field.replay.demo import write_demo_trace
from field.replay.schedule import (
    MAX_SEQ,
    LoopPlan,
    Pacer,
    ReplayError,
    TraceScan,
    rewrite,
    seq_of,
    source_of,
)
from field.simulator.trace import read_trace
from gateway.validation import FieldValidator, Refusal
from shared.contracts import GroundTruth, OccupancyReport, RssiReading, RssiReport
from shared.site import load_site

ROOT = Path(__file__).resolve().parents[2]
SITE_PATH = ROOT / "deploy" / "sites" / "uab-campus.geojson"
WALL0 = 1_800_000_000_000


def test_loop_offsets_follow_the_trace_and_the_gap() -> None:
    scan = TraceScan()
    for t in (500, 1500, 4500):
        scan.observe(t, "rssi", "obu-1", t // 1000)
    plan = scan.plan(gap_ms=1000)
    assert plan.period_ms == 4000 + 1000
    assert [plan.offset_ms(0, t) for t in (500, 1500, 4500)] == [0, 1000, 4000]
    assert [plan.offset_ms(1, t) for t in (500, 1500, 4500)] == [5000, 6000, 9000]
    assert plan.offset_ms(2, 500) == 10_000


def test_a_single_instant_trace_still_has_a_positive_period() -> None:
    scan = TraceScan()
    scan.observe(7, "truth", "car-1", None)
    assert scan.plan(gap_ms=0).period_ms == 1


def test_an_empty_trace_has_no_plan() -> None:
    with pytest.raises(ReplayError):
        TraceScan().plan()


records = st.lists(
    st.tuples(
        st.sampled_from(["rssi", "occupancy"]),
        st.sampled_from(["a", "b", "S01"]),
        st.integers(0, 10_000),
    ),
    min_size=1,
    max_size=60,
)


@given(records, st.integers(0, 10**12), st.integers(2, 5))
def test_every_loop_numbers_each_source_above_the_previous_loop(
    trace: list[tuple[str, str, int]], base: int, n_loops: int
) -> None:
    scan = TraceScan()
    for t, (kind, source, seq) in enumerate(trace):
        scan.observe(t, kind, source, seq)
    plan = scan.plan(seq_base=base)
    by_source: dict[tuple[str, str], list[list[int]]] = {}
    for loop in range(n_loops):
        for kind, source, seq in trace:
            loops = by_source.setdefault((kind, source), [[] for _ in range(n_loops)])
            loops[loop].append(plan.seq(loop, kind, source, seq))
    for per_loop in by_source.values():
        for earlier, later in itertools.pairwise(per_loop):
            assert max(earlier) < min(later)  # every number of a loop is new
            # and a loop is the previous one shifted: gaps and repeats are kept
            assert len({b - a for a, b in zip(earlier, later, strict=True)}) == 1
    # loop 0 with base 0 sends the trace's own numbers
    if base == 0:
        assert [plan.seq(0, k, s, q) for k, s, q in trace] == [q for _, _, q in trace]


def test_a_station_and_a_sensor_of_the_same_id_are_separate_sources() -> None:
    scan = TraceScan()
    scan.observe(0, "rssi", "X1", 0)
    scan.observe(1, "rssi", "X1", 9)
    scan.observe(2, "occupancy", "X1", 3)
    plan = scan.plan()
    assert plan.seq(1, "rssi", "X1", 0) == 10
    assert plan.seq(1, "occupancy", "X1", 3) == 4


def test_seq_overflow_is_refused() -> None:
    plan = LoopPlan(0, 1000, {("rssi", "a"): 10}, seq_base=MAX_SEQ - 5)
    assert plan.seq(0, "rssi", "a", 5) == MAX_SEQ
    with pytest.raises(ReplayError, match="overflows"):
        plan.seq(1, "rssi", "a", 0)


def test_pacing_divides_the_spacing_by_the_speed() -> None:
    pacer = Pacer(10.0, origin_mono=100.0, origin_wall_ms=WALL0)
    assert pacer.due(0, now=100.0) == (0.0, WALL0)
    wait, stamp = pacer.due(1000, now=100.0)
    assert wait == pytest.approx(0.1) and stamp == WALL0 + 100
    wait, stamp = pacer.due(5000, now=100.2)
    assert wait == pytest.approx(0.3) and stamp == WALL0 + 500
    assert pacer.slips == 0


def test_a_little_late_is_sent_at_once_with_its_scheduled_stamp() -> None:
    pacer = Pacer(1.0, origin_mono=0.0, origin_wall_ms=WALL0, max_lag_s=1.0)
    assert pacer.due(2000, now=2.5) == (0.0, WALL0 + 2000)
    assert pacer.slips == 0


def test_far_behind_slips_the_rest_of_the_schedule() -> None:
    pacer = Pacer(1.0, origin_mono=0.0, origin_wall_ms=WALL0, max_lag_s=1.0)
    wait, stamp = pacer.due(1000, now=6.0)  # 5 s late
    assert wait == 0.0 and stamp == WALL0 + 6000  # stamped now, not 5 s in the past
    assert pacer.slips == 1
    wait, stamp = pacer.due(2000, now=6.0)  # the next one keeps its 1 s spacing
    assert wait == pytest.approx(1.0) and stamp == WALL0 + 7000


@given(
    st.floats(0.1, 1000.0),
    st.lists(st.tuples(st.integers(0, 5000), st.floats(0.0, 3.0)), min_size=1, max_size=50),
)
def test_stamps_never_go_backwards_and_never_lag_much(
    speed: float, steps: list[tuple[int, float]]
) -> None:
    pacer = Pacer(speed, origin_mono=0.0, origin_wall_ms=WALL0, max_lag_s=1.0)
    offset, now, last = 0, 0.0, WALL0
    for d_offset, d_now in steps:
        offset += d_offset
        now += d_now
        wait, stamp = pacer.due(offset, now)
        assert stamp >= last
        assert stamp >= WALL0 + (now - 1.0) * 1000 - 1  # never more than max_lag behind
        last = stamp
        now += wait  # the sender waits as told


def test_rewrite_changes_only_the_time_and_the_seq() -> None:
    report = RssiReport(
        station="obu-1",
        vehicle="car-1",
        seq=4,
        ts_ms=5,
        readings=(RssiReading(sensor="S01", rssi_dbm=-60.5),),
    )
    assert rewrite(report, ts_ms=99, seq=1004) == {
        "station": "obu-1",
        "vehicle": "car-1",
        "seq": 1004,
        "ts_ms": 99,
        "readings": [{"sensor": "S01", "rssi_dbm": -60.5}],
    }
    truth = GroundTruth(vehicle="car-1", ts_ms=5, x_m=1.0, y_m=2.0, vx_mps=0.0, vy_mps=0.0)
    assert rewrite(truth, ts_ms=99, seq=None)["ts_ms"] == 99
    assert seq_of(truth) is None and source_of("truth", truth) == "car-1"
    occ = OccupancyReport(sensor="S02", seq=1, ts_ms=5, occupied=True)
    assert source_of("occupancy", occ) == "S02" and seq_of(occ) == 1
    assert "battery_v" not in rewrite(occ, ts_ms=6, seq=2)  # absent fields stay absent


def test_two_rewritten_loops_pass_the_gateway(tmp_path: Path) -> None:
    trace = tmp_path / "t.jsonl"
    write_demo_trace(SITE_PATH, trace, vehicles=3, duration_s=30.0, seed=5, mean_dwell_s=20.0)
    reader = read_trace(trace)
    scan = TraceScan.of(reader)
    assert scan.counts["occupancy"] > 20  # some changes after the initial reports
    for seq_base in (0, WALL0):
        validator = FieldValidator(load_site(SITE_PATH))
        plan = scan.plan(seq_base=seq_base)
        pacer = Pacer(20.0, origin_mono=0.0, origin_wall_ms=WALL0)
        refused = []
        for loop in range(2):
            for t_ms, kind, payload in read_trace(trace):
                offset = plan.offset_ms(loop, t_ms)
                now = offset / 1000.0 / 20.0  # on time
                _, stamp = pacer.due(offset, now)
                seq = seq_of(payload)
                fresh = None if seq is None else plan.seq(loop, kind, source_of(kind, payload), seq)
                body = orjson.dumps(rewrite(payload, ts_ms=stamp, seq=fresh))
                if kind == "truth":
                    continue
                check = validator.check_rssi if kind == "rssi" else validator.check_occupancy
                out: object = check(body, stamp)
                if isinstance(out, Refusal):
                    refused.append(out)
        assert refused == []
        assert validator.counters["accepted_rssi"] == 2 * scan.counts["rssi"]
        assert validator.counters["accepted_occupancy"] == 2 * scan.counts["occupancy"]


def test_without_fresh_seq_the_second_loop_is_refused(tmp_path: Path) -> None:
    trace = tmp_path / "t.jsonl"
    write_demo_trace(SITE_PATH, trace, vehicles=2, duration_s=10.0, seed=5)
    validator = FieldValidator(load_site(SITE_PATH))
    reasons = set()
    for loop in range(2):
        for t_ms, kind, payload in read_trace(trace):
            if kind != "rssi":
                continue
            stamp = WALL0 + loop * 20_000 + t_ms
            seq = seq_of(payload)
            out = validator.check_rssi(orjson.dumps(rewrite(payload, ts_ms=stamp, seq=seq)), stamp)
            if isinstance(out, Refusal):
                reasons.add(str(out.reason))
    assert reasons == {"replayed_seq"}
