"""Typed clients of the services behind the API, one per service, over the bus.

Each method sends one query, decodes the reply contract (``shared.replies``) and returns
it; a refusal raises ``ServiceRefused`` carrying the refusal's code, and a service that does
not answer (no queryable, a timeout, a bus error) raises ``ServiceRefused`` with the code
``unavailable``. Which HTTP status a code means is the API layer's business (``errors``).

    ServiceRefused           a service refused the query, or could not be asked
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal, TypeVar

import orjson
from pydantic import BaseModel

from services.api.metrics import ApiMetrics
from services.runtime.bus import Bus, QueryTimeout
from services.runtime.bus.base import BusError
from shared.contracts import (
    ContractError,
    GuidanceAnswer,
    PanelState,
    TrackEstimate,
    ZoneState,
    decode,
)
from shared.keys import KeySpaceError, SiteKeys, selector
from shared.replies import (
    AuditEntry,
    HistoryPoint,
    HoldReleased,
    JournalStats,
    RefusalCode,
    RejectStats,
    SensorItem,
    SiteSummary,
    SpotAction,
    SpotItem,
    TrackingStats,
    decode_items,
    decode_refusal,
)

__all__ = ["GatewayClient", "ParkingClient", "ServiceRefused", "TrackingClient"]

M = TypeVar("M", bound=BaseModel)
Params = Mapping[str, str | int | float]


class ServiceRefused(Exception):  # noqa: N818 (it is the refusal, not a failure to report)
    """A service refused a query (``code`` says why), or could not be asked (unavailable)."""

    def __init__(self, service: str, code: RefusalCode, detail: str) -> None:
        super().__init__(f"{service}: {code}: {detail}")
        self.service = service
        self.code = code
        self.detail = detail


class _BusClient:
    """Queries to one service: the first reply, decoded; refusals and silence raised."""

    service = "service"

    def __init__(
        self, bus: Bus, keys: SiteKeys, metrics: ApiMetrics | None, timeout_s: float
    ) -> None:
        self.bus = bus
        self.keys = keys
        self.metrics = metrics
        self.timeout_s = timeout_s

    def _count(self, key: str, outcome: str) -> None:
        if self.metrics is not None:
            label = "/".join(key.split("/query/", 1)[-1].split("/")[0:2])
            self.metrics.bus_queries.labels(label, outcome).inc()

    def _unavailable(self, detail: str) -> ServiceRefused:
        return ServiceRefused(self.service, RefusalCode.UNAVAILABLE, detail)

    async def _ask(
        self, key: str, params: Params | None = None, payload: bytes | None = None
    ) -> bytes:
        try:
            sel = selector(key, params or {})
        except KeySpaceError as exc:
            raise ServiceRefused(self.service, RefusalCode.INVALID, str(exc)) from exc
        try:
            replies = await self.bus.query(sel, payload, timeout_s=self.timeout_s)
        except QueryTimeout as exc:
            self._count(key, "timeout")
            raise self._unavailable(f"the {self.service} service did not answer in time") from exc
        except BusError as exc:
            self._count(key, "bus_error")
            raise self._unavailable(f"bus error: {exc}") from exc
        if not replies:
            self._count(key, "unreachable")
            raise self._unavailable(f"no {self.service} service is reachable")
        reply = replies[0]
        if reply.error:
            self._count(key, "refused")
            refusal = decode_refusal(reply.payload)
            raise ServiceRefused(self.service, refusal.code, refusal.detail)
        self._count(key, "ok")
        return reply.payload

    def _bad_reply(self, exc: ContractError) -> ServiceRefused:
        return self._unavailable(f"the {self.service} service answered out of contract: {exc}")

    async def _one(
        self, kind: type[M], key: str, params: Params | None = None, payload: bytes | None = None
    ) -> M:
        data = await self._ask(key, params, payload)
        try:
            return decode(kind, data)
        except ContractError as exc:
            raise self._bad_reply(exc) from exc

    async def _items(self, kind: type[M], key: str, params: Params | None = None) -> tuple[M, ...]:
        data = await self._ask(key, params)
        try:
            return decode_items(kind, data)
        except ContractError as exc:
            raise self._bad_reply(exc) from exc

    async def _single(self, kind: type[M], key: str, params: Params | None = None) -> M:
        items = await self._items(kind, key, params)
        if len(items) != 1:
            raise self._unavailable(f"expected one {kind.__name__}, got {len(items)}")
        return items[0]


class ParkingClient(_BusClient):
    """The parking service: current state, history, the audit trail, guidance, actions."""

    service = "parking"

    async def zones(self, zone: str | None = None) -> tuple[ZoneState, ...]:
        return await self._items(ZoneState, self.keys.state("zones", zone))

    async def spots(self, spot: str | None = None) -> tuple[SpotItem, ...]:
        return await self._items(SpotItem, self.keys.state("spots", spot))

    async def panels(self, panel: str | None = None) -> tuple[PanelState, ...]:
        return await self._items(PanelState, self.keys.state("panels", panel))

    async def sensors(self, sensor: str | None = None) -> tuple[SensorItem, ...]:
        return await self._items(SensorItem, self.keys.state("sensors", sensor))

    async def vehicles(self, vehicle: str | None = None) -> tuple[TrackEstimate, ...]:
        return await self._items(TrackEstimate, self.keys.state("vehicles", vehicle))

    async def history(
        self, vehicle: str, since_ms: int, until_ms: int, limit: int
    ) -> tuple[HistoryPoint, ...]:
        params: Params = {
            "vehicle": vehicle,
            "since_ms": since_ms,
            "until_ms": until_ms,
            "limit": limit,
        }
        return await self._items(HistoryPoint, self.keys.state("history"), params)

    async def audit(self, since_ms: int, limit: int) -> tuple[AuditEntry, ...]:
        params = {"since_ms": since_ms, "limit": limit}
        return await self._items(AuditEntry, self.keys.state("audit"), params)

    async def site(self) -> SiteSummary:
        return await self._single(SiteSummary, self.keys.state("site"))

    async def journal(self) -> JournalStats:
        return await self._single(JournalStats, self.keys.state("journal"))

    async def guide(self, vehicle: str) -> GuidanceAnswer:
        return await self._one(GuidanceAnswer, self.keys.guidance(), {"vehicle": vehicle})

    async def release(self, vehicle: str) -> HoldReleased:
        params: Params = {"vehicle": vehicle, "release": 1}
        return await self._one(HoldReleased, self.keys.guidance(), params)

    async def spot_action(
        self, action: Literal["close", "reopen"], spot: str, actor: str, reason: str
    ) -> SpotAction:
        # free text (the reason) goes in the payload, never in the selector
        body = {"action": action, "spot": spot, "actor": actor, "reason": reason}
        return await self._one(SpotAction, self.keys.operator(), None, orjson.dumps(body))


class GatewayClient(_BusClient):
    """The gateway: what it accepted and refused."""

    service = "gateway"

    async def rejects(self) -> RejectStats:
        return await self._single(RejectStats, self.keys.state("rejects"))


class TrackingClient(_BusClient):
    """A tracking instance: its stats."""

    service = "tracking"

    async def stats(self, instance: str) -> TrackingStats:
        return await self._single(TrackingStats, self.keys.state("tracking", instance))
