"""The batched IMM engine and the filterpy reference: equivalence and laws over both."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are

from bench.speed import TurningScenario, make_turning_scenario
from services.tracking.filters import BatchedIMM, IMMBank, IMMParams
from services.tracking.filters.models import (
    MEASUREMENT_MATRIX,
    ct_jacobian,
    ct_process_noise,
    cv_process_noise,
    cv_transition_matrix,
)
from services.tracking.filters.reference import ReferenceBank

BankFactory = Callable[[IMMParams, int], IMMBank]
IMPLS: dict[str, BankFactory] = {"batched": BatchedIMM, "reference": ReferenceBank}
H_IDX = [0, 2]


@pytest.fixture(scope="module", params=sorted(IMPLS))
def impl(request: pytest.FixtureRequest) -> str:
    """The name of an implementation; every test taking it runs over both."""
    name: str = request.param
    return name


def make(impl: str, params: IMMParams, capacity: int = 8) -> IMMBank:
    return IMPLS[impl](params, capacity)


def small(impl: str, batched: int, reference: int) -> int:
    """A problem size: the reference loops in Python and costs ~0.5 ms per vehicle-step."""
    return batched if impl == "batched" else reference


def stationary(M: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eig(M.T)
    p = np.real(v[:, np.argmin(np.abs(w - 1.0))])
    out: np.ndarray = p / p.sum()
    return out


def assert_psd(P: np.ndarray, what: str) -> None:
    """Symmetric (to round-off) and eigenvalues >= -1e-9 * scale, for stacks ``(..., 5, 5)``."""
    scale = np.maximum(np.abs(P).max(axis=(-2, -1)), 1.0)
    asym = np.abs(P - np.swapaxes(P, -1, -2)).max(axis=(-2, -1))
    assert np.all(asym <= 1e-12 * scale), f"{what}: asymmetry {asym.max():.2e}"
    eig = np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, -1, -2)))
    worst = (eig.min(axis=-1) / scale).min()
    assert worst >= -1e-9, f"{what}: min eigenvalue / scale {worst:.2e}"


def step(bank: IMMBank, idx: np.ndarray, sc: TurningScenario, s: int) -> None:
    """One step of a scenario: predict all, update the measured, skip the others."""
    bank.predict(idx, sc.dt[s])
    m = sc.measured[s]
    if m.any():
        bank.update(idx[m], sc.z[s][m], sc.R[s][m])
    if (~m).any():
        bank.skip(idx[~m])


# -- equivalence ------------------------------------------------------------------------------


def compare_implementations(params: IMMParams, n: int, steps: int, seed: int) -> dict[str, float]:
    """Run both on the same inputs; the largest differences seen at any step."""
    sc = make_turning_scenario(n, steps, seed=seed, p_miss=0.15, p_zero_dt=0.05)
    b = BatchedIMM(params, capacity=16)  # grows on demand
    r = ReferenceBank(params, capacity=16)
    ib = b.allocate(n)
    ir = r.allocate(n)
    assert np.array_equal(ib, ir)
    b.initiate(ib, sc.x0, sc.P0)
    r.initiate(ir, sc.x0, sc.P0)
    worst = dict.fromkeys(["dx", "dP", "dmu", "dz", "dnis", "dx_model", "dP_model"], 0.0)

    def track(key: str, a: np.ndarray, c: np.ndarray) -> None:
        if a.size:
            worst[key] = max(worst[key], float(np.abs(a - c).max()))

    for s in range(steps):
        b.predict(ib, sc.dt[s])
        r.predict(ir, sc.dt[s])
        zb, Sb = b.predicted_measurement(ib)
        zr, Sr = r.predicted_measurement(ir)
        track("dz", zb, zr)
        track("dz", Sb, Sr)
        m = sc.measured[s]
        track(
            "dnis", b.update(ib[m], sc.z[s][m], sc.R[s][m]), r.update(ir[m], sc.z[s][m], sc.R[s][m])
        )
        b.skip(ib[~m])
        r.skip(ir[~m])
        xb, Pb, mub = b.estimate(ib)
        xr, Pr, mur = r.estimate(ir)
        track("dx", xb, xr)
        track("dP", Pb, Pr)
        track("dmu", mub, mur)
        xb, Pb = b.model_estimates(ib)
        xr, Pr = r.model_estimates(ir)
        track("dx_model", xb, xr)
        track("dP_model", Pb, Pr)
    return worst


def check_bounds(worst: dict[str, float], label: str) -> None:
    print(
        f"\n{label}: max |dx| {worst['dx']:.2e} m (models {worst['dx_model']:.2e}), "
        f"max |dP| {worst['dP']:.2e} (models {worst['dP_model']:.2e}), "
        f"max |dmu| {worst['dmu']:.2e}, max |dzhat|,|dHPH'| {worst['dz']:.2e}, "
        f"max |dNIS| {worst['dnis']:.2e}"
    )
    assert worst["dx"] <= 1e-9 and worst["dx_model"] <= 1e-9
    assert worst["dP"] <= 1e-9 and worst["dP_model"] <= 1e-9
    assert worst["dmu"] <= 1e-12
    assert worst["dz"] <= 1e-9
    assert worst["dnis"] <= 1e-9


def test_equivalence_imm_cv_ct() -> None:
    """50 vehicles x 130 steps: turns both ways, irregular dt with zeros, 15 % misses
    (compared at every step, so every branch of the engine meets the reference)."""
    check_bounds(compare_implementations(IMMParams(), 50, 130, seed=11), "IMM CV/CT")


@pytest.mark.parametrize("model", ["cv", "ct"])
def test_equivalence_single_model(model: str) -> None:
    params = IMMParams.single(model)
    check_bounds(compare_implementations(params, 40, 130, seed=12), f"single {model}")


def test_equivalence_other_model_sets() -> None:
    p = IMMParams(
        models=("ct", "cv"), mu0=(0.3, 0.7), transition=np.array([[0.9, 0.1], [0.2, 0.8]])
    )
    check_bounds(compare_implementations(p, 20, 80, seed=13), "IMM CT/CV")
    M3 = np.array([[0.9, 0.05, 0.05], [0.1, 0.8, 0.1], [0.2, 0.2, 0.6]])
    p3 = IMMParams(
        models=("cv", "ct", "ct"), mu0=(0.5, 0.3, 0.2), transition=M3, sigma_omega_radps2=0.05
    )
    check_bounds(compare_implementations(p3, 20, 80, seed=14), "IMM CV/CT/CT")


def test_equivalence_with_fixed_rate_turns() -> None:
    """CV, the CT EKF and a fixed-rate pair: 40 vehicles x 130 steps, as for one model."""
    M = np.full((4, 4), 0.1 / 3)
    np.fill_diagonal(M, 0.9)
    p = IMMParams(
        models=("cv", "ct", "ct@+12", "ct@-12"),
        mu0=(0.4, 0.2, 0.2, 0.2),
        transition=M,
        sigma_ct_mps2=0.5,
    )
    check_bounds(compare_implementations(p, 40, 130, seed=15), "IMM CV/CT/CT@+-12")


def test_a_fixed_rate_model_keeps_its_rate_and_takes_the_turns() -> None:
    """Its turn rate is never moved by an update, and it wins on a turn at about its rate."""
    deg = np.pi / 180
    M = np.full((3, 3), 0.05)
    np.fill_diagonal(M, 0.9)
    params = IMMParams(
        models=("cv", "ct@+10", "ct@-10"), mu0=(0.8, 0.1, 0.1), transition=M, sigma_ct_mps2=0.3
    )
    eng = BatchedIMM(params, capacity=1)
    idx = eng.allocate(1)
    x0 = np.array([[0.0, 10.0, 0.0, 0.0, 0.0]])
    eng.initiate(idx, x0, np.diag([1.0, 1.0, 1.0, 1.0, 0.01])[None])
    state = x0[0, :4].copy()
    for _ in range(9):  # a left turn at 10 deg/s, exact positions
        F = np.array(
            [
                [1, np.sin(10 * deg) / (10 * deg), 0, -(1 - np.cos(10 * deg)) / (10 * deg)],
                [0, np.cos(10 * deg), 0, -np.sin(10 * deg)],
                [0, (1 - np.cos(10 * deg)) / (10 * deg), 1, np.sin(10 * deg) / (10 * deg)],
                [0, np.sin(10 * deg), 0, np.cos(10 * deg)],
            ]
        )
        state = F @ state
        eng.predict(idx, np.ones(1))
        eng.update(idx, state[[0, 2]][None], np.eye(2)[None] * 0.25)
    xm, Pm = eng.model_estimates(idx)
    assert xm[0, 1, 4] == pytest.approx(10 * deg, abs=0.0) and Pm[0, 1, 4].max() == 0.0
    assert xm[0, 2, 4] == pytest.approx(-10 * deg, abs=0.0)
    _, _, mu = eng.estimate(idx)
    assert mu[0, 1] > 0.9  # the left turn


def test_scenario_exercises_both_modes() -> None:
    """The equivalence scenario is not trivial: CT wins on turns, CV on straight stretches."""
    sc = make_turning_scenario(100, 130, seed=11, p_miss=0.15, p_zero_dt=0.05)
    eng = BatchedIMM(IMMParams(), capacity=100)
    idx = eng.allocate(100)
    eng.initiate(idx, sc.x0, sc.P0)
    lo, hi = 1.0, 0.0
    for s in range(130):
        step(eng, idx, sc, s)
        mu = eng.estimate(idx)[2][:, 0]
        lo, hi = min(lo, mu.min()), max(hi, mu.max())
    assert lo < 0.05 and hi > 0.95
    assert (sc.dt == 0).any() and (~sc.measured).mean() > 0.1
    assert (sc.truth[:, :, 4] > 0).any() and (sc.truth[:, :, 4] < 0).any()
    assert (sc.truth[:, :, 4] == 0).any()


def test_gather_path_equals_slice_path() -> None:
    """Slots in any order give bitwise the same result as a contiguous range."""
    n = 64
    sc = make_turning_scenario(n, 40, seed=5, p_miss=0.2, p_zero_dt=0.1)
    a = BatchedIMM(IMMParams(), capacity=n)
    b = BatchedIMM(IMMParams(), capacity=2 * n)
    ia = a.allocate(n)
    b.allocate(2 * n)
    perm = np.random.default_rng(0).permutation(2 * n)[:n]  # scattered slots, random order
    a.initiate(ia, sc.x0, sc.P0)
    b.initiate(perm, sc.x0, sc.P0)
    for s in range(40):
        step(a, ia, sc, s)
        step(b, perm, sc, s)
    for got, want in zip(b.estimate(perm), a.estimate(ia), strict=True):
        assert np.array_equal(got, want)
    for got, want in zip(b.model_estimates(perm), a.model_estimates(ia), strict=True):
        assert np.array_equal(got, want)


# -- laws over both implementations --------------------------------------------------------

params_st = st.builds(
    IMMParams,
    sigma_cv_mps2=st.floats(0.05, 5.0),
    sigma_ct_mps2=st.floats(0.05, 5.0),
    sigma_omega_radps2=st.floats(0.01, 1.0),
    mu0=st.floats(0.0, 1.0).map(lambda p: (p, 1.0 - p)),
    transition=st.tuples(st.floats(0.5, 0.99), st.floats(0.5, 0.99)).map(
        lambda t: np.array([[t[0], 1.0 - t[0]], [1.0 - t[1], t[1]]])
    ),
)
# CV, the CT EKF and a fixed-rate pair (a fixed-rate model never converges on a straight
# target: the combined estimate keeps its share of the turn, so that property excludes it)
FIXED_BANK = IMMParams(
    models=("cv", "ct", "ct@+8", "ct@-8"),
    mu0=(0.7, 0.1, 0.1, 0.1),
    transition=np.array(
        [
            [0.91, 0.03, 0.03, 0.03],
            [0.05, 0.85, 0.05, 0.05],
            [0.1, 0.05, 0.8, 0.05],
            [0.1, 0.05, 0.05, 0.8],
        ]
    ),
)
converging_params_st = st.one_of(
    params_st,
    st.sampled_from([IMMParams.single("cv"), IMMParams.single("ct"), IMMParams()]),
)
any_params_st = st.one_of(converging_params_st, st.just(FIXED_BANK))


def _run_alone(params: IMMParams, sc: TurningScenario, steps: int) -> tuple[np.ndarray, ...]:
    bank = BatchedIMM(params, capacity=sc.x0.shape[0])
    idx = bank.allocate(sc.x0.shape[0])
    bank.initiate(idx, sc.x0, sc.P0)
    for s in range(steps):
        step(bank, idx, sc, s)
    return bank.estimate(idx)


@settings(max_examples=10, deadline=None)
@given(sets=st.lists(params_st, min_size=2, max_size=4), seed=st.integers(0, 2**31))
def test_assigned_parameters_run_as_separate_banks(sets: list[IMMParams], seed: int) -> None:
    """Blocks of one bank given their own parameters run as banks of those parameters."""
    n, steps = 12, 30
    sc = make_turning_scenario(n, steps, seed=seed, p_miss=0.2, p_zero_dt=0.1)
    bank = BatchedIMM(sets[0], capacity=4)  # grows while the blocks are allocated
    blocks = [bank.allocate(n) for _ in sets]
    for params, idx in zip(sets[1:], blocks[1:], strict=True):
        bank.assign(idx, params)
    for idx in blocks:
        bank.initiate(idx, sc.x0, sc.P0)
    for s in range(steps):
        for idx in blocks:
            step(bank, idx, sc, s)
    for params, idx in zip(sets, blocks, strict=True):
        for got, want in zip(bank.estimate(idx), _run_alone(params, sc, steps), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_assigned_parameters_of_many_models_and_their_lifecycle() -> None:
    """Four models with other noises and transition per block; a released or new slot runs
    the bank's own parameters again; a snapshot keeps the assignment; other models refused."""
    n, steps = 10, 25
    sc = make_turning_scenario(n, steps, seed=3, p_miss=0.1, p_zero_dt=0.05)
    other = IMMParams.with_turns(
        (8.0,), stay_cv=0.8, stay_ct=0.7, sigma_cv_mps2=0.3, sigma_ct_mps2=2.0
    )
    assert other.models == FIXED_BANK.models
    bank = BatchedIMM(FIXED_BANK, capacity=2 * n)
    own, assigned = bank.allocate(n), bank.allocate(n)
    bank.assign(assigned, other)
    copy = BatchedIMM(FIXED_BANK, capacity=1)
    for s in range(steps):
        if s == 0:
            bank.initiate(own, sc.x0, sc.P0)
            bank.initiate(assigned, sc.x0, sc.P0)
        if s == steps // 2:  # a snapshot mid-run carries on identically
            copy.import_state(bank.export_state())
        for b in (bank, copy) if s >= steps // 2 else (bank,):
            step(b, own, sc, s)
            step(b, assigned, sc, s)
    for idx, params in ((own, FIXED_BANK), (assigned, other)):
        want = _run_alone(params, sc, steps)
        for got in (bank.estimate(idx), copy.estimate(idx)):
            for g, w in zip(got, want, strict=True):
                np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-9)
    bank.release(assigned)
    again = bank.allocate(n)
    assert np.array_equal(np.sort(again), np.sort(assigned))
    bank.initiate(again, sc.x0, sc.P0)
    bank.initiate(own, sc.x0, sc.P0)
    for s in range(steps):
        step(bank, own, sc, s)
        step(bank, again, sc, s)
    for g, w in zip(bank.estimate(again), bank.estimate(own), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="the bank's models"):
        bank.assign(own, IMMParams())


@settings(max_examples=25, deadline=None)
@given(
    params=any_params_st,
    seed=st.integers(0, 2**31),
    steps=st.integers(20, 120),
    p_miss=st.floats(0.0, 0.5),
    p_zero=st.floats(0.0, 0.3),
    r_scale=st.floats(1e-2, 1e2),
)
def test_random_runs_keep_covariances_psd_and_mu_a_distribution(
    impl: str,
    params: IMMParams,
    seed: int,
    steps: int,
    p_miss: float,
    p_zero: float,
    r_scale: float,
) -> None:
    n = small(impl, 30, 3)
    sc = make_turning_scenario(n, steps, seed=seed, p_miss=p_miss, p_zero_dt=p_zero)
    sc = TurningScenario(sc.x0, sc.P0, sc.dt, sc.z, sc.R * r_scale, sc.measured, sc.truth)
    bank = make(impl, params)
    idx = bank.allocate(n)
    bank.initiate(idx, sc.x0, sc.P0)
    for s in range(steps):
        step(bank, idx, sc, s)
        x, P, mu = bank.estimate(idx)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
        assert np.all(mu >= 0.0) and np.all(mu <= 1.0)
        assert np.allclose(mu.sum(axis=1), 1.0, rtol=0, atol=1e-12)
        if s % 10 == 0 or s == steps - 1:
            assert_psd(P, "combined")
            assert_psd(bank.model_estimates(idx)[1], "models")
            assert_psd(bank.predicted_measurement(idx)[1], "HPH'")


def test_long_run_covariances_stay_psd(impl: str) -> None:
    """Thousands of steps with tiny and huge R and repeated timestamps."""
    n, steps = small(impl, 50, 1), small(impl, 4000, 1500)
    sc = make_turning_scenario(n, steps, seed=9, p_miss=0.1, p_zero_dt=0.1)
    scale = np.exp(np.random.default_rng(1).uniform(np.log(1e-3), np.log(1e3), (steps, n)))
    sc = TurningScenario(sc.x0, sc.P0, sc.dt, sc.z, sc.R * scale[..., None, None], sc.measured,
                         sc.truth)  # fmt: skip
    bank = make(impl, IMMParams())
    idx = bank.allocate(n)
    bank.initiate(idx, sc.x0, sc.P0)
    for s in range(steps):
        step(bank, idx, sc, s)
        if s % 250 == 0 or s == steps - 1:
            assert_psd(bank.estimate(idx)[1], f"combined at step {s}")
            assert_psd(bank.model_estimates(idx)[1], f"models at step {s}")


def started_bank(impl: str, params: IMMParams, seed: int, warm: int) -> tuple[IMMBank, np.ndarray]:
    """A bank of a few tracks after ``warm`` steps of a turning scenario."""
    n = 4
    sc = make_turning_scenario(n, warm, seed=seed, p_miss=0.2)
    bank = make(impl, params)
    idx = bank.allocate(n)
    bank.initiate(idx, sc.x0, sc.P0)
    for s in range(warm):
        step(bank, idx, sc, s)
    return bank, idx


@settings(max_examples=20, deadline=None)
@given(model=st.sampled_from(["cv", "ct"]), seed=st.integers(0, 2**31), warm=st.integers(1, 30))
def test_predict_dt_zero_single_model_changes_nothing(
    impl: str, model: str, seed: int, warm: int
) -> None:
    bank, idx = started_bank(impl, IMMParams.single(model), seed, warm)
    before = bank.estimate(idx), bank.model_estimates(idx)
    bank.predict(idx, np.zeros(idx.shape[0]))
    after = bank.estimate(idx), bank.model_estimates(idx)
    for a, b in zip(before[0] + before[1], after[0] + after[1], strict=True):
        assert np.array_equal(a, b)


@settings(max_examples=25, deadline=None)
@given(
    params=st.one_of(params_st, st.just(FIXED_BANK)),
    seed=st.integers(0, 2**31),
    warm=st.integers(1, 30),
)
def test_predict_dt_zero_imm_mixes_but_does_not_move(
    impl: str, params: IMMParams, seed: int, warm: int
) -> None:
    """With dt = 0 the models' predictions are identity, but the IMM still mixes.

    What holds: each model's state becomes its mixed initial condition; the combination of the
    models with the predicted mode probabilities ``cbar = mu M`` (``predicted_measurement``)
    equals the previous combination; after ``skip`` (``mu <- cbar``) ``estimate`` returns the
    previous ``x`` and ``P`` again, and ``mu`` has made one Markov step.
    """
    bank, idx = started_bank(impl, params, seed, warm)
    x_prev, P_prev, mu_prev = bank.estimate(idx)
    xm, Pm = bank.model_estimates(idx)
    M = params.transition
    bank.predict(idx, np.zeros(idx.shape[0]))
    # each model's prior is the mixed state
    cbar = mu_prev @ M
    om = M[None, :, :] * mu_prev[:, :, None] / cbar[:, None, :]  # (k, i, j)
    x_mix = np.einsum("kij,kis->kjs", om, xm)
    e = xm[:, :, None, :] - x_mix[:, None, :, :]  # (k, i, j, 5)
    P_mix = np.einsum("kij,kijab->kjab", om, Pm[:, :, None] + e[..., :, None] * e[..., None, :])
    xa, Pa = bank.model_estimates(idx)
    scale = max(1.0, float(np.abs(P_prev).max()))
    assert np.allclose(xa, x_mix, rtol=0, atol=1e-9 * max(1.0, float(np.abs(x_prev).max())))
    assert np.allclose(Pa, P_mix, rtol=0, atol=1e-9 * scale)
    # the cbar-weighted prediction is the previous combined estimate
    zhat, hph = bank.predicted_measurement(idx)
    assert np.allclose(zhat, x_prev[:, H_IDX], rtol=0, atol=1e-9 * float(np.abs(x_prev).max()))
    assert np.allclose(hph, P_prev[:, H_IDX][:, :, H_IDX], rtol=0, atol=1e-9 * scale)
    bank.skip(idx)
    x_new, P_new, mu_new = bank.estimate(idx)
    assert np.allclose(x_new, x_prev, rtol=0, atol=1e-9 * float(np.abs(x_prev).max()))
    assert np.allclose(P_new, P_prev, rtol=0, atol=1e-9 * scale)
    assert np.allclose(mu_new, cbar, rtol=0, atol=1e-14)


def test_skip_keeps_the_predicted_mode_probabilities(impl: str) -> None:
    params = IMMParams()
    bank, idx = started_bank(impl, params, seed=3, warm=10)
    mu = bank.estimate(idx)[2]
    bank.predict(idx, np.full(idx.shape[0], 1.0))
    bank.skip(idx)
    assert np.allclose(bank.estimate(idx)[2], mu @ params.transition, rtol=0, atol=1e-15)
    bank.skip(idx)  # idempotent until the next prediction
    assert np.allclose(bank.estimate(idx)[2], mu @ params.transition, rtol=0, atol=1e-15)


def straight_run(
    impl: str, params: IMMParams, seed: int, steps: int, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noiseless measurements of constant-velocity targets; final estimate and truth."""
    rng = np.random.default_rng(seed)
    n = small(impl, 8, 1)
    pos = rng.uniform(-100, 100, (n, 2))
    vel = rng.uniform(-12, 12, (n, 2))
    x0 = np.zeros((n, 5))
    x0[:, H_IDX] = pos + rng.normal(0, 5, (n, 2))
    P0 = np.zeros((n, 5, 5))
    P0[:, [0, 2], [0, 2]] = 25.0
    P0[:, [1, 3], [1, 3]] = 225.0
    P0[:, 4, 4] = 0.09
    bank = make(impl, params)
    idx = bank.allocate(n)
    bank.initiate(idx, x0, P0)
    R = np.tile(np.eye(2) * 4.0, (n, 1, 1))  # the filter assumes noise; there is none
    mus = []
    for k in range(1, steps + 1):
        bank.predict(idx, np.full(n, dt))
        bank.update(idx, pos + vel * (k * dt), R)
        mus.append(bank.estimate(idx)[2][:, 0])
    x = bank.estimate(idx)[0]
    return x, pos + vel * (steps * dt), vel, np.array(mus)


def slowest_mode(params: IMMParams, speed_mps: float, dt: float) -> float:
    """The largest closed-loop pole of the models in use, in steady state on a straight track.

    Each model is linearised on the true track (CV on its four kinematic states; the CT
    EKF at ``omega = 0`` and the target's speed, where its turn-rate mode is the slow one:
    the rate is seen only through the bend it would give the reports, against the
    acceleration noise), its steady-state prior covariance taken from the discrete
    algebraic Riccati equation with the filter's ``R = 4 I``, and the spectral radius of
    ``(I - K H) F`` is the factor by which a noiseless error shrinks per step.
    """
    H = MEASUREMENT_MATRIX
    R = np.eye(2) * 4.0
    worst = 0.0
    for model in params.models:
        if model == "cv":
            keep = [0, 1, 2, 3]
            F = cv_transition_matrix(dt)
            Q = cv_process_noise(dt, params.sigma_cv_mps2)
        else:
            keep = [0, 1, 2, 3, 4]
            F = ct_jacobian(np.array([0.0, speed_mps, 0.0, 0.0, 0.0]), dt)
            Q = ct_process_noise(dt, params.sigma_ct_mps2, params.sigma_omega_radps2)
        F, Q, Hk = F[np.ix_(keep, keep)], Q[np.ix_(keep, keep)], H[:, keep]
        P = solve_discrete_are(F.T, Hk.T, Q, R)
        K = P @ Hk.T @ np.linalg.inv(Hk @ P @ Hk.T + R)
        A = (np.eye(len(keep)) - K @ Hk) @ F
        worst = max(worst, float(np.abs(np.linalg.eigvals(A)).max()))
    return worst


CONVERGED = 1e-6  # m, m/s, rad/s; the round-off floor is ~1e-11 (positions of 1e4 m)
INITIAL_ERROR = 20.0  # the start: ~5 m in position, the whole velocity (up to 17 m/s)
TRANSIENT = 10.0  # margin for the transient before the steady state and the IMM mixing
MAX_STEPS = 4000


@settings(max_examples=12, deadline=None)
@given(params=converging_params_st, seed=st.integers(0, 2**31), dt=st.floats(0.3, 2.0))
def test_noiseless_constant_velocity_target_converges(
    impl: str, params: IMMParams, seed: int, dt: float
) -> None:
    """The error shrinks at least by the slowest closed-loop pole ``rho`` per step.

    ``rho`` comes from ``slowest_mode`` for the slowest of the targets, and the run is long
    enough for ``TRANSIENT * INITIAL_ERROR * rho^steps`` to fall below ``CONVERGED`` (at
    least 300 steps: the IMM also settles its mode probabilities). For the CV model ``rho``
    is about ``1 - sqrt(lambda / 2)`` with ``lambda = sigma T^2 / sigma_r`` the tracking
    index; with a CT model the turn rate is slower to settle when its rate noise is small
    against its acceleration noise, or the target slow. A run that would need more than
    ``MAX_STEPS`` is held to the envelope at ``MAX_STEPS`` instead.
    """
    _, _, targets, _ = straight_run(impl, params, seed, 1, dt)  # the seed's targets
    rho = max(slowest_mode(params, float(np.hypot(*v)), dt) for v in targets)
    need = np.log(TRANSIENT * INITIAL_ERROR / CONVERGED) / -np.log(rho)
    steps = int(min(MAX_STEPS, max(300.0, np.ceil(need))))
    bound = max(CONVERGED, TRANSIENT * INITIAL_ERROR * rho**steps)
    x, pos, vel, _ = straight_run(impl, params, seed, steps, dt)
    assert np.abs(x[:, H_IDX] - pos).max() < bound
    assert np.abs(x[:, [1, 3]] - vel).max() < bound
    assert np.abs(x[:, 4]).max() < bound


@settings(max_examples=12, deadline=None)
@given(
    sigma=st.floats(0.1, 3.0),
    extra=st.floats(1.0, 3.0),
    sigma_w=st.floats(0.05, 0.5),
    stay=st.tuples(st.floats(0.6, 0.99), st.floats(0.6, 0.99)),
    seed=st.integers(0, 2**31),
    dt=st.floats(0.5, 1.5),
)
def test_cv_probability_rises_on_a_straight_noiseless_track(
    impl: str,
    sigma: float,
    extra: float,
    sigma_w: float,
    stay: tuple[float, float],
    seed: int,
    dt: float,
) -> None:
    """The CT model is the more uncertain one here (sigma_ct >= sigma_cv, omega noise > 0).

    Started at the Markov chain's stationary probabilities, the CV probability ends above them.
    """
    M = np.array([[stay[0], 1 - stay[0]], [1 - stay[1], stay[1]]])
    pi = stationary(M)
    params = IMMParams(
        sigma_cv_mps2=sigma,
        sigma_ct_mps2=sigma * extra,
        sigma_omega_radps2=sigma_w,
        transition=M,
        mu0=(float(pi[0]), float(1.0 - pi[0])),
    )
    _, _, _, mus = straight_run(impl, params, seed, 150, dt)
    # strictly above: by little when the CT model is barely more uncertain than the CV one
    assert np.all(mus[-20:] > pi[0] + 1e-9)


def test_cv_probability_rises_with_the_default_parameters(impl: str) -> None:
    """From mu0 = (0.8, 0.2), above the chain's stationary 2/3, it still rises."""
    _, _, _, mus = straight_run(impl, IMMParams(), seed=7, steps=100, dt=1.0)
    print(f"\ndefault params, straight noiseless track: final mu_cv {mus[-1].round(3)}")
    assert np.all(mus[-20:] > 0.8)


# -- slots, NIS and validation ----------------------------------------------------------------


def test_allocate_release_and_growth(impl: str) -> None:
    bank = make(impl, IMMParams(), capacity=2)
    a = bank.allocate(3)
    assert list(a) == [0, 1, 2]
    x0 = np.zeros((3, 5))
    P0 = np.tile(np.eye(5), (3, 1, 1))
    bank.initiate(a, x0, P0)
    bank.release(a[1:2])
    b = bank.allocate(2)
    assert list(b) == [1, 3]  # the freed slot first
    bank.initiate(b, np.ones((2, 5)), P0[:2])
    x, _, mu = bank.estimate(np.array([0, 1, 2, 3]))
    assert np.array_equal(x[[1, 3]], np.ones((2, 5)))
    assert np.array_equal(x[[0, 2]], np.zeros((2, 5)))
    assert np.allclose(mu, [0.8, 0.2])


def test_update_returns_the_nis_of_the_combined_prediction(impl: str) -> None:
    bank, idx = started_bank(impl, IMMParams(), seed=4, warm=8)
    bank.predict(idx, np.full(idx.shape[0], 1.0))
    zhat, hph = bank.predicted_measurement(idx)
    rng = np.random.default_rng(0)
    z = zhat + rng.normal(0, 3, zhat.shape)
    R = np.tile(np.array([[2.0, 0.3], [0.3, 1.0]]), (idx.shape[0], 1, 1))
    d = z - zhat
    expected = np.einsum("ki,kij,kj->k", d, np.linalg.inv(hph + R), d)
    nis = bank.update(idx, z, R)
    assert np.allclose(nis, expected, rtol=1e-12, atol=0)


def test_empty_selections_are_fine() -> None:
    eng = BatchedIMM(IMMParams())
    none = np.zeros(0, dtype=np.intp)
    eng.predict(none, np.zeros(0))
    assert eng.update(none, np.zeros((0, 2)), np.zeros((0, 2, 2))).shape == (0,)
    eng.skip(none)
    x, P, mu = eng.estimate(none)
    assert x.shape == (0, 5) and P.shape == (0, 5, 5) and mu.shape == (0, 2)


def test_batched_rejects_bad_input() -> None:
    eng = BatchedIMM(IMMParams(), capacity=4)
    idx = eng.allocate(2)
    with pytest.raises(ValueError):
        eng.initiate(idx, np.zeros((3, 5)), np.zeros((3, 5, 5)))
    eng.initiate(idx, np.zeros((2, 5)), np.tile(np.eye(5), (2, 1, 1)))
    with pytest.raises(ValueError):
        eng.predict(idx, np.array([1.0, -0.1]))
    with pytest.raises(ValueError):
        eng.predict(idx, np.array([1.0]))
    with pytest.raises(ValueError):
        eng.update(idx, np.zeros((2, 3)), np.zeros((2, 2, 2)))
    with pytest.raises(IndexError):
        eng.predict(np.array([0, 9]), np.ones(2))
