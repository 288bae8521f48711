"""The REST endpoints. Each declares its roles with an ``Access`` dependency (see ``auth``)."""

from __future__ import annotations

import time
from typing import Annotated, Any, Literal

import orjson
from fastapi import APIRouter, Body, Depends, HTTPException, Path, Query, Request, Response
from fastapi.security import OAuth2PasswordRequestForm
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.api.auth import ANY, OPERATOR, PANEL, SITE_READERS, VEHICLE, Authority, Principal
from services.api.models import (
    AuditOut,
    ErrorOut,
    GuidanceOut,
    HealthOut,
    HistoryOut,
    PairIn,
    PanelOut,
    ReadyOut,
    RejectsOut,
    ReleaseOut,
    SensorOut,
    SiteOut,
    SpotActionIn,
    SpotActionOut,
    SpotOut,
    TokenOut,
    VehicleOut,
    ZoneOut,
)
from services.runtime.bus import QueryTimeout
from services.runtime.bus.base import BusError
from shared.contracts import confidence_radius_m
from shared.keys import KeySpaceError, selector

__all__ = ["PUBLIC", "api_router", "auth_router", "ops_router", "standards_router"]

ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
Id = Annotated[str, Path(pattern=ID_PATTERN, description="An identifier")]
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "No or invalid credentials"},
    403: {"model": ErrorOut, "description": "Not allowed for this role or subject"},
    503: {"model": ErrorOut, "description": "A service behind the API did not answer"},
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut, "description": "Unknown"}}

auth_router = APIRouter(prefix="/api/v1/auth", tags=["auth"])
api_router = APIRouter(prefix="/api/v1", responses=ERRORS)
standards_router = APIRouter(tags=["standards"], responses=ERRORS)
ops_router = APIRouter(tags=["operations"])

# endpoints anyone may call (no Access dependency): the role tests check this list
PUBLIC = frozenset(
    {
        ("POST", "/api/v1/auth/token"),
        ("POST", "/api/v1/auth/pair"),
        ("GET", "/healthz"),
        ("GET", "/readyz"),
        ("GET", "/metrics"),
    }
)


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


async def ask(
    request: Request,
    key: str,
    params: dict[str, str | int | float] | None = None,
    payload: bytes | None = None,
    *,
    owner: str = "parking",
) -> Any:
    """Ask an owner's queryable; its JSON answer, or the HTTP error its refusal means."""
    app = request.app
    metric = app.state.metrics.bus_queries
    topic = key.split("/query/", 1)[-1].split("/")[0:2]
    label = "/".join(topic)
    try:
        sel = selector(key, params or {})
    except KeySpaceError as exc:
        raise HTTPException(400, str(exc)) from exc
    try:
        replies = await app.state.bus.query(
            sel, payload, timeout_s=app.state.settings.query_timeout_s
        )
    except QueryTimeout as exc:
        metric.labels(label, "timeout").inc()
        raise HTTPException(503, f"the {owner} service did not answer in time") from exc
    except BusError as exc:
        metric.labels(label, "bus_error").inc()
        raise HTTPException(503, f"bus error: {exc}") from exc
    if not replies:
        metric.labels(label, "unreachable").inc()
        raise HTTPException(503, f"no {owner} service is reachable")
    reply = replies[0]
    if reply.error:
        metric.labels(label, "refused").inc()
        try:
            detail = str(orjson.loads(reply.payload).get("error", "refused"))
        except (orjson.JSONDecodeError, AttributeError):
            detail = "refused"
        code = 404 if detail.startswith(("unknown", "no track")) else 409
        if detail.endswith(("required", "must be an integer", "must be numbers")):
            code = 400
        raise HTTPException(code, detail)
    metric.labels(label, "ok").inc()
    return orjson.loads(reply.payload)


def _authority(request: Request) -> Authority:
    auth: Authority = request.app.state.authority
    return auth


# --- auth -------------------------------------------------------------------------------


@auth_router.post(
    "/token",
    response_model=TokenOut,
    responses={401: {"model": ErrorOut, "description": "Wrong user or password"}},
    summary="Operator login (OAuth2 password flow)",
)
async def login(
    request: Request, form: Annotated[OAuth2PasswordRequestForm, Depends()]
) -> TokenOut:
    auth = _authority(request)
    if not auth.check_password(form.username, form.password):
        raise HTTPException(401, "wrong user or password", headers={"WWW-Authenticate": "Bearer"})
    ttl = request.app.state.settings.operator_token_ttl_s
    token, exp = auth.issue("operator", form.username, ttl)
    return TokenOut(
        access_token=token, role="operator", subject=form.username, expires_at_ms=exp * 1000
    )


@auth_router.post(
    "/pair",
    response_model=TokenOut,
    responses={401: {"model": ErrorOut, "description": "Wrong pairing code"}},
    summary="Pair a phone with a vehicle: a driver token for that vehicle only",
)
async def pair(request: Request, body: PairIn) -> TokenOut:
    auth = _authority(request)
    if not auth.check_pairing(body.vehicle, body.code):
        raise HTTPException(401, "wrong pairing code for this vehicle")
    ttl = request.app.state.settings.driver_token_ttl_s
    token, exp = auth.issue("driver", body.vehicle, ttl)
    return TokenOut(
        access_token=token, role="driver", subject=body.vehicle, expires_at_ms=exp * 1000
    )


# --- site, zones, spots, sensors ------------------------------------------------------------


def _site_id(request: Request, site: str) -> None:
    if site != request.app.state.site.id:
        raise HTTPException(404, "unknown site")


async def _site_out(request: Request) -> SiteOut:
    s = request.app.state.site
    (c,) = await ask(request, request.app.state.keys.state("site"))
    return SiteOut(
        site=s.id,
        name=s.name,
        origin_lat=s.frame.lat,
        origin_lon=s.frame.lon,
        total=c["total"],
        free=c["free"],
        occupied=c["occupied"],
        unknown=c["unknown"],
        closed=c["closed"],
        occupancy=c["occupancy"],
        status=c["status"],
        trend=c["trend"],
        vehicles=c["vehicles"],
        holds=c["holds"],
        ts_ms=c["ts_ms"],
        tile_url=request.app.state.settings.tile_url,
    )


@api_router.get("/sites", response_model=list[SiteOut], tags=["site"], summary="Sites served")
async def sites(request: Request, _: Annotated[Principal, Depends(ANY)]) -> list[SiteOut]:
    return [await _site_out(request)]


@api_router.get(
    "/sites/{site}", response_model=SiteOut, tags=["site"], responses=NOT_FOUND, summary="A site"
)
async def site_detail(request: Request, site: Id, _: Annotated[Principal, Depends(ANY)]) -> SiteOut:
    _site_id(request, site)
    return await _site_out(request)


@api_router.get(
    "/sites/{site}/plan",
    tags=["site"],
    responses=NOT_FOUND,
    summary="The site plan: the site file (GeoJSON: sensors, roads, zones, panels)",
)
async def site_plan(
    request: Request, site: Id, _: Annotated[Principal, Depends(ANY)]
) -> dict[str, Any]:
    _site_id(request, site)
    raw: dict[str, Any] = request.app.state.site.raw
    return raw


def _zone_out(request: Request, z: dict[str, Any]) -> ZoneOut:
    names: dict[str, str] = request.app.state.zone_names
    return ZoneOut.model_validate({**z, "name": names.get(z["zone"], z["zone"])})


@api_router.get("/zones", response_model=list[ZoneOut], tags=["site"], summary="Every zone")
async def zones(request: Request, _: Annotated[Principal, Depends(ANY)]) -> list[ZoneOut]:
    items = await ask(request, request.app.state.keys.state("zones"))
    return [_zone_out(request, z) for z in items]


@api_router.get(
    "/zones/{zone}", response_model=ZoneOut, tags=["site"], responses=NOT_FOUND, summary="A zone"
)
async def zone_detail(request: Request, zone: Id, _: Annotated[Principal, Depends(ANY)]) -> ZoneOut:
    (z,) = await ask(request, request.app.state.keys.state("zones", zone))
    return _zone_out(request, z)


def _spot_out(request: Request, item: dict[str, Any]) -> SpotOut:
    sensor = request.app.state.sensor_of_spot[item["spot"]]
    return SpotOut(
        spot=item["spot"],
        zone=item["zone"],
        sensor=sensor.id,
        status=item["status"],
        ts_ms=item.get("ts_ms"),
        lat=sensor.lat,
        lon=sensor.lon,
    )


def _bbox(text: str | None) -> tuple[float, float, float, float] | None:
    if text is None:
        return None
    try:
        west, south, east, north = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise HTTPException(400, "bbox is west,south,east,north in degrees") from exc
    if not (west <= east and south <= north):
        raise HTTPException(400, "bbox must have west <= east and south <= north")
    return west, south, east, north


@api_router.get("/spots", response_model=list[SpotOut], tags=["site"], summary="Spots, filtered")
async def spots(
    request: Request,
    _: Annotated[Principal, Depends(SITE_READERS)],
    zone: Annotated[str | None, Query(pattern=ID_PATTERN)] = None,
    status: Literal["free", "occupied", "unknown", "closed"] | None = None,
    bbox: Annotated[
        str | None,
        Query(description="west,south,east,north (degrees)", examples=["2.10,41.50,2.12,41.51"]),
    ] = None,
) -> list[SpotOut]:
    box = _bbox(bbox)
    items = await ask(request, request.app.state.keys.state("spots"))
    out = []
    for item in items:
        if zone is not None and item["zone"] != zone:
            continue
        if status is not None and item["status"] != status:
            continue
        s = _spot_out(request, item)
        if box is not None and not (box[0] <= s.lon <= box[2] and box[1] <= s.lat <= box[3]):
            continue
        out.append(s)
    return out


@api_router.get(
    "/spots/{spot}", response_model=SpotOut, tags=["site"], responses=NOT_FOUND, summary="A spot"
)
async def spot_detail(
    request: Request, spot: Id, _: Annotated[Principal, Depends(SITE_READERS)]
) -> SpotOut:
    (item,) = await ask(request, request.app.state.keys.state("spots", spot))
    return _spot_out(request, item)


@api_router.get("/sensors", response_model=list[SensorOut], tags=["site"], summary="Sensor health")
async def sensors(
    request: Request,
    _: Annotated[Principal, Depends(OPERATOR)],
    silent: bool | None = None,
    low_battery: bool | None = None,
) -> list[SensorOut]:
    items = await ask(request, request.app.state.keys.state("sensors"))
    return [
        SensorOut.model_validate(i)
        for i in items
        if (silent is None or i["silent"] == silent)
        and (low_battery is None or i["low_battery"] == low_battery)
    ]


@api_router.get(
    "/sensors/{sensor}",
    response_model=SensorOut,
    tags=["site"],
    responses=NOT_FOUND,
    summary="One sensor's health",
)
async def sensor_detail(
    request: Request, sensor: Id, _: Annotated[Principal, Depends(OPERATOR)]
) -> SensorOut:
    (item,) = await ask(request, request.app.state.keys.state("sensors", sensor))
    return SensorOut.model_validate(item)


# --- vehicles ----------------------------------------------------------------------------


def vehicle_out(data: dict[str, Any], trail: list[tuple[int, float, float]]) -> VehicleOut:
    cov = data["cov_xy_m2"]
    return VehicleOut.model_validate(
        {
            **data,
            "confidence_radius_m": confidence_radius_m(
                ((cov[0][0], cov[0][1]), (cov[1][0], cov[1][1]))
            ),
            "trail": trail,
        }
    )


@api_router.get(
    "/vehicles", response_model=list[VehicleOut], tags=["vehicles"], summary="Live vehicles"
)
async def vehicles(
    request: Request, _: Annotated[Principal, Depends(OPERATOR)]
) -> list[VehicleOut]:
    live = request.app.state.live
    out = []
    for v in list(live.vehicles):
        e = live.latest(v)
        if e is not None:
            out.append(vehicle_out(e.data, list(e.trail)))
    return out


@api_router.get(
    "/vehicles/{vehicle}",
    response_model=VehicleOut,
    tags=["vehicles"],
    responses=NOT_FOUND,
    summary="A vehicle's latest estimate",
)
async def vehicle_detail(
    request: Request, vehicle: Id, _: Annotated[Principal, Depends(VEHICLE)]
) -> VehicleOut:
    e = request.app.state.live.latest(vehicle)
    if e is not None:
        return vehicle_out(e.data, list(e.trail))
    # not seen by this replica (just started): the parking service keeps the latest too
    items = await ask(request, request.app.state.keys.state("vehicles", vehicle))
    if not items:
        raise HTTPException(404, "no live track for this vehicle")
    return vehicle_out(items[0], [])


@api_router.get(
    "/vehicles/{vehicle}/history",
    response_model=HistoryOut,
    tags=["vehicles"],
    summary="A vehicle's positions over a time range (sampled)",
)
async def vehicle_history(
    request: Request,
    vehicle: Id,
    _: Annotated[Principal, Depends(VEHICLE)],
    since_ms: Annotated[int | None, Query(ge=0, le=2**53)] = None,
    until_ms: Annotated[int | None, Query(ge=0, le=2**53)] = None,
    limit: Annotated[int, Query(ge=1, le=100_000)] = 10_000,
) -> HistoryOut:
    until = _now_ms() if until_ms is None else until_ms
    since = until - 3_600_000 if since_ms is None else since_ms
    if since > until:
        raise HTTPException(400, "since_ms must not be after until_ms")
    params: dict[str, str | int | float] = {
        "vehicle": vehicle,
        "since_ms": since,
        "until_ms": until,
        "limit": limit,
    }
    points = await ask(request, request.app.state.keys.state("history"), params)
    return HistoryOut.model_validate(
        {"vehicle": vehicle, "since_ms": since, "until_ms": until, "points": points}
    )


@api_router.post(
    "/vehicles/{vehicle}/guidance",
    response_model=GuidanceOut,
    tags=["vehicles"],
    responses={
        404: {"model": ErrorOut, "description": "No live track for this vehicle"},
        409: {"model": ErrorOut, "description": "No free spot"},
    },
    summary="Guide a vehicle to the best free spot and hold it",
)
async def guidance(
    request: Request, vehicle: Id, _: Annotated[Principal, Depends(VEHICLE)]
) -> GuidanceOut:
    g = await ask(request, request.app.state.keys.guidance(), {"vehicle": vehicle})
    return GuidanceOut(
        vehicle=g["vehicle"],
        spot=g["spot"],
        zone=g["zone"],
        spot_lat=g["spot_lat"],
        spot_lon=g["spot_lon"],
        distance_m=g["distance_m"],
        eta_s=g["eta_s"],
        route=[(p[0], p[1]) for p in g["route_latlon"]],
        roads=g["roads"],
        hold_expires_ms=g["hold_expires_ms"],
    )


@api_router.delete(
    "/vehicles/{vehicle}/guidance",
    response_model=ReleaseOut,
    tags=["vehicles"],
    summary="Release the vehicle's hold (the driver has parked or given up)",
)
async def release(
    request: Request, vehicle: Id, _: Annotated[Principal, Depends(VEHICLE)]
) -> ReleaseOut:
    out = await ask(request, request.app.state.keys.guidance(), {"vehicle": vehicle, "release": 1})
    return ReleaseOut(vehicle=vehicle, released=bool(out.get("released")))


# --- panels ---------------------------------------------------------------------------------


@api_router.get("/panels", response_model=list[PanelOut], tags=["panels"], summary="Every panel")
async def panels(request: Request, _: Annotated[Principal, Depends(OPERATOR)]) -> list[PanelOut]:
    items = await ask(request, request.app.state.keys.state("panels"))
    return [PanelOut.model_validate(p) for p in items]


@api_router.get(
    "/panels/{panel}",
    response_model=PanelOut,
    tags=["panels"],
    responses=NOT_FOUND,
    summary="What a panel shows",
)
async def panel_detail(
    request: Request, panel: Id, _: Annotated[Principal, Depends(PANEL)]
) -> PanelOut:
    (item,) = await ask(request, request.app.state.keys.state("panels", panel))
    return PanelOut.model_validate(item)


# --- operator ------------------------------------------------------------------------------


@api_router.get(
    "/rejects", response_model=RejectsOut, tags=["operator"], summary="Refused field messages"
)
async def rejects(request: Request, _: Annotated[Principal, Depends(OPERATOR)]) -> RejectsOut:
    (item,) = await ask(request, request.app.state.keys.state("rejects"), owner="gateway")
    return RejectsOut.model_validate(item)


async def _spot_action(
    request: Request, spot: str, action: str, who: Principal, body: SpotActionIn | None
) -> SpotActionOut:
    payload = orjson.dumps(
        {
            "action": action,
            "spot": spot,
            "actor": who.subject,
            "reason": "" if body is None else body.reason,
        }
    )
    out = await ask(request, request.app.state.keys.operator(), None, payload)
    return SpotActionOut.model_validate(out)


@api_router.post(
    "/spots/{spot}/close",
    response_model=SpotActionOut,
    tags=["operator"],
    responses=NOT_FOUND,
    summary="Close a spot (audited)",
)
async def close_spot(
    request: Request,
    spot: Id,
    who: Annotated[Principal, Depends(OPERATOR)],
    body: Annotated[SpotActionIn | None, Body()] = None,
) -> SpotActionOut:
    return await _spot_action(request, spot, "close", who, body)


@api_router.post(
    "/spots/{spot}/reopen",
    response_model=SpotActionOut,
    tags=["operator"],
    responses=NOT_FOUND,
    summary="Reopen a closed spot (audited)",
)
async def reopen_spot(
    request: Request,
    spot: Id,
    who: Annotated[Principal, Depends(OPERATOR)],
    body: Annotated[SpotActionIn | None, Body()] = None,
) -> SpotActionOut:
    return await _spot_action(request, spot, "reopen", who, body)


@api_router.get(
    "/audit", response_model=list[AuditOut], tags=["operator"], summary="Operator actions"
)
async def audit(
    request: Request,
    _: Annotated[Principal, Depends(OPERATOR)],
    since_ms: Annotated[int, Query(ge=0, le=2**53)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 500,
) -> list[AuditOut]:
    items = await ask(
        request, request.app.state.keys.state("audit"), {"since_ms": since_ms, "limit": limit}
    )
    return [AuditOut.model_validate(i) for i in items]


# --- standards -------------------------------------------------------------------------------

NGSI_TYPES = ("OffStreetParking", "ParkingGroup", "ParkingSpot")
_NGSI_ERRORS = "https://uri.etsi.org/ngsi-ld/errors/"


def _ngsi_error(status: int, kind: str, detail: str) -> Response:
    body = {"type": _NGSI_ERRORS + kind, "title": kind, "detail": detail}
    return Response(orjson.dumps(body), status_code=status, media_type="application/json")


def _representation(request: Request, options: str | None, format: str | None) -> Any:
    """The NGSI-LD representation asked for, or the error response refusing the request."""
    from services.api import standards as sd

    try:
        return sd.negotiate(request.headers.get("accept"), options, format)
    except sd.RepresentationError as exc:
        code = 406 if exc.reason == "not_acceptable" else 400
        return _ngsi_error(code, "NotAcceptable" if code == 406 else "BadRequestData", str(exc))


async def _ngsi_views(request: Request, want: set[str]) -> tuple[Any, list[Any], list[Any]]:
    from services.api import standards as sd
    from shared.contracts import ZoneState

    site = request.app.state.site
    keys = request.app.state.keys
    zones: list[Any] = []
    spot_views: list[Any] = []
    if want & {"OffStreetParking", "ParkingGroup"}:
        items = await ask(request, keys.state("zones"))
        zones = sd.zone_views(site, [ZoneState.model_validate(z) for z in items])
    if "ParkingSpot" in want:
        by_spot = request.app.state.sensor_of_spot
        for item in await ask(request, keys.state("spots")):
            sensor = by_spot[item["spot"]]
            spot_views.append(
                sd.SpotView(
                    item["spot"],
                    item["zone"],
                    item["status"],
                    item.get("ts_ms"),
                    sensor.lat,
                    sensor.lon,
                )
            )
    return sd.site_view(site), zones, spot_views


@standards_router.get(
    "/ngsi-ld/v1/entities",
    summary="NGSI-LD entities (Smart Data Models): OffStreetParking, ParkingGroup, ParkingSpot",
    responses={
        200: {
            "description": "A list of entities",
            "content": {"application/ld+json": {}, "application/json": {}},
        },
        400: {"description": "Bad request (NGSI-LD error)"},
        406: {"description": "Not acceptable (NGSI-LD error)"},
    },
)
async def ngsi_entities(
    request: Request,
    _: Annotated[Principal, Depends(OPERATOR)],
    type: Annotated[
        str | None, Query(description="Comma-separated entity types", examples=["ParkingSpot"])
    ] = None,
    id: Annotated[str | None, Query(description="Comma-separated entity ids")] = None,
    options: Annotated[str | None, Query(examples=["keyValues"])] = None,
    format: Annotated[str | None, Query(examples=["normalized"])] = None,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> Response:
    from services.api import standards as sd

    rep = _representation(request, options, format)
    if isinstance(rep, Response):
        return rep
    types = set(NGSI_TYPES) if type is None else {t.strip() for t in type.split(",")}
    unknown = types - set(NGSI_TYPES)
    if unknown:
        # an NGSI-LD broker answers an unknown type with an empty list
        types -= unknown
    ids = None if id is None else {i.strip() for i in id.split(",") if i.strip()}
    site, zones, spot_views = await _ngsi_views(request, types)
    out: list[dict[str, Any]] = []
    if "OffStreetParking" in types:
        out.append(sd.offstreet_parking(site, zones, rep))
    if "ParkingGroup" in types:
        out.extend(sd.parking_group(site.site, z, rep) for z in zones)
    if "ParkingSpot" in types:
        out.extend(sd.parking_spot(site.site, v, rep) for v in spot_views)
    if ids is not None:
        out = [e for e in out if e["id"] in ids]
    page = out[offset : offset + limit]
    headers = {**rep.headers(), "NGSILD-Results-Count": str(len(out))}
    return Response(orjson.dumps(page), media_type=rep.media_type, headers=headers)


@standards_router.get(
    "/ngsi-ld/v1/entities/{entity_id}",
    summary="One NGSI-LD entity by id (urn:ngsi-ld:<Type>:<site>[:<item>])",
    responses={
        200: {"content": {"application/ld+json": {}, "application/json": {}}},
        404: {"description": "No such entity (NGSI-LD error)"},
    },
)
async def ngsi_entity(
    request: Request,
    entity_id: Annotated[str, Path(max_length=200)],
    _: Annotated[Principal, Depends(OPERATOR)],
    options: str | None = None,
    format: str | None = None,
) -> Response:
    from services.api import standards as sd

    rep = _representation(request, options, format)
    if isinstance(rep, Response):
        return rep
    parts = entity_id.split(":")
    kind = parts[2] if len(parts) >= 4 and parts[:2] == ["urn", "ngsi-ld"] else None
    if kind not in NGSI_TYPES:
        return _ngsi_error(404, "ResourceNotFound", f"no entity {entity_id!r}")
    site, zones, spot_views = await _ngsi_views(request, {kind})
    if kind == "OffStreetParking":
        found = [sd.offstreet_parking(site, zones, rep)]
    elif kind == "ParkingGroup":
        found = [sd.parking_group(site.site, z, rep) for z in zones]
    else:
        found = [sd.parking_spot(site.site, v, rep) for v in spot_views]
    for e in found:
        if e["id"] == entity_id:
            return Response(orjson.dumps(e), media_type=rep.media_type, headers=rep.headers())
    return _ngsi_error(404, "ResourceNotFound", f"no entity {entity_id!r}")


@standards_router.get(
    "/api/v1/datex/parking-status",
    summary="DATEX II 2.3 parking status publication (XML), one record per zone",
    responses={200: {"content": {"application/xml": {}}, "description": "d2LogicalModel"}},
)
async def datex_status(request: Request, _: Annotated[Principal, Depends(OPERATOR)]) -> Response:
    from services.api import standards as sd
    from shared.contracts import ZoneState

    site = request.app.state.site
    items = await ask(request, request.app.state.keys.state("zones"))
    zones = sd.zone_views(site, [ZoneState.model_validate(z) for z in items])
    body = sd.datex_parking_status(site.id, site.name, zones, _now_ms())
    return Response(body, media_type="application/xml")


# --- operations -------------------------------------------------------------------------------


@ops_router.get("/healthz", response_model=HealthOut, summary="The process is up")
async def healthz() -> HealthOut:
    return HealthOut()


@ops_router.get(
    "/readyz",
    response_model=ReadyOut,
    responses={503: {"model": ReadyOut, "description": "Not ready"}},
    summary="The bus is open and the parking service answers",
)
async def readyz(request: Request, response: Response) -> ReadyOut:
    state = request.app.state
    t, cached = state.ready_cache
    if cached is not None and time.monotonic() - t < 1.0:
        out: ReadyOut = cached
    else:
        bus = state.bus
        bus_ok = not bus.closed
        parking_ok = gateway_ok = False
        detail = ""
        if bus_ok:
            try:
                parking_ok = bool(await bus.query(state.keys.state("site"), timeout_s=1.0))
            except BusError as exc:
                detail = f"parking: {exc}"
            try:
                gateway_ok = bool(await bus.query(state.keys.state("rejects"), timeout_s=1.0))
            except BusError as exc:
                detail = f"{detail} gateway: {exc}".strip()
        out = ReadyOut(
            ready=bus_ok and parking_ok,
            bus=bus_ok,
            parking=parking_ok,
            gateway=gateway_ok,
            detail=detail,
        )
        state.ready_cache = (time.monotonic(), out)
    if not out.ready:
        response.status_code = 503
    return out


@ops_router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Text exposition"}},
)
async def metrics(request: Request) -> Response:
    state = request.app.state
    m = state.metrics
    hub = state.hub
    counts: dict[str, int] = {"operator": 0, "driver": 0, "panel": 0}
    for c in hub.clients:
        counts[c.principal.role] += 1
    for role, n in counts.items():
        m.ws_clients.labels(role).set(n)
    journal: dict[str, Any] | None = None
    try:
        replies = await state.bus.query(state.keys.state("journal"), timeout_s=1.0)
        ok = [r for r in replies if not r.error]
        if ok:
            journal = orjson.loads(ok[0].payload)[0]
    except (BusError, orjson.JSONDecodeError, IndexError, TypeError):
        journal = None
    m.set_parking(journal)
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)
