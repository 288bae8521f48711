"""Scenarios: reproducibility, contract validity, report rate, truth, array form."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from functools import cache
from pathlib import Path

import numpy as np
import orjson
import pytest

from field.grid import generate_grid
from field.simulator.channel import RadioChannel
from field.simulator.scenario import (
    DEFAULT_START_MS,
    Scenario,
    Vehicle,
    random_scenario,
    simulate,
    simulate_arrays,
    simulate_json,
    simulate_payloads,
)
from field.simulator.trajectory import drive_along_road
from shared.contracts import GroundTruth, RssiReport
from shared.site import Site, load_site, parse_site

CAMPUS = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "uab-campus.geojson"


@cache
def campus() -> Site:
    return load_site(CAMPUS)


@cache
def city() -> Site:
    return parse_site(generate_grid(5, 4, spots_per_block=24))


Record = tuple[int, str, dict[str, object]]


def decoded(s: Scenario) -> list[Record]:
    return [(t, k, orjson.loads(p)) for t, k, p in simulate_json(s)]


def by_vehicle(records: list[Record]) -> dict[object, list[Record]]:
    out: dict[object, list[Record]] = defaultdict(list)
    for rec in records:
        out[rec[2]["vehicle"]].append(rec)
    return out


def test_same_seed_same_messages_and_other_seed_differs() -> None:
    a = list(simulate_json(random_scenario(campus(), 4, 90, seed=11)))
    b = list(simulate_json(random_scenario(campus(), 4, 90, seed=11)))
    c = list(simulate_json(random_scenario(campus(), 4, 90, seed=12)))
    assert a == b
    assert a != c


def test_adding_a_vehicle_changes_nothing_for_the_others() -> None:
    two = by_vehicle(decoded(random_scenario(campus(), 2, 120, seed=5)))
    three = by_vehicle(decoded(random_scenario(campus(), 3, 120, seed=5)))
    assert set(three) == {"car-0", "car-1", "car-2"}
    assert two["car-0"] == three["car-0"] and two["car-0"]
    assert two["car-1"] == three["car-1"]


@pytest.mark.parametrize("resolution_db", [0.5, 0.1, 0.0])
def test_json_fast_path_is_byte_identical_to_orjson_of_the_payloads(resolution_db: float) -> None:
    s = random_scenario(city(), 5, 70, seed=2, channel=RadioChannel(resolution_db=resolution_db))
    slow = [(t, k, orjson.dumps(p)) for t, k, p in simulate_payloads(s)]
    assert slow == list(simulate_json(s))


def test_every_report_is_a_valid_contract_in_time_order() -> None:
    site = campus()
    s = random_scenario(site, 6, 120, seed=3)
    records = list(simulate(s))
    known = {x.id for x in site.sensors}
    t_prev = -1
    seqs: dict[str, list[int]] = defaultdict(list)
    for i, (t, kind, model) in enumerate(records):
        assert t >= t_prev
        t_prev = t
        if kind == "rssi":
            assert isinstance(model, RssiReport)
            RssiReport.model_validate(model.model_dump(mode="json"))
            assert model.ts_ms == DEFAULT_START_MS + t
            assert model.station == model.vehicle.replace("car-", "obu-")
            values = [r.rssi_dbm for r in model.readings]
            assert values == sorted(values, reverse=True)
            assert all(v >= -95.0 and v * 2 == round(v * 2) for v in values)
            assert {r.sensor for r in model.readings} <= known
            assert len({r.sensor for r in model.readings}) == len(values)
            seqs[model.station].append(model.seq)
            truth = records[i + 1][2]
            assert records[i + 1][1] == "truth" and isinstance(truth, GroundTruth)
            assert (truth.vehicle, truth.ts_ms) == (model.vehicle, model.ts_ms)
        else:
            assert isinstance(model, GroundTruth)
    assert len(seqs) == 6
    for seq in seqs.values():
        assert seq == list(range(len(seq)))


def test_campus_scenario_reports_about_once_a_second() -> None:
    s = random_scenario(campus(), 8, 300, seed=4)
    counts: dict[str, int] = defaultdict(int)
    firsts: dict[str, int] = {}
    for t, kind, payload in simulate_payloads(s):
        if kind == "rssi":
            counts[payload["vehicle"]] += 1
            firsts.setdefault(payload["vehicle"], t)
    for vid, n in counts.items():
        active_s = 300 - firsts[vid] / 1000
        assert n == pytest.approx(active_s, abs=1.5)
    readings = [len(p["readings"]) for _, k, p in simulate_payloads(s) if k == "rssi"]
    assert 8 < np.mean(readings) < 20  # most of the 20 sensors, minus the 10 % losses


def test_truth_is_the_trajectory_at_the_report_time() -> None:
    site = campus()
    traj = drive_along_road(site, "R1", 20 / 3.6)
    s = Scenario(site, (Vehicle(7, traj),), seed=1, jitter_s=0.05)
    truths = [m for _, k, m in simulate(s) if k == "truth"]
    assert len(truths) == pytest.approx(traj.duration_s, abs=1)
    for g in truths:
        assert isinstance(g, GroundTruth)
        st = traj.sample((g.ts_ms - DEFAULT_START_MS) / 1000.0)
        assert (g.x_m, g.y_m) == pytest.approx((float(st.x_m), float(st.y_m)), abs=1e-4)
        assert g.road == "R1" and g.vehicle == "car-7"
        assert np.hypot(g.vx_mps, g.vy_mps) == pytest.approx(20 / 3.6, abs=1e-3)
    gaps = np.diff([g.ts_ms for g in truths])
    assert gaps.min() >= 900 and gaps.max() <= 1100  # 1 s period, 50 ms jitter


def test_arrays_match_the_messages() -> None:
    site = campus()
    traj = drive_along_road(site, "R1", 10 / 3.6).shifted(3.0)
    arr = simulate_arrays(site, traj, seed=9, vehicle=2)
    assert arr.rssi_dbm.shape == (len(arr.t_s), len(site.sensors))
    assert len(arr.t_s) == pytest.approx(traj.duration_s, abs=1)
    s = Scenario(site, (Vehicle(2, traj),), seed=9)
    reports = [m for _, k, m in simulate(s) if k == "rssi"]
    ids = [x.id for x in site.sensors]
    for k, rep in enumerate(reports):
        assert isinstance(rep, RssiReport)
        row = {r.sensor: r.rssi_dbm for r in rep.readings}
        want = {ids[j]: arr.rssi_dbm[k, j] for j in np.flatnonzero(~np.isnan(arr.rssi_dbm[k]))}
        assert row == want
    assert arr.truth_xy == pytest.approx(traj.sample(arr.t_s).xy)


def test_arrays_are_fast_for_a_long_drive() -> None:
    import time

    site = campus()
    traj = drive_along_road(site, "R1", 1.0)  # 106 s
    t0 = time.perf_counter()
    arr = simulate_arrays(site, traj, RadioChannel(), seed=0)
    assert time.perf_counter() - t0 < 0.5
    assert np.isfinite(arr.rssi_dbm).any(axis=1).all()


def test_city_scenario_speeds_stops_and_routes() -> None:
    site = city()
    s = random_scenario(site, 30, 200, seed=8)
    vmax, stopped, starts = [], 0, []
    for v in s.vehicles:
        tr = v.trajectory
        st = tr.sample(np.arange(tr.t_start_s, min(tr.t_end_s, 200), 0.5))
        vmax.append(st.speed_mps.max())
        stopped += any(seg.speed0_mps == 0 and seg.accel_mps2 == 0 for seg in tr.segments)
        starts.append(tr.t_start_s)
        assert tr.t_end_s >= 200 or tr.t_end_s - tr.t_start_s > 60
    assert min(vmax) >= 5 / 3.6 - 1e-9 and max(vmax) <= 40 / 3.6 + 1e-9
    assert stopped >= 5
    assert min(starts) >= 0 and max(starts) <= 40 and len(set(starts)) == 30


def test_reports_carry_at_most_the_strongest_max_readings() -> None:
    from field.grid import generate_grid_for_spots
    from field.simulator.scenario import random_scenario, simulate
    from shared.site import parse_site

    city = parse_site(generate_grid_for_spots(600, seed=1))
    scen = random_scenario(city, 3, 20.0, seed=2)
    capped = dataclasses.replace(scen, max_readings=8)
    sizes = [len(m.readings) for _, k, m in simulate(capped) if k == "rssi"]
    full = [m for _, k, m in simulate(dataclasses.replace(scen, max_readings=None)) if k == "rssi"]
    assert max(sizes) == 8 and max(len(m.readings) for m in full) > 8
    for (_, _kind, m), f in zip((r for r in simulate(capped) if r[1] == "rssi"), full, strict=True):
        assert [r.sensor for r in m.readings] == [r.sensor for r in f.readings][:8]
