"""Occupancy fault scenarios: no accepted occupancy change is ever lost.

Each scenario runs a router, the gateway and the parking service as processes, the parking
service on a PostgreSQL server of its own (``PrivatePostgres``), on a generated 2,000-spot
city grid. This process is the field: it publishes occupancy reports at ``rate_hz``, each
one turning its spot (a sensor after another) free or occupied, so every report is a
change. Mid-stream it injects one fault:

- ``parking-kill``: SIGKILL of the parking service, restarted ``down_s`` later;
- ``postgres-restart``: PostgreSQL stopped like a crash (``immediate``) and started again
  ``down_s`` later, the parking service running throughout;
- ``router-restart``: SIGKILL of the router, restarted on the same port ``down_s`` later
  (what the field sends while it is down never reaches the gateway: it is counted as
  sent, not accepted).

Then it waits until the parking service has applied the gateway's whole journal and its
database writer holds nothing, and checks the database against what the gateway accepted
(its journal, read back in full): ``accepted`` is the number of reports the gateway
accepted, ``expected`` the spot changes they make when applied in order by a fresh
``OccupancyBook``, ``applied`` how many of those are in the history table, ``lost`` the
difference (it must be 0), and ``inconsistent_spots`` the spots whose stored status is not
the one the accepted reports give. ``recovery_s`` runs from the end of the fault (the
restart) to the moment the parking service has applied every report the gateway had
accepted by then, and writes to its database again (the field still sending meanwhile);
``drained_s`` to the moment everything is applied and written once the field has stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import orjson
from rich.console import Console
from sqlalchemy import select
from sqlalchemy.orm import Session

from bench.faults import ScenarioResult
from bench.pg import PrivatePostgres
from bench.procs import ServiceProcess, start_router, wait_port
from field.grid import generate_grid_for_spots, write_site
from services.parking.models import OccupancyEventRow, SpotRow
from services.parking.occupancy import OccupancyBook
from services.parking.store import make_engine
from services.runtime.bus import BusError, BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.contracts import ContractError, JournalPage, OccupancyReport, decode
from shared.keys import SiteKeys, selector
from shared.site import Site, load_site

__all__ = ["OccupancyRig", "parking_kill", "postgres_restart", "router_restart_occupancy"]

Fault = Literal["parking-kill", "postgres-restart", "router-restart"]
GATEWAY = "0"


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


@dataclass
class _Progress:
    applied: int = -1
    head: int = -1
    backlog: int = -1
    writer_down: bool = True
    epoch_parking: int | None = None
    epoch_gateway: int | None = None

    @property
    def caught_up(self) -> bool:
        return (
            self.head > 0
            and self.applied == self.head
            and self.backlog == 0
            and self.epoch_parking == self.epoch_gateway
        )


class OccupancyRig:
    """Router, gateway and parking processes on a grid site; the field is this process."""

    def __init__(self, work: Path, pg: PrivatePostgres, spots: int = 2_000) -> None:
        self.work = work
        self.pg = pg
        self.site_path = work / "grid.geojson"
        write_site(generate_grid_for_spots(spots, seed=0), self.site_path)
        self.site: Site = load_site(self.site_path)
        self.keys = SiteKeys(self.site.id)
        self.router: ServiceProcess | None = None
        self.port = 0
        self.endpoint = ""
        self.procs: dict[str, ServiceProcess] = {}
        self.starts: dict[str, int] = {}

    def env(self) -> dict[str, str]:
        return {
            **{k: v for k, v in os.environ.items() if not k.startswith("PARKWISE_")},
            "PARKWISE_BUS_CONNECT": f'["{self.endpoint}"]',
            "DATABASE_URL": self.pg.url,
            "PYTHONUNBUFFERED": "1",
        }

    def start_router(self) -> float:
        n = self.starts.get("router", 0) + 1
        self.starts["router"] = n
        if self.router is None:
            self.router, self.endpoint = start_router(self.work, name=f"router-{n}")
            self.port = int(self.endpoint.rsplit(":", 1)[1])
            return time.monotonic()
        self.router = ServiceProcess(
            f"router-{n}", ["router", "--listen", self.endpoint], self.work, self.env()
        )
        return wait_port(self.port, self.router)

    def start(self, name: Literal["gateway", "parking"]) -> float:
        n = self.starts.get(name, 0) + 1
        self.starts[name] = n
        self.procs[name] = ServiceProcess(
            f"{name}-{n}", [name, str(self.site_path)], self.work, self.env()
        )
        return time.monotonic()

    def check_running(self) -> None:
        for proc in [*self.procs.values(), *([self.router] if self.router else [])]:
            if not proc.running:
                raise RuntimeError(f"{proc.name} exited: {proc.tail()}")

    def stop(self) -> None:
        for proc in reversed(list(self.procs.values())):
            proc.stop()
        if self.router is not None:
            self.router.stop()

    # -- the bus side ---------------------------------------------------------------------

    async def _page(self, bus: ZenohBus, after: int, limit: int) -> JournalPage | None:
        sel = selector(self.keys.journal_query(GATEWAY), {"after": after, "limit": limit})
        with contextlib.suppress(BusError, ContractError):
            for reply in await bus.query(sel, timeout_s=3.0):
                if not reply.error:
                    return decode(JournalPage, reply.payload)
        return None

    async def progress(self, bus: ZenohBus) -> _Progress:
        p = _Progress()
        page = await self._page(bus, 2**62, 1)
        if page is not None:
            p.head, p.epoch_gateway = page.head, page.epoch
        with contextlib.suppress(BusError, ValueError):
            for reply in await bus.query(self.keys.state("journal"), timeout_s=3.0):
                if reply.error:
                    continue
                (state,) = orjson.loads(reply.payload)
                cursors = {c["gateway"]: c for c in state["cursors"]}
                if GATEWAY in cursors:
                    p.applied = cursors[GATEWAY]["applied"]
                    p.epoch_parking = cursors[GATEWAY]["epoch"]
                p.backlog = state["writer"]["backlog"]
                p.writer_down = state["writer"]["down_s"] is not None
        return p

    async def recovered(self, bus: ZenohBus) -> float:
        """Until parking has applied (and is writing again) every entry the gateway had
        accepted when this was called (its first answer after): the gap is closed."""
        target = -1
        while True:
            p = await self.progress(bus)
            if target < 0 and p.head > 0:
                target = p.head
            same_run = p.epoch_parking == p.epoch_gateway
            if 0 < target <= p.applied and same_run and not p.writer_down:
                return time.monotonic()
            await asyncio.sleep(0.05)

    async def settled(
        self, bus: ZenohBus, sent: int, timeout_s: float = 10.0, quiet_s: float = 1.0
    ) -> None:
        """Until the gateway's journal holds ``sent`` entries, or has not grown for
        ``quiet_s`` (what the field sent during a router restart never arrives): the last
        reports the field sent may still be on their way when it stops."""
        deadline = time.monotonic() + timeout_s
        head, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            p = await self.progress(bus)
            if p.head >= sent:
                return
            if p.head != head:
                head, since = p.head, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                return
            await asyncio.sleep(0.05)

    async def caught_up(self, bus: ZenohBus, timeout_s: float = 60.0) -> float:
        """Until parking has applied the gateway's whole journal and written it all."""
        deadline = time.monotonic() + timeout_s
        while True:
            p = await self.progress(bus)
            if p.caught_up:
                return time.monotonic()
            self.check_running()
            if time.monotonic() > deadline:
                raise RuntimeError(f"parking did not catch up: {p}")
            await asyncio.sleep(0.05)

    async def accepted_reports(self, bus: ZenohBus) -> list[OccupancyReport]:
        """Every report the gateway accepted, from its journal, in order."""
        out: list[OccupancyReport] = []
        after = 0
        while True:
            page = await self._page(bus, after, 20_000)
            if page is None:
                raise RuntimeError("the gateway's journal did not answer")
            if not page.complete:
                raise RuntimeError("the gateway's journal no longer holds every entry")
            out.extend(e.report for e in page.entries)
            if not page.more:
                return out
            after = page.entries[-1].n


class _Field:
    """Occupancy reports at a rate, each flipping its spot: sensor after sensor."""

    def __init__(self, rig: OccupancyRig, bus: ZenohBus, rate_hz: float) -> None:
        self.rig, self.bus, self.rate_hz = rig, bus, rate_hz
        self.sensors = [s.id for s in rig.site.sensors]
        self.seq = dict.fromkeys(self.sensors, 0)
        self.occupied = dict.fromkeys(self.sensors, False)
        self.sent = 0
        self.stopped = False

    async def run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self.stopped:
            due = int((time.monotonic() - start) * self.rate_hz)
            while k < due:
                sensor = self.sensors[k % len(self.sensors)]
                self.seq[sensor] += 1
                self.occupied[sensor] = not self.occupied[sensor]
                payload = orjson.dumps(
                    {
                        "v": 1,
                        "sensor": sensor,
                        "seq": self.seq[sensor],
                        "ts_ms": _now_ms(),
                        "occupied": self.occupied[sensor],
                        "battery_v": 3.0,
                    }
                )
                await self.bus.publish(self.rig.keys.occupancy_report(sensor), payload)
                k += 1
                self.sent += 1
            await asyncio.sleep(0.005)


async def _scenario(
    work: Path,
    console: Console,
    fault: Fault,
    *,
    rate_hz: float = 400.0,
    before_s: float = 3.0,
    down_s: float = 1.5,
    after_s: float = 3.0,
) -> ScenarioResult:
    with PrivatePostgres() as pg:  # its own directory: the server may run as postgres
        rig = OccupancyRig(work, pg)
        rig.start_router()
        rig.start("gateway")
        rig.start("parking")
        try:
            settings = BusSettings(connect=[rig.endpoint], open_timeout_s=10.0)
            async with await ZenohBus.open(settings) as bus:
                # both services up: the gateway subscribed, parking answering its state
                probe = rig.keys.occupancy_report(rig.site.sensors[0].id)
                if not await bus.wait_for_subscribers(probe, timeout_s=60.0):
                    raise RuntimeError(f"no gateway: {rig.procs['gateway'].tail()}")
                if not await bus.wait_for_queryables(rig.keys.state("journal"), timeout_s=60.0):
                    raise RuntimeError(f"no parking: {rig.procs['parking'].tail()}")
                field = _Field(rig, bus, rate_hz)
                feeding = asyncio.create_task(field.run())
                await asyncio.sleep(before_s)
                fault_at = time.monotonic()
                sent_before = field.sent
                if fault == "parking-kill":
                    rig.procs["parking"].kill()
                    await asyncio.sleep(down_s)
                    back_at = rig.start("parking")
                elif fault == "postgres-restart":
                    pg.stop("immediate")
                    await asyncio.sleep(down_s)
                    back_at = pg.start()
                else:
                    assert rig.router is not None
                    rig.router.kill()
                    await asyncio.sleep(down_s)
                    back_at = rig.start_router()
                recovering = asyncio.create_task(rig.recovered(bus))
                await asyncio.sleep(after_s)
                recovered_at = await asyncio.wait_for(recovering, 60.0)
                field.stopped = True
                await feeding
                await rig.settled(bus, field.sent)
                caught_up_at = await rig.caught_up(bus)
                reports = await rig.accepted_reports(bus)
            result = _verify(rig, pg, reports, field.sent)
        finally:
            rig.stop()
    result.update(
        {
            "fault": fault,
            "down_s": round(back_at - fault_at, 3),
            "sent_before_fault": sent_before,
            "rate_hz": rate_hz,
        }
    )
    recovery = recovered_at - back_at
    result["drained_s"] = round(caught_up_at - back_at, 3)
    console.print(
        f"[bold]{fault}[/]: down {back_at - fault_at:.2f} s, gap closed {recovery:.2f} s after;"
        f" sent {field.sent}, accepted {result['accepted']}, changes {result['expected']},"
        f" in the database {result['applied']}, lost {result['lost']},"
        f" inconsistent spots {result['inconsistent_spots']}"
    )
    return ScenarioResult(
        name=fault,
        kind="occupancy",
        recovery_s=recovery,
        sent=field.sent,
        accepted=int(result.pop("accepted")),
        applied=int(result.pop("applied")),
        lost=int(result.pop("lost")),
        detail=result,
    )


def _verify(
    rig: OccupancyRig, pg: PrivatePostgres, reports: list[OccupancyReport], sent: int
) -> dict[str, Any]:
    """What the database holds against what the gateway accepted."""
    book = OccupancyBook.from_site(rig.site)
    now = max((r.ts_ms for r in reports), default=0) + 1
    expected = {(c.spot, c.ts_ms, str(c.new)) for c in book.apply_many(reports, now)}
    engine = make_engine(pg.url)
    try:
        with Session(engine) as s:
            rows = s.execute(
                select(OccupancyEventRow.spot_id, OccupancyEventRow.ts_ms, OccupancyEventRow.status)
            )
            stored = {(a, b, c) for a, b, c in rows.tuples()}
            status = {r.id: r.status for r in s.scalars(select(SpotRow))}
    finally:
        engine.dispose()
    final = {spot: str(state) for spot, state in book.states().items()}
    return {
        "accepted": len(reports),
        "expected": len(expected),
        "applied": len(expected & stored),
        "lost": len(expected - stored),
        "not_accepted": sent - len(reports),
        "inconsistent_spots": sum(status.get(spot) != st for spot, st in final.items()),
    }


def _sync(fault: Fault) -> Callable[..., ScenarioResult]:
    def run(
        work: Path, console: Console, *, before_s: float = 3.0, after_s: float = 3.0
    ) -> ScenarioResult:
        """The scenario with ``before_s`` of traffic before the fault and ``after_s`` after
        the service is back."""
        work.mkdir(parents=True, exist_ok=True)
        return asyncio.run(_scenario(work, console, fault, before_s=before_s, after_s=after_s))

    run.__name__ = fault.replace("-", "_")
    return run


parking_kill = _sync("parking-kill")
postgres_restart = _sync("postgres-restart")
router_restart_occupancy = _sync("router-restart")
