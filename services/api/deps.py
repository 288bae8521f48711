"""The API's dependencies as ``Annotated`` aliases (the typed ``app.state``, settings, the
service clients, the caller by role), and the one mapping of refusal codes to HTTP
statuses."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.responses import JSONResponse

from services.api.auth import ANY, OPERATOR, PANEL, SITE_READERS, VEHICLE, Principal
from services.api.clients import GatewayClient, ParkingClient, ServiceRefused, TrackingClient
from services.api.settings import ApiSettings
from services.api.state import ApiState
from shared.replies import RefusalCode

__all__ = [
    "STATUS_OF",
    "ApiState",
    "CurrentOperator",
    "CurrentPrincipal",
    "GatewayDep",
    "PanelReader",
    "ParkingDep",
    "SettingsDep",
    "SiteReader",
    "StateDep",
    "TrackingDep",
    "VehicleReader",
    "api_state",
    "refused_response",
]

# what a service's refusal means over HTTP: the only place that decides it
STATUS_OF: dict[RefusalCode, int] = {
    RefusalCode.NOT_FOUND: 404,
    RefusalCode.INVALID: 400,
    RefusalCode.CONFLICT: 409,
    RefusalCode.FORBIDDEN: 403,
    RefusalCode.UNAVAILABLE: 503,
}


async def api_state(request: Request) -> ApiState:  # async: no thread hop per request
    return ApiState(request.app)


StateDep = Annotated[ApiState, Depends(api_state)]


async def settings(state: StateDep) -> ApiSettings:
    return state.settings


async def parking_client(state: StateDep) -> ParkingClient:
    return state.parking()


async def gateway_client(state: StateDep) -> GatewayClient:
    return state.gateway()


async def tracking_client(state: StateDep) -> TrackingClient:
    return state.tracking()


SettingsDep = Annotated[ApiSettings, Depends(settings)]
ParkingDep = Annotated[ParkingClient, Depends(parking_client)]
GatewayDep = Annotated[GatewayClient, Depends(gateway_client)]
TrackingDep = Annotated[TrackingClient, Depends(tracking_client)]

# the caller, by the roles an endpoint admits (see services.api.auth)
CurrentOperator = Annotated[Principal, Depends(OPERATOR)]
CurrentPrincipal = Annotated[Principal, Depends(ANY)]
SiteReader = Annotated[Principal, Depends(SITE_READERS)]
VehicleReader = Annotated[Principal, Depends(VEHICLE)]
PanelReader = Annotated[Principal, Depends(PANEL)]


async def refused_response(_: Request, exc: Exception) -> JSONResponse:
    """A service's refusal as the HTTP status its code means."""
    assert isinstance(exc, ServiceRefused)
    return JSONResponse({"detail": exc.detail[:300]}, status_code=STATUS_OF[exc.code])
