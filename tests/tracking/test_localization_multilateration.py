"""Multilateration: ML fixes (batched LM), the study's range baseline, road-constrained ML."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares, minimize_scalar

from services.tracking.localization.multilateration import (
    ml_cost,
    ml_fix,
    range_multilateration,
    road_ml_fix,
)
from services.tracking.localization.wapm import strongest_k, wapm_fix
from tests.tracking._loc_helpers import (
    GAMMA,
    H_M,
    P0_DBM,
    SIGMA_DB,
    campus,
    campus_network,
    loop_network,
    r1_points,
    simulate_rssi,
)

A = campus().sensor_xy
CH = (P0_DBM, GAMMA, SIGMA_DB, H_M)


def _field_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """Points inside the sensor strip (within 6 m of R1, away from its ends)."""
    net = campus_network()
    xy, t = net.point_at(0, rng.uniform(8, 98, n))
    normal = np.column_stack([-t[:, 1], t[:, 0]])
    return xy + rng.uniform(-6, 6, (n, 1)) * normal


def test_noiseless_ml_fix_is_exact() -> None:
    rng = np.random.default_rng(0)
    truth = _field_points(300, rng)
    r = simulate_rssi(truth, A, rng, sigma_db=0.0)
    f = ml_fix(r, A, *CH, iters=50, tol_m=1e-12)
    assert f.ok.all() and not f.fallback.any()
    assert np.abs(f.xy - truth).max() < 1e-6


def test_noiseless_ml_fix_with_per_sensor_p0_and_few_sensors() -> None:
    rng = np.random.default_rng(1)
    p0 = P0_DBM + rng.normal(0, 3, A.shape[0])
    truth = _field_points(100, rng)
    r = simulate_rssi(truth, A, rng, p0_dbm=p0, sigma_db=0.0)
    r = strongest_k(r, 5)
    f = ml_fix(r, A, p0, GAMMA, SIGMA_DB, H_M, iters=60, tol_m=1e-12)
    assert (f.n_used == 5).all()
    assert np.abs(f.xy - truth).max() < 1e-6


def test_batch_lm_equals_scipy_least_squares() -> None:
    """Equal to 1e-6 m; where scipy stops a few um short in a flat valley, ours costs less."""
    rng = np.random.default_rng(2)
    truth = r1_points(150, rng)
    r = simulate_rssi(truth, A, rng)
    start = wapm_fix(r, A, "linear", 4).xy
    f = ml_fix(r, A, *CH, x0=start, iters=200, tol_m=1e-13)
    ours = ml_cost(f.xy, r, A, P0_DBM, GAMMA, H_M)
    close = 0
    for k in range(r.shape[0]):
        heard = np.isfinite(r[k])
        ai, rk = A[heard], r[k, heard]

        def res(x: np.ndarray, ai: np.ndarray = ai, rk: np.ndarray = rk) -> np.ndarray:
            d2 = np.sum((x - ai) ** 2, axis=1) + H_M**2
            return rk - P0_DBM + 5 * GAMMA * np.log10(d2)

        sol = least_squares(res, start[k], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        gap = float(np.linalg.norm(sol.x - f.xy[k]))
        assert gap < 1e-5, k
        assert ours[k] <= 2 * sol.cost + 1e-10, k
        close += gap < 1e-6
    assert close >= 0.95 * r.shape[0]


def test_covariance_is_the_inverse_fisher_information() -> None:
    rng = np.random.default_rng(3)
    truth = _field_points(5, rng)
    f = ml_fix(simulate_rssi(truth, A, rng, sigma_db=0.0), A, *CH, iters=50, tol_m=1e-12)
    for k in range(5):
        u = truth[k] - A
        q = np.sum(u * u, axis=1) + H_M**2
        J = -(10 * GAMMA / np.log(10)) * u / q[:, None]
        assert np.allclose(f.cov[k], SIGMA_DB**2 * np.linalg.inv(J.T @ J), rtol=1e-6)


def test_nees_is_nominal_at_high_snr() -> None:
    rng = np.random.default_rng(4)
    truth = r1_points(4000, rng, margin_m=10.0)
    sigma = 1.0
    r = simulate_rssi(truth, A, rng, sigma_db=sigma)
    f = ml_fix(r, A, P0_DBM, GAMMA, sigma, H_M, iters=30)
    e = f.xy - truth
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(f.cov), e)
    assert 1.85 < nees.mean() < 2.2


def test_nees_on_the_road_at_5_db() -> None:
    """At 5 dB the core is consistent (median near chi2_2's 1.39) but the tail is heavy.

    Measured on R1: mean NEES about 3.4, median 1.5, 10 % beyond the 99 % bound.
    """
    rng = np.random.default_rng(5)
    truth = r1_points(4000, rng, margin_m=10.0)
    f = ml_fix(simulate_rssi(truth, A, rng), A, *CH, iters=30)
    e = f.xy - truth
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(f.cov), e)
    assert 1.2 < np.median(nees) < 1.8
    assert 2.0 < nees.mean() < 4.5
    assert np.mean(nees < 5.99) > 0.8  # nominal 0.95


def test_residual_inflation_only_grows_the_covariance() -> None:
    rng = np.random.default_rng(6)
    truth = r1_points(200, rng)
    r = simulate_rssi(truth, A, rng, sigma_db=8.0)
    plain = ml_fix(r, A, *CH)
    inflated = ml_fix(r, A, *CH, inflate=True)
    assert np.allclose(plain.xy, inflated.xy)
    ratio = inflated.cov[:, 0, 0] / plain.cov[:, 0, 0]
    assert (ratio >= 1 - 1e-12).all() and (ratio > 1.5).mean() > 0.5


def test_degenerate_reports_fall_back_to_wapm() -> None:
    rng = np.random.default_rng(7)
    truth = r1_points(4, rng)
    r = simulate_rssi(truth, A, rng)
    r[0] = strongest_k(r[:1], 2)[0]
    r[1] = np.nan
    f = ml_fix(r, A, *CH)
    assert f.fallback.tolist() == [True, False, False, False]
    assert f.ok.tolist() == [True, False, True, True]
    assert np.allclose(f.xy[0], wapm_fix(r[:1], A).xy[0])
    assert np.isnan(f.xy[1]).all()
    g = ml_fix(r, A, *CH, fallback="none")
    assert g.ok.tolist() == [False, False, True, True] and not g.fallback.any()
    assert np.isnan(g.xy[0]).all()


def test_range_multilateration_noiseless_is_exact() -> None:
    rng = np.random.default_rng(8)
    truth = _field_points(20, rng)
    r = simulate_rssi(truth, A, rng, sigma_db=0.0)
    for weights in ("uniform", "inverse_variance"):
        f = range_multilateration(r, A, *CH, weights=weights)  # type: ignore[arg-type]
        assert f.ok.all()
        assert np.abs(f.xy - truth).max() < 1e-5
        assert (np.linalg.eigvalsh(f.cov) > 0).all()


def test_road_ml_fix_noiseless_is_exact_on_every_road() -> None:
    """Also at and near polyline vertices (R2 has corners at s = 4 and 78)."""
    net = loop_network()
    assert net.n_roads == 3
    rng = np.random.default_rng(9)
    for r_idx in range(net.n_roads):
        corners = net.seg_s0[net.seg_road == r_idx]
        s = np.concatenate(
            [rng.uniform(0, net.lengths_m[r_idx], 30), corners, corners - 2e-4, corners + 3e-4]
        )
        s = np.clip(s, 0, net.lengths_m[r_idx])
        truth, _ = net.point_at(r_idx, s)
        rssi = simulate_rssi(truth, A, rng, sigma_db=0.0, threshold_dbm=None)
        rf = road_ml_fix(
            rssi, A, *CH, net, road_idx=r_idx, x0=truth + rng.normal(0, 3, truth.shape)
        )
        assert np.abs(rf.along_m - s).max() < 1e-6, r_idx
        assert np.abs(rf.xy - truth).max() < 1e-6


def test_road_ml_fix_picks_the_road_when_not_told() -> None:
    net = loop_network()
    rng = np.random.default_rng(10)
    s = rng.uniform(15, 90, 40)
    truth, _ = net.point_at(0, s)
    rssi = simulate_rssi(truth, A, rng, sigma_db=0.0)
    rf = road_ml_fix(rssi, A, *CH, net)
    assert (rf.road_idx == 0).all()
    assert np.abs(rf.along_m - s).max() < 1e-6
    cand = (np.arange(40), np.zeros(40, dtype=np.intp))
    assert np.allclose(road_ml_fix(rssi, A, *CH, net, candidates=cand).along_m, s, atol=1e-6)


def test_road_ml_fix_equals_a_bounded_scalar_search() -> None:
    net = campus_network()
    rng = np.random.default_rng(11)
    truth = r1_points(60, rng)
    r = simulate_rssi(truth, A, rng)
    rf = road_ml_fix(r, A, *CH, net, road_idx=0)
    for k in range(r.shape[0]):

        def cost(s: float, k: int = k) -> float:
            p, _ = net.point_at(0, np.array([s]))
            return float(ml_cost(p, r[k : k + 1], A, P0_DBM, GAMMA, H_M)[0])

        grid = np.linspace(0, net.lengths_m[0], 2001)
        pts, _ = net.point_at(0, grid)
        g = grid[
            np.argmin(ml_cost(pts, np.repeat(r[k : k + 1], grid.size, 0), A, P0_DBM, GAMMA, H_M))
        ]
        lo, hi = max(g - 0.2, 0.0), min(g + 0.2, net.lengths_m[0])
        sol = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
        best = min((sol.x, sol.fun), (lo, cost(lo)), (hi, cost(hi)), key=lambda v: v[1])
        assert abs(best[0] - rf.along_m[k]) < 1e-5, k
        assert rf.cost[k] <= best[1] + 1e-9


def test_road_ml_variance_is_consistent() -> None:
    net = campus_network()
    rng = np.random.default_rng(12)
    truth = r1_points(3000, rng)
    rf = road_ml_fix(simulate_rssi(truth, A, rng), A, *CH, net, road_idx=0)
    s_true = net.project_onto(0, truth).along_m
    nees = (rf.along_m - s_true) ** 2 / rf.var_along
    assert 0.85 < nees.mean() < 1.4
    assert np.allclose(rf.cov[:, 0, 0] + rf.cov[:, 1, 1], rf.var_along)


def test_accuracy_on_the_field_road() -> None:
    """Mean error along R1 (P0 -40, gamma 2.7, 5 dB, h 1.5 m); the measured figures are
    about: linear WAPM 3.4 m, study WAPM 27 m, ML 3.0 m, ML projected 1.8 m,
    road-constrained ML 1.47 m, range multilateration (study) 7.9 m."""
    net = campus_network()
    rng = np.random.default_rng(13)
    truth = r1_points(6000, rng)
    r = simulate_rssi(truth, A, rng)

    def err(xy: np.ndarray) -> float:
        return float(np.linalg.norm(xy - truth, axis=1).mean())

    wl = err(wapm_fix(r, A, "linear").xy)
    ws = err(wapm_fix(r, A, "study").xy)
    f = ml_fix(r, A, *CH)
    ml = err(f.xy)
    mlp = err(net.project(f.xy).xy)
    road = err(road_ml_fix(r, A, *CH, net, road_idx=0).xy)
    road_any = err(road_ml_fix(r, A, *CH, net).xy)
    rm = float(
        np.linalg.norm(range_multilateration(r[:300], A, *CH).xy - truth[:300], axis=1).mean()
    )
    assert road < 1.6 and road_any < 1.7
    assert road < mlp < ml < wl < ws
    assert mlp < 2.0
    assert rm > ml


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError):
        ml_fix(np.zeros((3, 4)), A, *CH)
