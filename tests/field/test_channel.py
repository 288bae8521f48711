"""Channel statistics: path loss, shadowing and its correlation, losses, threshold, survey."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from field.simulator.channel import PathSampler, RadioChannel, RadioField, survey

CLEAN = RadioChannel(
    fading="none",
    p_missing=0.0,
    p_outlier=0.0,
    threshold_dbm=-1e9,
    resolution_db=0.0,
    offset_sigma_db=0.0,
)


def straight_path(n: int, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    s = step_m * np.arange(n)
    return np.column_stack([s - s[-1] / 2, np.zeros(n)]), s


def scattered_sensors(n: int, rng: np.random.Generator, half_m: float = 300.0) -> np.ndarray:
    return rng.uniform(-half_m, half_m, (n, 2))


def drive(
    channel: RadioChannel,
    n_sensors: int = 200,
    n_steps: int = 2000,
    step_m: float = 5.0,
    seed: int = 0,
) -> tuple[RadioField, np.ndarray, np.ndarray]:
    """RSSI (n_steps, n_sensors) along a straight path, in blocks of 60 like a scenario."""
    rng = np.random.default_rng(seed)
    field = RadioField.draw(channel, scattered_sensors(n_sensors, rng), rng)
    sampler = PathSampler(field, np.random.default_rng(seed + 1))
    xy, dist = straight_path(n_steps, step_m)
    out = np.full((n_steps, n_sensors), np.nan)
    for a in range(0, n_steps, 60):
        idx, rssi = sampler.sample(xy[a : a + 60], dist[a : a + 60])
        out[a : a + 60, idx] = rssi
    return field, xy, out


def distances(field: RadioField, xy: np.ndarray) -> np.ndarray:
    h = field.channel.antenna_height_m
    return np.sqrt(((xy[:, None] - field.sensor_xy[None]) ** 2).sum(-1) + h * h)


def test_defaults_are_the_field_channel() -> None:
    c = RadioChannel()
    assert (c.p0_dbm, c.gamma, c.shadowing_db, c.shadowing_corr_m) == (-40.0, 2.7, 5.0, 5.0)
    assert (c.offset_sigma_db, c.p_missing, c.threshold_dbm, c.antenna_height_m) == (
        2.0,
        0.10,
        -95.0,
        1.5,
    )
    assert c.fading == "rician" and c.fading_std_db < 1.5 and c.p_outlier < 0.01


def test_path_loss_fit_recovers_p0_gamma_and_shadowing() -> None:
    field, xy, rssi = drive(CLEAN)
    d = distances(field, xy)
    ok = ~np.isnan(rssi)
    assert ok.all()  # no threshold, no losses
    design = np.column_stack([np.ones(ok.sum()), -10 * np.log10(d[ok])])
    (p0, gamma), *_ = np.linalg.lstsq(design, rssi[ok], rcond=None)
    resid = rssi[ok] - design @ [p0, gamma]
    assert p0 == pytest.approx(-40.0, abs=0.3)
    assert gamma == pytest.approx(2.7, abs=0.05)
    assert resid.mean() == pytest.approx(0.0, abs=1e-6)
    assert resid.std() == pytest.approx(5.0, abs=0.15)


def test_fading_is_centred_and_adds_its_variance() -> None:
    ch = replace(CLEAN, fading="rician")
    field, xy, rssi = drive(ch)
    resid = rssi - ch.mean_rssi_dbm(distances(field, xy))
    assert resid.mean() == pytest.approx(0.0, abs=0.2)
    assert resid.std() == pytest.approx(math.hypot(5.0, ch.fading_std_db), abs=0.15)
    ray = replace(ch, fading="rayleigh", fading_samples=1)
    g = ray.fading_db(np.random.default_rng(1), (200_000,))
    assert ray.fading_mean_db == pytest.approx(-2.51, abs=0.01)  # E[10 log10 Exp(1)]
    assert g.mean() == pytest.approx(0.0, abs=0.05)
    assert g.std() == pytest.approx(5.57, abs=0.05)


@pytest.mark.parametrize("lag", [1, 2])
def test_shadowing_correlation_decays_with_distance(lag: int) -> None:
    field, xy, rssi = drive(CLEAN, step_m=5.0)  # one sample per d_corr = 5 m
    resid = rssi - CLEAN.mean_rssi_dbm(distances(field, xy))
    a, b = resid[:-lag].ravel(), resid[lag:].ravel()
    assert np.corrcoef(a, b)[0, 1] == pytest.approx(math.exp(-lag), abs=0.03)


def test_a_stopped_vehicle_keeps_its_shadowing() -> None:
    rng = np.random.default_rng(4)
    field = RadioField.draw(CLEAN, scattered_sensors(30, rng), rng)
    sampler = PathSampler(field, rng)
    xy = np.zeros((20, 2))
    _, rssi = sampler.sample(xy, np.zeros(20))
    assert np.ptp(rssi, axis=0).max() < 1e-9


def test_offsets_are_per_sensor_and_sigma_two() -> None:
    rng = np.random.default_rng(5)
    field = RadioField.draw(RadioChannel(), scattered_sensors(20000, rng), rng)
    assert field.offsets_db.std() == pytest.approx(2.0, abs=0.05)
    assert field.p0_dbm == pytest.approx(-40.0 + field.offsets_db)


def test_missing_fraction_is_ten_percent() -> None:
    ch = replace(CLEAN, p_missing=0.10)
    _, _, rssi = drive(ch, n_sensors=100, n_steps=1000)
    assert np.isnan(rssi).mean() == pytest.approx(0.10, abs=0.005)


def test_default_channel_hears_nothing_below_threshold_in_half_db_steps() -> None:
    field, xy, rssi = drive(RadioChannel(), n_sensors=300, n_steps=600)
    heard = rssi[~np.isnan(rssi)]
    assert heard.size > 1000
    assert heard.min() >= -95.0
    assert np.all(heard * 2 == np.round(heard * 2))
    d = distances(field, xy)
    assert d[~np.isnan(rssi)].max() < field.range_m  # cut-off range is not binding
    # a fraction is unheard beyond the 10 % losses: the far sensors
    assert np.isnan(rssi).mean() > 0.10


def test_outliers_have_probability_and_size() -> None:
    ch = replace(CLEAN, shadowing_db=0.0, p_outlier=0.05, outlier_db=20.0)
    field, xy, rssi = drive(ch, n_sensors=100, n_steps=1000)
    resid = np.abs(rssi - ch.mean_rssi_dbm(distances(field, xy)))
    assert (resid > 9.0).mean() == pytest.approx(0.05, abs=0.005)
    assert resid.max() <= 30.0 + 1e-9


def test_survey_offsets_belong_to_the_transmitter() -> None:
    rng = np.random.default_rng(6)
    ch = replace(RadioChannel(), p_missing=0.0, threshold_dbm=-1e9, p_outlier=0.0)
    field = RadioField.draw(ch, scattered_sensors(25, rng, 60.0), rng)
    res = survey(field, 200, rng)
    dense = res.dense()
    assert dense.shape == (200, 25, 25)
    assert np.isnan(dense[:, np.arange(25), np.arange(25)]).all()
    assert not np.isnan(dense[:, ~np.eye(25, dtype=bool)]).any()
    mean = dense.mean(axis=0)  # NaN only on the diagonal
    o = field.offsets_db
    # shadowing is reciprocal: the asymmetry of a link is the offsets' difference
    asym = (mean - mean.T)[~np.eye(25, dtype=bool)]
    want = (o[:, None] - o[None, :])[~np.eye(25, dtype=bool)]
    assert np.abs(asym - want).max() < 0.5  # fading averaged over 200 rounds
    # ground level: the distance is horizontal
    d = np.linalg.norm(field.sensor_xy[res.tx] - field.sensor_xy[res.rx], axis=1)
    assert res.distance_m == pytest.approx(d)


def test_many_vehicles_sample_fast() -> None:
    rng = np.random.default_rng(7)
    field = RadioField.draw(RadioChannel(), scattered_sensors(20, rng, 50.0), rng)
    xy, dist = straight_path(60, 3.0)
    import time

    t0 = time.perf_counter()
    for k in range(200):
        PathSampler(field, np.random.default_rng(k)).sample(xy, dist)
    per_vehicle_minute = (time.perf_counter() - t0) / 200
    assert per_vehicle_minute < 0.01  # 1,000 vehicles x 300 s: well under a minute
