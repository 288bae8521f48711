"""The compiled kernels compile once: the live path's argument types are the warm-up's.

A kernel compiles a specialization for each new combination of argument types, and a
read-only array is a type of its own: a step that meets a new one compiles for seconds on
the event loop (or in the refit worker, delaying the refit). After ``warm_up`` neither the
default locator on a site (read-only sensor positions and network), nor a refit's
road-constrained fixes on a network unpickled in a worker (writable arrays), nor a
channel fitted since (a writable P0) may add one.
"""

from __future__ import annotations

import pickle

import numpy as np

from services.tracking.config import TrackerConfig, build_locator
from services.tracking.localization import kernels, road_index
from services.tracking.localization.base import ChannelParams
from services.tracking.localization.multilateration import ml_fix, road_ml_fix
from services.tracking.localization.road_constraint import warm_up
from services.tracking.localization.sparse import Readings
from shared.roads import RoadNetwork
from shared.site import Site

KERNELS = {
    "lm_fix": kernels.lm_fix,
    "road_fix": kernels.road_fix,
    "compact": kernels.compact,
    "from_flat": kernels.from_flat,
    "wapm_start": kernels.wapm_start,
    "locate_on_roads": road_index._locate_on_roads,
}


def _signatures() -> dict[str, int]:
    return {name: len(k.signatures) for name, k in KERNELS.items()}


def test_the_live_path_and_a_refit_reuse_the_warm_up_kernels(site: Site) -> None:
    warm_up()
    before = _signatures()
    assert all(n >= 1 for n in before.values()), before
    network = RoadNetwork.from_site(site)
    p0 = np.array(site.sensor_p0_dbm, dtype=float)
    assert not site.sensor_xy.flags.writeable and not network.seg_a.flags.writeable
    locator = build_locator(TrackerConfig(), site.sensor_xy, network)
    rng = np.random.default_rng(3)
    n, k = 12, 8
    cols = np.concatenate([rng.choice(len(p0), k, replace=False) for _ in range(n)])
    rssi = rng.uniform(-85.0, -50.0, n * k)
    readings = Readings.from_flat(np.full(n, k), cols, rssi, len(p0))
    fixes = locator.locate(readings, ChannelParams.of(site.channel, p0))
    assert fixes.ok.any()
    # a refit: a network and sensors unpickled in the worker, a fitted (writable) P0
    unpickled = pickle.loads(pickle.dumps(network))
    anchors = pickle.loads(pickle.dumps(site.sensor_xy))
    assert unpickled.seg_a.flags.writeable and anchors.flags.writeable
    fitted = p0 + 1.5
    gamma, sigma, h = site.channel.gamma, 5.0, site.channel.antenna_height_m
    ml = ml_fix(readings, anchors, fitted, gamma, sigma, h, x0=fixes.xy)
    road_ml_fix(readings, anchors, fitted, gamma, sigma, h, unpickled, x0=ml.xy)
    road_ml_fix(readings, anchors, fitted, gamma, sigma, h, unpickled, road_idx=0, x0=ml.xy)
    assert _signatures() == before
