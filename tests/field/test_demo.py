"""The demo traces: small, valid, reproducible byte for byte, written only when missing."""

from __future__ import annotations

import hashlib
from collections import Counter
from pathlib import Path

from field.replay.demo import DEMO_TRACES, ensure_demo_traces, occupancy_reports
from field.simulator.trace import read_trace
from shared.contracts import OccupancyReport, decode
from shared.site import load_site

ROOT = Path(__file__).resolve().parents[2]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_demo_traces_are_small_valid_and_reproducible(tmp_path: Path) -> None:
    paths = ensure_demo_traces(tmp_path)
    assert set(paths) == {"uab-campus", "grid-2000"}
    expected = {d.name: d for d in DEMO_TRACES}
    for name, path in paths.items():
        assert path.stat().st_size < 6_000_000
        reader = read_trace(path)
        kinds: Counter[str] = Counter()
        vehicles, last_t = set(), 0
        for t_ms, kind, payload in reader:
            assert t_ms >= last_t  # time order across the merged streams
            last_t = t_ms
            kinds[kind] += 1
            if kind == "truth":
                vehicles.add(payload.model_dump()["vehicle"])
        demo = expected[name]
        assert reader.header.site == name
        assert len(vehicles) == demo.vehicles
        assert last_t <= demo.duration_s * 1000
        site = load_site(demo.site_path(tmp_path))
        assert kinds["occupancy"] > len(site.sensors)  # every sensor at t=0, then changes
        assert kinds["rssi"] == kinds["truth"] > 0
    grid = load_site(tmp_path / "grid-2000.geojson")
    assert grid.id == "grid-2000" and len(grid.sensors) == 2000

    before = {name: (_digest(p), p.stat().st_mtime_ns) for name, p in paths.items()}
    ensure_demo_traces(tmp_path)  # present: left alone
    assert {n: (_digest(p), p.stat().st_mtime_ns) for n, p in paths.items()} == before
    ensure_demo_traces(tmp_path, force=True)  # regenerated: the same bytes
    assert {n: _digest(p) for n, p in paths.items()} == {n: d for n, (d, _) in before.items()}


def test_occupancy_reports_count_per_sensor_and_alternate() -> None:
    site = load_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")
    last: dict[str, OccupancyReport] = {}
    for t_ms, kind, payload in occupancy_reports(site, 600.0, seed=3, mean_dwell_s=60.0):
        report = decode(OccupancyReport, payload)
        assert kind == "occupancy" and report.ts_ms - t_ms == 1_765_533_600_000
        previous = last.get(report.sensor)
        if previous is None:
            assert report.seq == 0 and t_ms == 0
        else:
            assert report.seq == previous.seq + 1 and report.occupied != previous.occupied
        last[report.sensor] = report
    assert set(last) == {s.id for s in site.sensors}
    assert sum(r.seq for r in last.values()) > 50  # about 600 / 60 * 20 = 200 changes
