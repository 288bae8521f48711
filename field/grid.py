"""City-grid site generator: streets, kerbside spots with their sensors, zones and panels.

Layout, in the site's local frame (metres, ``x`` east, ``y`` north), centred on the origin:

- street centre lines at ``x = X_0 .. X_bx`` and ``y = Y_0 .. Y_by`` with
  ``X_{i+1} = X_i + w_i + street_m``; block ``(i, j)`` is the ``w_i x h_j`` rectangle
  between the kerbs, ``w_i = block_m (1 + U(-block_jitter, block_jitter))`` (by seed);
- one road per street stretch between two neighbouring intersections (a two-vertex
  LineString), so roads share their end points at every intersection and the road graph
  is the grid graph; ``H<j>-<i>`` runs east from ``(X_i, Y_j)``, ``V<i>-<j>`` north from it;
- parking spots along the four kerbs of every block, in the kerbside lane: spot centres
  ``street_m / 2 - lane_m / 2`` from the centre line, evenly spaced along each block face
  and ``corner_clear_m`` clear of the corners; one sensor at each spot;
- one zone per ``zone_blocks x zone_blocks`` group of blocks: the rectangle between the
  centre lines around the group, which holds all the spots of its blocks (zones tile the
  city, their edges on street centre lines);
- panels at every ``panel_every``-th intersection, one per approach: a driver arriving
  along a street reads, for each way out (left, straight, right), the zone of the block
  on the right-hand kerb of the stretch that way leads to (else the left-hand one);
  duplicate zones are listed once. The panel stands ``panel_setback_m`` before the
  intersection on the right-hand pavement.

Spot counts: ``spots_per_face`` from the spot pitch ``spot_m`` by default;
``spots_per_block`` or ``total_spots`` are spread over the block faces in proportion to
their usable length (largest remainder, ties by seed), never closer than ``min_spot_m``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from shared.arrays import FloatArray, IntArray
from shared.site import LocalFrame

__all__ = ["FIELD_CHANNEL", "generate_grid", "generate_grid_for_spots", "write_site"]


FIELD_CHANNEL: dict[str, float] = {
    "p0_dbm": -40.0,
    "gamma": 2.7,
    "shadowing_db": 5.0,
    "antenna_height_m": 1.5,
}
DEFAULT_ORIGIN = (41.3870, 2.1700)  # Eixample, Barcelona
_FACES = ("S", "E", "N", "W")  # block faces, counter-clockwise from the south kerb
_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # E, N, W, S


def _largest_remainder(total: int, weights: FloatArray, rng: np.random.Generator) -> IntArray:
    """Integers summing to ``total`` in proportion to ``weights``; ties broken at random."""
    quota = total * weights / weights.sum()
    base: IntArray = np.floor(quota).astype(np.int64)
    left = total - int(base.sum())
    if left:
        frac = quota - base
        tie = rng.random(len(weights))
        order = np.lexsort((tie, -frac))
        base[order[:left]] += 1
    return base


def generate_grid(
    blocks_x: int,
    blocks_y: int,
    block_m: float = 100.0,
    street_m: float = 12.0,
    spots_per_block: int | None = None,
    origin: tuple[float, float] = DEFAULT_ORIGIN,
    site_id: str = "city-grid",
    *,
    name: str | None = None,
    total_spots: int | None = None,
    spot_m: float = 6.0,
    min_spot_m: float = 4.5,
    lane_m: float = 2.5,
    corner_clear_m: float = 5.0,
    zone_blocks: int = 2,
    panel_every: int = 3,
    panel_setback_m: float = 20.0,
    block_jitter: float = 0.0,
    spot_jitter_m: float = 0.0,
    channel: dict[str, float] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """A city-grid site document (GeoJSON FeatureCollection in the site format)."""
    if blocks_x < 1 or blocks_y < 1:
        raise ValueError("need at least one block each way")
    if not 0 <= block_jitter < 1:
        raise ValueError("block_jitter must be in [0, 1)")
    if lane_m >= street_m / 2:
        raise ValueError("the parking lane must be narrower than half the street")
    if zone_blocks < 1 or panel_every < 1:
        raise ValueError("zone_blocks and panel_every must be >= 1")
    rng = np.random.default_rng(seed)
    w = block_m * (1.0 + rng.uniform(-block_jitter, block_jitter, blocks_x))
    h = block_m * (1.0 + rng.uniform(-block_jitter, block_jitter, blocks_y))
    if min(w.min(), h.min()) <= 2 * corner_clear_m + min_spot_m:
        raise ValueError("blocks are too small for a parking spot")
    gx = np.concatenate([[0.0], np.cumsum(w + street_m)])
    gy = np.concatenate([[0.0], np.cumsum(h + street_m)])
    gx -= gx[-1] / 2.0
    gy -= gy[-1] / 2.0
    half = street_m / 2.0
    kerb = half - lane_m / 2.0  # spot centre from the street centre line

    # block faces: (block i, block j, face, start xy, unit direction, usable length)
    faces: list[tuple[int, int, int]] = []
    start: list[tuple[float, float]] = []
    unit: list[tuple[float, float]] = []
    usable: list[float] = []
    for j in range(blocks_y):
        for i in range(blocks_x):
            x0, x1 = gx[i] + half, gx[i + 1] - half
            y0, y1 = gy[j] + half, gy[j + 1] - half
            # counter-clockwise around the block, spots in the lane outside the kerb
            for f, (p, d, length) in enumerate(
                (
                    ((x0 + corner_clear_m, y0 - (half - kerb)), (1.0, 0.0), x1 - x0),
                    ((x1 + (half - kerb), y0 + corner_clear_m), (0.0, 1.0), y1 - y0),
                    ((x1 - corner_clear_m, y1 + (half - kerb)), (-1.0, 0.0), x1 - x0),
                    ((x0 - (half - kerb), y1 - corner_clear_m), (0.0, -1.0), y1 - y0),
                )
            ):
                faces.append((i, j, f))
                start.append(p)
                unit.append(d)
                usable.append(length - 2 * corner_clear_m)
    use = np.array(usable)
    cap = np.floor(use / min_spot_m).astype(np.int64)
    if total_spots is not None:
        if total_spots < 1:
            raise ValueError("total_spots must be >= 1")
        count = _largest_remainder(total_spots, use, rng)
    elif spots_per_block is not None:
        if spots_per_block < 1:
            raise ValueError("spots_per_block must be >= 1")
        count = np.concatenate(
            [
                _largest_remainder(spots_per_block, use[b : b + 4], rng)
                for b in range(0, len(use), 4)
            ]
        )
    else:
        count = np.floor(use / spot_m).astype(np.int64)
    if np.any(count > cap):
        raise ValueError(f"too many spots: at most {int(cap.sum())} fit at {min_spot_m} m each")

    # spot centres, all faces at once
    face_of = np.repeat(np.arange(len(faces)), count)
    k_in_face = np.arange(len(face_of)) - np.repeat(np.cumsum(count) - count, count)
    pitch = use / np.maximum(count, 1)
    along = (k_in_face + 0.5) * pitch[face_of]
    if spot_jitter_m > 0:
        along += rng.uniform(-spot_jitter_m, spot_jitter_m, len(along))
    s_xy = np.array(start)[face_of] + np.array(unit)[face_of] * along[:, None]

    frame = LocalFrame(*origin)

    def lonlat(xy: FloatArray) -> list[list[float]]:
        lat, lon = frame.to_wgs84(xy[:, 0], xy[:, 1])
        out: list[list[float]] = np.round(np.column_stack([lon, lat]), 8).tolist()
        return out

    features: list[dict[str, Any]] = []
    zx, zy = math.ceil(blocks_x / zone_blocks), math.ceil(blocks_y / zone_blocks)

    def zone_id(bi: int, bj: int) -> str:
        return f"Z{bi // zone_blocks:02d}-{bj // zone_blocks:02d}"

    for b in range(zy):
        for a in range(zx):
            i0, i1 = a * zone_blocks, min((a + 1) * zone_blocks, blocks_x)
            j0, j1 = b * zone_blocks, min((b + 1) * zone_blocks, blocks_y)
            ring = np.array(
                [
                    [gx[i0], gy[j0]],
                    [gx[i1], gy[j0]],
                    [gx[i1], gy[j1]],
                    [gx[i0], gy[j1]],
                    [gx[i0], gy[j0]],
                ]
            )
            features.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "Polygon", "coordinates": [lonlat(ring)]},
                    "properties": {
                        "kind": "zone",
                        "id": zone_id(i0, j0),
                        "name": f"Zone {a + 1}-{b + 1}",
                    },
                }
            )

    nodes = np.array([[x, y] for y in gy for x in gx])
    node_ll = lonlat(nodes)

    def node(i: int, j: int) -> list[float]:
        return node_ll[j * (blocks_x + 1) + i]

    for j in range(blocks_y + 1):
        for i in range(blocks_x):
            features.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "LineString", "coordinates": [node(i, j), node(i + 1, j)]},
                    "properties": {
                        "kind": "road",
                        "id": f"H{j:03d}-{i:03d}",
                        "name": f"Street {j + 1}",
                        "oneway": False,
                    },
                }
            )
    for i in range(blocks_x + 1):
        for j in range(blocks_y):
            features.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "LineString", "coordinates": [node(i, j), node(i, j + 1)]},
                    "properties": {
                        "kind": "road",
                        "id": f"V{i:03d}-{j:03d}",
                        "name": f"Avenue {i + 1}",
                        "oneway": False,
                    },
                }
            )

    width = max(6, len(str(len(face_of))))
    s_ll = lonlat(s_xy) if len(s_xy) else []
    for n, (fidx, k) in enumerate(zip(face_of.tolist(), k_in_face.tolist(), strict=True)):
        bi, bj, f = faces[fidx]
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": s_ll[n]},
                "properties": {
                    "kind": "sensor",
                    "id": f"S{n + 1:0{width}d}",
                    "spot": f"P{bi:03d}-{bj:03d}-{_FACES[f]}{k + 1:02d}",
                    "zone": zone_id(bi, bj),
                },
            }
        )

    def block_zone(bi: int, bj: int) -> str | None:
        return zone_id(bi, bj) if 0 <= bi < blocks_x and 0 <= bj < blocks_y else None

    def ways_out(i: int, j: int, d: tuple[int, int]) -> str | None:
        """The zone on the right-hand (else left-hand) kerb leaving (i, j) heading d."""
        dx, dy = d
        ni, nj = i + dx, j + dy
        if not (0 <= ni <= blocks_x and 0 <= nj <= blocks_y):
            return None
        if dx:
            c = i if dx > 0 else i - 1
            right, left = ((c, j - 1), (c, j)) if dx > 0 else ((c, j), (c, j - 1))
        else:
            r = j if dy > 0 else j - 1
            right, left = ((i, r), (i - 1, r)) if dy > 0 else ((i - 1, r), (i, r))
        return block_zone(*right) or block_zone(*left)

    panel_pts: list[tuple[float, float]] = []
    panel_props: list[dict[str, Any]] = []
    offset = panel_every // 2
    for j in range(offset, blocks_y + 1, panel_every):
        for i in range(offset, blocks_x + 1, panel_every):
            for a, (dx, dy) in enumerate(_DIRS):  # the driver heads (dx, dy)
                fi, fj = i - dx, j - dy  # coming from this intersection
                if not (0 <= fi <= blocks_x and 0 <= fj <= blocks_y):
                    continue
                lines: list[dict[str, str]] = []
                for arrow, turn in (("left", 1), ("straight", 0), ("right", -1)):
                    zone = ways_out(i, j, _DIRS[(a + turn) % 4])
                    if zone is not None and all(ln["zone"] != zone for ln in lines):
                        lines.append({"zone": zone, "arrow": arrow})
                if not lines:
                    continue
                px = gx[i] - dx * panel_setback_m + dy * (half + 1.0)
                py = gy[j] - dy * panel_setback_m - dx * (half + 1.0)
                heading = ("eastbound", "northbound", "westbound", "southbound")[a]
                panel_pts.append((px, py))
                panel_props.append(
                    {
                        "kind": "panel",
                        "id": f"G{i:03d}-{j:03d}-{'ENWS'[a]}",
                        "name": f"Avenue {i + 1} / Street {j + 1}, {heading}",
                        "zones": lines,
                    }
                )
    p_ll = lonlat(np.array(panel_pts).reshape(-1, 2)) if panel_pts else []
    for ll, props in zip(p_ll, panel_props, strict=True):
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": ll},
                "properties": props,
            }
        )

    return {
        "type": "FeatureCollection",
        "site": {
            "id": site_id,
            "name": name or f"City grid {blocks_x} x {blocks_y} blocks",
            "origin": {"lat": origin[0], "lon": origin[1]},
            "channel": dict(channel or FIELD_CHANNEL),
        },
        "features": features,
    }


def generate_grid_for_spots(n_spots: int, seed: int = 0, **kwargs: Any) -> dict[str, Any]:
    """A city grid with exactly ``n_spots`` spots: about square, blocks of 80-120 m.

    The number of blocks is chosen so that spots are about ``spot_m`` (6 m) apart; the
    block sizes and the spread of the remainder follow ``seed``.
    """
    if n_spots < 1:
        raise ValueError("n_spots must be >= 1")
    block_m = float(kwargs.pop("block_m", 100.0))
    spot_m = float(kwargs.get("spot_m", 6.0))
    clear = float(kwargs.get("corner_clear_m", 5.0))
    jitter = float(kwargs.pop("block_jitter", 0.2))
    per_block = max(1.0, 4.0 * (block_m - 2 * clear) / spot_m)  # at the mean block size
    n_blocks = max(1, math.ceil(n_spots / per_block))
    bx = math.ceil(math.sqrt(n_blocks))
    by = math.ceil(n_blocks / bx)
    kwargs.setdefault("site_id", f"grid-{n_spots}")
    kwargs.setdefault("name", f"City grid, {n_spots} spots")
    kwargs.setdefault("spot_jitter_m", 0.25)
    return generate_grid(
        bx, by, block_m, total_spots=n_spots, block_jitter=jitter, seed=seed, **kwargs
    )


def write_site(doc: dict[str, Any], path: str | Path, *, indent: bool | None = None) -> Path:
    """Write a site document (indented when small, unless ``indent`` says otherwise)."""
    out = Path(path)
    if indent is None:
        indent = len(doc.get("features", ())) <= 5000
    data = orjson.dumps(doc, option=orjson.OPT_INDENT_2 if indent else 0) + b"\n"
    tmp = out.with_name(out.name + ".part")
    tmp.write_bytes(data)
    os.replace(tmp, out)
    return out
