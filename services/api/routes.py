"""The REST endpoints. Each declares its roles with an ``Access`` dependency (see ``auth``)."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from typing import Annotated, Any, Literal

import orjson
from fastapi import APIRouter, Body, Depends, HTTPException, Path, Query, Request, Response
from fastapi.security import OAuth2PasswordRequestForm
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.api.clients import ServiceRefused
from services.api.deps import (
    CurrentOperator,
    CurrentPrincipal,
    GatewayDep,
    PanelReader,
    ParkingDep,
    SiteReader,
    StateDep,
    VehicleReader,
)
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
from services.api.ngsi_query import QueryError, compile_query
from services.api.state import ApiState
from services.runtime.clock import wall_ms
from shared.contracts import SpotStatus, ZoneState, confidence_radius_m
from shared.ids import ID_MAX_LENGTH, IDENTIFIER_PATTERN
from shared.replies import SpotItem

__all__ = ["PUBLIC", "api_router", "auth_router", "ops_router", "standards_router"]

Id = Annotated[
    str,
    Path(
        pattern=IDENTIFIER_PATTERN,
        min_length=1,
        max_length=ID_MAX_LENGTH,
        description="An identifier",
    ),
]
ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "The request is not valid"},
    401: {"model": ErrorOut, "description": "No or invalid credentials"},
    403: {"model": ErrorOut, "description": "Not allowed for this role or subject"},
    503: {"model": ErrorOut, "description": "A service behind the API did not answer"},
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut, "description": "Unknown"}}
# a bounding box: four decimal numbers (degrees), west,south,east,north
BBOX_PATTERN = r"^\s*-?\d+(\.\d+)?\s*(,\s*-?\d+(\.\d+)?\s*){3}$"

auth_router = APIRouter(
    prefix="/api/v1/auth",
    tags=["auth"],
    responses={400: {"model": ErrorOut, "description": "The body cannot be parsed"}},
)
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


# --- auth -------------------------------------------------------------------------------


@auth_router.post(
    "/token",
    response_model=TokenOut,
    responses={401: {"model": ErrorOut, "description": "Wrong user or password"}},
    summary="Operator login (OAuth2 password flow)",
)
async def login(state: StateDep, form: Annotated[OAuth2PasswordRequestForm, Depends()]) -> TokenOut:
    if not state.authority.check_password(form.username, form.password):
        raise HTTPException(401, "wrong user or password", headers={"WWW-Authenticate": "Bearer"})
    return _token_out(state, "operator", form.username, state.settings.operator_token_ttl_s)


@auth_router.post(
    "/pair",
    response_model=TokenOut,
    responses={401: {"model": ErrorOut, "description": "Wrong pairing code"}},
    summary="Pair a phone with a vehicle: a driver token for that vehicle only",
)
async def pair(state: StateDep, body: PairIn) -> TokenOut:
    if not state.authority.check_pairing(body.vehicle, body.code):
        raise HTTPException(401, "wrong pairing code for this vehicle")
    return _token_out(state, "driver", body.vehicle, state.settings.driver_token_ttl_s)


def _token_out(
    state: ApiState, role: Literal["operator", "driver"], subject: str, ttl_s: int
) -> TokenOut:
    """A token of ``role`` for ``subject``, valid ``ttl_s`` seconds."""
    token, exp = state.authority.issue(role, subject, ttl_s)
    return TokenOut(access_token=token, role=role, subject=subject, expires_at_ms=exp * 1000)


# --- site, zones, spots, sensors ------------------------------------------------------------


def _site_id(state: ApiState, site: str) -> None:
    if site != state.site.id:
        raise HTTPException(404, "unknown site")


async def _site_out(state: ApiState, parking: ParkingDep) -> SiteOut:
    s = state.site
    c = await parking.site()
    return SiteOut(
        site=s.id,
        name=s.name,
        origin_lat=s.frame.lat,
        origin_lon=s.frame.lon,
        total=c.total,
        free=c.free,
        occupied=c.occupied,
        unknown=c.unknown,
        closed=c.closed,
        occupancy=c.occupancy,
        status=c.status,
        trend=c.trend,
        vehicles=c.vehicles,
        holds=c.holds,
        ts_ms=c.ts_ms,
        tile_url=state.settings.tile_url,
    )


@api_router.get("/sites", response_model=list[SiteOut], tags=["site"], summary="Sites served")
async def sites(state: StateDep, parking: ParkingDep, _: CurrentPrincipal) -> list[SiteOut]:
    return [await _site_out(state, parking)]


@api_router.get(
    "/sites/{site}", response_model=SiteOut, tags=["site"], responses=NOT_FOUND, summary="A site"
)
async def site_detail(
    state: StateDep, parking: ParkingDep, site: Id, _: CurrentPrincipal
) -> SiteOut:
    _site_id(state, site)
    return await _site_out(state, parking)


@api_router.get(
    "/sites/{site}/plan",
    tags=["site"],
    responses=NOT_FOUND,
    summary="The site plan: the site file (GeoJSON: sensors, roads, zones, panels)",
)
async def site_plan(state: StateDep, site: Id, _: CurrentPrincipal) -> dict[str, Any]:
    _site_id(state, site)
    raw: dict[str, Any] = state.site.raw
    return raw


def _zone_out(state: ApiState, z: ZoneState) -> ZoneOut:
    return ZoneOut.model_validate({**z.model_dump(), "name": state.zone_names.get(z.zone, z.zone)})


@api_router.get("/zones", response_model=list[ZoneOut], tags=["site"], summary="Every zone")
async def zones(state: StateDep, parking: ParkingDep, _: CurrentPrincipal) -> list[ZoneOut]:
    return [_zone_out(state, z) for z in await parking.zones()]


@api_router.get(
    "/zones/{zone}", response_model=ZoneOut, tags=["site"], responses=NOT_FOUND, summary="A zone"
)
async def zone_detail(
    state: StateDep, parking: ParkingDep, zone: Id, _: CurrentPrincipal
) -> ZoneOut:
    (z,) = await parking.zones(zone)
    return _zone_out(state, z)


def _spot_out(state: ApiState, item: SpotItem) -> SpotOut:
    sensor = state.sensor_of_spot[item.spot]
    return SpotOut.model_validate(
        {**item.model_dump(), "sensor": sensor.id, "lat": sensor.lat, "lon": sensor.lon}
    )


def _in_bbox(text: str | None) -> Callable[[float, float], bool]:
    """Whether a point (lon, lat) is in the box; a box with ``west > east`` crosses the
    antimeridian (RFC 7946, 5.2), one with ``south > north`` holds nothing."""
    if text is None:
        return lambda lon, lat: True
    west, south, east, north = (float(v) for v in text.split(","))
    if west <= east:
        return lambda lon, lat: west <= lon <= east and south <= lat <= north
    return lambda lon, lat: (lon >= west or lon <= east) and south <= lat <= north


@api_router.get("/spots", response_model=list[SpotOut], tags=["site"], summary="Spots, filtered")
async def spots(
    state: StateDep,
    parking: ParkingDep,
    _: SiteReader,
    zone: Annotated[
        str | None, Query(pattern=IDENTIFIER_PATTERN, min_length=1, max_length=ID_MAX_LENGTH)
    ] = None,
    status: SpotStatus | None = None,
    bbox: Annotated[
        str | None,
        Query(
            description="west,south,east,north (degrees; west > east crosses the antimeridian)",
            pattern=BBOX_PATTERN,
            max_length=200,
            examples=["2.10,41.50,2.12,41.51"],
        ),
    ] = None,
) -> list[SpotOut]:
    inside = _in_bbox(bbox)
    out = []
    for item in await parking.spots():
        if zone is not None and item.zone != zone:
            continue
        if status is not None and item.status != status:
            continue
        s = _spot_out(state, item)
        if inside(s.lon, s.lat):
            out.append(s)
    return out


@api_router.get(
    "/spots/{spot}", response_model=SpotOut, tags=["site"], responses=NOT_FOUND, summary="A spot"
)
async def spot_detail(state: StateDep, parking: ParkingDep, spot: Id, _: SiteReader) -> SpotOut:
    (item,) = await parking.spots(spot)
    return _spot_out(state, item)


@api_router.get("/sensors", response_model=list[SensorOut], tags=["site"], summary="Sensor health")
async def sensors(
    parking: ParkingDep,
    _: CurrentOperator,
    silent: bool | None = None,
    low_battery: bool | None = None,
) -> list[SensorOut]:
    return [
        SensorOut.model_validate(i.model_dump())
        for i in await parking.sensors()
        if (silent is None or i.silent == silent)
        and (low_battery is None or i.low_battery == low_battery)
    ]


@api_router.get(
    "/sensors/{sensor}",
    response_model=SensorOut,
    tags=["site"],
    responses=NOT_FOUND,
    summary="One sensor's health",
)
async def sensor_detail(parking: ParkingDep, sensor: Id, _: CurrentOperator) -> SensorOut:
    (item,) = await parking.sensors(sensor)
    return SensorOut.model_validate(item.model_dump())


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
async def vehicles(state: StateDep, _: CurrentOperator) -> list[VehicleOut]:
    live = state.live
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
    state: StateDep, parking: ParkingDep, vehicle: Id, _: VehicleReader
) -> VehicleOut:
    e = state.live.latest(vehicle)
    if e is not None:
        return vehicle_out(e.data, list(e.trail))
    # not seen by this replica (just started): the parking service keeps the latest too
    items = await parking.vehicles(vehicle)
    if not items:
        raise HTTPException(404, "no live track for this vehicle")
    return vehicle_out(items[0].model_dump(mode="json"), [])


@api_router.get(
    "/vehicles/{vehicle}/history",
    response_model=HistoryOut,
    tags=["vehicles"],
    summary="A vehicle's positions over a time range (sampled; empty when since_ms > until_ms)",
)
async def vehicle_history(
    parking: ParkingDep,
    vehicle: Id,
    _: VehicleReader,
    since_ms: Annotated[int | None, Query(ge=0, le=2**53)] = None,
    until_ms: Annotated[int | None, Query(ge=0, le=2**53)] = None,
    limit: Annotated[int, Query(ge=1, le=100_000)] = 10_000,
) -> HistoryOut:
    until = wall_ms() if until_ms is None else until_ms
    since = until - 3_600_000 if since_ms is None else since_ms
    points = [] if since > until else await parking.history(vehicle, since, until, limit)
    return HistoryOut.model_validate(
        {
            "vehicle": vehicle,
            "since_ms": since,
            "until_ms": until,
            "points": [p.model_dump() for p in points],
        }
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
async def guidance(parking: ParkingDep, vehicle: Id, _: VehicleReader) -> GuidanceOut:
    g = await parking.guide(vehicle)
    return GuidanceOut.model_validate({**g.model_dump(), "route": g.route_latlon})


@api_router.delete(
    "/vehicles/{vehicle}/guidance",
    response_model=ReleaseOut,
    tags=["vehicles"],
    summary="Release the vehicle's hold (the driver has parked or given up)",
)
async def release(parking: ParkingDep, vehicle: Id, _: VehicleReader) -> ReleaseOut:
    out = await parking.release(vehicle)
    return ReleaseOut(vehicle=vehicle, released=out.released)


# --- panels ---------------------------------------------------------------------------------


@api_router.get("/panels", response_model=list[PanelOut], tags=["panels"], summary="Every panel")
async def panels(parking: ParkingDep, _: CurrentOperator) -> list[PanelOut]:
    return [PanelOut.model_validate(p.model_dump()) for p in await parking.panels()]


@api_router.get(
    "/panels/{panel}",
    response_model=PanelOut,
    tags=["panels"],
    responses=NOT_FOUND,
    summary="What a panel shows",
)
async def panel_detail(parking: ParkingDep, panel: Id, _: PanelReader) -> PanelOut:
    (item,) = await parking.panels(panel)
    return PanelOut.model_validate(item.model_dump())


# --- operator ------------------------------------------------------------------------------


@api_router.get(
    "/rejects", response_model=RejectsOut, tags=["operator"], summary="Refused field messages"
)
async def rejects(gateway: GatewayDep, _: CurrentOperator) -> RejectsOut:
    stats = await gateway.rejects()
    return RejectsOut.model_validate(stats.model_dump())


async def _spot_action(
    parking: ParkingDep,
    spot: str,
    action: Literal["close", "reopen"],
    who: CurrentOperator,
    body: SpotActionIn | None,
) -> SpotActionOut:
    reason = "" if body is None else body.reason
    out = await parking.spot_action(action, spot, who.subject, reason)
    return SpotActionOut.model_validate(out.model_dump())


@api_router.post(
    "/spots/{spot}/close",
    response_model=SpotActionOut,
    tags=["operator"],
    responses=NOT_FOUND,
    summary="Close a spot (audited)",
)
async def close_spot(
    parking: ParkingDep,
    spot: Id,
    who: CurrentOperator,
    body: Annotated[SpotActionIn | None, Body()] = None,
) -> SpotActionOut:
    return await _spot_action(parking, spot, "close", who, body)


@api_router.post(
    "/spots/{spot}/reopen",
    response_model=SpotActionOut,
    tags=["operator"],
    responses=NOT_FOUND,
    summary="Reopen a closed spot (audited)",
)
async def reopen_spot(
    parking: ParkingDep,
    spot: Id,
    who: CurrentOperator,
    body: Annotated[SpotActionIn | None, Body()] = None,
) -> SpotActionOut:
    return await _spot_action(parking, spot, "reopen", who, body)


@api_router.get(
    "/audit", response_model=list[AuditOut], tags=["operator"], summary="Operator actions"
)
async def audit(
    parking: ParkingDep,
    _: CurrentOperator,
    since_ms: Annotated[int, Query(ge=0, le=2**53)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 500,
) -> list[AuditOut]:
    return [AuditOut.model_validate(i.model_dump()) for i in await parking.audit(since_ms, limit)]


# --- standards -------------------------------------------------------------------------------

NGSI_TYPES = ("OffStreetParking", "ParkingGroup", "ParkingSpot")
NgsiFormat = Annotated[
    Literal["normalized", "keyValues", "simplified"] | None, Query(examples=["normalized"])
]
_NGSI_ERRORS = "https://uri.etsi.org/ngsi-ld/errors/"


def _ngsi_error(status: int, kind: str, detail: str) -> Response:
    body = {"type": _NGSI_ERRORS + kind, "title": kind, "detail": detail}
    return Response(orjson.dumps(body), status_code=status, media_type="application/json")


def _unsupported(request: Request, known: frozenset[str]) -> Response | None:
    """The NGSI-LD error for a query parameter this API does not implement (the query
    language, geo-queries, projections...): refused with its name, never ignored."""
    extra = sorted(set(request.query_params) - known)
    if not extra:
        return None
    names = ", ".join(extra)
    return _ngsi_error(400, "BadRequestData", f"unsupported parameter(s): {names}")


_ENTITIES_PARAMS = frozenset({"type", "id", "q", "options", "format", "limit", "offset", "count"})
_ENTITY_PARAMS = frozenset({"options", "format"})
# the documented shape of q (services.api.ngsi_query reads more: parentheses)
_Q_PATH = r"[A-Za-z_@][\w@:-]*(?:\.[A-Za-z_@][\w@:-]*)*"
_Q_VALUE = r'(?:"[^"\\]*"|[A-Za-z0-9_:@-]+(?:\.[0-9]+)?)'
_Q_TERM = (
    rf"{_Q_PATH}(?:\s*(?:==|!=)\s*(?:{_Q_VALUE}\.\.{_Q_VALUE}|{_Q_VALUE}(?:,{_Q_VALUE})*)"
    rf"|\s*(?:<=|>=|<|>)\s*{_Q_VALUE})?"
)
_Q_TERMS = rf"{_Q_TERM}(?:\s*[;|]\s*{_Q_TERM})*"
_Q_GROUP = rf"(?:\(\s*{_Q_TERMS}\s*\)|{_Q_TERM})"
Q_PATTERN = rf"^\s*{_Q_GROUP}(?:\s*[;|]\s*{_Q_GROUP})*\s*$"  # one level of parentheses
_Q_RE = re.compile(Q_PATTERN)


def _representation(request: Request, options: str | None, format: str | None) -> Any:
    """The NGSI-LD representation asked for, or the error response refusing the request."""
    from services.api import standards as sd

    try:
        return sd.negotiate(request.headers.get("accept"), options, format)
    except sd.RepresentationError as exc:
        code = 406 if exc.reason == "not_acceptable" else 400
        return _ngsi_error(code, "NotAcceptable" if code == 406 else "BadRequestData", str(exc))


async def _ngsi_views(
    state: ApiState, parking: ParkingDep, want: set[str]
) -> tuple[Any, list[Any], list[Any]]:
    from services.api import standards as sd

    site = state.site
    zones: list[Any] = []
    spot_views: list[Any] = []
    if want & {"OffStreetParking", "ParkingGroup"}:
        zones = sd.zone_views(site, await parking.zones())
    if "ParkingSpot" in want:
        by_spot = state.sensor_of_spot
        for item in await parking.spots():
            sensor = by_spot[item.spot]
            spot_views.append(
                sd.SpotView(item.spot, item.zone, item.status, item.ts_ms, sensor.lat, sensor.lon)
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
        400: {
            "description": "Bad request (NGSI-LD error), for example a parameter this API"
            " does not implement (georel, attrs, ...), a q it cannot read, or limit=0"
            " without count=true"
        },
        406: {"description": "Not acceptable (NGSI-LD error)"},
    },
)
async def ngsi_entities(
    request: Request,
    state: StateDep,
    parking: ParkingDep,
    _: CurrentOperator,
    type: Annotated[
        str | None, Query(description="Comma-separated entity types", examples=["ParkingSpot"])
    ] = None,
    id: Annotated[str | None, Query(description="Comma-separated entity ids")] = None,
    q: Annotated[
        str | None,
        Query(
            max_length=2000,
            json_schema_extra={"pattern": Q_PATTERN},  # checked in the handler: a 400
            description="The NGSI-LD query language: comparisons of attributes (==, !=, <,"
            " <=, >, >=, lists and ranges) with ; (and), | (or) and parentheses",
            examples=['status=="free"'],
        ),
    ] = None,
    options: Annotated[str | None, Query(examples=["keyValues"])] = None,
    format: NgsiFormat = None,
    limit: Annotated[
        int, Query(ge=0, le=10_000, description="0 with count=true: only the count")
    ] = 1000,
    offset: Annotated[int, Query(ge=0)] = 0,
    count: Annotated[
        bool, Query(description="The number of matching entities in NGSILD-Results-Count")
    ] = False,
) -> Response:
    from services.api import standards as sd

    refused = _unsupported(request, _ENTITIES_PARAMS)
    if refused is not None:
        return refused
    if limit == 0 and not count:
        return _ngsi_error(400, "BadRequestData", "limit=0 asks for the count: add count=true")
    rep = _representation(request, options, format)
    if isinstance(rep, Response):
        return rep
    if q is not None and _Q_RE.fullmatch(q) is None:
        return _ngsi_error(
            400, "BadRequestData", f"q: not a query this API reads (its pattern): {q[:100]!r}"
        )
    try:
        match = None if q is None else compile_query(q)
    except QueryError as exc:
        return _ngsi_error(400, "BadRequestData", str(exc))
    types = set(NGSI_TYPES) if type is None else {t.strip() for t in type.split(",")}
    unknown = types - set(NGSI_TYPES)
    if unknown:
        # an NGSI-LD broker answers an unknown type with an empty list
        types -= unknown
    ids = None if id is None else {i.strip() for i in id.split(",") if i.strip()}
    site, zones, spot_views = await _ngsi_views(state, parking, types)
    # the site's status is parking's rule, with its hysteresis
    status = (await parking.site()).status if "OffStreetParking" in types else None

    def render(r: Any) -> list[dict[str, Any]]:
        return sd.ngsi_ld_entities(site, spot_views, zones, r, status=status, types=types)

    out = render(rep)
    if ids is not None:
        out = [e for e in out if e["id"] in ids]
    if match is not None:  # q reads the attributes' values: the keyValues form
        if rep.key_values:
            out = [e for e in out if match(e)]
        else:
            kv = sd.Representation(key_values=True, ld_json=False)
            chosen = {e["id"] for e in render(kv) if match(e)}
            out = [e for e in out if e["id"] in chosen]
    page = out[offset : offset + limit]
    headers = {**rep.headers(), "NGSILD-Results-Count": str(len(out))}
    return Response(orjson.dumps(page), media_type=rep.media_type, headers=headers)


@standards_router.get(
    "/ngsi-ld/v1/entities/{entity_id}",
    summary="One NGSI-LD entity by id (urn:ngsi-ld:<Type>:<site>[:<item>])",
    responses={
        200: {"content": {"application/ld+json": {}, "application/json": {}}},
        400: {"description": "A parameter this API does not implement (NGSI-LD error)"},
        404: {"description": "No such entity (NGSI-LD error)"},
    },
)
async def ngsi_entity(
    request: Request,
    state: StateDep,
    parking: ParkingDep,
    entity_id: Annotated[str, Path(max_length=200)],
    _: CurrentOperator,
    options: str | None = None,
    format: NgsiFormat = None,
) -> Response:
    from services.api import standards as sd

    refused = _unsupported(request, _ENTITY_PARAMS)
    if refused is not None:
        return refused
    rep = _representation(request, options, format)
    if isinstance(rep, Response):
        return rep
    parts = entity_id.split(":")
    kind = parts[2] if len(parts) >= 4 and parts[:2] == ["urn", "ngsi-ld"] else None
    if kind not in NGSI_TYPES:
        return _ngsi_error(404, "ResourceNotFound", f"no entity {entity_id!r}")
    site, zones, spot_views = await _ngsi_views(state, parking, {kind})
    # the site's status is parking's rule, with its hysteresis
    status = (await parking.site()).status if kind == "OffStreetParking" else None
    found = sd.ngsi_ld_entities(site, spot_views, zones, rep, status=status, types={kind})
    for e in found:
        if e["id"] == entity_id:
            return Response(orjson.dumps(e), media_type=rep.media_type, headers=rep.headers())
    return _ngsi_error(404, "ResourceNotFound", f"no entity {entity_id!r}")


@standards_router.get(
    "/ngsi-ld/v1/types",
    summary="The NGSI-LD entity types served (an EntityTypeList)",
    responses={
        200: {"content": {"application/ld+json": {}, "application/json": {}}},
        400: {"description": "A parameter this API does not implement (NGSI-LD error)"},
        406: {"description": "Not acceptable (NGSI-LD error)"},
    },
)
async def ngsi_types(request: Request, state: StateDep, _: CurrentOperator) -> Response:
    from services.api import standards as sd

    refused = _unsupported(request, frozenset())
    if refused is not None:
        return refused
    rep = _representation(request, None, None)
    if isinstance(rep, Response):
        return rep
    body = sd.entity_type_list(state.site.id, NGSI_TYPES, rep)
    return Response(orjson.dumps(body), media_type=rep.media_type, headers=rep.headers())


@standards_router.get(
    "/api/v1/datex/parking-status",
    summary="DATEX II 2.3 parking status publication (XML), one record per zone",
    responses={200: {"content": {"application/xml": {}}, "description": "d2LogicalModel"}},
)
async def datex_status(state: StateDep, parking: ParkingDep, _: CurrentOperator) -> Response:
    from services.api import standards as sd

    site = state.site
    zones = sd.zone_views(site, await parking.zones())
    body = sd.datex_parking_status(site.id, site.name, zones, wall_ms())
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
async def readyz(state: StateDep, response: Response) -> ReadyOut:
    t, cached = state.ready_cache
    if cached is not None and time.monotonic() - t < 1.0:
        out: ReadyOut = cached
    else:
        bus_ok = not state.bus.closed
        parking_ok = gateway_ok = False
        detail = ""
        if bus_ok:
            try:
                await state.parking(1.0, counted=False).site()
                parking_ok = True
            except ServiceRefused as exc:
                detail = f"parking: {exc.detail}"
            try:
                await state.gateway(1.0, counted=False).rejects()
                gateway_ok = True
            except ServiceRefused as exc:
                detail = f"{detail} gateway: {exc.detail}".strip()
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
async def metrics(state: StateDep) -> Response:
    m = state.metrics
    counts: dict[str, int] = {"operator": 0, "driver": 0, "panel": 0}
    for c in state.hub.clients:
        counts[c.principal.role] += 1
    for role, n in counts.items():
        m.ws_clients.labels(role).set(n)
    journal: dict[str, Any] | None = None
    try:
        journal = (await state.parking(1.0, counted=False).journal()).model_dump(mode="json")
    except ServiceRefused:
        journal = None
    m.set_parking(journal)
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)
