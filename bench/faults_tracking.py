"""The tracking fault: ``kill -9`` of a shard's owner while a hot standby watches it.

Real processes over real Zenoh: a router (``parkwise router``), then two tracking
instances of shard 0 of 1, ``tracking-a`` started first (it owns the shard) and
``tracking-b`` (its standby), sharing one ``--state-dir``. This process is the field: it
publishes the RSSI reports of simulated drives (``VEHICLES`` vehicles on road R1, one
report every ``PERIOD_S`` each, stamped with the wall clock) straight on the shard's
measurement key (a measurement frame of one report each), and receives every estimate.
After ``BEFORE_S`` of traffic the owner gets SIGKILL; the traffic goes on for ``AFTER_S``.

Measured:

- ``recovery_s``: from the kill to the first estimate received of a report sent after the
  kill (only the standby can have made it; a report every ``PERIOD_S / VEHICLES`` s, so
  this includes up to that much waiting for traffic);
- ``sent``: reports published; ``accepted``: reports the tracking instances counted
  (from their stats: the owner's polled just before the kill, the standby's at the end,
  its replays included);
  ``applied``: distinct reports with an estimate;
- ``lost``: reports sent after the kill that never got an estimate; ``lost_before_kill``
  in ``detail`` counts those sent in the second before the kill (the owner's last ticks,
  which the standby must replay);
- ``detail``: whether the resumed tracks continued (same vehicles, confirmed, distance to
  their last estimate before the kill), how often both instances reported owning the shard
  when polled (every 0.1 s; must be 0), the owner token's changes, duplicate estimates
  (reports the owner had applied after its last snapshot, estimated again by the standby).

With ``restart=True`` the standby, now the owner, is killed as well and a third instance
starts alone on the same state directory: ``detail["restart"]`` says how long it took from
its start to its first estimate and whether it resumed the tracks (confirmed at once).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from rich.console import Console

from bench.faults import ScenarioResult
from bench.procs import ROOT, ServiceProcess, start_router
from field.simulator.channel import RadioChannel
from field.simulator.scenario import simulate_arrays
from field.simulator.trajectory import drive_along_road
from services.runtime.bus import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import RssiReading, RssiReport, TrackEstimate, decode, encode
from shared.frames import join_frame, meas_frame_head
from shared.keys import SiteKeys
from shared.site import Site, load_site

__all__ = ["Field", "start_tracking", "tracking_kill"]


SITE_PATH = ROOT / "deploy" / "sites" / "uab-campus.geojson"
VEHICLES = 4
PERIOD_S = 0.2
BEFORE_S = 6.0
AFTER_S = 4.0
START_S = 30.0  # a child's start (imports, Zenoh) on a loaded machine


def start_tracking(work: Path, endpoint: str, name: str, *extra: str) -> ServiceProcess:
    """A tracking instance of shard 0 of 1 named ``name``, without self-calibration."""
    args = ["tracking", "uab-campus", "--instance", name, "--no-self-calibrate"]
    return ServiceProcess(name, [*args, "--connect", endpoint, *extra], work)


@dataclass
class Field:
    """Simulated drives sent live on the shard's key, and the estimates that come back."""

    site: Site
    bus: ZenohBus
    vehicles: int = VEHICLES
    sent: dict[tuple[str, int], float] = field(default_factory=dict)  # -> monotonic time
    got: list[tuple[float, TrackEstimate]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.keys = SiteKeys(self.site.id)
        self.head = meas_frame_head("faults")
        traj = drive_along_road(self.site, "R1", 5.0 / 3.6)
        self.rssi = [
            simulate_arrays(
                self.site, traj, RadioChannel(), seed=500 + v, vehicle=v, report_period_s=PERIOD_S
            ).rssi_dbm
            for v in range(self.vehicles)
        ]
        self.ids = [s.id for s in self.site.sensors]
        self.step = 0
        self.tracks = self.bus.subscribe(self.keys.tracks(), queue_size=1_000_000)

    def report(self, v: int, k: int, ts_ms: int) -> RssiReport:
        row = self.rssi[v][k % len(self.rssi[v])]
        heard = np.flatnonzero(np.isfinite(row))
        return RssiReport.model_construct(
            v=1,
            station=f"obu-f-{v}",
            vehicle=f"f-{v}",
            seq=k,
            ts_ms=ts_ms,
            readings=tuple(
                RssiReading.model_construct(sensor=self.ids[j], rssi_dbm=float(row[j]))
                for j in heard
            ),
        )

    async def feed(self, seconds: float) -> None:
        """Send for ``seconds``: each vehicle every ``PERIOD_S``, the vehicles staggered."""
        end = time.monotonic() + seconds
        gap = PERIOD_S / self.vehicles
        while time.monotonic() < end:
            for v in range(self.vehicles):
                rep = self.report(v, self.step, time.time_ns() // 1_000_000)
                key = self.keys.measurement_frame(0)
                await self.bus.publish(key, join_frame(self.head, [encode(rep)]))
                self.sent[(rep.vehicle, rep.ts_ms)] = time.monotonic()
                await asyncio.sleep(gap)
                self.collect()
            self.step += 1

    def collect(self) -> None:
        while (s := self.tracks.get_nowait()) is not None:
            self.got.append((time.monotonic(), decode(TrackEstimate, s.payload)))

    async def drain(self, seconds: float = 1.0) -> None:
        """Collect what is still on its way."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.collect()
            await asyncio.sleep(0.02)


async def stats(bus: ZenohBus, name: str) -> dict[str, Any]:
    """The stats of one tracking instance ({} when it does not answer)."""
    try:
        replies = await bus.query(SiteKeys("uab-campus").state("tracking", name), timeout_s=1.0)
    except TimeoutError:
        return {}
    for r in replies:
        if r.ok:
            value = orjson.loads(r.payload)
            if isinstance(value, list) and value and isinstance(value[0], dict):
                return value[0]
    return {}


async def until_role(bus: ZenohBus, name: str, role: str, timeout_s: float = START_S) -> None:
    """Wait until an instance reports ``role`` (owner or standby)."""
    deadline = time.monotonic() + timeout_s
    while (await stats(bus, name)).get("role") != role:
        if time.monotonic() > deadline:
            raise TimeoutError(f"{name} never became {role}")
        await asyncio.sleep(0.05)


async def _watch_owners(bus: ZenohBus, names: list[str], log: list[int]) -> None:
    """Poll the instances' stats; ``log`` gets how many own shard 0 at each poll."""
    while True:
        owners = 0
        for n in names:
            owners += 0 in (await stats(bus, n)).get("owned", [])
        log.append(owners)
        await asyncio.sleep(0.1)


def _estimated(fld: Field) -> set[tuple[str, int]]:
    return {(e.vehicle, e.ts_ms) for _, e in fld.got}


async def _run(work: Path, console: Console, restart: bool) -> ScenarioResult:
    site = load_site(SITE_PATH)
    state = work / "state"
    router, endpoint = start_router(work, timeout_s=START_S)
    children = [router]
    try:
        async with await ZenohBus.open(BusSettings(connect=[endpoint])) as bus:
            owner_key = SiteKeys(site.id).alive("tracking", "shard-0")
            owner_events = bus.watch_liveliness(owner_key)
            fld = Field(site, bus)
            common = ("--state-dir", str(state), "--snapshot-ms", "250", "--settle-ms", "300")
            a = start_tracking(work, endpoint, "tracking-a", *common)
            children.append(a)
            await until_role(bus, "tracking-a", "owner")
            b = start_tracking(work, endpoint, "tracking-b", *common)
            children.append(b)
            await until_role(bus, "tracking-b", "standby")
            console.print("tracking kill: owner tracking-a, standby tracking-b, feeding")
            polls: list[int] = []
            watcher = asyncio.create_task(_watch_owners(bus, ["tracking-a", "tracking-b"], polls))
            await fld.feed(BEFORE_S)
            standby_before = await stats(bus, "tracking-b")
            owner_before = await stats(bus, "tracking-a")
            last_before = {e.vehicle: e for _, e in fld.got}
            kill_wall_ms = time.time_ns() // 1_000_000
            t_kill = time.monotonic()
            a.kill()
            await fld.feed(AFTER_S)
            await fld.drain()
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
            standby_after = await stats(bus, "tracking-b")
            # what the standby made of reports sent after the kill
            resumed = [
                (t, e)
                for t, e in fld.got
                if t > t_kill and e.ts_ms > kill_wall_ms and (e.vehicle, e.ts_ms) in fld.sent
            ]
            recovery = resumed[0][0] - t_kill if resumed else None
            first: dict[str, TrackEstimate] = {}
            for _, e in resumed:
                first.setdefault(e.vehicle, e)
            jumps = {
                v: float(np.hypot(e.x_m - last_before[v].x_m, e.y_m - last_before[v].y_m))
                for v, e in first.items()
                if v in last_before
            }
            done = _estimated(fld)
            after = [k for k in fld.sent if k[1] > kill_wall_ms]
            lost = sum(k not in done for k in after)
            late = [k for k, t in fld.sent.items() if t_kill - 1.0 <= t <= t_kill]
            per_report = Counter((e.vehicle, e.ts_ms) for _, e in fld.got)
            changes = []
            while (ev := owner_events.get_nowait()) is not None:
                changes.append(ev.alive)
            detail: dict[str, Any] = {
                "continued": sorted(first) == sorted(last_before)
                and all(e.status == "confirmed" for e in first.values()),
                "first_status": {v: e.status for v, e in first.items()},
                "max_jump_m": round(max(jumps.values()), 2) if jumps else None,
                "double_owner_polls": sum(n > 1 for n in polls),
                "polls": len(polls),
                "owner_token_changes": changes,
                "standby_estimates_before_kill": standby_before.get("estimates", 0),
                "standby_role_before_kill": standby_before.get("role"),
                "owner_role_before_kill": owner_before.get("role"),
                "role_after": standby_after.get("role"),
                "takeovers": standby_after.get("takeovers"),
                "replayed": standby_after.get("replayed", 0),
                "duplicates": sum(n - 1 for n in per_report.values() if n > 1),
                "lost_before_kill": sum(k not in done for k in late),
            }
            accepted = owner_before.get("measurements", 0) + standby_after.get("measurements", 0)
            result = ScenarioResult(
                name="tracking-kill",
                kind="tracking",
                recovery_s=recovery,
                sent=len(fld.sent),
                accepted=int(accepted),
                applied=len(done & set(fld.sent)),
                lost=lost,
                detail=detail,
            )
            if restart:
                detail["restart"] = await _restart(work, endpoint, fld, b, common, children)
            return result
    finally:
        for child in reversed(children):
            child.stop()


async def _restart(
    work: Path,
    endpoint: str,
    fld: Field,
    b: ServiceProcess,
    common: tuple[str, ...],
    children: list[ServiceProcess],
) -> dict[str, Any]:
    """Kill the remaining owner and start one instance alone on the state directory."""
    last = {e.vehicle: e for _, e in fld.got}
    b.kill()
    c = start_tracking(work, endpoint, "tracking-c", *common)
    children.append(c)
    t_start = time.monotonic()
    await until_role(fld.bus, "tracking-c", "owner")
    claimed = await stats(fld.bus, "tracking-c")
    t_owner = time.monotonic()
    fld.got.clear()
    await fld.feed(2.0)
    await fld.drain(0.5)
    first: dict[str, TrackEstimate] = {}
    fed = [(t, e) for t, e in fld.got if (e.vehicle, e.ts_ms) in fld.sent]  # no coasting
    for _, e in fed:
        first.setdefault(e.vehicle, e)
    return {
        "start_to_owner_s": round(t_owner - t_start, 3),
        "first_estimate_after_owner_s": (round(fed[0][0] - t_owner, 3) if fed else None),
        "resumed_tracks": claimed.get("tracks"),
        "takeovers": claimed.get("takeovers"),
        "continued": sorted(first) == sorted(last)
        and all(e.status == "confirmed" for e in first.values()),
        "max_jump_m": round(
            max(
                float(np.hypot(e.x_m - last[v].x_m, e.y_m - last[v].y_m)) for v, e in first.items()
            ),
            2,
        )
        if first
        else None,
    }


def tracking_kill(work: Path, console: Console, restart: bool = False) -> ScenarioResult:
    """The kill -9 with a hot standby (module doc); ``restart`` adds the restart from file."""
    work.mkdir(parents=True, exist_ok=True)
    result = asyncio.run(_run(work, console, restart))
    console.print(
        f"tracking kill: recovery {result.recovery_s}, sent {result.sent},"
        f" applied {result.applied}, lost {result.lost}"
    )
    return result
