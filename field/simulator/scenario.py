"""Scenarios: vehicles driving a site, their base stations' RSSI reports and the truth.

A scenario is a site, vehicles with their trajectories, a radio channel, the report
period (1 s) with an optional uniform jitter, a start epoch and a seed. ``simulate``
yields ``(t_ms, kind, model)`` in time order across vehicles: for every report an
``RssiReport`` (``kind == "rssi"``) followed by the vehicle's ``GroundTruth``
(``"truth"``) at the same ``ts_ms = start_ms + t_ms``.

Randomness: one numpy ``Generator`` per purpose and vehicle, each from
``SeedSequence(seed, spawn_key=key)``:

- ``(0,)`` the site: per-sensor offsets (shared by every vehicle);
- ``(1, n)`` vehicle ``n``'s trajectory (``random_scenario``);
- ``(2, n)`` vehicle ``n``'s radio (shadowing, fading, losses, outliers);
- ``(3, n)`` vehicle ``n``'s report clock (phase and jitter).

So a scenario is reproducible from its seed, and adding a vehicle changes nothing for the
others. The channel is sampled in fixed windows of the scenario clock (``WINDOW_S``), so
``simulate`` and ``simulate_arrays`` draw the same numbers for the same vehicle.

Reports: vehicle ``n`` is station ``obu-<n>`` on vehicle ``car-<n>``; ``seq`` counts from 0
per station; the first report comes a random phase in ``[0, period)`` after the vehicle's
start, then one every period (plus jitter in ``[-jitter, +jitter]``), while the trajectory
lasts. The RSSI is evaluated at the vehicle's position at ``ts_ms``. Readings are sorted
strongest first and quantized to 0.5 dB (``RadioChannel.resolution_db``) as base-station
firmware reports them, at most ``max_readings`` of them (the strongest; 32 by default: a
bounded report, whatever the density of sensors around the vehicle). A window in which
nothing was heard gives a report with no readings.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import orjson
from pydantic import BaseModel

from field.simulator.channel import PathSampler, RadioChannel, RadioField
from field.simulator.trajectory import (
    RoadGraph,
    Trajectory,
    TrajectoryState,
    random_route,
    route_trajectory,
)
from shared.arrays import FloatArray, IntArray
from shared.contracts import GroundTruth, RssiReport
from shared.site import Site

__all__ = [
    "DEFAULT_SPEED_KMH",
    "DEFAULT_START_MS",
    "WINDOW_S",
    "Kind",
    "Scenario",
    "SimulatedArrays",
    "Vehicle",
    "random_scenario",
    "rng_stream",
    "simulate",
    "simulate_arrays",
    "simulate_json",
    "simulate_payloads",
]

Kind = Literal["rssi", "truth"]

DEFAULT_START_MS = 1_765_533_600_000  # 2025-12-12T10:00:00Z
WINDOW_S = 60.0
DEFAULT_SPEED_KMH = (5.0, 40.0)  # random_scenario's cruise speeds, uniform
_SITE, _TRAJ, _RADIO, _CLOCK = 0, 1, 2, 3


def rng_stream(seed: int, *key: int) -> np.random.Generator:
    """The independent random stream ``key`` of a scenario seed."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


@dataclass(frozen=True)
class Vehicle:
    """A simulated vehicle with its base station."""

    index: int
    trajectory: Trajectory

    @property
    def vehicle_id(self) -> str:
        return f"car-{self.index}"

    @property
    def station_id(self) -> str:
        return f"obu-{self.index}"


@dataclass(frozen=True)
class Scenario:
    """Everything a simulation needs; ``channel=None`` is the site's configured channel."""

    site: Site
    vehicles: tuple[Vehicle, ...]
    channel: RadioChannel | None = None
    report_period_s: float = 1.0
    jitter_s: float = 0.0
    start_ms: int = DEFAULT_START_MS
    seed: int = 0
    duration_s: float | None = None  # reports only before this offset
    max_readings: int | None = 32  # a report carries at most the strongest this many

    def __post_init__(self) -> None:
        if self.report_period_s <= 0:
            raise ValueError("report_period_s must be positive")
        if not 0 <= self.jitter_s < self.report_period_s / 2:
            raise ValueError("jitter_s must be in [0, report_period_s / 2)")
        if len({v.index for v in self.vehicles}) != len(self.vehicles):
            raise ValueError("vehicle indices must be unique")
        if any(v.index < 0 for v in self.vehicles):
            raise ValueError("vehicle indices must be >= 0")
        if self.max_readings is not None and self.max_readings < 1:
            raise ValueError("max_readings must be >= 1")

    @property
    def radio(self) -> RadioChannel:
        return self.channel if self.channel is not None else RadioChannel.from_site(self.site)

    def draw_field(self) -> RadioField:
        """The scenario's per-sensor channel draw (stream ``(0,)``)."""
        return RadioField.for_site(self.site, self.radio, rng_stream(self.seed, _SITE))

    @property
    def end_s(self) -> float:
        ends = [v.trajectory.t_end_s for v in self.vehicles] or [0.0]
        end = max(ends)
        return end if self.duration_s is None else min(end, self.duration_s)


def _report_times_ms(
    traj: Trajectory,
    period_s: float,
    jitter_s: float,
    duration_s: float | None,
    rng: np.random.Generator,
) -> IntArray:
    t0 = traj.t_start_s
    t1 = traj.t_end_s if duration_s is None else min(traj.t_end_s, duration_s)
    phase = float(rng.uniform(0.0, period_s))
    count = max(0, math.floor((t1 - t0 - phase) / period_s) + 2)
    t = t0 + phase + period_s * np.arange(count)
    if jitter_s > 0:
        t = t + rng.uniform(-jitter_s, jitter_s, count)
    t_ms = np.round(t * 1000.0).astype(np.int64)
    keep = (t_ms >= math.ceil(t0 * 1000.0 - 1e-6)) & (t_ms <= math.floor(t1 * 1000.0 + 1e-6))
    keep &= t_ms >= 0
    if duration_s is not None:
        keep &= t_ms < round(duration_s * 1000.0)
    return np.asarray(t_ms[keep], dtype=np.int64)


class _VehicleRun:
    """One vehicle's report clock and radio, advanced window by window."""

    def __init__(self, scenario: Scenario, vehicle: Vehicle, radio: RadioField) -> None:
        self.vehicle = vehicle
        self.t_ms = _report_times_ms(
            vehicle.trajectory,
            scenario.report_period_s,
            scenario.jitter_s,
            scenario.duration_s,
            rng_stream(scenario.seed, _CLOCK, vehicle.index),
        )
        self.sampler: PathSampler = radio.path_sampler(
            rng_stream(scenario.seed, _RADIO, vehicle.index)
        )
        self.seq = 0

    def window(
        self, lo_ms: int, hi_ms: int
    ) -> tuple[IntArray, TrajectoryState, IntArray, FloatArray] | None:
        a, b = np.searchsorted(self.t_ms, [lo_ms, hi_ms], side="left")
        if a == b:
            return None
        t_ms = self.t_ms[a:b]
        state = self.vehicle.trajectory.sample(t_ms / 1000.0)
        idx, rssi = self.sampler.sample(state.xy, state.distance_m)
        return t_ms, state, idx, rssi


def _windows(end_s: float) -> Iterator[tuple[int, int]]:
    w_ms = round(WINDOW_S * 1000)
    for k in range(max(1, math.ceil(end_s * 1000 / w_ms) + 1)):
        yield k * w_ms, (k + 1) * w_ms


@dataclass(frozen=True)
class _Frame:
    """One vehicle's reports in one window, readings sorted strongest first."""

    vehicle: Vehicle
    seq0: int
    t_ms: list[int]
    state: TrajectoryState
    sensors: IntArray  # (B, m) sensor index, by decreasing RSSI (the unheard last)
    rssi: FloatArray  # (B, m) the RSSI in that order, NaN if unheard
    heard: list[int]  # per report, how many readings

    def rssi_payloads(self, start_ms: int, sensor_ids: Sequence[str]) -> list[dict[str, Any]]:
        vid, sid = self.vehicle.vehicle_id, self.vehicle.station_id
        out = []
        for k, (t, h, cols, vals) in enumerate(
            zip(self.t_ms, self.heard, self.sensors.tolist(), self.rssi.tolist(), strict=True)
        ):
            readings = [
                {"sensor": sensor_ids[c], "rssi_dbm": v}
                for c, v in zip(cols[:h], vals[:h], strict=True)
            ]
            out.append(
                {
                    "v": 1,
                    "station": sid,
                    "vehicle": vid,
                    "seq": self.seq0 + k,
                    "ts_ms": start_ms + t,
                    "readings": readings,
                }
            )
        return out

    def truth_payloads(self, start_ms: int) -> list[dict[str, Any]]:
        st = self.state
        names = [None, *st.road_ids]

        def rounded(a: FloatArray, digits: int) -> list[float]:
            out: list[float] = (np.round(a, digits) + 0.0).tolist()  # + 0.0: no -0.0
            return out

        cols = zip(
            self.t_ms,
            rounded(st.x_m, 4),
            rounded(st.y_m, 4),
            rounded(st.vx_mps, 4),
            rounded(st.vy_mps, 4),
            rounded(st.omega_radps, 6),
            rounded(st.along_m, 4),
            [names[k + 1] for k in st.road_index.tolist()],
            strict=True,
        )
        vid = self.vehicle.vehicle_id
        return [
            {
                "v": 1,
                "vehicle": vid,
                "ts_ms": start_ms + t,
                "x_m": x,
                "y_m": y,
                "vx_mps": vx,
                "vy_mps": vy,
                "omega_radps": om,
                "road": road,
                "along_m": None if road is None else al,
            }
            for t, x, y, vx, vy, om, al, road in cols
        ]


def _frames(scenario: Scenario) -> Iterator[list[_Frame]]:
    """Per window of the scenario clock, every vehicle's reports in it."""
    radio = scenario.draw_field()
    runs = sorted(
        (_VehicleRun(scenario, v, radio) for v in scenario.vehicles), key=lambda r: r.vehicle.index
    )
    for lo, hi in _windows(scenario.end_s):
        frames = []
        for run in runs:
            got = run.window(lo, hi)
            if got is None:
                continue
            t_ms, st, idx, rssi = got
            heard = ~np.isnan(rssi)
            count = heard.sum(axis=1)
            if scenario.max_readings is not None:
                np.minimum(count, scenario.max_readings, out=count)
            cols = heard.any(axis=0)  # drop the sensors nobody heard in this window
            idx, rssi = idx[cols], rssi[:, cols]
            order = np.argsort(np.where(heard[:, cols], -rssi, np.inf), axis=1, kind="stable")
            width = int(count.max()) if len(count) else 0
            order = order[:, :width]
            frames.append(
                _Frame(
                    run.vehicle,
                    run.seq,
                    t_ms.tolist(),
                    st,
                    idx[order],
                    np.take_along_axis(rssi, order, axis=1),
                    count.tolist(),
                )
            )
            run.seq += len(t_ms)
        yield frames


def simulate_payloads(scenario: Scenario) -> Iterator[tuple[int, Kind, dict[str, Any]]]:
    """``(t_ms, kind, payload)`` in time order, payloads as wire JSON objects.

    The messages of ``simulate``, unvalidated (``simulate`` validates each one).
    """
    ids = [s.id for s in scenario.site.sensors]
    for frames in _frames(scenario):
        batch: list[tuple[int, int, Kind, dict[str, Any]]] = []
        for f in frames:
            n = f.vehicle.index
            for t, rep, truth in zip(
                f.t_ms,
                f.rssi_payloads(scenario.start_ms, ids),
                f.truth_payloads(scenario.start_ms),
                strict=True,
            ):
                batch.append((t, n, "rssi", rep))
                batch.append((t, n, "truth", truth))
        batch.sort(key=lambda r: (r[0], r[1]))  # stable: rssi stays before its truth
        for t, _, kind, payload in batch:
            yield t, kind, payload


class _QuantizedJson(dict[int, bytes]):
    """``<RSSI>}``: the JSON of a quantized RSSI ``q * resolution`` closing its reading."""

    def __init__(self, resolution_db: float) -> None:
        super().__init__()
        self._res = resolution_db

    def __missing__(self, key: int) -> bytes:
        b = self[key] = orjson.dumps(key * self._res) + b"}"
        return b


def simulate_json(scenario: Scenario) -> Iterator[tuple[int, Kind, bytes]]:
    """``(t_ms, kind, payload JSON)``: the bytes ``orjson`` writes for ``simulate_payloads``.

    The fast path for trace files: a reading is joined from the cached JSON of its sensor
    and of its quantized value instead of building and encoding one dict per reading.
    """
    ids = [s.id for s in scenario.site.sensors]
    res = scenario.radio.resolution_db
    dumps = orjson.dumps
    heads = [b'{"sensor":' + dumps(i) + b',"rssi_dbm":' for i in ids]
    values = _QuantizedJson(res)
    for frames in _frames(scenario):
        batch: list[tuple[int, int, Kind, bytes | dict[str, Any]]] = []
        for f in frames:
            n = f.vehicle.index
            truths = f.truth_payloads(scenario.start_ms)
            reps: list[bytes | dict[str, Any]]
            if res <= 0:  # unquantized: the dicts, encoded when yielded
                reps = list(f.rssi_payloads(scenario.start_ms, ids))
            else:
                cols = f.sensors.tolist()
                qs = np.round(np.nan_to_num(f.rssi) / res).astype(np.int64).tolist()
                head = (
                    b'{"v":1,"station":'
                    + dumps(f.vehicle.station_id)
                    + b',"vehicle":'
                    + dumps(f.vehicle.vehicle_id)
                    + b',"seq":'
                )
                reps = []
                for k, (t, h) in enumerate(zip(f.t_ms, f.heard, strict=True)):
                    readings = b",".join(
                        [heads[c] + values[q] for c, q in zip(cols[k][:h], qs[k][:h], strict=True)]
                    )
                    reps.append(
                        b'%s%d,"ts_ms":%d,"readings":[%s]}'
                        % (head, f.seq0 + k, scenario.start_ms + t, readings)
                    )
            for t, rep, truth in zip(f.t_ms, reps, truths, strict=True):
                batch.append((t, n, "rssi", rep))
                batch.append((t, n, "truth", truth))
        batch.sort(key=lambda r: (r[0], r[1]))
        for t, _, kind, payload in batch:
            # truths are encoded only now: orjson's output keeps a 4 KiB buffer each
            yield t, kind, payload if isinstance(payload, bytes) else dumps(payload)


def simulate(scenario: Scenario) -> Iterator[tuple[int, Kind, BaseModel]]:
    """``(t_ms offset, kind, model)``: ``RssiReport`` s and ``GroundTruth`` in time order."""
    for t, kind, payload in simulate_payloads(scenario):
        model: BaseModel = (
            RssiReport.model_validate(payload)
            if kind == "rssi"
            else GroundTruth.model_validate(payload)
        )
        yield t, kind, model


@dataclass(frozen=True)
class SimulatedArrays:
    """One vehicle's reports as arrays: ``rssi_dbm[k, s]`` at ``t_s[k]``, NaN if unheard."""

    t_ms: IntArray  # (T,) offsets from the scenario start
    t_s: FloatArray  # (T,)
    rssi_dbm: FloatArray  # (T, n_sensors)
    truth: TrajectoryState  # at t_s
    sensor_xy: FloatArray  # (n_sensors, 2)
    p0_dbm: FloatArray  # (n_sensors,) true P0 of each sensor, offset included
    offsets_db: FloatArray  # (n_sensors,)
    channel: RadioChannel

    @property
    def truth_xy(self) -> FloatArray:
        return self.truth.xy


def simulate_arrays(
    site: Site,
    trajectory: Trajectory,
    channel: RadioChannel | None = None,
    *,
    seed: int = 0,
    vehicle: int = 0,
    report_period_s: float = 1.0,
    jitter_s: float = 0.0,
    duration_s: float | None = None,
) -> SimulatedArrays:
    """One vehicle's RSSI as a dense ``(T, n_sensors)`` array, for benchmarks.

    The numbers are those ``simulate`` produces for a scenario with the same seed, channel
    and a vehicle of index ``vehicle`` on ``trajectory``.
    """
    scen = Scenario(
        site,
        (Vehicle(vehicle, trajectory),),
        channel,
        report_period_s,
        jitter_s,
        seed=seed,
        duration_s=duration_s,
    )
    radio = scen.draw_field()
    run = _VehicleRun(scen, scen.vehicles[0], radio)
    n = radio.n_sensors
    rssi = np.full((len(run.t_ms), n), np.nan)
    row = 0
    for lo, hi in _windows(scen.end_s):
        got = run.window(lo, hi)
        if got is None:
            continue
        t_ms, _, idx, block = got
        rssi[row : row + len(t_ms), idx] = block
        row += len(t_ms)
    cap = scen.max_readings
    if cap is not None and n > cap:
        # as in the reports: only the strongest ``cap`` readings are kept
        weakest = np.argsort(np.where(np.isnan(rssi), np.inf, -rssi), axis=1)[:, cap:]
        np.put_along_axis(rssi, weakest, np.nan, axis=1)
    t_s = run.t_ms / 1000.0
    return SimulatedArrays(
        run.t_ms,
        t_s,
        rssi,
        trajectory.sample(t_s),
        radio.sensor_xy,
        radio.p0_dbm,
        radio.offsets_db,
        radio.channel,
    )


def random_scenario(
    site: Site,
    n_vehicles: int,
    duration_s: float,
    seed: int,
    channel: RadioChannel | None = None,
    *,
    speed_kmh: tuple[float, float] = DEFAULT_SPEED_KMH,
    speed_choices_kmh: Sequence[float] | None = None,
    stop_rate_per_km: float = 1.0,
    dwell_s: tuple[float, float] = (5.0, 30.0),
    stagger_s: float | None = None,
    start_at_rest: bool = True,
    report_period_s: float = 1.0,
    jitter_s: float = 0.02,
    start_ms: int = DEFAULT_START_MS,
    graph: RoadGraph | None = None,
) -> Scenario:
    """Vehicles driving random routes through the site's road network.

    Vehicle ``n`` (stream ``(1, n)``) starts at a time uniform in ``[0, stagger_s]``
    (default ``min(60, duration / 5)``) at a uniformly random point of the network, from
    rest, cruises at a speed uniform in ``speed_kmh`` (or one of ``speed_choices_kmh``),
    takes a random turn at every junction, and stops ``stop_rate_per_km`` times per km on
    average (Poisson) for a dwell uniform in ``dwell_s``.
    """
    if n_vehicles < 0 or duration_s <= 0:
        raise ValueError("need n_vehicles >= 0 and duration_s > 0")
    g = graph or RoadGraph.from_site(site)
    stagger = min(60.0, duration_s / 5.0) if stagger_s is None else stagger_s
    vehicles = []
    for n in range(n_vehicles):
        rng = rng_stream(seed, _TRAJ, n)
        t0 = float(rng.uniform(0.0, stagger))
        if speed_choices_kmh:
            kmh = float(speed_choices_kmh[int(rng.integers(len(speed_choices_kmh)))])
        else:
            kmh = float(rng.uniform(*speed_kmh))
        v = kmh / 3.6
        need = v * max(duration_s - t0, 1.0) + 100.0
        legs = random_route(g, rng, need)
        route_len = sum(leg.length_m for leg in legs)
        n_stops = int(rng.poisson(stop_rate_per_km * route_len / 1000.0))
        where = np.sort(rng.uniform(0.05, 0.95, n_stops)) * route_len
        waits = rng.uniform(dwell_s[0], dwell_s[1], n_stops)
        traj = route_trajectory(
            g,
            legs,
            v,
            t0_s=t0,
            start_speed_mps=0.0 if start_at_rest else None,
            stops=list(zip(where.tolist(), waits.tolist(), strict=True)),
        )
        vehicles.append(Vehicle(n, traj))
    return Scenario(
        site, tuple(vehicles), channel, report_period_s, jitter_s, start_ms, seed, duration_s
    )
