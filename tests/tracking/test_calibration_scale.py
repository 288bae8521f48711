"""Self-calibration at city scale: compact storage, censoring within reach, speed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import optimize, special
from scipy.spatial import cKDTree

from field.grid import generate_grid_for_spots, write_site
from services.tracking.calibration import (
    ChannelFit,
    OnlineChannelCalibrator,
    fit_channel,
)
from services.tracking.localization import road_ml_fix
from services.tracking.localization.sparse import Readings
from shared.roads import RoadNetwork
from shared.site import Site, load_site
from tests.tracking._loc_helpers import (
    H_M,
    campus,
    campus_network,
    r1_drive,
    simulate_rssi,
    smoothed_wapm_track,
)

A = campus().sensor_xy
N_S = A.shape[0]


# -- the small site: the fit is the dense one ------------------------------------------


def _dense_fit(cal: OnlineChannelCalibrator, xy: np.ndarray, rssi: np.ndarray) -> ChannelFit:
    """The fit as it was computed before storage went sparse: every (report, sensor)."""
    d = np.sqrt(np.sum((xy[:, None] - A[None]) ** 2, axis=-1) + H_M**2)
    sensor = np.broadcast_to(np.arange(N_S), d.shape)
    return fit_channel(
        d.ravel(),
        rssi.ravel(),
        sensor.ravel() if cal.per_sensor else None,
        N_S if cal.per_sensor else None,
        offset_prior_db=cal.offset_prior_db,
        threshold_dbm=cal.threshold_dbm,
        min_points=cal.min_readings,
    )


@pytest.mark.parametrize("per_sensor", [False, True])
def test_sparse_and_dense_paths_give_the_same_fit_on_the_small_site(per_sensor: bool) -> None:
    rng = np.random.default_rng(21)
    truth = r1_drive(2.78, 300)
    rssi = simulate_rssi(truth, A, rng)
    est = smoothed_wapm_track(rssi, A)

    def calibrator(rounds: int = 1) -> OnlineChannelCalibrator:
        return OnlineChannelCalibrator(
            A,
            H_M,
            p0_dbm=-37.0,
            gamma=2.4,
            network=campus_network(),
            min_readings=500,
            per_sensor=per_sensor,
            offset_prior_db=2.0 if per_sensor else None,
            rounds=rounds,
        )

    dense_in, sparse_in = calibrator(rounds=0), calibrator(rounds=0)
    dense_in.add(est, rssi)
    sparse_in.add(est, Readings.from_dense(rssi))
    np.testing.assert_array_equal(dense_in.stored.dense(), rssi)
    a, b = dense_in.refit(), sparse_in.refit()
    assert a is not None and b is not None
    assert (a.p0_dbm, a.gamma, a.sigma_db, a.n) == (b.p0_dbm, b.gamma, b.sigma_db, b.n)
    # every sensor is within reach of every report here: the fit is the dense one
    assert np.all(dense_in.censor_radii() > 150.0)
    ref = _dense_fit(dense_in, est, rssi)
    assert a.n == ref.n == rssi.size
    assert abs(a.p0_dbm - ref.p0_dbm) < 1e-9
    assert abs(a.gamma - ref.gamma) < 1e-10
    assert abs(a.sigma_db - ref.sigma_db) < 1e-9
    if per_sensor:
        assert a.sensor_offsets_db is not None and ref.sensor_offsets_db is not None
        assert float(np.max(np.abs(a.sensor_offsets_db - ref.sensor_offsets_db))) < 1e-8
    # with a round of re-localization (the default): the dense fit, re-localization of the
    # dense reports with it, the dense fit again
    cal = calibrator()
    cal.add(est, Readings.from_dense(rssi))
    got = cal.refit()
    first = _dense_fit(cal, est, rssi)
    net = campus_network()
    p0 = first.sensor_p0_dbm(N_S)
    rf = road_ml_fix(
        rssi,
        A,
        p0,
        first.gamma,
        first.sigma_db,
        H_M,
        net,
        road_idx=net.project(est).road_idx,
        x0=est,
    )
    second = _dense_fit(cal, np.where(rf.ok[:, None], rf.xy, est), rssi)
    assert got is not None
    assert abs(got.p0_dbm - second.p0_dbm) < 1e-3
    assert abs(got.gamma - second.gamma) < 1e-4


def test_readings_concat_trimmed_flat() -> None:
    rng = np.random.default_rng(20)
    dense = np.where(rng.random((7, 12)) < 0.3, rng.normal(-70.0, 8.0, (7, 12)), np.nan)
    dense[3] = np.nan  # a report that heard nothing
    parts = [Readings.from_dense(dense[:2]), Readings.from_dense(dense[2:])]
    both = Readings.concat(parts)
    np.testing.assert_array_equal(both.dense(), dense)
    assert Readings.concat([], 12).shape == (0, 12)
    with pytest.raises(ValueError):
        Readings.concat([parts[0], Readings.from_dense(dense[:, :5])])
    # a padded, scattered layout trims to the widest report
    wide = Readings(
        np.pad(both.idx, ((0, 0), (2, 3)), constant_values=-1),
        np.pad(both.rssi, ((0, 0), (2, 3)), constant_values=np.nan),
        12,
    )
    slim = wide.trimmed()
    np.testing.assert_array_equal(slim.dense(), dense)
    assert slim.idx.shape[1] == int(np.isfinite(dense).sum(axis=1).max())
    row, col, val = wide.flat()
    np.testing.assert_array_equal(dense[row, col], val)
    assert row.size == int(np.isfinite(dense).sum())


def test_storage_is_a_ring_of_compact_reports() -> None:
    rng = np.random.default_rng(22)
    truth = r1_drive(2.78, 120)
    rssi = simulate_rssi(truth, A, rng)
    cal = OnlineChannelCalibrator(A, H_M, p0_dbm=-40.0, gamma=2.7, capacity=50)
    for lo in range(0, 120, 25):
        cal.add(truth[lo : lo + 25], Readings.from_dense(rssi[lo : lo + 25]))
    assert cal.n_reports == 50
    np.testing.assert_array_equal(cal.positions, truth[-50:])
    np.testing.assert_array_equal(cal.stored.dense(), rssi[-50:])
    assert cal.stored.idx.shape[1] == int(np.isfinite(rssi[-50:]).sum(axis=1).max())
    bad = truth[:3].copy()
    bad[1] = np.nan  # a report without a position is not stored
    cal.add(bad, rssi[:3])
    assert cal.n_reports == 50
    np.testing.assert_array_equal(cal.stored.dense()[-2:], rssi[[0, 2]])
    with pytest.raises(ValueError):
        cal.add(truth[:2], Readings.from_dense(rssi[:3]))


def test_truncated_reports_are_censored_at_their_weakest_reading() -> None:
    rng = np.random.default_rng(23)
    truth = r1_drive(2.78, 100)
    rssi = simulate_rssi(truth, A, rng)
    k = 6  # keep only the 6 strongest readings of each report
    weakest = np.argsort(np.where(np.isnan(rssi), np.inf, -rssi), axis=1)[:, k:]
    capped = rssi.copy()
    np.put_along_axis(capped, weakest, np.nan, axis=1)
    cal = OnlineChannelCalibrator(A, H_M, p0_dbm=-40.0, gamma=2.7)
    cal.add(truth, capped)
    assert cal.truncation() == k
    levels = cal.censor_levels()
    np.testing.assert_array_equal(levels, np.maximum(np.nanmin(capped, axis=1), -95.0))
    plain = OnlineChannelCalibrator(A, H_M, p0_dbm=-40.0, gamma=2.7)
    plain.add(truth, rssi)  # reports hear up to all 20 sensors: not truncated
    assert plain.truncation() is None
    np.testing.assert_array_equal(plain.censor_levels(), -95.0)
    fixed = OnlineChannelCalibrator(A, H_M, p0_dbm=-40.0, gamma=2.7, max_readings=None)
    fixed.add(truth, capped)
    assert fixed.truncation() is None


def test_per_reading_thresholds_equal_a_common_one() -> None:
    rng = np.random.default_rng(24)
    d = rng.uniform(2.0, 150.0, 5000)
    r = -40.0 - 27.0 * np.log10(d) + rng.normal(0.0, 5.0, d.size)
    r[r < -95.0] = np.nan
    a = fit_channel(d, r, threshold_dbm=-95.0)
    b = fit_channel(d, r, threshold_dbm=np.full(d.size, -95.0))
    assert (a.p0_dbm, a.gamma, a.sigma_db) == (b.p0_dbm, b.gamma, b.sigma_db)
    with pytest.raises(ValueError, match="one per reading"):
        fit_channel(d, r, threshold_dbm=np.full(3, -95.0))


def test_censored_fit_is_the_tobit_maximum_likelihood_when_most_are_unheard() -> None:
    """89 % unheard: the fit (without robust weights) is the exact censored MLE."""
    rng = np.random.default_rng(25)
    d = np.sqrt(rng.uniform(1.0, 400.0**2, 60_000))
    r = -40.0 - 27.0 * np.log10(d) + rng.normal(0.0, 5.0, d.size)
    r = np.where(r >= -95.0, r, np.nan)
    assert np.isnan(r).mean() > 0.85
    x = -10.0 * np.log10(d)
    h = np.isfinite(r)

    def nll(t: np.ndarray) -> float:
        p0, g, ls = t
        s = np.exp(ls)
        mu = p0 + g * x
        heard = np.sum(-0.5 * ((r[h] - mu[h]) / s) ** 2 - ls)
        return -float(heard + np.sum(special.log_ndtr((-95.0 - mu[~h]) / s)))

    mle = optimize.minimize(
        nll, [-40.0, 2.7, np.log(5.0)], method="Nelder-Mead", options={"xatol": 1e-7}
    )
    f = fit_channel(d, r, threshold_dbm=-95.0, robust=False)
    assert abs(f.p0_dbm - mle.x[0]) < 0.02
    assert abs(f.gamma - mle.x[1]) < 0.002
    assert abs(f.sigma_db - np.exp(mle.x[2])) < 0.02


# -- the city: 2,000 sensors ------------------------------------------------------------


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Site:
    path = Path(tmp_path_factory.mktemp("grid")) / "grid.geojson"
    return load_site(write_site(generate_grid_for_spots(2000, seed=7), path))


def _city_reports(
    site: Site, net: RoadNetwork, n: int, rng: np.random.Generator, cap: int = 32
) -> tuple[np.ndarray, Readings]:
    """``n`` reports at random road points: log-distance, 5 dB shadowing, -95 dBm, the
    ``cap`` strongest readings of each (as base stations report them)."""
    a = site.sensor_xy
    lengths = net.lengths_m
    road = rng.choice(lengths.size, n, p=lengths / lengths.sum())
    truth, _ = net.point_at(road, rng.uniform(0.0, lengths[road]))
    # beyond 250 m a sensor's reading (mean below -105 dBm) never makes the 32 strongest
    pairs = cKDTree(truth).sparse_distance_matrix(cKDTree(a), 250.0, output_type="ndarray")
    i, j = pairs["i"].astype(np.intp), pairs["j"].astype(np.intp)
    d = np.sqrt(pairs["v"] ** 2 + H_M**2)
    r = -40.0 - 27.0 * np.log10(d) + rng.normal(0.0, 5.0, d.size)
    heard = r >= -95.0
    i, j, r = i[heard], j[heard], r[heard]
    order = np.lexsort((-r, i))
    i, j, r = i[order], j[order], r[order]
    count = np.bincount(i, minlength=n)
    rank = np.arange(i.size) - np.repeat(np.cumsum(count) - count, count)
    top = rank < cap
    i, j, r = i[top], j[top], r[top]
    readings = Readings.from_flat(np.bincount(i, minlength=n), j, r, a.shape[0])
    return truth, readings


def test_city_scale_refit_is_fast_and_recovers_a_wrong_channel(grid: Site) -> None:
    """2,000 sensors, 2,000 stored reports, channel configured 3 dB / 0.3 off."""
    rng = np.random.default_rng(26)
    net = RoadNetwork.from_site(grid)
    truth, readings = _city_reports(grid, net, 2000, rng)
    est = net.project(truth + rng.normal(0.0, 1.5, truth.shape)).xy  # pipeline positions
    cal = OnlineChannelCalibrator(
        grid.sensor_xy,
        H_M,
        p0_dbm=-37.0,
        gamma=2.4,
        network=net,
        per_sensor=True,
        offset_prior_db=2.0,
        min_readings=1000,
        tol_p0_db=1.0,
    )
    cal.add(est, readings)
    assert cal.truncation() == 32
    first = cal.refit()
    fit = cal.refit()
    assert first is not None and fit is not None and cal.converged
    assert abs(fit.p0_dbm + 40.0) < 0.75 and abs(fit.gamma - 2.7) < 0.06
    assert abs(fit.sigma_db - 5.0) < 0.3
    # a few hundred readings per report, not 2,000: O(readings), not O(sensors)
    assert fit.n < 250 * cal.n_reports


def test_tracker_refits_less_often_once_converged() -> None:
    """Refits at 50, 100 and 150 stored reports (converged there), at 300 (150 more), then
    not before 4 x 300 more; meanwhile the parallel tracker follows a quarter of the
    vehicles."""
    from bench.accuracy import field_data
    from services.tracking.tracker import Tracker, TrackerConfig

    site = campus()
    wrong = site.with_channel(
        site.channel.model_copy(update={"p0_dbm": site.channel.p0_dbm + 3.0, "gamma": 2.4})
    )
    tracker = Tracker(wrong, TrackerConfig(self_calibrate=True, calibrate_every=50))
    assert tracker.calibration is not None
    cal = tracker.calibration.calibrator
    sizes: list[int] = []
    refit = cal.refit

    def counted() -> ChannelFit | None:
        sizes.append(cal.n_reports)
        return refit()

    cal.refit = counted  # type: ignore[method-assign]
    for i in range(14):
        d = field_data(site, 10.0, [7], vehicle=i)
        for step in d.reports(site, prefix=f"drive{i}", t0_ms=i * 100_000):
            tracker.step(step)
    assert tracker.calibrated and abs(tracker.channel.gamma - 2.7) < 0.15
    assert sizes == [50, 100, 150, 300]  # the old schedule refitted every 50 reports
    shadow = tracker.calibration.shadow
    assert shadow.counters["reports"] < 0.8 * tracker.counters["reports"]
