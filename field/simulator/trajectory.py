"""Vehicle trajectories: piecewise constant-curvature, constant-acceleration motion.

A trajectory is a time-ordered list of ``Segment`` s. Within one segment the path
curvature ``kappa`` (1/m, positive to the left) and the tangential acceleration ``a`` are
constant. With ``tau = t - t0`` the time into the segment:

    v(tau)   = v0 + a tau                       speed, m/s
    s(tau)   = v0 tau + a tau^2 / 2             distance along the path, m
    psi(tau) = psi0 + kappa s                   heading, rad counter-clockwise from east
    omega    = kappa v                          turn rate, rad/s (positive: turning left)
    x(tau)   = x0 + s (cos psi0 S(u) - sin psi0 C(u))
    y(tau)   = y0 + s (sin psi0 S(u) + cos psi0 C(u)),    u = kappa s

with ``S(u) = sin(u) / u`` and ``C(u) = (1 - cos u) / u = sin(u/2) * sin(u/2) / (u/2)``,
both evaluated through ``numpy.sinc`` so that straights (``u = 0``) need no branch. These
are the exact integrals of ``dx/ds = cos psi``, ``dy/ds = sin psi``. The segment kinds:

- straight: ``kappa = 0, a = 0``;
- coordinated turn: ``a = 0``, constant speed and turn rate ``omega = kappa v``, the
  motion of the study's nearly-coordinated-turn model (state ``[x vx y vy omega]``);
- speed change: ``a != 0`` (on a straight or an arc);
- stop: ``v0 = 0, a = 0``, a dwell in place; a turnaround (at a dead end) is a stop whose
  heading turns at a constant rate ``spin``: ``psi(tau) = psi0 + spin tau``, ``omega = spin``.

Along a site's roads, a route is a chain of road traversals sharing junctions. Its
polyline is rounded at every vertex by a circular fillet: for a deflection ``theta``
between the incoming and outgoing directions the arc has radius ``R`` and tangent length
``l = R tan(|theta|/2)`` on either side of the vertex. ``R = v^2 / a_lat`` from the cruise
speed and a lateral acceleration limit (or a given radius), reduced if the tangent would
not fit into half of the neighbouring polyline edges (the whole edge at either end of the
route). Where the route doubles back (a U-turn at a dead end) it is cut in two: the vehicle
brakes to a halt, turns round on the spot and drives back. On an arc the speed is limited to
``sqrt(a_lat R)``; the speed profile is then planned over the pieces (lines and arcs) with
a forward pass (acceleration limit) and a backward pass (deceleration limit) on the
junction speeds, and inside each piece accelerate / cruise / decelerate phases. The
motion is C1: position, heading and speed are continuous; the turn rate steps at the
ends of an arc, as in the coordinated-turn model.

The along-road coordinate (``along_m``, metres from the road's first vertex, the frame of
``shared.site.Road``) is exact on straight pieces. On a fillet, the first half of the arc
is mapped linearly onto the incoming road up to the vertex and the second half onto the
outgoing road from it, so ``along_m`` stays continuous and monotone on each road.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from shared.arrays import BoolArray, FloatArray, IntArray
from shared.site import Site

__all__ = [
    "RoadGraph",
    "RouteLeg",
    "Segment",
    "Trajectory",
    "TrajectoryBuilder",
    "TrajectoryState",
    "drive_along_road",
    "random_route",
    "route_trajectory",
    "urban_trajectory",
]


_EPS_T = 1e-9  # s: shorter phases are dropped
_EPS_S = 1e-9  # m: shorter pieces are dropped


def _advance(
    x0: npt.ArrayLike,
    y0: npt.ArrayLike,
    h0: npt.ArrayLike,
    kappa: npt.ArrayLike,
    s: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position and heading after ``s`` metres on an arc of curvature ``kappa``."""
    s_ = np.asarray(s, dtype=float)
    h = np.asarray(h0, dtype=float)
    u = np.asarray(kappa, dtype=float) * s_
    sinc_u = np.sinc(u / np.pi)
    cinc_u = np.sin(0.5 * u) * np.sinc(u / (2.0 * np.pi))
    ch, sh = np.cos(h), np.sin(h)
    x = np.asarray(x0, dtype=float) + s_ * (ch * sinc_u - sh * cinc_u)
    y = np.asarray(y0, dtype=float) + s_ * (sh * sinc_u + ch * cinc_u)
    return x, y, h + u


def _advance1(
    x0: float, y0: float, h0: float, kappa: float, s: float
) -> tuple[float, float, float]:
    """``_advance`` for one point, in plain floats (route construction)."""
    u = kappa * s
    if u == 0.0:
        sinc_u, cinc_u = 1.0, 0.0
    else:
        sinc_u = math.sin(u) / u
        cinc_u = 2.0 * math.sin(0.5 * u) ** 2 / u
    ch, sh = math.cos(h0), math.sin(h0)
    return x0 + s * (ch * sinc_u - sh * cinc_u), y0 + s * (sh * sinc_u + ch * cinc_u), h0 + u


def _wrap(angle: FloatArray) -> FloatArray:
    return np.asarray((angle + np.pi) % (2.0 * np.pi) - np.pi, dtype=float)


@dataclass(frozen=True)
class Segment:
    """One piece of motion with constant curvature and constant tangential acceleration."""

    t0_s: float
    duration_s: float
    x0_m: float
    y0_m: float
    heading0_rad: float
    speed0_mps: float
    accel_mps2: float = 0.0
    curvature_1pm: float = 0.0
    road: str | None = None
    along0_m: float = math.nan
    along_rate: float = 0.0  # d(along_m) / d(path distance); signed, 0 when off-road
    spin_radps: float = 0.0  # heading rate while standing still (a turnaround)

    def __post_init__(self) -> None:
        if self.spin_radps and (self.speed0_mps or self.accel_mps2):
            raise ValueError("only a standing vehicle can spin")

    @property
    def length_m(self) -> float:
        tau = self.duration_s
        return self.speed0_mps * tau + 0.5 * self.accel_mps2 * tau * tau

    @property
    def speed1_mps(self) -> float:
        return max(0.0, self.speed0_mps + self.accel_mps2 * self.duration_s)

    def end_pose(self) -> tuple[float, float, float]:
        """``(x_m, y_m, heading_rad)`` at the end of the segment."""
        x, y, h = _advance1(
            self.x0_m, self.y0_m, self.heading0_rad, self.curvature_1pm, self.length_m
        )
        return x, y, h + self.spin_radps * self.duration_s


@dataclass(frozen=True)
class TrajectoryState:
    """A trajectory sampled at times ``t_s``; every array has the shape of ``t_s``.

    Outside ``[t_start, t_end]`` the state is the one at the nearest end and ``active`` is
    false. ``road_index`` indexes ``road_ids`` (-1: off-road); ``along_m`` is NaN off-road.
    """

    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    vx_mps: FloatArray
    vy_mps: FloatArray
    heading_rad: FloatArray  # counter-clockwise from east, in [-pi, pi)
    omega_radps: FloatArray
    speed_mps: FloatArray
    accel_mps2: FloatArray  # tangential
    distance_m: FloatArray  # path length travelled since the start
    road_index: IntArray
    along_m: FloatArray
    active: BoolArray
    road_ids: tuple[str, ...]

    @property
    def xy(self) -> FloatArray:
        """``(..., 2)`` positions."""
        return np.stack([self.x_m, self.y_m], axis=-1)

    @property
    def compass_deg(self) -> FloatArray:
        """Heading in degrees clockwise from north, in [0, 360)."""
        return np.asarray((90.0 - np.degrees(self.heading_rad)) % 360.0, dtype=float)

    def road(self, i: int) -> str | None:
        """The road id at flat sample ``i`` (None off-road)."""
        k = int(self.road_index.ravel()[i])
        return None if k < 0 else self.road_ids[k]


class Trajectory:
    """A vehicle's motion as contiguous segments, sampled at any times (vectorized)."""

    def __init__(self, segments: Sequence[Segment]) -> None:
        segs = tuple(s for s in segments if s.duration_s > _EPS_T)
        if not segs:
            if not segments:
                raise ValueError("a trajectory needs at least one segment")
            segs = (segments[0],)
        for a, b in itertools.pairwise(segs):
            if abs(a.t0_s + a.duration_s - b.t0_s) > 1e-6:
                raise ValueError(f"segments are not contiguous in time at t={b.t0_s}")
        self.segments = segs
        road_ids: list[str] = []
        for s in segs:
            if s.road is not None and s.road not in road_ids:
                road_ids.append(s.road)
        self.road_ids = tuple(road_ids)
        lut = {r: i for i, r in enumerate(road_ids)}
        self._t0 = np.array([s.t0_s for s in segs])
        self._dur = np.array([s.duration_s for s in segs])
        self._x0 = np.array([s.x0_m for s in segs])
        self._y0 = np.array([s.y0_m for s in segs])
        self._h0 = np.array([s.heading0_rad for s in segs])
        self._v0 = np.array([s.speed0_mps for s in segs])
        self._a = np.array([s.accel_mps2 for s in segs])
        self._k = np.array([s.curvature_1pm for s in segs])
        self._road = np.array([-1 if s.road is None else lut[s.road] for s in segs], dtype=np.int64)
        self._along0 = np.array([s.along0_m for s in segs])
        self._rate = np.array([s.along_rate for s in segs])
        self._spin = np.array([s.spin_radps for s in segs])
        lengths = np.array([s.length_m for s in segs])
        self._cum0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        self.length_m = float(lengths.sum())

    @property
    def t_start_s(self) -> float:
        return float(self._t0[0])

    @property
    def t_end_s(self) -> float:
        return float(self._t0[-1] + self._dur[-1])

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    def __repr__(self) -> str:
        return (
            f"Trajectory({len(self.segments)} segments, t {self.t_start_s:.1f}-"
            f"{self.t_end_s:.1f} s, {self.length_m:.1f} m)"
        )

    def sample(self, t_s: npt.ArrayLike) -> TrajectoryState:
        """The state at times ``t_s`` (any shape), by the closed forms of the module."""
        t = np.asarray(t_s, dtype=float)
        tf = t.ravel()
        tc = np.clip(tf, self.t_start_s, self.t_end_s)
        k = np.clip(np.searchsorted(self._t0, tc, side="right") - 1, 0, len(self._t0) - 1)
        tau = np.clip(tc - self._t0[k], 0.0, self._dur[k])
        v0, a, kap = self._v0[k], self._a[k], self._k[k]
        s = tau * (v0 + 0.5 * a * tau)
        v = np.maximum(v0 + a * tau, 0.0)
        x, y, h = _advance(self._x0[k], self._y0[k], self._h0[k], kap, s)
        spin = self._spin[k]
        h = h + spin * tau
        road = self._road[k]
        along = np.where(road >= 0, self._along0[k] + self._rate[k] * s, np.nan)
        c, sn = np.cos(h), np.sin(h)
        shp = t.shape
        return TrajectoryState(
            t_s=t.copy(),
            x_m=x.reshape(shp),
            y_m=y.reshape(shp),
            vx_mps=(v * c).reshape(shp),
            vy_mps=(v * sn).reshape(shp),
            heading_rad=_wrap(h).reshape(shp),
            omega_radps=(kap * v + spin).reshape(shp),
            speed_mps=v.reshape(shp),
            accel_mps2=a.reshape(shp),
            distance_m=(self._cum0[k] + s).reshape(shp),
            road_index=road.reshape(shp),
            along_m=along.reshape(shp),
            active=((tf >= self.t_start_s) & (tf <= self.t_end_s)).reshape(shp),
            road_ids=self.road_ids,
        )

    def shifted(self, dt_s: float) -> Trajectory:
        """The same motion ``dt_s`` seconds later."""
        return Trajectory([dataclasses.replace(s, t0_s=s.t0_s + dt_s) for s in self.segments])


class TrajectoryBuilder:
    """Chains motion primitives from a start pose; each method appends and returns self."""

    def __init__(
        self,
        x_m: float = 0.0,
        y_m: float = 0.0,
        heading_deg: float = 0.0,
        speed_mps: float = 0.0,
        t0_s: float = 0.0,
    ) -> None:
        if speed_mps < 0:
            raise ValueError("speed must be >= 0")
        self._x, self._y = float(x_m), float(y_m)
        self._h = math.radians(heading_deg)
        self._v = float(speed_mps)
        self._t = float(t0_s)
        self._segments: list[Segment] = []

    @property
    def speed_mps(self) -> float:
        return self._v

    def _append(self, duration: float, accel: float = 0.0, kappa: float = 0.0) -> None:
        if duration < 0 or not math.isfinite(duration):
            raise ValueError(f"bad segment duration {duration}")
        seg = Segment(self._t, duration, self._x, self._y, self._h, self._v, accel, kappa)
        self._segments.append(seg)
        self._x, self._y, self._h = seg.end_pose()
        self._v = seg.speed1_mps if accel != 0.0 else self._v
        self._t += duration

    def straight(
        self, length_m: float | None = None, duration_s: float | None = None
    ) -> TrajectoryBuilder:
        """Constant speed, straight ahead, for a length or a duration."""
        if (length_m is None) == (duration_s is None):
            raise ValueError("give exactly one of length_m and duration_s")
        if duration_s is None:
            assert length_m is not None
            if self._v <= 0:
                raise ValueError("a straight by length needs a positive speed")
            duration_s = length_m / self._v
        self._append(duration_s)
        return self

    def turn(
        self, angle_deg: float, rate_degps: float | None = None, radius_m: float | None = None
    ) -> TrajectoryBuilder:
        """A coordinated turn at the current speed; positive angles turn left."""
        if self._v <= 0:
            raise ValueError("a coordinated turn needs a positive speed")
        if (rate_degps is None) == (radius_m is None):
            raise ValueError("give exactly one of rate_degps and radius_m")
        angle = math.radians(angle_deg)
        if angle == 0.0:
            return self
        if rate_degps is not None:
            omega = math.radians(abs(rate_degps))
            if omega <= 0:
                raise ValueError("turn rate must be positive")
            kappa = math.copysign(omega / self._v, angle)
            duration = abs(angle) / omega
        else:
            assert radius_m is not None
            if radius_m <= 0:
                raise ValueError("turn radius must be positive")
            kappa = math.copysign(1.0 / radius_m, angle)
            duration = abs(angle) * radius_m / self._v
        self._append(duration, kappa=kappa)
        return self

    def change_speed(self, to_mps: float, accel_mps2: float) -> TrajectoryBuilder:
        """Accelerate or brake on a straight at ``|accel_mps2|`` to ``to_mps``."""
        if to_mps < 0 or accel_mps2 == 0:
            raise ValueError("target speed must be >= 0 and acceleration non-zero")
        dv = to_mps - self._v
        if dv == 0:
            return self
        a = math.copysign(abs(accel_mps2), dv)
        self._append(dv / a, accel=a)
        self._v = float(to_mps)
        return self

    def stop(self, dwell_s: float, decel_mps2: float | None = None) -> TrajectoryBuilder:
        """Dwell at zero speed, braking first at ``decel_mps2`` if still moving."""
        if self._v > 0:
            if decel_mps2 is None:
                raise ValueError("moving: give decel_mps2 to brake before the stop")
            self.change_speed(0.0, decel_mps2)
        self._append(dwell_s)
        return self

    def build(self) -> Trajectory:
        return Trajectory(self._segments)


def urban_trajectory(
    n_legs: int,
    leg_m: float = 100.0,
    speed_mps: float = 10.0,
    turn_deg: float = 90.0,
    turn_rate_degps: float = 10.0,
    *,
    turns: Literal["alternate", "random", "left", "right"] = "alternate",
    seed: int | None = None,
    x0_m: float = 0.0,
    y0_m: float = 0.0,
    heading_deg: float = 0.0,
    t0_s: float = 0.0,
) -> Trajectory:
    """The study's simulation trajectory: straights at constant speed joined by turns.

    ``n_legs`` straights of ``leg_m`` at ``speed_mps``, joined by ``n_legs - 1``
    coordinated turns of ``turn_deg`` at ``turn_rate_degps`` (10 m/s and 10 deg/s: radius
    57.3 m, 9 s per 90-degree turn). Directions alternate left/right, all one way, or are
    drawn by ``seed``.
    """
    if n_legs < 1:
        raise ValueError("n_legs must be >= 1")
    rng = np.random.default_rng(seed)
    b = TrajectoryBuilder(x0_m, y0_m, heading_deg, speed_mps, t0_s)
    for i in range(n_legs):
        if i > 0:
            if turns == "alternate":
                sign = 1.0 if i % 2 else -1.0
            elif turns == "left":
                sign = 1.0
            elif turns == "right":
                sign = -1.0
            else:
                sign = 1.0 if rng.random() < 0.5 else -1.0
            b.turn(sign * turn_deg, rate_degps=turn_rate_degps)
        b.straight(length_m=leg_m)
    return b.build()


# --- road network ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RoadGraph:
    """The directed road graph of a site: junctions are road endpoints within a tolerance.

    ``out_edges[node]`` lists the traversals ``(road, forward)`` leaving a junction; a
    two-way road leaves from both ends, a one-way road only from its first vertex.
    """

    road_ids: tuple[str, ...]
    polylines: tuple[FloatArray, ...]
    vertex_along_m: tuple[FloatArray, ...]
    oneway: tuple[bool, ...]
    node_xy: FloatArray
    road_nodes: IntArray  # (n_roads, 2): junction at the first and the last vertex
    out_edges: tuple[tuple[tuple[int, bool], ...], ...]
    junction_tol_m: float
    _lut: dict[str, int] = field(repr=False)

    @classmethod
    def from_site(cls, site: Site, junction_tol_m: float = 0.5) -> RoadGraph:
        polylines = tuple(np.asarray(r.xy, dtype=float) for r in site.roads)
        along = tuple(
            np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
            for p in polylines
        )
        ends = np.array([[p[0], p[-1]] for p in polylines]).reshape(-1, 2)
        n_ends = len(ends)
        pairs = cKDTree(ends).query_pairs(junction_tol_m, output_type="ndarray")
        adj = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_ends, n_ends))
        _, labels = connected_components(adj, directed=False)
        # renumber junctions in order of first appearance, for stable ids
        _, first = np.unique(labels, return_index=True)
        order = np.argsort(first)
        remap = np.empty(len(order), dtype=np.int64)
        remap[order] = np.arange(len(order))
        node_of_end = remap[labels]
        n_nodes = len(order)
        node_xy = np.zeros((n_nodes, 2))
        np.add.at(node_xy, node_of_end, ends)
        node_xy /= np.bincount(node_of_end, minlength=n_nodes)[:, None]
        road_nodes = node_of_end.reshape(-1, 2).astype(np.int64)
        out: list[list[tuple[int, bool]]] = [[] for _ in range(n_nodes)]
        for i, r in enumerate(site.roads):
            out[int(road_nodes[i, 0])].append((i, True))
            if not r.oneway:
                out[int(road_nodes[i, 1])].append((i, False))
        ids = tuple(r.id for r in site.roads)
        return cls(
            ids,
            polylines,
            along,
            tuple(r.oneway for r in site.roads),
            node_xy,
            road_nodes,
            tuple(tuple(o) for o in out),
            junction_tol_m,
            {r: i for i, r in enumerate(ids)},
        )

    def index(self, road_id: str) -> int:
        try:
            return self._lut[road_id]
        except KeyError:
            raise KeyError(f"no road {road_id!r}") from None

    def length_m(self, road: int) -> float:
        return float(self.vertex_along_m[road][-1])

    @property
    def lengths_m(self) -> FloatArray:
        return np.array([a[-1] for a in self.vertex_along_m])

    def point_at(self, road: int, along_m: float) -> FloatArray:
        """The point ``along_m`` metres from the first vertex of ``road``."""
        p, a = self.polylines[road], self.vertex_along_m[road]
        s = min(max(float(along_m), 0.0), float(a[-1]))
        k = min(max(bisect.bisect_right(a.tolist(), s) - 1, 0), len(a) - 2)
        f = (s - a[k]) / (a[k + 1] - a[k])
        return np.asarray(p[k] + f * (p[k + 1] - p[k]), dtype=float)

    def n_components(self) -> int:
        """Weakly connected components of the road graph (1 for a connected network)."""
        n = len(self.node_xy)
        adj = coo_matrix(
            (np.ones(len(self.road_nodes)), (self.road_nodes[:, 0], self.road_nodes[:, 1])),
            shape=(n, n),
        )
        count, _ = connected_components(adj, directed=False)
        return int(count)


@dataclass(frozen=True)
class RouteLeg:
    """One traversal of a road from ``start_m`` to ``end_m`` (its along-road frame)."""

    road: int
    start_m: float
    end_m: float

    @property
    def forward(self) -> bool:
        return self.end_m >= self.start_m

    @property
    def length_m(self) -> float:
        return abs(self.end_m - self.start_m)


def random_route(
    graph: RoadGraph, rng: np.random.Generator, length_m: float, *, start: RouteLeg | None = None
) -> list[RouteLeg]:
    """A random drive of at least ``length_m`` through the network.

    It starts at a uniformly random point of the network (or on ``start``), in a random
    allowed direction, and at every junction takes one of the traversals leaving it at
    random, never straight back along the road it came by, except at a dead end of a
    two-way road, where it turns round (``route_trajectory`` stops and turns on the spot).
    A one-way dead end ends the route early.
    """
    if start is None:
        lengths = graph.lengths_m
        road = int(rng.choice(len(lengths), p=lengths / lengths.sum()))
        forward = bool(graph.oneway[road] or rng.random() < 0.5)
        length = float(lengths[road])
        start = RouteLeg(road, float(rng.uniform(0.0, length)), length if forward else 0.0)
    legs = [start]
    total = start.length_m
    while total < length_m:
        last = legs[-1]
        node = int(graph.road_nodes[last.road, 1 if last.forward else 0])
        options = [o for o in graph.out_edges[node] if o[0] != last.road]
        if not options:
            options = [o for o in graph.out_edges[node] if o[0] == last.road]
            if not options:
                break
        road, forward = options[int(rng.integers(len(options)))]
        length = graph.length_m(road)
        legs.append(RouteLeg(road, 0.0 if forward else length, length if forward else 0.0))
        total += length
    return legs


@dataclass(frozen=True)
class _Piece:
    """A geometric piece of a route: a line (kappa 0) or an arc, with its road mapping."""

    x0: float
    y0: float
    h0: float
    length: float
    kappa: float
    road: int
    along0: float
    rate: float
    vmax: float

    def at(self, s: float) -> tuple[float, float, float]:
        return _advance1(self.x0, self.y0, self.h0, self.kappa, s)

    def split(self, s: float) -> tuple[_Piece, _Piece]:
        x, y, h = self.at(s)
        a = _Piece(
            self.x0, self.y0, self.h0, s, self.kappa, self.road, self.along0, self.rate, self.vmax
        )
        b = _Piece(
            x,
            y,
            h,
            self.length - s,
            self.kappa,
            self.road,
            self.along0 + self.rate * s,
            self.rate,
            self.vmax,
        )
        return a, b


def _route_polyline(
    graph: RoadGraph, legs: Sequence[RouteLeg]
) -> tuple[FloatArray, IntArray, FloatArray, FloatArray]:
    """Vertices of a route and, per edge, its road, along-road start and direction."""
    pts: list[FloatArray] = []
    edge_road: list[int] = []
    edge_along: list[float] = []
    edge_sign: list[float] = []
    for leg in legs:
        if leg.length_m <= _EPS_S:
            continue
        a = graph.vertex_along_m[leg.road]
        lo, hi = sorted((leg.start_m, leg.end_m))
        if lo < -1e-6 or hi > a[-1] + 1e-6:
            raise ValueError(f"leg {leg} is outside road {graph.road_ids[leg.road]}")
        inner = np.flatnonzero((a > lo + 1e-6) & (a < hi - 1e-6))
        stations = [lo, *a[inner].tolist(), hi]
        if not leg.forward:
            stations.reverse()
        sign = 1.0 if leg.forward else -1.0
        leg_pts = [graph.point_at(leg.road, s) for s in stations]
        if pts:
            gap = float(np.linalg.norm(pts[-1] - leg_pts[0]))
            if gap > graph.junction_tol_m + 1e-6:
                raise ValueError(
                    f"route legs are not connected ({gap:.3f} m apart) at road "
                    f"{graph.road_ids[leg.road]}"
                )
            leg_pts = leg_pts[1:]
        else:
            pts.append(leg_pts[0])
            leg_pts = leg_pts[1:]
        for s, p in zip(stations[:-1], leg_pts, strict=True):
            pts.append(p)
            edge_road.append(leg.road)
            edge_along.append(s)
            edge_sign.append(sign)
    if len(pts) < 2:
        raise ValueError("the route has zero length")
    return (
        np.array(pts),
        np.array(edge_road, dtype=np.int64),
        np.array(edge_along),
        np.array(edge_sign),
    )


def _path_pieces(
    pts: FloatArray,
    e_road: IntArray,
    e_along: FloatArray,
    e_sign: FloatArray,
    speed_mps: float,
    lat_accel_mps2: float,
    r_des: float,
) -> list[_Piece]:
    """Lines and fillet arcs (each arc in two halves, one per road) of a polyline."""
    vec = np.diff(pts, axis=0)
    length = np.linalg.norm(vec, axis=1)
    unit = vec / length[:, None]
    n_e = len(length)
    tl = [0.0] * (n_e + 1)  # tangent length at each vertex (0 at the ends)
    radius = [math.inf] * (n_e + 1)
    theta = [0.0] * (n_e + 1)
    for v in range(1, n_e):
        u1, u2 = unit[v - 1], unit[v]
        th = math.atan2(u1[0] * u2[1] - u1[1] * u2[0], float(u1 @ u2))
        if abs(th) < 1e-9:
            continue
        avail = min(
            length[v - 1] * (1.0 if v == 1 else 0.5), length[v] * (1.0 if v == n_e - 1 else 0.5)
        )
        t_half = math.tan(abs(th) / 2.0)
        r = min(r_des, float(avail) / t_half)
        theta[v], radius[v], tl[v] = th, r, r * t_half
    len_ = length.tolist()
    pieces: list[_Piece] = []
    for e in range(n_e):
        road, a0, sg = int(e_road[e]), float(e_along[e]), float(e_sign[e])
        if e > 0 and tl[e] > 0:  # the fillet at vertex e, second half on this edge's road
            prev = pieces[-1]
            xm, ym, hm = prev.at(prev.length)
            half = radius[e] * abs(theta[e]) / 2.0
            pieces.append(
                _Piece(xm, ym, hm, half, prev.kappa, road, a0, sg * tl[e] / half, prev.vmax)
            )
        lin = len_[e] - tl[e] - tl[e + 1]
        x0, y0 = (pts[e] + unit[e] * tl[e]).tolist()
        h = math.atan2(unit[e][1], unit[e][0])
        if lin > _EPS_S:
            pieces.append(_Piece(x0, y0, h, lin, 0.0, road, a0 + sg * tl[e], sg, speed_mps))
        if e < n_e - 1 and tl[e + 1] > 0:  # first half of the next fillet, on this road
            v = e + 1
            half = radius[v] * abs(theta[v]) / 2.0
            xs, ys = (pts[v] - unit[e] * tl[v]).tolist()
            vmax = math.sqrt(lat_accel_mps2 * radius[v])
            vmax = speed_mps if vmax >= speed_mps * (1 - 1e-9) else vmax
            kappa = math.copysign(1.0 / radius[v], theta[v])
            along0 = a0 + sg * (len_[e] - tl[v])
            pieces.append(_Piece(xs, ys, h, half, kappa, road, along0, sg * tl[v] / half, vmax))
    return pieces


def _route_pieces(
    graph: RoadGraph,
    legs: Sequence[RouteLeg],
    speed_mps: float,
    lat_accel_mps2: float,
    corner_radius_m: float | None,
) -> tuple[list[_Piece], list[int]]:
    """The pieces of a route, and the pieces that start after a turnaround.

    Where the route doubles back (a U-turn at a dead end, deflection near 180 degrees) the
    polyline is cut: the vehicle stops there and turns on the spot.
    """
    pts, e_road, e_along, e_sign = _route_polyline(graph, legs)
    unit = np.diff(pts, axis=0)
    unit /= np.linalg.norm(unit, axis=1)[:, None]
    dots = np.einsum("ij,ij->i", unit[:-1], unit[1:])
    cuts = (np.flatnonzero(dots < math.cos(math.pi - 1e-3)) + 1).tolist()  # vertex indices
    r_des = corner_radius_m if corner_radius_m is not None else speed_mps**2 / lat_accel_mps2
    pieces: list[_Piece] = []
    turnarounds: list[int] = []
    bounds = [0, *cuts, len(pts) - 1]
    for lo, hi in itertools.pairwise(bounds):
        if lo:
            turnarounds.append(len(pieces))
        pieces += _path_pieces(
            pts[lo : hi + 1],
            e_road[lo:hi],
            e_along[lo:hi],
            e_sign[lo:hi],
            speed_mps,
            lat_accel_mps2,
            r_des,
        )
    return pieces, turnarounds


def route_trajectory(
    graph: RoadGraph,
    legs: Sequence[RouteLeg],
    speed_mps: float,
    *,
    t0_s: float = 0.0,
    start_speed_mps: float | None = None,
    end_speed_mps: float | None = None,
    lat_accel_mps2: float = 2.0,
    corner_radius_m: float | None = None,
    accel_mps2: float = 1.5,
    decel_mps2: float = 2.0,
    stops: Sequence[tuple[float, float]] = (),
    turnaround_s: float = 8.0,
) -> Trajectory:
    """A smooth drive along a route at cruise ``speed_mps``.

    Corners are rounded by fillets (radius from ``lat_accel_mps2`` or ``corner_radius_m``,
    see the module docstring); the vehicle slows for arcs too tight for its speed. It
    starts at ``start_speed_mps`` and ends at ``end_speed_mps`` (default: the cruise
    speed). ``stops`` are ``(distance along the route in m, dwell in s)``: the vehicle
    brakes to a halt there and waits. Where the route doubles back on itself (a U-turn at
    a dead end) the vehicle halts and turns round on the spot in ``turnaround_s``, its
    heading turning at a constant rate (counter-clockwise).
    """
    if speed_mps <= 0 or lat_accel_mps2 <= 0 or accel_mps2 <= 0 or decel_mps2 <= 0:
        raise ValueError("speed and acceleration limits must be positive")
    if turnaround_s <= 0:
        raise ValueError("turnaround_s must be positive")
    pieces, turnarounds = _route_pieces(graph, legs, speed_mps, lat_accel_mps2, corner_radius_m)
    # waits at the start of piece j (j == N: at the end); spins where the route turns round
    waits: dict[int, float] = dict.fromkeys(turnarounds, 0.0)
    spins: dict[int, tuple[float, float]] = {}  # (heading on arrival, turn)
    for j in turnarounds:
        h_in = pieces[j - 1].at(pieces[j - 1].length)[2]
        turn = (pieces[j].h0 - h_in + math.pi) % (2 * math.pi) - math.pi
        spins[j] = (h_in, math.pi if abs(turn) > math.pi - 1e-3 else turn)
        waits[j] = turnaround_s
    total = sum(p.length for p in pieces)
    for s_stop, dwell in sorted(stops):
        if dwell < 0:
            raise ValueError("a stop's dwell must be >= 0")
        s = min(max(float(s_stop), 0.0), total)
        starts = np.concatenate([[0.0], np.cumsum([p.length for p in pieces])])
        j = int(np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(pieces) - 1))
        off = s - float(starts[j])
        if off <= 1e-6:
            key = j
        elif pieces[j].length - off <= 1e-6:
            key = j + 1
        else:
            head, tail = pieces[j].split(off)
            pieces[j : j + 1] = [head, tail]
            waits = {(k + 1 if k > j else k): w for k, w in waits.items()}
            spins = {(k + 1 if k > j else k): w for k, w in spins.items()}
            key = j + 1
        waits[key] = waits.get(key, 0.0) + float(dwell)
    n = len(pieces)
    vmax = np.array([p.vmax for p in pieces])
    lengths = np.array([p.length for p in pieces])
    u = np.empty(n + 1)
    u[1:n] = np.minimum(vmax[:-1], vmax[1:])
    u[0] = min(speed_mps if start_speed_mps is None else start_speed_mps, vmax[0])
    u[n] = min(speed_mps if end_speed_mps is None else end_speed_mps, vmax[-1])
    for j in waits:
        u[j] = 0.0
    for j in range(1, n + 1):
        u[j] = min(u[j], math.sqrt(u[j - 1] ** 2 + 2 * accel_mps2 * lengths[j - 1]))
    for j in range(n - 1, -1, -1):
        u[j] = min(u[j], math.sqrt(u[j + 1] ** 2 + 2 * decel_mps2 * lengths[j]))
    segs: list[Segment] = []
    t = t0_s
    names = graph.road_ids

    def wait_at(p: _Piece, s: float, wait: float, spin: tuple[float, float] | None) -> None:
        nonlocal t
        x, y, h = p.at(s)
        rate = 0.0
        if spin is not None:  # turn round from the heading of arrival to the way out
            h, rate = spin[0], spin[1] / wait
        along = float(p.along0 + p.rate * s)
        segs.append(Segment(t, wait, x, y, h, 0.0, 0.0, p.kappa, names[p.road], along, 0.0, rate))
        t += wait

    for j, p in enumerate(pieces):
        if waits.get(j, 0.0) > 0:
            wait_at(p, 0.0, waits[j], spins.get(j))
        u0, u1, L, a, d = u[j], u[j + 1], p.length, accel_mps2, decel_mps2
        vp = math.sqrt(max(0.0, (2 * a * d * L + d * u0**2 + a * u1**2) / (a + d)))
        vp = max(min(p.vmax, vp), u0, u1)
        dist_a = (vp**2 - u0**2) / (2 * a)
        dist_c = (vp**2 - u1**2) / (2 * d)
        dist_b = max(0.0, L - dist_a - dist_c)
        s = 0.0
        for v0, acc, dur, dist in (
            (u0, a, (vp - u0) / a, dist_a),
            (vp, 0.0, dist_b / vp if vp > 0 else 0.0, dist_b),
            (vp, -d, (vp - u1) / d, dist_c),
        ):
            if dur <= _EPS_T:
                continue
            x, y, h = p.at(s)
            along = p.along0 + p.rate * s
            segs.append(
                Segment(
                    t, float(dur), x, y, h, float(v0), acc, p.kappa, names[p.road], along, p.rate
                )
            )
            t += dur
            s += dist
    if waits.get(n, 0.0) > 0:
        wait_at(pieces[-1], pieces[-1].length, waits[n], None)
    return Trajectory(segs)


def drive_along_road(
    site: Site,
    road_id: str,
    speed_mps: float,
    *,
    reverse: bool = False,
    t0_s: float = 0.0,
    stops: Sequence[tuple[float, float]] = (),
    lat_accel_mps2: float = 2.0,
    corner_radius_m: float | None = None,
    graph: RoadGraph | None = None,
) -> Trajectory:
    """Constant speed along one road from one end to the other (the field experiment).

    The reference study drove R1 of uab-campus at 10 and 20 km/h (2.78 and 5.56 m/s).
    The vehicle is at cruise speed from the first to the last vertex; it slows only for
    polyline corners too tight for ``lat_accel_mps2`` and at ``stops``.
    """
    g = graph or RoadGraph.from_site(site)
    r = g.index(road_id)
    length = g.length_m(r)
    leg = RouteLeg(r, length, 0.0) if reverse else RouteLeg(r, 0.0, length)
    return route_trajectory(
        g,
        [leg],
        speed_mps,
        t0_s=t0_s,
        stops=stops,
        lat_accel_mps2=lat_accel_mps2,
        corner_radius_m=corner_radius_m,
    )
