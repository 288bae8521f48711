"""Guidance: against a brute-force shortest path, on uab-campus, holds, and panels."""

from __future__ import annotations

import heapq
import io
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, note, settings
from hypothesis import strategies as st
from rich.console import Console

from bench import guidance as bench
from field.grid import generate_grid_for_spots
from services.parking.graph import GuidanceConfig, RoadGraph, RoadSpec
from services.parking.guidance import Guidance, GuidanceEngine, SpotSite, heading_from_velocity
from services.parking.occupancy import OccupancyBook, SpotSpec, SpotState
from services.parking.panels import PanelBoard
from services.parking.zones import ZoneCounter
from shared.contracts import OccupancyReport, TrackEstimate
from shared.site import Site, load_site, parse_site

CAMPUS = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "uab-campus.geojson"

# -- the brute-force oracle ----------------------------------------------------------------


def _project(roads: list[RoadSpec], p: np.ndarray) -> tuple[int, float, float]:
    """(road, along, left-of-tangent sign) of the nearest point of any road."""
    best = (math.inf, -1, 0.0, 0.0)
    for r, road in enumerate(roads):
        s0 = 0.0
        for a, b in zip(road.xy[:-1], road.xy[1:], strict=True):
            ab = b - a
            u = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
            foot = a + u * ab
            d = float(np.linalg.norm(p - foot))
            if d < best[0]:
                side = float(ab[0] * (p - foot)[1] - ab[1] * (p - foot)[0])
                best = (d, r, s0 + u * float(np.linalg.norm(ab)), side)
            s0 += float(np.linalg.norm(ab))
    return best[1], best[2], best[3]


def oracle(
    roads: list[RoadSpec],
    spots: list[SpotSite],
    available: set[int],
    start_road: int,
    start_along: float,
    forward: bool,
    *,
    zone: str | None = None,
    u_turn_penalty_m: float | None = None,
) -> tuple[float, set[int]]:
    """Shortest driving distance to an available spot, and every spot at that distance.

    States are ``(road, direction)`` arcs just driven to their end; a turn into the reverse
    of the arc just driven is allowed only at a dead end (or everywhere, with a penalty).
    """
    key: dict[tuple[float, float], int] = {}

    def node(p: np.ndarray) -> int:
        return key.setdefault((round(float(p[0]), 6), round(float(p[1]), 6)), len(key))

    length = [float(np.sum(np.linalg.norm(np.diff(r.xy, axis=0), axis=1))) for r in roads]
    arcs = []  # (road, forward, tail, head)
    for r, road in enumerate(roads):
        n0, n1 = node(road.xy[0]), node(road.xy[-1])
        arcs.append((r, True, n0, n1))
        if not road.oneway:
            arcs.append((r, False, n1, n0))
    on_arc: dict[int, list[tuple[float, int]]] = {a: [] for a in range(len(arcs))}
    for k, sp in enumerate(spots):
        r, s, _ = _project(roads, np.array([sp.x_m, sp.y_m]))
        for a, (ar, fwd, _, _) in enumerate(arcs):
            if ar == r:
                on_arc[a].append((s if fwd else length[r] - s, k))

    def ok(k: int) -> bool:
        return k in available and (zone is None or spots[k].zone == zone)

    a0 = next(a for a, (r, f, _, _) in enumerate(arcs) if r == start_road and f == forward)
    s0 = start_along if forward else length[start_road] - start_along
    best = math.inf
    cands: dict[int, float] = {}
    for off, k in on_arc[a0]:
        if off >= s0 - 1e-9 and ok(k):  # the engine's tolerance for "at the vehicle"
            cands[k] = min(cands.get(k, math.inf), max(off - s0, 0.0))
    dist = {a0: length[start_road] - s0}
    heap = [(dist[a0], a0)]
    done: set[int] = set()
    while heap:
        d, a = heapq.heappop(heap)
        if a in done:
            continue
        done.add(a)
        r, f, _, head = arcs[a]
        exits = [b for b, (_, _, tail, _) in enumerate(arcs) if tail == head]
        rev = [b for b in exits if arcs[b][0] == r and arcs[b][1] != f]
        for b in exits:
            pen = 0.0
            if b in rev:
                if u_turn_penalty_m is not None:
                    pen = u_turn_penalty_m
                elif len(exits) > 1:
                    continue
            for off, k in on_arc[b]:
                if ok(k):
                    cands[k] = min(cands.get(k, math.inf), d + pen + off)
            nd = d + pen + length[arcs[b][0]]
            if nd < dist.get(b, math.inf):
                dist[b] = nd
                heapq.heappush(heap, (nd, b))
    if cands:
        best = min(cands.values())
    return best, {k for k, v in cands.items() if v <= best + 1e-6}


# -- random small networks -----------------------------------------------------------------


@st.composite
def small_cities(draw: st.DrawFn) -> tuple[list[RoadSpec], list[SpotSite]]:
    """A jittered 3 x 3 junction grid, some streets missing, bent or one-way, with spots."""
    nx, ny = 3, 3
    jit = st.floats(-6.0, 6.0, allow_nan=False)
    pts = {
        (i, j): np.array([i * 50.0 + draw(jit), j * 50.0 + draw(jit)])
        for i in range(nx)
        for j in range(ny)
    }
    pairs = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)]
    pairs += [((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)]
    keep = draw(st.lists(st.booleans(), min_size=len(pairs), max_size=len(pairs)))
    if not any(keep):
        keep[0] = True
    roads: list[RoadSpec] = []
    for n, ((p, q), k) in enumerate(zip(pairs, keep, strict=True)):
        if not k:
            continue
        a, b = pts[p], pts[q]
        if draw(st.booleans()):
            a, b = b, a
        xy = [a, b]
        bend = draw(st.floats(-5.0, 5.0, allow_nan=False))
        if abs(bend) > 1.0:
            mid = (
                0.6 * a
                + 0.4 * b
                + bend * np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
            )
            xy = [a, mid, b]
        roads.append(RoadSpec(f"R{n}", np.array(xy), oneway=draw(st.integers(0, 2)) == 0))
    spots: list[SpotSite] = []
    for r, road in enumerate(roads):
        for m in range(draw(st.integers(0, 3))):
            u = draw(st.floats(0.15, 0.85))
            side = draw(st.sampled_from([-3.0, 3.0]))
            a, b = road.xy[0], road.xy[-1]
            t = (b - a) / np.linalg.norm(b - a)
            p = a + u * (b - a) + side * np.array([-t[1], t[0]])
            zone = draw(st.sampled_from(["ZA", "ZB"]))
            spots.append(SpotSite(f"P{r}-{m}", zone, f"S{r}-{m}", float(p[0]), float(p[1])))
    return roads, spots


def _road_point(road: RoadSpec, u: float) -> tuple[np.ndarray, np.ndarray]:
    """Point at fraction ``u`` of the road's length and the unit tangent there."""
    seg = np.diff(road.xy, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    s = u * cum[-1]
    j = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
    t = seg[j] / np.linalg.norm(seg[j])
    return road.xy[j] + (s - cum[j]) * t, t


def _heading(t: np.ndarray) -> float:
    return math.degrees(math.atan2(t[0], t[1])) % 360.0


def _check_route(engine: GuidanceEngine, g: Guidance, start_xy: np.ndarray) -> None:
    """The route starts at the vehicle's point, ends at the spot's, and is as long as said."""
    route = g.route_xy
    assert np.allclose(route[0], start_xy, atol=1e-6)
    length = float(np.sum(np.linalg.norm(np.diff(route, axis=0), axis=1)))
    assert length == pytest.approx(g.distance_m, abs=1e-6)
    k = engine.spot_ids.index(g.spot)
    spot = engine.spot_xy[k]
    foot = engine.graph.network.project(spot[None])
    assert np.linalg.norm(route[-1] - foot.xy[0]) == pytest.approx(0.0, abs=1e-6)
    assert g.eta_s == pytest.approx(g.distance_m / engine.config.speed_mps)


@settings(max_examples=200, deadline=None)
@given(
    city=small_cities(),
    data=st.data(),
    u_turns=st.sampled_from([None, 15.0]),
)
def test_guidance_matches_brute_force_shortest_path(
    city: tuple[list[RoadSpec], list[SpotSite]], data: st.DataObject, u_turns: float | None
) -> None:
    roads, spots = city
    cfg = GuidanceConfig(u_turn_penalty_m=u_turns, hold_ms=0)
    engine = GuidanceEngine(RoadGraph(roads, cfg), spots)
    free = data.draw(st.sets(st.integers(0, max(len(spots) - 1, 0)))) if spots else set()
    for k in free:
        engine.set_free(spots[k].spot, True)
    r = data.draw(st.integers(0, len(roads) - 1))
    u = data.draw(st.floats(0.3, 0.7))
    forward = roads[r].oneway or data.draw(st.booleans())
    p, t = _road_point(roads[r], u)
    heading = _heading(t if forward else -t)
    zone = data.draw(st.sampled_from([None, "ZA", "ZB"]))
    length = float(np.sum(np.linalg.norm(np.diff(roads[r].xy, axis=0), axis=1)))
    along = u * length
    want, best = oracle(roads, spots, free, r, along, forward, zone=zone, u_turn_penalty_m=u_turns)
    g = engine.guide("car", float(p[0]), float(p[1]), heading, 0, zone=zone, hold=False)
    note(f"roads {[(r.id, r.xy.tolist(), r.oneway) for r in roads]}")
    note(f"spots {spots}")
    note(f"start {p.tolist()} {heading} {engine.graph.locate(float(p[0]), float(p[1]), heading)}")
    if not math.isfinite(want):
        assert g is None
        return
    assert g is not None
    assert g.cost_m == pytest.approx(want, abs=1e-3)
    assert g.distance_m <= g.cost_m + 1e-9
    assert engine.spot_ids.index(g.spot) in best
    assert zone is None or g.zone == zone
    _check_route(engine, g, p)


def _ring(oneway_east: bool = False) -> list[RoadSpec]:
    """A 100 x 60 m block: A east along the south side, then B, C, D round it."""
    j0, j1, j2, j3 = (np.array(v, float) for v in ([0, 0], [100, 0], [100, 60], [0, 60]))
    return [
        RoadSpec("A", np.array([j0, j1]), oneway=oneway_east),
        RoadSpec("B", np.array([j1, j2])),
        RoadSpec("C", np.array([j2, j3])),
        RoadSpec("D", np.array([j3, j0])),
    ]


def test_no_u_turn_the_vehicle_goes_round_the_block() -> None:
    spots = [SpotSite("behind", "Z", "S1", 40.0, -3.0)]
    eng = GuidanceEngine(RoadGraph(_ring()), spots, {"behind": SpotState.FREE})
    g = eng.guide("car", 50.0, 0.5, 90.0, 0)  # heading east at x = 50 on A
    assert g is not None
    # A to its end (50), B, C, D (60 + 100 + 60), then 40 along A: no U-turn at (100, 0)
    assert g.distance_m == pytest.approx(50 + 60 + 100 + 60 + 40)
    assert g.roads == ("A", "B", "C", "D", "A")
    # allowed with a penalty, the U-turn at the junction is the shorter way
    cfg = GuidanceConfig(u_turn_penalty_m=0.0)
    eng = GuidanceEngine(RoadGraph(_ring(), cfg), spots, {"behind": SpotState.FREE})
    g = eng.guide("car", 50.0, 0.5, 90.0, 0, hold=False)
    assert g is not None and g.distance_m == pytest.approx(50 + 60)
    # heading west, the spot is 10 m ahead
    g = eng.guide("car2", 50.0, 0.5, 270.0, 0)
    assert g is not None and g.distance_m == pytest.approx(10.0) and g.roads == ("A",)


def test_one_way_road_is_driven_forward_whatever_the_heading() -> None:
    spots = [SpotSite("ahead", "Z", "S1", 70.0, -3.0), SpotSite("behind", "Z", "S2", 30.0, -3.0)]
    states = {"ahead": SpotState.FREE, "behind": SpotState.FREE}
    eng = GuidanceEngine(RoadGraph(_ring(oneway_east=True)), spots, states)
    g = eng.guide("car", 50.0, 0.0, 270.0, 0, hold=False)  # heading west on a one-way east road
    assert g is not None and g.spot == "ahead" and g.distance_m == pytest.approx(20.0)
    # only "behind" free: round the block (no U-turn on the one-way road)
    eng.set_free("ahead", False)
    g = eng.guide("car", 50.0, 0.0, 270.0, 0, hold=False)
    assert g is not None and g.spot == "behind"
    assert g.distance_m == pytest.approx(50 + 60 + 100 + 60 + 30)
    assert g.roads == ("A", "B", "C", "D", "A")
    assert g.route_xy[1, 0] > g.route_xy[0, 0]  # it sets off eastwards


def test_one_way_street_is_not_driven_against_its_direction() -> None:
    # A from (0,0) to (100,0) two-way; B one-way from (100,60) down to (100,0): the car at the
    # east end cannot go up B, so a spot on B is reached only from its top, via C and D.
    j0, j1, j2, j3 = (np.array(v, float) for v in ([0, 0], [100, 0], [100, 60], [0, 60]))
    roads = [
        RoadSpec("A", np.array([j0, j1])),
        RoadSpec("B", np.array([j2, j1]), oneway=True),
        RoadSpec("C", np.array([j2, j3])),
        RoadSpec("D", np.array([j3, j0])),
    ]
    spots = [SpotSite("b", "Z", "S1", 103.0, 30.0)]
    eng = GuidanceEngine(RoadGraph(roads), spots, {"b": SpotState.FREE})
    g = eng.guide("car", 90.0, 0.0, 90.0, 0)  # east, 10 m before B's foot
    assert g is not None
    # B cannot be driven up from its foot, so eastbound A ends in a dead end for this car:
    # it turns there (the only way on), then A west, D, C and down B to the spot
    assert g.roads == ("A", "D", "C", "B")
    assert g.distance_m == pytest.approx(10 + 100 + 60 + 100 + 30)


def test_right_kerb_only() -> None:
    # on two-way A, a spot on the north kerb is on the right of westbound cars only
    spots = [SpotSite("north", "Z", "S1", 30.0, 3.0)]
    states = {"north": SpotState.FREE}
    right = GuidanceEngine(RoadGraph(_ring(), GuidanceConfig(kerb="right")), spots, states)
    g = right.guide("car", 50.0, 0.0, 270.0, 0, hold=False)
    assert g is not None and g.distance_m == pytest.approx(20.0)
    # eastbound on the ring it can never face west without a U-turn
    assert right.guide("car", 50.0, 0.0, 90.0, 0, hold=False) is None
    cfg = GuidanceConfig(kerb="right", u_turn_penalty_m=5.0)
    turning = GuidanceEngine(RoadGraph(_ring(), cfg), spots, states)
    g = turning.guide("car", 50.0, 0.0, 90.0, 0, hold=False)
    assert g is not None and g.distance_m == pytest.approx(50 + 70)  # turns at (100, 0)
    anyside = GuidanceEngine(RoadGraph(_ring()), spots, states)
    g = anyside.guide("car", 50.0, 0.0, 90.0, 0, hold=False)
    assert g is not None and g.distance_m == pytest.approx(50 + 60 + 100 + 60 + 30)


def test_heading_picks_the_road_at_a_junction_and_none_tries_both_ways() -> None:
    spots = [SpotSite("a", "Z", "S1", 10.0, -3.0), SpotSite("b", "Z", "S2", 97.0, 30.0)]
    eng = GuidanceEngine(RoadGraph(_ring()), spots, {"a": SpotState.FREE, "b": SpotState.FREE})
    # near the south-east corner heading north: on B, not on A
    g = eng.guide("car", 100.5, 2.0, 0.0, 0, hold=False)
    assert g is not None and g.spot == "b" and g.distance_m == pytest.approx(28.0)
    # no heading: the nearest road, both directions
    g = eng.guide("car", 20.0, 0.0, None, 0, hold=False)
    assert g is not None and g.spot == "a" and g.distance_m == pytest.approx(10.0)


# -- uab-campus ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def campus() -> Site:
    return load_site(CAMPUS)


def _along(site: Site, spot: str) -> float:
    s = next(x for x in site.sensors if x.spot == spot)
    r = site.roads[0].xy
    t = (r[1] - r[0]) / np.linalg.norm(r[1] - r[0])
    return float(np.dot(np.array([s.x_m, s.y_m]) - r[0], t))


def test_campus_nearest_free_spot_ahead(campus: Site) -> None:
    road = campus.roads[0].xy
    length = float(np.linalg.norm(road[1] - road[0]))
    t = (road[1] - road[0]) / length
    free = {"A02", "B03", "A07", "B09"}
    states = {
        s.spot: SpotState.FREE if s.spot in free else SpotState.OCCUPIED for s in campus.sensors
    }
    eng = GuidanceEngine.from_site(campus, states=states)
    along = {sp: _along(campus, sp) for sp in free}
    x0 = road[0] + 50.0 * t + 1.2 * np.array([t[1], -t[0]])  # 50 m along R1, 1.2 m off it
    ne = _heading(t)
    g = eng.guide("car", float(x0[0]), float(x0[1]), ne, 0, hold=False)
    ahead = min((a, sp) for sp, a in along.items() if a >= 50.0)
    assert ahead[1] == "A07"
    assert g is not None and g.spot == ahead[1]
    assert g.distance_m == pytest.approx(ahead[0] - 50.0, abs=1e-6)
    assert g.roads == ("R1",)
    # heading south-west: the nearest one behind the 50 m mark
    g = eng.guide("car", float(x0[0]), float(x0[1]), (ne + 180) % 360, 0, hold=False)
    behind = max((a, sp) for sp, a in along.items() if a <= 50.0)
    assert g is not None and g.spot == behind[1] == "B03"
    assert g.distance_m == pytest.approx(50.0 - behind[0], abs=1e-6)
    # nothing free ahead: on to the dead end, turn there, and come back
    for sp in ("A07", "B09"):
        eng.set_free(sp, False)
    g = eng.guide("car", float(x0[0]), float(x0[1]), ne, 0, hold=False)
    assert g is not None and g.spot == "B03"
    assert g.distance_m == pytest.approx((length - 50.0) + (length - along["B03"]), abs=1e-6)


def test_campus_track_estimate(campus: Site) -> None:
    states = {s.spot: SpotState.FREE for s in campus.sensors}
    eng = GuidanceEngine.from_site(campus, states=states)
    est = TrackEstimate(
        vehicle="car-17",
        ts_ms=0,
        lat=0.0,
        lon=0.0,
        x_m=20.0,
        y_m=17.5,
        vx_mps=2.1,
        vy_mps=1.84,
        cov_xy_m2=((1.0, 0.0), (0.0, 1.0)),
        model_probs={"cv": 1.0},
        status="confirmed",
        speed_mps=2.8,
        heading_deg=48.8,
    )
    g = eng.guide_estimate(est, 0)
    assert g is not None and g.vehicle == "car-17" and g.hold is not None
    assert _along(campus, g.spot) >= 20.0 * 1.0 - 1e-6  # ahead of it
    assert heading_from_velocity(0.1, 0.1, 0.5) is None
    assert heading_from_velocity(1.0, 0.0, 0.5) == pytest.approx(90.0)


# -- holds -----------------------------------------------------------------------------------


def _line_engine(hold_ms: int = 60_000) -> GuidanceEngine:
    roads = [RoadSpec("R", np.array([[0.0, 0.0], [200.0, 0.0]]))]
    spots = [SpotSite(f"P{i}", "Z", f"S{i}", 50.0 + 20.0 * i, -3.0) for i in range(4)]
    cfg = GuidanceConfig(hold_ms=hold_ms, keep_margin_m=25.0)
    return GuidanceEngine(RoadGraph(roads, cfg), spots, {s.spot: SpotState.FREE for s in spots})


def test_hold_sends_the_next_driver_elsewhere_and_expires() -> None:
    eng = _line_engine()
    g1 = eng.guide("car1", 10.0, 0.0, 90.0, 1_000)
    assert g1 is not None and g1.spot == "P0" and g1.hold is not None
    assert g1.hold.expires_ms == 61_000
    assert not eng.is_available("P0") and eng.is_available("P0", "car1")
    g2 = eng.guide("car2", 10.0, 0.0, 90.0, 2_000)
    assert g2 is not None and g2.spot == "P1"
    # car1 asks again: keeps its spot, and its hold is refreshed
    g1b = eng.guide("car1", 20.0, 0.0, 90.0, 3_000)
    assert g1b is not None and g1b.spot == "P0" and g1b.hold is not None
    assert g1b.hold.expires_ms == 63_000
    assert len(eng.holds()) == 2
    # expiry: after car2's hold ends, P1 is offered again
    assert [(h.vehicle, h.spot) for h in eng.expire(62_000)] == [("car2", "P1")]
    assert eng.hold_of("car2") is None
    g3 = eng.guide("car3", 10.0, 0.0, 90.0, 62_500)
    assert g3 is not None and g3.spot == "P1"
    # car1's hold (refreshed to 63 000) still stands at 62 500
    assert eng.hold_of("car1") is not None
    g4 = eng.guide("car4", 10.0, 0.0, 90.0, 63_000)
    assert g4 is not None and g4.spot == "P0"  # car1's hold is over
    assert eng.hold_of("car1") is None


def test_release_and_spot_taken_end_holds() -> None:
    eng = _line_engine()
    g1 = eng.guide("car1", 10.0, 0.0, 90.0, 0)
    assert g1 is not None and g1.spot == "P0"
    released = eng.release("car1")
    assert released is not None and released.spot == "P0"
    assert eng.release("car1") is None
    assert eng.is_available("P0")
    g1 = eng.guide("car1", 10.0, 0.0, 90.0, 0)
    assert g1 is not None and g1.spot == "P0"
    ended = eng.set_free("P0", False)  # car1 parked (or someone else did)
    assert [h.vehicle for h in ended] == ["car1"] and eng.hold_of("car1") is None
    g = eng.guide("car1", 10.0, 0.0, 90.0, 0)
    assert g is not None and g.spot == "P1"


def test_a_vehicle_moves_its_hold_when_it_passes_its_spot() -> None:
    eng = _line_engine()
    g = eng.guide("car1", 10.0, 0.0, 90.0, 0)
    assert g is not None and g.spot == "P0"
    g = eng.guide("car1", 75.0, 0.0, 90.0, 1_000)  # drove past P0 (x = 50)
    assert g is not None and g.spot == "P2" and eng.is_available("P0")
    assert [h.spot for h in eng.holds()] == ["P2"]
    # no hold requested: nothing placed, nothing moved
    g = eng.guide("car9", 10.0, 0.0, 90.0, 1_000, hold=False)
    assert g is not None and g.hold is None and eng.hold_of("car9") is None


def test_closed_unknown_and_held_spots_are_not_offered() -> None:
    eng = _line_engine()
    for sp in ("P0", "P1"):
        eng.set_free(sp, False)
    g = eng.guide("a", 10.0, 0.0, 90.0, 0)
    assert g is not None and g.spot == "P2"
    g = eng.guide("b", 10.0, 0.0, 90.0, 0)
    assert g is not None and g.spot == "P3"
    assert eng.guide("c", 10.0, 0.0, 90.0, 0) is None
    assert eng.available_count() == 0


def test_engine_follows_the_occupancy_book() -> None:
    roads = [RoadSpec("R", np.array([[0.0, 0.0], [200.0, 0.0]]))]
    spots = [SpotSite(f"P{i}", "Z", f"S{i}", 50.0 + 20.0 * i, -3.0) for i in range(3)]
    book = OccupancyBook([SpotSpec(s.spot, s.zone, s.sensor) for s in spots])
    eng = GuidanceEngine(RoadGraph(roads), spots, book.states())
    assert eng.guide("car", 10.0, 0.0, 90.0, 0) is None  # all unknown
    for i in range(3):
        rep = OccupancyReport(sensor=f"S{i}", seq=1, ts_ms=1_000, occupied=False)
        eng.apply_many(book.apply(rep, 1_000).changes)
    eng.apply_many(book.close("P0", 1_000))
    g = eng.guide("car", 10.0, 0.0, 90.0, 1_000)
    assert g is not None and g.spot == "P1"


# -- panels and the generated city -----------------------------------------------------------


def test_panels_show_zone_counts_and_arrows(campus: Site) -> None:
    book = OccupancyBook.from_site(campus)
    for i, s in enumerate(campus.sensors):
        book.apply(OccupancyReport(sensor=s.id, seq=1, ts_ms=0, occupied=i % 3 == 0), 0)
    counter = ZoneCounter.from_site(campus, book.states())
    board = PanelBoard.from_site(campus)
    (shown,) = board.displays(counter)
    assert [(ln.zone, ln.arrow) for ln in shown.lines] == [("Z1", "left"), ("Z2", "right")]
    for ln in shown.lines:
        assert ln.free == counter.counts(ln.zone, 0).free
        assert ln.status == counter.counts(ln.zone, 0).status
    assert board.affected(["Z2"]) == ["P1"] and board.affected(["nope"]) == []


def test_generated_city_panels_and_zone_queries() -> None:
    site = parse_site(generate_grid_for_spots(1500, 3))
    rng = np.random.default_rng(0)
    states = {
        s.spot: SpotState.FREE if rng.random() < 0.2 else SpotState.OCCUPIED for s in site.sensors
    }
    counter = ZoneCounter.from_site(site, states)
    board = PanelBoard.from_site(site)
    for d, panel in zip(board.displays(counter), site.panels, strict=True):
        assert [(ln.zone, ln.arrow) for ln in d.lines] == [(z.zone, z.arrow) for z in panel.zones]
        assert all(ln.free == counter.counts(ln.zone, 0).free for ln in d.lines)
    eng = GuidanceEngine.from_site(site, states=states)
    r = site.roads[5]
    p, t = _road_point(RoadSpec(r.id, r.xy), 0.5)
    for z in site.zones:
        g = eng.guide(f"car-{z.id}", float(p[0]), float(p[1]), _heading(t), 0, zone=z.id)
        has_free = counter.counts(z.id, 0).free > 0
        assert (g is not None) == has_free
        assert g is None or g.zone == z.id


def test_graph_computed_on_demand_equals_all_pairs() -> None:
    site = parse_site(generate_grid_for_spots(800, 1))
    rng = np.random.default_rng(2)
    states = {
        s.spot: SpotState.FREE if rng.random() < 0.1 else SpotState.OCCUPIED for s in site.sensors
    }
    full = GuidanceEngine.from_site(site, GuidanceConfig(), states)
    lazy = GuidanceEngine.from_site(site, GuidanceConfig(apsp_max_arcs=0, row_cache=4), states)
    assert full.graph.precomputed and not lazy.graph.precomputed and lazy.graph.nbytes == 0
    for q in range(40):
        r = site.roads[int(rng.integers(len(site.roads)))]
        p, t = _road_point(RoadSpec(r.id, r.xy), float(rng.uniform(0.2, 0.8)))
        h = _heading(t) if rng.random() < 0.5 else (_heading(t) + 180) % 360
        a = full.guide(f"v{q}", float(p[0]), float(p[1]), h, q, hold=False)
        b = lazy.guide(f"v{q}", float(p[0]), float(p[1]), h, q, hold=False)
        assert a is not None and b is not None
        assert a.distance_m == pytest.approx(b.distance_m, abs=1e-2)


def test_guidance_bench_runs_small_and_returns_its_keys() -> None:
    out = io.StringIO()
    res = bench.run(spots=1500, queries=300, seed=4, console=Console(file=out, width=120))
    assert res["bench"] == "guidance" and res["spots"] == 1500
    for key in ("p50_ms", "p99_ms", "p90_ms", "max_ms", "build_graph_s", "build_engine_s"):
        assert isinstance(res[key], float) and res[key] >= 0.0
    assert res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]
    assert res["queries"] == 300 and res["answered"] > 250
    assert "Guidance query latency" in out.getvalue()


def test_locate_finds_the_nearest_road_like_the_projection() -> None:
    site = parse_site(generate_grid_for_spots(1500, 5))
    graph = RoadGraph.from_site(site)
    rng = np.random.default_rng(3)
    lo, hi = graph.network.seg_a.min(axis=0) - 40, graph.network.seg_a.max(axis=0) + 40
    pts = rng.uniform(lo, hi, (400, 2))
    proj = graph.network.project(pts)
    for p, d in zip(pts, proj.distance_m, strict=True):
        starts = graph.locate(float(p[0]), float(p[1]), None)
        assert starts[0].off_road_m == pytest.approx(float(d), abs=1e-9)
        assert len(starts) == 2  # two-way streets: both directions without a heading
