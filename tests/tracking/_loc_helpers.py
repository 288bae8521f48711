"""Test helpers for localization: the field site and a minimal RSSI generator.

Deliberately local (log-distance + i.i.d. Gaussian shadowing + antenna height + detection
threshold) so the localization tests do not depend on the real simulator.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.arrays import FloatArray
from shared.roads import RoadNetwork
from shared.site import Site, load_site

SITE_PATH = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "uab-campus.geojson"
P0_DBM = -40.0
GAMMA = 2.7
SIGMA_DB = 5.0
H_M = 1.5
THRESHOLD_DBM = -95.0


@cache
def campus() -> Site:
    """The uab-campus field site."""
    return load_site(SITE_PATH)


@cache
def campus_network() -> RoadNetwork:
    """The road network of the field site."""
    return RoadNetwork.from_site(campus())


def simulate_rssi(
    xy: npt.ArrayLike,
    anchors: npt.ArrayLike,
    rng: np.random.Generator,
    *,
    p0_dbm: npt.ArrayLike = P0_DBM,
    gamma: float = GAMMA,
    sigma_db: float = SIGMA_DB,
    h_m: float = H_M,
    threshold_dbm: float | None = THRESHOLD_DBM,
) -> FloatArray:
    """RSSI (N, n) heard at positions (N, 2); NaN below the detection threshold."""
    p = np.asarray(xy, dtype=float)
    a = np.asarray(anchors, dtype=float)
    d = np.sqrt(np.sum((p[:, None, :] - a[None, :, :]) ** 2, axis=-1) + h_m**2)
    r = np.asarray(p0_dbm, dtype=float) - 10.0 * gamma * np.log10(np.maximum(d, 0.1))
    r = r + sigma_db * rng.standard_normal(r.shape)
    if threshold_dbm is not None:
        r = np.where(r >= threshold_dbm, r, np.nan)
    return r


def r1_points(n: int, rng: np.random.Generator, margin_m: float = 0.0) -> FloatArray:
    """``n`` points uniformly along road R1 of the field site."""
    net = campus_network()
    r1 = net.index_of("R1")
    s = rng.uniform(margin_m, net.lengths_m[r1] - margin_m, n)
    xy, _ = net.point_at(r1, s)
    return xy


@cache
def loop_network() -> RoadNetwork:
    """R1 of the field site closed into a loop by two polyline access roads (with vertices)."""
    r1 = campus().road("R1").xy
    end = r1[-1]
    return RoadNetwork(
        [
            ("R1", r1),
            ("R2", [end, [end[0] + 4.0, end[1]], [end[0] + 4.0, -4.0], [end[0], -4.0]]),
            ("R3", [[end[0], -4.0], [-4.0, -4.0], r1[0]]),
        ]
    )


def r1_drive(speed_mps: float, seconds: int, rate_hz: float = 1.0) -> FloatArray:
    """Positions of a vehicle driving R1 end to end and back at constant speed."""
    net = campus_network()
    r1 = net.index_of("R1")
    length = float(net.lengths_m[r1])
    t = np.arange(0, seconds, 1.0 / rate_hz)
    g = (speed_mps * t) % (2.0 * length)
    s = np.where(g <= length, g, 2.0 * length - g)
    xy, _ = net.point_at(r1, s)
    return xy


def smoothed_wapm_track(
    rssi: npt.ArrayLike, anchors: npt.ArrayLike, dt_s: float = 1.0, accel_mps2: float = 0.5
) -> FloatArray:
    """A channel-insensitive track: linear WAPM fixes, a 2-D CV Kalman filter, projection."""
    from services.tracking.localization.wapm import wapm_fix

    f = wapm_fix(rssi, anchors, "linear")
    F = np.array([[1, dt_s, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt_s], [0, 0, 0, 1]], dtype=float)
    G = np.array([[dt_s**2 / 2, 0], [dt_s, 0], [0, dt_s**2 / 2], [0, dt_s]])
    Q = G @ G.T * accel_mps2**2
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    x = np.array([f.xy[0, 0], 0.0, f.xy[0, 1], 0.0])
    P = np.diag([f.cov[0, 0, 0], 4.0, f.cov[0, 1, 1], 4.0])
    out = np.empty_like(f.xy)
    for k in range(f.xy.shape[0]):
        if k:
            x = F @ x
            P = F @ P @ F.T + Q
        S = H @ P @ H.T + f.cov[k]
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (f.xy[k] - H @ x)
        P = (np.eye(4) - K @ H) @ P
        P = 0.5 * (P + P.T)
        out[k] = H @ x
    return campus_network().project(out).xy
