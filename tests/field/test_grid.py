"""The city-grid site generator: loads, exact spot counts, connected roads, zones, panels."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from field.grid import generate_grid, generate_grid_for_spots, write_site
from field.simulator.trajectory import RoadGraph
from shared.site import Site, load_site, parse_site


def inside(points: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Even-odd rule: which of ``points`` (N, 2) lie inside the closed ``ring`` (k, 2)."""
    x, y = points[:, 0:1], points[:, 1:2]
    a, b = ring[:-1][None], ring[1:][None]
    crosses = (a[..., 1] > y) != (b[..., 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[..., 0] + (y - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
    return np.asarray((crosses & (x < xc)).sum(axis=1) % 2 == 1)


def road_components(site: Site) -> int:
    ends = np.array([[r.xy[0], r.xy[-1]] for r in site.roads]).reshape(-1, 2)
    _, node = np.unique(np.round(ends, 2), axis=0, return_inverse=True)
    node = node.reshape(-1, 2)
    n = int(node.max()) + 1
    adj = coo_matrix((np.ones(len(node)), (node[:, 0], node[:, 1])), shape=(n, n))
    return int(connected_components(adj, directed=False)[0])


@cache
def city2000() -> Site:
    return parse_site(generate_grid_for_spots(2000, seed=1))


def test_2000_spots_load_and_hold_together() -> None:
    site = city2000()
    assert len(site.sensors) == 2000
    assert len({s.spot for s in site.sensors}) == 2000
    assert road_components(site) == 1
    assert RoadGraph.from_site(site).n_components() == 1
    # every intersection is a road end shared by 2-4 roads: a grid graph
    g = RoadGraph.from_site(site)
    degree = np.bincount(g.road_nodes.ravel())
    assert set(degree.tolist()) <= {2, 3, 4}


def test_every_sensor_is_in_its_zone() -> None:
    site = city2000()
    zones = {z.id: z for z in site.zones}
    for zid in {s.zone for s in site.sensors}:
        idx = [i for i, s in enumerate(site.sensors) if s.zone == zid]
        assert inside(site.sensor_xy[idx], zones[zid].xy).all()
    # and in no other zone: zones tile the city
    for z in site.zones:
        ins = inside(site.sensor_xy, z.xy)
        assert all(site.sensors[i].zone == z.id for i in np.flatnonzero(ins))


def test_spots_are_in_the_kerbside_lane() -> None:
    site = city2000()
    dist = np.full(len(site.sensors), np.inf)
    for r in site.roads:
        a, b = r.xy[0], r.xy[-1]
        ab = b - a
        f = np.clip(((site.sensor_xy - a) @ ab) / (ab @ ab), 0, 1)
        dist = np.minimum(dist, np.linalg.norm(site.sensor_xy - (a + f[:, None] * ab), axis=1))
    assert dist == pytest.approx(4.75, abs=0.01)  # 12 m street, 2.5 m lane
    gaps = np.linalg.norm(site.sensor_xy[:, None] - site.sensor_xy[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min() >= 4.5 - 0.5  # min spot length, less the installation jitter


def test_panels_point_the_right_way() -> None:
    site = city2000()
    assert site.panels
    zones = {z.id: z for z in site.zones}
    nodes = RoadGraph.from_site(site).node_xy
    for p in site.panels:
        here = np.array([p.x_m, p.y_m])
        node = nodes[np.argmin(np.linalg.norm(nodes - here, axis=1))]
        d = node - here  # 20 m ahead and 7 m to the left of the panel
        heading = (
            np.array([np.sign(d[0]), 0.0])
            if abs(d[0]) > abs(d[1])
            else np.array([0.0, np.sign(d[1])])
        )
        assert heading[0] * d[1] - heading[1] * d[0] > 0  # on the right-hand pavement
        for line in p.zones:
            turn = {"left": 1, "straight": 0, "right": -1}[line.arrow]
            out = (
                np.array([[0, -1], [1, 0]]) @ heading
                if turn == 1
                else (np.array([[0, 1], [-1, 0]]) @ heading if turn == -1 else heading)
            )
            right = np.array([out[1], -out[0]])
            probes = np.array([node + 16 * out + 4.75 * right, node + 16 * out - 4.75 * right])
            assert inside(probes, zones[line.zone].xy).any(), (p.id, line)
        assert len({ln.zone for ln in p.zones}) == len(p.zones)


def test_grid_options_and_limits(tmp_path: Path) -> None:
    doc = generate_grid(3, 2, spots_per_block=20, zone_blocks=1, panel_every=1)
    site = parse_site(doc)
    assert len(site.sensors) == 3 * 2 * 20 and len(site.zones) == 6
    assert len(site.roads) == 3 * 3 + 4 * 2
    path = write_site(doc, tmp_path / "g.geojson")
    assert load_site(path).sensor_xy == pytest.approx(site.sensor_xy)
    assert generate_grid(2, 2, seed=3, block_jitter=0.2) == generate_grid(
        2, 2, seed=3, block_jitter=0.2
    )
    with pytest.raises(ValueError, match="too many spots"):
        generate_grid(1, 1, spots_per_block=200)


@pytest.mark.slow
def test_50000_spots(tmp_path: Path) -> None:
    doc = generate_grid_for_spots(50_000, seed=2)
    path = write_site(doc, tmp_path / "big.geojson")
    site = load_site(path)
    assert len(site.sensors) == 50_000
    assert road_components(site) == 1
    assert {s.zone for s in site.sensors} <= {z.id for z in site.zones}
