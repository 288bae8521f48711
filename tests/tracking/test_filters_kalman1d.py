"""The batched 1-D road KF: against a textbook filter, convergence, slots."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.tracking.filters import BatchedKF1D


class TextbookKF:
    """A plain matrix Kalman filter, one vehicle: x = F x, P = F P F' + Q, Joseph update."""

    def __init__(self, x0: np.ndarray, P0: np.ndarray, sigma: float) -> None:
        self.x = x0.astype(float).copy()
        self.P = P0.astype(float).copy()
        self.sigma = sigma

    def predict(self, T: float) -> None:
        F = np.array([[1.0, T], [0.0, 1.0]])
        G = np.array([[T * T / 2.0], [T]])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + self.sigma**2 * (G @ G.T)

    def update(self, z: float, r: float) -> float:
        H = np.array([[1.0, 0.0]])
        S = float((H @ self.P @ H.T)[0, 0] + r)
        K = self.P @ H.T / S
        y = z - float(self.x[0])
        self.x = self.x + K[:, 0] * y
        IKH = np.eye(2) - K @ H
        self.P = IKH @ self.P @ IKH.T + r * (K @ K.T)
        return y * y / S


def test_matches_a_textbook_filter() -> None:
    rng = np.random.default_rng(3)
    n, steps, sigma = 30, 200, 0.7
    kf = BatchedKF1D(sigma, capacity=4)  # grows
    idx = kf.allocate(n)
    x0 = np.column_stack([rng.uniform(0, 100, n), rng.uniform(-5, 5, n)])
    P0 = np.tile(np.diag([9.0, 25.0]), (n, 1, 1))
    kf.initiate(idx, x0, P0)
    ref = [TextbookKF(x0[i], P0[i], sigma) for i in range(n)]
    s = x0[:, 0].copy()
    v = rng.uniform(2, 8, n)
    worst = 0.0
    for _ in range(steps):
        dt = rng.uniform(0.5, 1.5, n)
        dt[rng.random(n) < 0.05] = 0.0
        s += v * dt
        r = rng.uniform(0.5, 9.0, n)
        z = s + rng.normal(0, np.sqrt(r))
        kf.predict(idx, dt)
        shat, var = kf.predicted_measurement(idx)
        for i in range(n):
            ref[i].predict(float(dt[i]))
        assert np.allclose(shat, [f.x[0] for f in ref], rtol=0, atol=1e-9)
        assert np.allclose(var, [f.P[0, 0] for f in ref], rtol=1e-12, atol=0)
        measured = rng.random(n) > 0.1
        nis = kf.update(idx[measured], z[measured], r[measured])
        nis_ref = [ref[i].update(float(z[i]), float(r[i])) for i in np.flatnonzero(measured)]
        assert np.allclose(nis, nis_ref, rtol=1e-10, atol=1e-12)
        x, P = kf.estimate(idx)
        worst = max(worst, np.abs(x - np.array([f.x for f in ref])).max())
        assert np.allclose(P, np.array([f.P for f in ref]), rtol=1e-10, atol=1e-12)
        assert np.array_equal(P, np.swapaxes(P, 1, 2))
    print(f"\n1-D KF vs textbook: max |dx| {worst:.1e}")
    assert worst <= 1e-9


@settings(max_examples=30, deadline=None)
@given(
    s0=st.floats(-500, 500),
    v=st.floats(-15, 15),
    sigma=st.floats(0.2, 3.0),
    dt=st.floats(0.5, 2.0),
)
def test_noiseless_constant_speed_converges(s0: float, v: float, sigma: float, dt: float) -> None:
    kf = BatchedKF1D(sigma)
    idx = kf.allocate(1)
    kf.initiate(idx, np.array([[s0 + 20.0, 0.0]]), np.diag([100.0, 100.0])[None])
    for k in range(1, 301):
        kf.predict(idx, np.array([dt]))
        kf.update(idx, np.array([s0 + v * k * dt]), np.array([4.0]))
    x, P = kf.estimate(idx)
    assert abs(x[0, 0] - (s0 + v * 300 * dt)) < 1e-6
    assert abs(x[0, 1] - v) < 1e-6
    assert np.all(np.linalg.eigvalsh(P[0]) > 0.0)


def test_dt_zero_changes_nothing() -> None:
    kf = BatchedKF1D(1.0)
    idx = kf.allocate(3)
    kf.initiate(idx, np.array([[1.0, 2.0], [3.0, -1.0], [0.0, 0.0]]), np.tile(np.eye(2), (3, 1, 1)))
    kf.update(idx, np.array([1.5, 2.0, 0.3]), np.ones(3))
    before = kf.estimate(idx)
    kf.predict(idx, np.zeros(3))
    for a, b in zip(before, kf.estimate(idx), strict=True):
        assert np.array_equal(a, b)


def test_slots_and_validation() -> None:
    kf = BatchedKF1D(0.5, capacity=1)
    a = kf.allocate(2)
    assert list(a) == [0, 1] and kf.capacity >= 2
    kf.initiate(a, np.zeros((2, 2)), np.tile(np.eye(2), (2, 1, 1)))
    kf.release(a[:1])
    assert list(kf.allocate(1)) == [0]
    with pytest.raises(ValueError):
        kf.predict(a, np.array([1.0, -1.0]))
    with pytest.raises(ValueError):
        kf.update(a, np.zeros(3), np.ones(3))
    with pytest.raises(IndexError):
        kf.predict(np.array([5]), np.ones(1))
    with pytest.raises(ValueError):
        BatchedKF1D(0.0)
