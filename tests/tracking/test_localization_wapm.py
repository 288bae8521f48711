"""WAPM: weights, strongest-k, covariance, and linear vs study weights on the field."""

from __future__ import annotations

import numpy as np
import pytest

from services.tracking.localization.wapm import Fixes, strongest_k, wapm_fix
from tests.tracking._loc_helpers import campus, campus_network, r1_points, simulate_rssi


def test_linear_weights_are_power_in_mw() -> None:
    anchors = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    rssi = np.array([[-50.0, -60.0, np.nan]])
    f = wapm_fix(rssi, anchors, "linear")
    w = np.array([1e-5, 1e-6])
    assert np.allclose(f.xy[0], (w / w.sum()) @ anchors[:2])
    assert f.n_used[0] == 2 and f.ok[0] and not f.fallback[0]


def test_study_weights_are_dbm_ratios() -> None:
    anchors = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    rssi = np.array([[-50.0, -60.0, -70.0]])
    f = wapm_fix(rssi, anchors, "study")
    alpha = rssi[0] / rssi[0].sum()
    assert np.allclose(f.xy[0], alpha @ anchors)


def test_nothing_heard_is_not_ok() -> None:
    anchors = np.array([[0.0, 0.0], [10.0, 0.0]])
    f = wapm_fix(np.full((2, 2), np.nan), anchors)
    assert not f.ok.any()
    assert np.isnan(f.xy).all() and np.isnan(f.cov).all()
    assert (f.n_used == 0).all()


def test_strongest_k_keeps_the_k_strongest() -> None:
    rssi = np.array([[-60.0, np.nan, -50.0, -70.0, -55.0], [np.nan, -80.0, np.nan, np.nan, -90.0]])
    kept = strongest_k(rssi, 2)
    assert np.array_equal(np.isfinite(kept[0]), [False, False, True, False, True])
    assert np.array_equal(np.isfinite(kept[1]), [False, True, False, False, True])
    assert np.array_equal(kept[np.isfinite(kept)], rssi[np.isfinite(kept)])
    with pytest.raises(ValueError):
        strongest_k(rssi, 0)


def test_covariance_is_symmetric_positive_definite() -> None:
    rng = np.random.default_rng(0)
    a = campus().sensor_xy
    r = simulate_rssi(r1_points(500, rng), a, rng)
    for weights in ("linear", "study"):
        f = wapm_fix(r, a, weights)  # type: ignore[arg-type]
        assert np.allclose(f.cov, np.swapaxes(f.cov, 1, 2))
        assert (np.linalg.eigvalsh(f.cov) > 0).all()


def test_fixes_validates_shapes() -> None:
    with pytest.raises(ValueError):
        Fixes(np.zeros((2, 2)), np.zeros((3, 2, 2)), np.ones(2, bool), np.ones(2, np.intp))


def test_linear_beats_study_on_the_field_layout() -> None:
    """Measured: linear about 3.4 m (2.6 m projected), study over all heard about 27 m."""
    rng = np.random.default_rng(1)
    a = campus().sensor_xy
    truth = r1_points(4000, rng)
    r = simulate_rssi(truth, a, rng)
    net = campus_network()
    err = {}
    for weights in ("linear", "study"):
        f = wapm_fix(r, a, weights)  # type: ignore[arg-type]
        err[weights] = float(np.linalg.norm(f.xy - truth, axis=1).mean())
        err[weights + "_proj"] = float(np.linalg.norm(net.project(f.xy).xy - truth, axis=1).mean())
    assert err["linear"] < 4.0
    assert err["linear_proj"] < 3.0
    assert err["study"] > 15.0
    assert err["linear"] < err["study"] / 4
    # the study weights work only on the strongest few
    assert np.linalg.norm(wapm_fix(r, a, "study", 3).xy - truth, axis=1).mean() < 5.0


def test_linear_covariance_is_consistent_on_the_road() -> None:
    rng = np.random.default_rng(2)
    a = campus().sensor_xy
    truth = r1_points(4000, rng)
    f = wapm_fix(simulate_rssi(truth, a, rng), a, "linear")
    e = f.xy - truth
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(f.cov), e)
    assert 1.6 < nees.mean() < 2.4
