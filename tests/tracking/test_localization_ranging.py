"""Ranging: the log-distance model and its inverse."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.tracking.localization.ranging import (
    MIN_DISTANCE_M,
    horizontal_range,
    log_range_sigma,
    range_from_rssi,
    rssi_at,
    slant_distance,
)


def test_rssi_at_matches_the_model() -> None:
    assert rssi_at(1.0, -40.0, 2.7) == -40.0
    assert np.isclose(rssi_at(10.0, -40.0, 2.7), -67.0)
    assert np.isclose(rssi_at(100.0, -40.0, 2.0), -80.0)


def test_rssi_at_clips_tiny_distances() -> None:
    assert np.isfinite(rssi_at(0.0, -40.0, 2.7))
    assert rssi_at(0.0, -40.0, 2.7) == rssi_at(MIN_DISTANCE_M, -40.0, 2.7)


@given(
    st.floats(0.2, 500.0),
    st.floats(-80.0, 0.0),
    st.floats(1.0, 6.0),
)
def test_range_inverts_rssi(d: float, p0: float, gamma: float) -> None:
    assert np.isclose(range_from_rssi(rssi_at(d, p0, gamma), p0, gamma), d, rtol=1e-10)


@given(st.floats(0.0, 200.0), st.floats(0.0, 5.0))
def test_horizontal_range_removes_antenna_height(rho: float, h: float) -> None:
    d = np.hypot(rho, h)
    r = rssi_at(max(d, MIN_DISTANCE_M), -40.0, 2.7)
    expected = np.sqrt(max(max(d, MIN_DISTANCE_M) ** 2 - h * h, 0.0))
    assert np.isclose(horizontal_range(r, -40.0, 2.7, h), expected, rtol=1e-8, atol=1e-6)


def test_horizontal_range_clips_at_zero() -> None:
    # a reading stronger than the model allows at the antenna height: slant range < h
    assert horizontal_range(-40.0, -40.0, 2.7, 1.5) == 0.0


def test_slant_distance_shapes_and_values() -> None:
    anchors = np.array([[0.0, 0.0], [3.0, 4.0]])
    d = slant_distance(np.array([[0.0, 0.0], [3.0, 0.0]]), anchors, 0.0)
    assert d.shape == (2, 2)
    assert np.allclose(d, [[0.0, 5.0], [3.0, 4.0]])
    assert np.allclose(slant_distance(np.zeros(2), anchors, 1.5), [1.5, np.sqrt(25 + 2.25)])


def test_log_range_sigma() -> None:
    assert np.isclose(log_range_sigma(5.0, 2.7), 5.0 * np.log(10) / 27.0)
