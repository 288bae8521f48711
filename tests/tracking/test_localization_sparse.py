"""Sparse readings: the same fixes as the dense batch they stand for, at city scale."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.tracking.localization import ml_fix, road_ml_fix, strongest_k, wapm_fix
from services.tracking.localization.sparse import Readings
from shared.roads import RoadNetwork


def _batch(seed: int, n: int = 40, sensors: int = 60) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    anchors = rng.uniform(0, 200, (sensors, 2))
    truth = rng.uniform(20, 180, (n, 2))
    d = np.hypot(*(truth[:, None, :] - anchors[None, :, :]).transpose(2, 0, 1))
    rssi = -40 - 25 * np.log10(np.maximum(d, 1.0)) + rng.normal(0, 3, d.shape)
    rssi[rssi < -92] = np.nan  # only what is in range is heard
    return rssi, anchors


@given(st.integers(0, 10_000))
@settings(max_examples=40, deadline=None)
def test_every_construction_agrees_with_the_dense_batch(seed: int) -> None:
    rssi, _ = _batch(seed, n=12, sensors=30)
    rd = Readings.from_dense(rssi)
    np.testing.assert_array_equal(rd.dense(), rssi)
    rows = [
        [(int(c), float(rssi[i, c])) for c in np.flatnonzero(np.isfinite(rssi[i]))]
        for i in range(len(rssi))
    ]
    np.testing.assert_array_equal(Readings.from_lists(rows, 30).dense(), rssi)
    # laid end to end, with unknown sensors, non-finite values and repeats (max kept)
    counts, cols, vals = [], [], []
    for row in rows:
        extra = [(-1, -50.0), (row[0][0], row[0][1] - 5.0)] if row else [(-1, -50.0)]
        items = [*row, *extra, (3, float("nan"))]
        counts.append(len(items))
        cols += [c for c, _ in items]
        vals += [v for _, v in items]
    np.testing.assert_array_equal(Readings.from_flat(counts, cols, vals, 30).dense(), rssi)
    for k in (1, 3, 8):
        np.testing.assert_array_equal(rd.strongest(k).dense(), strongest_k(rssi, k))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sparse_fixes_equal_dense_fixes(seed: int) -> None:
    rssi, anchors = _batch(seed)
    rd = Readings.from_dense(rssi)
    p0 = np.full(len(anchors), -40.0)
    for weights in ("linear", "study"):
        a, b = wapm_fix(rssi, anchors, weights, 5), wapm_fix(rd, anchors, weights, 5)
        np.testing.assert_allclose(b.xy, a.xy, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(b.cov, a.cov, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(b.ok, a.ok)
    a, b = ml_fix(rssi, anchors, p0, 2.5, 3.0, 1.5), ml_fix(rd, anchors, p0, 2.5, 3.0, 1.5)
    np.testing.assert_allclose(b.xy, a.xy, atol=1e-6)
    np.testing.assert_allclose(b.cov, a.cov, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(b.ok, a.ok)
    net = RoadNetwork(
        [("A", [[0.0, 100.0], [200.0, 100.0]]), ("B", [[100.0, 0.0], [100.0, 200.0]])]
    )
    a = road_ml_fix(rssi, anchors, p0, 2.5, 3.0, 1.5, net)
    b = road_ml_fix(rd, anchors, p0, 2.5, 3.0, 1.5, net)
    np.testing.assert_array_equal(b.road_idx, a.road_idx)
    np.testing.assert_allclose(b.along_m, a.along_m, atol=1e-6)
    np.testing.assert_allclose(b.var_along, a.var_along, rtol=1e-6)
