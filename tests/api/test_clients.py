"""The typed service clients: replies decoded to their contracts, refusals raised with
their code, and the one mapping of codes to HTTP statuses."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from services.api.clients import GatewayClient, ParkingClient, ServiceRefused, TrackingClient
from services.api.deps import STATUS_OF, parking_client
from services.runtime.bus import MemoryBus, MemoryNetwork, Query, QueryRefused
from shared.replies import RefusalCode, refusal
from tests.api.conftest import KEYS, stack

pytestmark = pytest.mark.anyio


async def _refusing(code: RefusalCode) -> tuple[MemoryBus, MemoryBus]:
    net = MemoryNetwork()
    service, api = MemoryBus(net), MemoryBus(net)

    async def refuse(query: Query) -> bytes:
        raise QueryRefused(refusal(code, "whatever the text says"))

    service.declare_queryable(KEYS.state_queryable(), refuse)
    return service, api


@pytest.mark.parametrize("code", list(RefusalCode))
async def test_a_refusal_raises_with_its_code(code: RefusalCode) -> None:
    _, api = await _refusing(code)
    with pytest.raises(ServiceRefused) as info:
        await ParkingClient(api, KEYS, None, 1.0).zones("Z1")
    assert info.value.code == code and info.value.service == "parking"


async def test_silence_and_replies_out_of_contract_are_unavailable() -> None:
    net = MemoryNetwork()
    service, api = MemoryBus(net), MemoryBus(net)
    with pytest.raises(ServiceRefused) as info:
        await GatewayClient(api, KEYS, None, 0.2).rejects()
    assert info.value.code == RefusalCode.UNAVAILABLE

    async def sloppy(query: Query) -> bytes:
        return b'[{"instance": "tracking-0"}]'

    service.declare_queryable(KEYS.state_queryable(), sloppy)
    with pytest.raises(ServiceRefused) as info:
        await TrackingClient(api, KEYS, None, 1.0).stats("tracking-0")
    assert info.value.code == RefusalCode.UNAVAILABLE and "contract" in info.value.detail


def test_every_code_has_one_http_status() -> None:
    assert set(STATUS_OF) == set(RefusalCode)
    assert STATUS_OF[RefusalCode.NOT_FOUND] == 404 and STATUS_OF[RefusalCode.CONFLICT] == 409


@pytest.mark.parametrize("code", list(RefusalCode))
async def test_the_api_answers_a_refusal_with_the_status_of_its_code(
    tmp_path: Path, code: RefusalCode
) -> None:
    async with stack(tmp_path) as s:
        _, bus = await _refusing(code)
        s.app.dependency_overrides[parking_client] = lambda: ParkingClient(bus, KEYS, None, 1.0)
        r = await s.client.get("/api/v1/zones/Z1", headers=s.operator)
        assert r.status_code == STATUS_OF[code]
        assert r.json() == {"detail": "whatever the text says"}
        await asyncio.sleep(0)
