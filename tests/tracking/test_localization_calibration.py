"""Channel calibration: exact and noisy recovery, censoring, survey and online refits."""

from __future__ import annotations

import numpy as np
import pytest

from services.tracking.calibration import (
    OnlineChannelCalibrator,
    fit_channel,
    survey_calibration,
)
from tests.tracking._loc_helpers import (
    H_M,
    campus,
    campus_network,
    r1_drive,
    r1_points,
    simulate_rssi,
    smoothed_wapm_track,
)

A = campus().sensor_xy
N_S = A.shape[0]


def _readings(xy: np.ndarray, rssi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = np.sqrt(np.sum((xy[:, None] - A[None]) ** 2, axis=-1) + H_M**2)
    sensor = np.broadcast_to(np.arange(N_S), d.shape)
    return d.ravel(), rssi.ravel(), sensor.ravel()


def test_noiseless_global_fit_is_exact() -> None:
    d = np.geomspace(1.5, 90, 50)
    f = fit_channel(d, -42.5 - 10 * 3.1 * np.log10(d))
    assert abs(f.p0_dbm + 42.5) < 1e-9 and abs(f.gamma - 3.1) < 1e-9
    assert f.sensor_offsets_db is None and f.n == 50
    assert f.sigma_db < 1e-5


def test_noiseless_offsets_fit_is_exact() -> None:
    rng = np.random.default_rng(0)
    offsets = rng.normal(0, 2, N_S)
    offsets -= offsets.mean()
    xy = r1_points(40, rng)
    p0 = -40.0 + offsets
    d, r, s = _readings(xy, simulate_rssi(xy, A, rng, p0_dbm=p0, sigma_db=0.0))
    f = fit_channel(d, r, s, N_S)
    assert abs(f.p0_dbm + 40) < 1e-8 and abs(f.gamma - 2.7) < 1e-9
    assert f.sensor_offsets_db is not None
    assert np.allclose(f.sensor_offsets_db, offsets, atol=1e-8)
    assert np.allclose(f.sensor_p0_dbm(), p0, atol=1e-8)
    ridge = fit_channel(d, r, s, N_S, offset_prior_db=3.0)
    assert np.allclose(ridge.sensor_p0_dbm(), p0, atol=1e-6)


def test_refuses_undetermined_gamma_and_too_few_points() -> None:
    rng = np.random.default_rng(1)
    d = np.full(100, 10.0) * (1 + 0.01 * rng.random(100))
    with pytest.raises(ValueError, match="distances too alike"):
        fit_channel(d, -67 + rng.normal(0, 5, 100))
    with pytest.raises(ValueError, match="too few"):
        fit_channel([1.0, 10.0, 100.0], [-40.0, -67.0, -94.0])
    with pytest.raises(ValueError):
        fit_channel([1.0, -1.0], [-40.0, -40.0])
    # each sensor always at the same distance: no within-sensor spread to fit gamma with
    dd = np.repeat(np.geomspace(2, 50, 20), 3)
    with pytest.raises(ValueError, match="distances too alike"):
        fit_channel(dd, -40 - 27 * np.log10(dd), np.repeat(np.arange(20), 3), 20)


def test_noisy_recovery_from_a_few_hundred_reports() -> None:
    rng = np.random.default_rng(2)
    xy = r1_points(300, rng)
    d, r, s = _readings(xy, simulate_rssi(xy, A, rng))
    for fit in (
        fit_channel(d, r, threshold_dbm=-95.0),
        fit_channel(d, r, s, N_S, threshold_dbm=-95.0),
    ):
        assert abs(fit.p0_dbm + 40) < 0.5
        assert abs(fit.gamma - 2.7) < 0.05
        assert abs(fit.sigma_db - 5) < 0.3
        assert 0.1 < fit.p0_sd_db < 0.5 and 0.005 < fit.gamma_sd < 0.05


def test_robust_to_gross_outliers() -> None:
    rng = np.random.default_rng(3)
    d = rng.uniform(2, 40, 2000)
    r = -40 - 27 * np.log10(d) + rng.normal(0, 5, d.size)
    clean = fit_channel(d, r, robust=False)
    bad = rng.random(d.size) < 0.05
    r[bad] += 35.0
    robust = fit_channel(d, r)
    plain = fit_channel(d, r, robust=False)
    assert abs(robust.p0_dbm - clean.p0_dbm) < 0.2 and abs(robust.gamma - clean.gamma) < 0.015
    assert abs(plain.p0_dbm - clean.p0_dbm) > 1.0
    assert abs(robust.sigma_db - 5.0) < 0.4


def test_censoring_removes_the_threshold_bias() -> None:
    """Unheard readings (NaN) are censored below -95 dBm; ignoring them biases gamma low."""
    rng = np.random.default_rng(4)
    i, j = np.nonzero(~np.eye(N_S, dtype=bool))
    d = np.linalg.norm(A[i] - A[j], axis=1)
    naive, tobit = [], []
    for _ in range(40):
        r = -40 - 27 * np.log10(d) + rng.normal(0, 5, d.size)
        r = np.where(r >= -95, r, np.nan)
        naive.append(fit_channel(d, r).gamma)
        tobit.append(fit_channel(d, r, threshold_dbm=-95.0).gamma)
    assert np.mean(naive) < 2.62
    assert abs(np.mean(tobit) - 2.7) < 0.03


def test_survey_calibration() -> None:
    rng = np.random.default_rng(5)
    i, j = np.nonzero(~np.eye(N_S, dtype=bool))
    d = np.linalg.norm(A[i] - A[j], axis=1)
    exact = survey_calibration(A, i, j, -40 - 27 * np.log10(d), per_sensor=False)
    assert abs(exact.p0_dbm + 40) < 1e-9 and abs(exact.gamma - 2.7) < 1e-9
    fits = []
    for _ in range(20):
        r = -40 - 27 * np.log10(d) + rng.normal(0, 5, d.size)
        r = np.where(r >= -95, r, np.nan)
        fits.append(survey_calibration(A, i, j, r, threshold_dbm=-95.0))
    p0 = np.array([f.p0_dbm for f in fits])
    gamma = np.array([f.gamma for f in fits])
    # one survey of the 20-sensor field is 380 links, about 365 heard: P0 +- 1.4 dB
    assert abs(p0.mean() + 40) < 0.8 and abs(gamma.mean() - 2.7) < 0.05
    assert p0.std() < 2.0 and gamma.std() < 0.15
    with pytest.raises(ValueError):
        survey_calibration(A, [0, 1], [0, 2], [-50.0, -60.0])


@pytest.mark.parametrize(("dp0", "dgamma"), [(3.0, 0.3), (-3.0, -0.3), (3.0, -0.3), (-3.0, 0.3)])
def test_online_calibration_recovers_a_wrong_channel(dp0: float, dgamma: float) -> None:
    rng = np.random.default_rng(6)
    truth = r1_drive(2.78, 300)
    rssi = simulate_rssi(truth, A, rng)
    est = smoothed_wapm_track(rssi, A)
    cal = OnlineChannelCalibrator(
        A,
        H_M,
        p0_dbm=-40 + dp0,
        gamma=2.7 + dgamma,
        network=campus_network(),
        min_readings=500,
    )
    assert cal.fit.p0_dbm == -40 + dp0 and not cal.converged
    cal.add(est[:150], rssi[:150])
    first = cal.refit()
    assert first is not None and not cal.converged  # nothing to compare with yet
    cal.add(est[150:], rssi[150:])
    fit = cal.refit()
    assert fit is not None and cal.converged
    assert abs(fit.p0_dbm + 40) < 0.75
    assert abs(fit.gamma - 2.7) < 0.06
    assert cal.n_reports == 300


def test_online_calibration_waits_for_enough_data() -> None:
    rng = np.random.default_rng(7)
    truth = r1_drive(2.78, 5)
    cal = OnlineChannelCalibrator(A, H_M, p0_dbm=-43.0, gamma=3.0, min_readings=500)
    cal.add(truth, simulate_rssi(truth, A, rng))
    assert cal.refit() is None
    assert cal.fit.p0_dbm == -43.0 and not cal.converged
    assert np.allclose(cal.p0_dbm(), -43.0)


def test_online_calibration_without_a_network_and_with_offsets() -> None:
    rng = np.random.default_rng(8)
    offsets = rng.normal(0, 2, N_S)
    offsets -= offsets.mean()
    truth = r1_drive(2.78, 400)
    rssi = simulate_rssi(truth, A, rng, p0_dbm=-40 + offsets)
    cal = OnlineChannelCalibrator(
        A, H_M, p0_dbm=-43.0, gamma=3.0, per_sensor=True, offset_prior_db=3.0, min_readings=500
    )
    cal.add(smoothed_wapm_track(rssi, A), rssi)
    fit = cal.refit()
    assert fit is not None and fit.sensor_offsets_db is not None
    assert abs(fit.p0_dbm + 40) < 1.0 and abs(fit.gamma - 2.7) < 0.08
    assert np.sqrt(np.mean((fit.sensor_offsets_db - offsets) ** 2)) < 1.5


def test_lost_readings_far_above_the_threshold_are_not_censored() -> None:
    """Packets lost at short range must not be read as 'below the threshold'."""
    rng = np.random.default_rng(11)
    d = rng.uniform(2.0, 60.0, 8000)
    r = -40.0 - 27.0 * np.log10(d) + rng.normal(0.0, 5.0, d.size)
    r[r < -95.0] = np.nan
    r[rng.random(d.size) < 0.10] = np.nan  # 10 % of packets lost anywhere
    fit = fit_channel(d, r, threshold_dbm=-95.0)
    assert abs(fit.p0_dbm + 40.0) < 0.6 and abs(fit.gamma - 2.7) < 0.06
