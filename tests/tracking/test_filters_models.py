"""Motion models: CT Jacobian against finite differences, dt = 0, CV/CT noise, IMMParams."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.tracking.filters.models import (
    SERIES_THRESHOLD,
    IMMParams,
    ct_coefficients,
    ct_coefficients_scalar,
    ct_jacobian,
    ct_jacobian_batch,
    ct_process_noise,
    ct_process_noise_batch,
    ct_transition,
    ct_transition_batch,
    cv_process_noise,
    cv_process_noise_batch,
    cv_transition_matrix,
    cv_transition_matrix_batch,
    fixed_turn_rate,
    model_family,
)


def central_jacobian(x: np.ndarray, dt: float, h: float = 1e-5) -> np.ndarray:
    """Central finite differences of ``ct_transition``, Richardson-extrapolated (O(h^4))."""

    def d(step: float) -> np.ndarray:
        J = np.empty((5, 5))
        for i in range(5):
            e = np.zeros(5)
            e[i] = step
            J[:, i] = (ct_transition(x + e, dt) - ct_transition(x - e, dt)) / (2.0 * step)
        return J

    out: np.ndarray = (4.0 * d(h / 2.0) - d(h)) / 3.0
    return out


OMEGAS = [0.0, 1e-9, -1e-9, 1e-6, -1e-6, 6.7e-4, 1e-3, -1e-3, 2e-3, 0.1, -0.1, 0.7]


@pytest.mark.parametrize("omega", OMEGAS)
@pytest.mark.parametrize("dt", [0.5, 1.0, 1.5])
def test_ct_jacobian_matches_central_differences(omega: float, dt: float) -> None:
    x = np.array([12.0, 8.0, -30.0, -5.0, omega])
    J = ct_jacobian(x, dt)
    Jfd = central_jacobian(x, dt)
    err = np.abs(J - Jfd)
    # relative to each column's scale (the omega column is O(T^2 v), the others O(1))
    scale = np.maximum(np.abs(J).max(axis=0), 1e-12)
    rel = (err / scale).max()
    assert rel <= 1e-7, f"omega={omega} dt={dt}: relative Jacobian error {rel:.2e}"
    # the d/d omega column specifically, relative to its own magnitude
    col = np.abs(J[:4, 4] - Jfd[:4, 4]).max() / np.abs(J[:4, 4]).max()
    assert col <= 1e-7


@settings(max_examples=200, deadline=None)
@given(
    vx=st.floats(-20, 20),
    vy=st.floats(-20, 20),
    omega=st.one_of(st.floats(-1.0, 1.0), st.floats(-2e-3, 2e-3), st.floats(-1e-8, 1e-8)),
    dt=st.floats(0.05, 2.0),
)
def test_ct_jacobian_property(vx: float, vy: float, omega: float, dt: float) -> None:
    x = np.array([3.0, vx, -4.0, vy, omega])
    J = ct_jacobian(x, dt)
    Jfd = central_jacobian(x, dt)
    scale = max(np.abs(J).max(), 1.0)
    assert np.abs(J - Jfd).max() <= 1e-7 * scale


def test_ct_coefficients_continuous_across_the_series_threshold() -> None:
    dt = 1.0
    below = np.nextafter(SERIES_THRESHOLD, 0.0)
    above = np.nextafter(SERIES_THRESHOLD, 1.0)
    lo = np.array(ct_coefficients_scalar(below, dt))
    hi = np.array(ct_coefficients_scalar(above, dt))
    # derivative terms: the closed form loses ~eps/theta^2 relative just above the threshold
    assert np.allclose(lo, hi, rtol=1e-9, atol=1e-15)


def test_ct_coefficients_batched_equal_scalar() -> None:
    rng = np.random.default_rng(1)
    w = np.concatenate([rng.uniform(-1, 1, 50), rng.uniform(-2e-3, 2e-3, 50), [0.0, 1e-12]])
    dt = np.asarray(rng.uniform(0.0, 2.0, w.shape[0]))
    dt[:5] = 0.0
    k = ct_coefficients(w, dt)
    for i in range(w.shape[0]):
        ref = ct_coefficients_scalar(float(w[i]), float(dt[i]))
        got = [k.s[i], k.c[i], k.a[i], k.b[i], k.da[i], k.db[i]]
        assert np.allclose(got, ref, rtol=1e-13, atol=1e-16)


def test_batched_transition_and_jacobian_equal_scalar() -> None:
    rng = np.random.default_rng(2)
    n = 40
    x = np.column_stack(
        [
            rng.normal(0, 50, n),
            rng.normal(0, 8, n),
            rng.normal(0, 50, n),
            rng.normal(0, 8, n),
            np.concatenate([rng.uniform(-0.5, 0.5, n // 2), rng.uniform(-1e-4, 1e-4, n // 2)]),
        ]
    )
    dt = rng.uniform(0.0, 1.5, n)
    X = ct_transition_batch(x, dt)
    J = ct_jacobian_batch(x, dt)
    Q = ct_process_noise_batch(dt, 0.7, 0.2)
    Fcv = cv_transition_matrix_batch(dt)
    Qcv = cv_process_noise_batch(dt, 0.9)
    for i in range(n):
        assert np.allclose(X[i], ct_transition(x[i], float(dt[i])), rtol=1e-14, atol=1e-12)
        assert np.allclose(J[i], ct_jacobian(x[i], float(dt[i])), rtol=1e-13, atol=1e-14)
        assert np.allclose(Q[i], ct_process_noise(float(dt[i]), 0.7, 0.2), rtol=1e-14, atol=0)
        assert np.array_equal(Fcv[i], cv_transition_matrix(float(dt[i])))
        assert np.allclose(Qcv[i], cv_process_noise(float(dt[i]), 0.9), rtol=1e-14, atol=0)


@pytest.mark.parametrize("omega", [0.0, 1e-7, 0.3, -2.0])
def test_dt_zero_is_the_identity(omega: float) -> None:
    x = np.array([1.5, -2.0, 7.0, 3.0, omega])
    assert np.array_equal(ct_transition(x, 0.0), x)
    assert np.array_equal(ct_jacobian(x, 0.0), np.eye(5))
    assert np.array_equal(ct_process_noise(0.0, 1.0, 1.0), np.zeros((5, 5)))
    assert np.array_equal(cv_transition_matrix(0.0), np.eye(5))
    assert np.array_equal(cv_process_noise(0.0, 1.0), np.zeros((5, 5)))


def test_cv_model_holds_omega_at_zero() -> None:
    F = cv_transition_matrix(0.8)
    x = np.array([1.0, 2.0, 3.0, 4.0, 0.5])
    assert np.allclose(F @ x, [1.0 + 1.6, 2.0, 3.0 + 3.2, 4.0, 0.0])
    Q = cv_process_noise(0.8, 2.0)
    G = np.array([[0.32, 0], [0.8, 0], [0, 0.32], [0, 0.8], [0, 0]])
    assert np.allclose(Q, 4.0 * G @ G.T)
    assert Q[4, 4] == 0.0


def test_ct_process_noise_formula() -> None:
    T = 1.3
    G = np.array([[T * T / 2, 0, 0], [T, 0, 0], [0, T * T / 2, 0], [0, T, 0], [0, 0, T]])
    expected = G @ np.diag([0.49, 0.49, 0.04]) @ G.T
    assert np.allclose(ct_process_noise(T, 0.7, 0.2), expected)


def test_ct_transition_is_a_rotation_of_velocity() -> None:
    x = np.array([0.0, 10.0, 0.0, 0.0, np.pi / 2])  # quarter turn in one second
    out = ct_transition(x, 1.0)
    assert np.allclose(out[[1, 3]], [0.0, 10.0], atol=1e-12)
    r = 10.0 / (np.pi / 2)
    assert np.allclose(out[[0, 2]], [r, r], atol=1e-12)  # turning left about (0, r)


# -- parameters -----------------------------------------------------------------------------


def test_params_defaults() -> None:
    p = IMMParams()
    assert p.models == ("cv", "ct")
    assert np.array_equal(p.transition, [[0.95, 0.05], [0.10, 0.90]])
    assert p.mu0 == (0.8, 0.2)
    assert p == IMMParams()
    assert hash(p) == hash(IMMParams())
    assert p != IMMParams(sigma_cv_mps2=2.0)
    with pytest.raises(ValueError):
        p.transition[0, 0] = 0.5  # read-only


def test_fixed_rate_models_are_named_by_their_rate_in_degrees_per_second() -> None:
    assert fixed_turn_rate("ct@+12") == pytest.approx(np.radians(12.0))
    assert fixed_turn_rate("ct@-7.5") == pytest.approx(np.radians(-7.5))
    assert fixed_turn_rate("ct") is None and fixed_turn_rate("cv") is None
    assert [model_family(k) for k in ("cv", "ct", "ct@+12")] == ["cv", "ct", "ct"]
    M = np.full((3, 3), 0.1)
    np.fill_diagonal(M, 0.8)
    p = IMMParams(models=("cv", "ct@+12", "ct@-12"), transition=M, mu0=(0.6, 0.2, 0.2))
    assert p.models == ("cv", "ct@+12", "ct@-12")


def test_with_turns_builds_cv_the_ct_ekf_and_a_pair_per_rate() -> None:
    two = IMMParams.with_turns((), stay_cv=0.95, stay_ct=0.9)
    assert two.models == ("cv", "ct") and two.mu0 == (0.5, 0.5)
    assert np.allclose(two.transition, IMMParams().transition, rtol=0, atol=1e-15)
    p = IMMParams.with_turns((6, 12), stay_cv=0.9, stay_ct=0.8, sigma_ct_mps2=0.3)
    assert p.models == ("cv", "ct", "ct@+6", "ct@-6", "ct@+12", "ct@-12")
    assert p.sigma_ct_mps2 == 0.3 and p.mu0 == pytest.approx((1 / 6,) * 6)
    M = p.transition
    assert np.allclose(M.sum(axis=1), 1.0) and M[0, 0] == 0.9 and M[3, 3] == 0.8
    assert M[0, 1] == pytest.approx(0.1 / 5) and M[2, 0] == pytest.approx(0.2 / 5)
    for bad in ((0,), (-5,), (181,), (float("nan"),)):
        with pytest.raises(ValueError):
            IMMParams.with_turns(bad)


def test_params_single_model() -> None:
    p = IMMParams.single("ct", sigma_ct_mps2=0.4)
    assert p.models == ("ct",) and p.mu0 == (1.0,) and p.transition.shape == (1, 1)
    assert p.sigma_ct_mps2 == 0.4


@pytest.mark.parametrize(
    "kwargs",
    [
        {"transition": np.array([[0.9, 0.2], [0.1, 0.9]])},  # rows do not sum to 1
        {"transition": np.array([[1.1, -0.1], [0.1, 0.9]])},  # negative entry
        {"transition": np.eye(3) * 1.0},  # wrong size
        {"sigma_cv_mps2": 0.0},
        {"sigma_ct_mps2": -1.0},
        {"sigma_omega_radps2": float("nan")},
        {"mu0": (0.5, 0.6)},
        {"mu0": (1.0,)},
        {"models": ("cv", "xx")},
        {"models": ("cv", "ct@")},
        {"models": ("cv", "ct@ten")},
        {"models": ("cv", "ct@+200")},  # faster than 180 deg/s
        {"models": ("cv",)},  # transition and mu0 still 2-model
        {"models": (), "transition": np.zeros((0, 0)), "mu0": ()},
    ],
)
def test_params_validation(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        IMMParams(**kwargs)  # type: ignore[arg-type]
