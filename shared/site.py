"""The site model: a GeoJSON FeatureCollection (WGS84) and its local metric frame.

A site file has a top-level member ``"site"``::

    {"id", "name", "origin": {"lat", "lon"},
     "channel": {"p0_dbm", "gamma", "shadowing_db", "antenna_height_m"?}}

and features whose ``properties.kind`` is

- ``sensor`` (Point): ``id``, ``spot``, ``zone``, optional ``p0_dbm``;
- ``road`` (LineString): ``id``, ``name``, optional ``oneway``;
- ``zone`` (Polygon): ``id``, ``name``;
- ``panel`` (Point): ``id``, ``zones: [{"zone", "arrow"}]``, arrow in left/right/straight.

The local frame is an azimuthal equidistant projection centred on the origin: ``x`` east,
``y`` north, in metres (a local tangent plane; distortion below 1 mm over 1 km).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pyproj import Transformer

from shared.arrays import FloatArray
from shared.ids import ID_MAX_LENGTH, IDENTIFIER_PATTERN, SITE_ID_PATTERN

__all__ = [
    "Channel",
    "LocalFrame",
    "Panel",
    "PanelZone",
    "Road",
    "Sensor",
    "Site",
    "SiteError",
    "Zone",
    "load_site",
    "parse_site",
]

Arrow = Literal["left", "right", "straight"]


class SiteError(ValueError):
    """A site file is invalid; the message names the feature and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Origin(_Strict):
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)


class Channel(_Strict):
    """Log-distance path loss: ``RSSI = p0_dbm - 10 gamma log10(d)`` with ``d`` in metres."""

    p0_dbm: float = Field(ge=-120, le=20)
    gamma: float = Field(gt=0.5, le=8)
    shadowing_db: float = Field(ge=0, le=30)
    antenna_height_m: float = Field(default=1.5, ge=0, le=20)


class _SiteHeader(_Strict):
    id: str = Field(min_length=1, max_length=ID_MAX_LENGTH, pattern=SITE_ID_PATTERN)
    name: str = Field(min_length=1)
    origin: _Origin
    channel: Channel


_Id = Field(min_length=1, max_length=ID_MAX_LENGTH, pattern=IDENTIFIER_PATTERN)


class _SensorProps(_Strict):
    kind: Literal["sensor"]
    id: str = _Id
    spot: str = _Id
    zone: str = _Id
    p0_dbm: float | None = Field(default=None, ge=-120, le=20)


class _RoadProps(_Strict):
    kind: Literal["road"]
    id: str = _Id
    name: str = Field(min_length=1)
    oneway: bool = False


class _ZoneProps(_Strict):
    kind: Literal["zone"]
    id: str = _Id
    name: str = Field(min_length=1)


class PanelZone(_Strict):
    """One line of a guidance panel: a zone and the arrow pointing to it."""

    zone: str = _Id
    arrow: Arrow


class _PanelProps(_Strict):
    kind: Literal["panel"]
    id: str = _Id
    name: str | None = None
    zones: tuple[PanelZone, ...] = Field(min_length=1)


_GEOMETRY = {"sensor": "Point", "road": "LineString", "zone": "Polygon", "panel": "Point"}
_PROPS: dict[str, type[_Strict]] = {
    "sensor": _SensorProps,
    "road": _RoadProps,
    "zone": _ZoneProps,
    "panel": _PanelProps,
}


class LocalFrame:
    """WGS84 <-> local tangent plane (east, north metres) around a site origin."""

    def __init__(self, lat: float, lon: float) -> None:
        self.lat = lat
        self.lon = lon
        proj = f"+proj=aeqd +lat_0={lat} +lon_0={lon} +datum=WGS84 +units=m +no_defs"
        self._fwd = Transformer.from_crs("EPSG:4326", proj, always_xy=True)
        self._inv = Transformer.from_crs(proj, "EPSG:4326", always_xy=True)

    def to_local(self, lon: Any, lat: Any) -> tuple[FloatArray, FloatArray]:
        """Longitude/latitude (degrees) to ``(x_m, y_m)``."""
        x, y = self._fwd.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.asarray(x, float), np.asarray(y, float)

    def to_wgs84(self, x_m: Any, y_m: Any) -> tuple[FloatArray, FloatArray]:
        """``(x_m, y_m)`` to ``(lat, lon)`` in degrees."""
        lon, lat = self._inv.transform(np.asarray(x_m, float), np.asarray(y_m, float))
        return np.asarray(lat, float), np.asarray(lon, float)


@dataclass(frozen=True)
class Sensor:
    id: str
    spot: str
    zone: str
    lat: float
    lon: float
    x_m: float
    y_m: float
    p0_dbm: float | None


@dataclass(frozen=True)
class Road:
    id: str
    name: str
    oneway: bool
    xy: FloatArray  # (k, 2) vertices in the local frame

    @property
    def length_m(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1)))


@dataclass(frozen=True)
class Zone:
    id: str
    name: str
    xy: FloatArray  # (k, 2) exterior ring in the local frame


@dataclass(frozen=True)
class Panel:
    id: str
    name: str
    x_m: float
    y_m: float
    zones: tuple[PanelZone, ...]


@dataclass(frozen=True)
class Site:
    """A loaded site: its header, features and the local metric frame."""

    id: str
    name: str
    channel: Channel
    frame: LocalFrame
    sensors: tuple[Sensor, ...]
    roads: tuple[Road, ...]
    zones: tuple[Zone, ...]
    panels: tuple[Panel, ...]
    raw: dict[str, Any] = field(repr=False, compare=False)

    @cached_property
    def sensor_index(self) -> dict[str, int]:
        return {s.id: i for i, s in enumerate(self.sensors)}

    @cached_property
    def sensor_xy(self) -> FloatArray:
        """``(n, 2)`` sensor positions in the local frame."""
        xy = np.array([[s.x_m, s.y_m] for s in self.sensors], dtype=float).reshape(-1, 2)
        xy.setflags(write=False)
        return xy

    @cached_property
    def sensor_p0_dbm(self) -> FloatArray:
        """``(n,)`` configured P0 of each sensor (its own, else the site's)."""
        p0 = np.array(
            [self.channel.p0_dbm if s.p0_dbm is None else s.p0_dbm for s in self.sensors],
            dtype=float,
        )
        p0.setflags(write=False)
        return p0

    def road(self, road_id: str) -> Road:
        for r in self.roads:
            if r.id == road_id:
                return r
        raise KeyError(road_id)

    def with_channel(self, channel: Channel) -> Site:
        """The same site with another configured channel (per-sensor P0 cleared)."""
        sensors = tuple(
            Sensor(s.id, s.spot, s.zone, s.lat, s.lon, s.x_m, s.y_m, None) for s in self.sensors
        )
        return Site(
            self.id,
            self.name,
            channel,
            self.frame,
            sensors,
            self.roads,
            self.zones,
            self.panels,
            self.raw,
        )


def _where(i: int, feature: Any) -> str:
    props = feature.get("properties") if isinstance(feature, dict) else None
    if isinstance(props, dict) and isinstance(props.get("id"), str):
        return f"feature {i} ({props.get('kind', '?')} {props['id']})"
    return f"feature {i}"


def _err(exc: ValidationError, prefix: str) -> SiteError:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    return SiteError(f"{prefix}.{loc}: {first['msg']}" if loc else f"{prefix}: {first['msg']}")


def _coords(geom: dict[str, Any], kind: str, where: str) -> FloatArray:
    gtype = geom.get("type")
    if gtype != _GEOMETRY[kind]:
        raise SiteError(
            f"{where}: geometry.type: a {kind} must be a {_GEOMETRY[kind]}, not {gtype}"
        )
    raw = geom.get("coordinates")
    if _GEOMETRY[kind] == "Point" and isinstance(raw, list) and 2 <= len(raw) <= 3:
        # fast path (a city has tens of thousands of sensors): plain floats
        try:
            lon, lat = float(raw[0]), float(raw[1])
        except (TypeError, ValueError) as exc:
            raise SiteError(f"{where}: geometry.coordinates: {exc}") from exc
        if not (math.isfinite(lon) and math.isfinite(lat)):
            raise SiteError(f"{where}: geometry.coordinates: expected finite [lon, lat] positions")
        if abs(lon) > 180 or abs(lat) > 90:
            raise SiteError(f"{where}: geometry.coordinates: outside WGS84 lon/lat range")
        return np.array([[lon, lat]])
    try:
        if raw is None:
            raise KeyError("coordinates")
        if kind == "zone":
            raw = raw[0]
        arr = np.asarray(raw, dtype=float)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise SiteError(f"{where}: geometry.coordinates: {exc}") from exc
    arr = arr.reshape(1, -1) if arr.ndim == 1 else arr
    if arr.ndim != 2 or arr.shape[1] < 2 or not np.all(np.isfinite(arr)):
        raise SiteError(f"{where}: geometry.coordinates: expected finite [lon, lat] positions")
    arr = arr[:, :2]
    if np.any(np.abs(arr[:, 0]) > 180) or np.any(np.abs(arr[:, 1]) > 90):
        raise SiteError(f"{where}: geometry.coordinates: outside WGS84 lon/lat range")
    if kind == "road" and len(arr) < 2:
        raise SiteError(f"{where}: geometry.coordinates: a road needs at least two positions")
    if kind == "zone" and len(arr) < 4:
        raise SiteError(f"{where}: geometry.coordinates: a zone ring needs at least four positions")
    return arr


def parse_site(doc: Any) -> Site:
    """Validate a site document and build the site in its local frame."""
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise SiteError("type: a site file must be a GeoJSON FeatureCollection")
    try:
        header = _SiteHeader.model_validate(doc.get("site"))
    except ValidationError as exc:
        raise _err(exc, "site") from exc
    features = doc.get("features")
    if not isinstance(features, list):
        raise SiteError("features: must be a list")
    frame = LocalFrame(header.origin.lat, header.origin.lon)
    sensors: list[Sensor] = []
    roads: list[Road] = []
    zones: list[Zone] = []
    panels: list[Panel] = []
    seen: dict[tuple[str, str], str] = {}
    spots: dict[str, str] = {}
    parsed: list[tuple[str, Any, FloatArray, str]] = []
    for i, feature in enumerate(features):
        where = _where(i, feature)
        if not isinstance(feature, dict) or feature.get("type") != "Feature":
            raise SiteError(f"{where}: type: must be a GeoJSON Feature")
        props = feature.get("properties")
        if not isinstance(props, dict):
            raise SiteError(f"{where}: properties: must be an object")
        kind = props.get("kind")
        if kind not in _PROPS:
            raise SiteError(f"{where}: properties.kind: one of {sorted(_PROPS)}, not {kind!r}")
        try:
            p: Any = _PROPS[kind].model_validate(props)
        except ValidationError as exc:
            raise _err(exc, f"{where}: properties") from exc
        if (kind, p.id) in seen:
            raise SiteError(f"{where}: properties.id: duplicate {kind} id {p.id!r}")
        seen[(kind, p.id)] = where
        geom = feature.get("geometry")
        if not isinstance(geom, dict):
            raise SiteError(f"{where}: geometry: must be an object")
        parsed.append((kind, p, _coords(geom, kind, where), where))
    # one projection call for every coordinate of the file
    if parsed:
        all_ll = np.concatenate([ll for _, _, ll, _ in parsed])
        all_x, all_y = frame.to_local(all_ll[:, 0], all_ll[:, 1])
        all_xy = np.column_stack([np.atleast_1d(all_x), np.atleast_1d(all_y)])
    start = 0
    for kind, p, ll, where in parsed:
        xy = all_xy[start : start + len(ll)].copy()
        start += len(ll)
        xy.setflags(write=False)
        if kind == "sensor":
            if p.spot in spots:
                raise SiteError(
                    f"{where}: properties.spot: spot {p.spot!r} already has sensor {spots[p.spot]}"
                )
            spots[p.spot] = p.id
            sensors.append(
                Sensor(
                    p.id,
                    p.spot,
                    p.zone,
                    float(ll[0, 1]),
                    float(ll[0, 0]),
                    float(xy[0, 0]),
                    float(xy[0, 1]),
                    p.p0_dbm,
                )
            )
        elif kind == "road":
            if np.any(np.linalg.norm(np.diff(xy, axis=0), axis=1) < 1e-6):
                raise SiteError(f"{where}: geometry.coordinates: repeated road vertex")
            roads.append(Road(p.id, p.name, p.oneway, xy))
        elif kind == "zone":
            zones.append(Zone(p.id, p.name, xy))
        else:
            panels.append(Panel(p.id, p.name or p.id, float(xy[0, 0]), float(xy[0, 1]), p.zones))
    zone_ids = {z.id for z in zones}
    for i, feature in enumerate(features):
        props = feature["properties"]
        refs = (
            [props["zone"]]
            if props["kind"] == "sensor"
            else [z["zone"] for z in props.get("zones", [])]
            if props["kind"] == "panel"
            else []
        )
        for ref in refs:
            if ref not in zone_ids:
                raise SiteError(f"{_where(i, feature)}: properties.zone: unknown zone {ref!r}")
    if not sensors:
        raise SiteError("features: a site needs at least one sensor")
    if not roads:
        raise SiteError("features: a site needs at least one road")
    return Site(
        header.id,
        header.name,
        header.channel,
        frame,
        tuple(sensors),
        tuple(roads),
        tuple(zones),
        tuple(panels),
        doc,
    )


def load_site(path: str | Path) -> Site:
    """Load a site file; a bad file raises ``SiteError`` naming the feature and field."""
    path = Path(path)
    try:
        doc = orjson.loads(path.read_bytes())
    except FileNotFoundError as exc:
        raise SiteError(f"{path}: no such site file") from exc
    except orjson.JSONDecodeError as exc:
        raise SiteError(f"{path}: not valid JSON: {exc}") from exc
    try:
        return parse_site(doc)
    except SiteError as exc:
        raise SiteError(f"{path}: {exc}") from exc
