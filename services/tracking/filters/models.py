"""Motion models of the 2-D tracking filters, and the parameters of the IMM.

State and measurement
---------------------
State ``x = [x, vx, y, vy, omega]``: position (m, x east, y north), velocity (m/s) and
turn rate (rad/s, positive counter-clockwise). Measurement ``z = [x, y]``:
``z = H x + v``, ``H = [[1, 0, 0, 0, 0], [0, 0, 1, 0, 0]]``, ``v ~ N(0, R)`` with a ``2 x 2``
``R`` per measurement. ``T`` is the time step of one vehicle (s), irregular in general.

Nearly constant velocity (CV), padded to five states
----------------------------------------------------
::

        [1 T 0 0 0]
        [0 1 0 0 0]                   [T^2/2   0  ]
    F = [0 0 1 T 0]     Q = G su^2 G' G = [  T     0  ]
        [0 0 0 1 0]                   [  0   T^2/2]
        [0 0 0 0 f]                   [  0     T  ]
                                      [  0     0  ]

``su`` is ``sigma_cv_mps2``. The turn rate is held at zero: ``f = 0`` for ``T > 0``, which
sets ``omega`` and its variance to zero, and ``f = 1`` for ``T = 0`` so that a step of zero
length is the identity (``F = I``, ``Q = 0``).

Nearly coordinated turn (CT), extended Kalman filter
----------------------------------------------------
With ``s = sin(wT)``, ``c = cos(wT)``, ``a = sin(wT)/w`` and ``b = (1 - cos(wT))/w``::

    x'  = x + a vx - b vy           vx' = c vx - s vy
    y'  = y + b vx + a vy           vy' = s vx + c vy           w' = w

The Jacobian at the (mixed) prior, including the derivative with respect to ``w``::

        [1  a  0 -b  da vx - db vy]
        [0  c  0 -s  -T vy'       ]
    F = [0  b  1  a  db vx + da vy]       da = d a / d w = (wT cos wT - sin wT) / w^2
        [0  s  0  c   T vx'       ]       db = d b / d w = (wT sin wT - (1 - cos wT)) / w^2
        [0  0  0  0   1           ]

``Q = G diag(sa^2, sa^2, sw^2) G'`` with ``G = [[T^2/2,0,0],[T,0,0],[0,T^2/2,0],[0,T,0],
[0,0,T]]``, ``sa`` = ``sigma_ct_mps2`` and ``sw`` = ``sigma_omega_radps2``.

The coefficients are written in ``theta = wT``, without a division by ``w`` and with
``1 - cos(theta) = 2 sin^2(theta/2)`` (no cancellation)::

    a  = T sin(theta)/theta                 b  = T 2 sin^2(theta/2)/theta
    da = T^2 (theta cos theta - sin theta)/theta^2
    db = T^2 (theta sin theta - 2 sin^2(theta/2))/theta^2

and, for ``|theta| < 1e-3``, by their series (truncation below 1e-21 relative)::

    a  = T (1 - theta^2/6 + theta^4/120)    b  = T (theta/2 - theta^3/24 + theta^5/720)
    da = T^2 (-theta/3 + theta^3/30 - theta^5/840)
    db = T^2 (1/2 - theta^2/8 + theta^4/144)

so that ``T = 0`` gives ``F = I`` and ``Q = 0`` for any ``w``.

Coordinated turn at a fixed rate
--------------------------------
A model ``"ct@<rate>"`` (``"ct@+12"``, ``"ct@-12"``: degrees per second, positive
counter-clockwise) is the CT model with its turn rate held at that value: before each
prediction over ``T > 0``, ``w`` is set to the rate and its variance and covariances to
zero, then the CT prediction runs with ``sw = 0`` (over ``T = 0`` it is the identity). It
is the linear CT transition at a known rate, and its update never moves ``w``. Where the
CT EKF has to learn a turn rate from several reports before it follows a turn, a pair of
these is ready at once: an IMM of CV, the CT EKF and fixed-rate pairs switches to a turn
as soon as the reports bend, and hands the EKF the rate through the mixing.

IMM parameters
--------------
``IMMParams.transition`` is row-stochastic: ``M[i, j]`` is the probability of switching from
model ``i`` to model ``j`` in one step, so the predicted mode probabilities are
``cbar = mu M``. (The reference study's matrix, written column-wise as
``[[0.95, 0.10], [0.05, 0.90]]``, is the default ``[[0.95, 0.05], [0.10, 0.90]]`` here.)
A single model (``models=("cv",)`` or ``("ct",)``, ``transition=[[1]]``, ``mu0=(1,)``, see
``IMMParams.single``) makes the engine a plain KF-CV or EKF-CT.

Both a scalar (one state, ``(5,)``) and a batched (``(N, 5)`` states, ``(N,)`` steps)
version of each model are provided; the batched IMM engine uses ``ct_coefficients``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from shared.arrays import FloatArray

__all__ = [
    "MEASUREMENT_MATRIX",
    "MODEL_KINDS",
    "SERIES_THRESHOLD",
    "STATE_DIM",
    "CTCoefficients",
    "IMMParams",
    "ct_coefficients",
    "ct_coefficients_scalar",
    "ct_jacobian",
    "ct_jacobian_batch",
    "ct_process_noise",
    "ct_process_noise_batch",
    "ct_transition",
    "ct_transition_batch",
    "cv_process_noise",
    "cv_process_noise_batch",
    "cv_transition_matrix",
    "cv_transition_matrix_batch",
    "fixed_turn_rate",
    "initial_state",
    "model_family",
]


STATE_DIM = 5
MEASUREMENT_MATRIX: FloatArray = np.array([[1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0]])
MEASUREMENT_MATRIX.setflags(write=False)
SERIES_THRESHOLD = 1e-3
MODEL_KINDS = ("cv", "ct")  # and "ct@<deg/s>", a coordinated turn at a fixed rate
_FIXED_TURN = re.compile(r"ct@([+-]?\d{1,3}(?:\.\d{1,6})?)")
MAX_FIXED_TURN_DEGPS = 180.0


def fixed_turn_rate(kind: str) -> float | None:
    """The turn rate (rad/s) of a fixed-rate CT model ``"ct@<deg/s>"``; ``None`` otherwise."""
    m = _FIXED_TURN.fullmatch(kind)
    return None if m is None else math.radians(float(m.group(1)))


def model_family(kind: str) -> str:
    """``"cv"`` or ``"ct"``: a fixed-rate CT model is of the CT family."""
    return "ct" if kind == "ct" or fixed_turn_rate(kind) is not None else kind


# -- the CT coefficients ----------------------------------------------------------------


class CTCoefficients(NamedTuple):
    """``sin(wT)``, ``cos(wT)``, ``a``, ``b``, ``da/dw``, ``db/dw`` of the CT model."""

    s: FloatArray
    c: FloatArray
    a: FloatArray
    b: FloatArray
    da: FloatArray
    db: FloatArray


def ct_coefficients_scalar(
    omega: float, dt: float
) -> tuple[float, float, float, float, float, float]:
    """The CT coefficients ``(s, c, a, b, da, db)`` of one state, stable near ``omega = 0``."""
    th = omega * dt
    sh = math.sin(0.5 * th)
    ch = math.cos(0.5 * th)
    s = 2.0 * sh * ch
    omc = 2.0 * sh * sh  # 1 - cos(theta)
    c = 1.0 - omc
    if abs(th) < SERIES_THRESHOLD:
        t2 = th * th
        a = dt * (1.0 - t2 / 6.0 + t2 * t2 / 120.0)
        b = dt * th * (0.5 - t2 / 24.0 + t2 * t2 / 720.0)
        da = dt * dt * th * (-1.0 / 3.0 + t2 / 30.0 - t2 * t2 / 840.0)
        db = dt * dt * (0.5 - t2 / 8.0 + t2 * t2 / 144.0)
    else:
        a = dt * s / th
        b = dt * omc / th
        da = dt * dt * (th * c - s) / (th * th)
        db = dt * dt * (th * s - omc) / (th * th)
    return s, c, a, b, da, db


def ct_coefficients(omega: FloatArray, dt: FloatArray) -> CTCoefficients:
    """The CT coefficients of many states (``omega``, ``dt`` of shape ``(N,)``)."""
    th = omega * dt
    half = 0.5 * th
    sh = np.sin(half)
    ch = np.cos(half)
    s = sh * ch
    s *= 2.0
    omc = sh * sh
    omc *= 2.0
    c = 1.0 - omc
    small = np.abs(th) < SERIES_THRESHOLD
    t2 = th * th
    dt2 = dt * dt
    if small.all():
        a = dt * (1.0 - t2 * (1.0 / 6.0 - t2 / 120.0))
        b = dt * th * (0.5 - t2 * (1.0 / 24.0 - t2 / 720.0))
        da = dt2 * th * (-1.0 / 3.0 + t2 * (1.0 / 30.0 - t2 / 840.0))
        db = dt2 * (0.5 - t2 * (1.0 / 8.0 - t2 / 144.0))
        return CTCoefficients(s, c, a, b, da, db)
    ths = np.where(small, 1.0, th)
    inv = 1.0 / ths
    a = dt * s * inv
    b = dt * omc * inv
    inv2 = inv * inv
    da = dt2 * (th * c - s) * inv2
    db = dt2 * (th * s - omc) * inv2
    if small.any():
        sel = np.flatnonzero(small)
        u = t2[sel]
        w = th[sel]
        d = dt[sel]
        d2 = dt2[sel]
        a[sel] = d * (1.0 - u * (1.0 / 6.0 - u / 120.0))
        b[sel] = d * w * (0.5 - u * (1.0 / 24.0 - u / 720.0))
        da[sel] = d2 * w * (-1.0 / 3.0 + u * (1.0 / 30.0 - u / 840.0))
        db[sel] = d2 * (0.5 - u * (1.0 / 8.0 - u / 144.0))
    return CTCoefficients(s, c, a, b, da, db)


# -- scalar models ------------------------------------------------------------------------


def cv_transition_matrix(dt: float) -> FloatArray:
    """The ``5 x 5`` CV transition matrix over ``dt`` (identity for ``dt = 0``)."""
    F = np.eye(STATE_DIM)
    F[0, 1] = F[2, 3] = dt
    F[4, 4] = 1.0 if dt == 0.0 else 0.0
    return F


def cv_process_noise(dt: float, sigma_mps2: float) -> FloatArray:
    """The CV process noise ``G sigma^2 I G'`` over ``dt``."""
    G = np.array([[0.5 * dt * dt, 0.0], [dt, 0.0], [0.0, 0.5 * dt * dt], [0.0, dt], [0.0, 0.0]])
    Q: FloatArray = sigma_mps2**2 * (G @ G.T)
    return Q


def ct_transition(x: FloatArray, dt: float) -> FloatArray:
    """The CT state transition of one state ``(5,)`` over ``dt``."""
    px, vx, py, vy, w = (float(v) for v in x)
    s, c, a, b, _, _ = ct_coefficients_scalar(w, dt)
    return np.array([px + a * vx - b * vy, c * vx - s * vy, py + b * vx + a * vy,
                     s * vx + c * vy, w])  # fmt: skip


def ct_jacobian(x: FloatArray, dt: float) -> FloatArray:
    """The Jacobian of ``ct_transition`` at ``x``, including the derivative in ``omega``."""
    _, vx, _, vy, w = (float(v) for v in x)
    s, c, a, b, da, db = ct_coefficients_scalar(w, dt)
    return np.array(
        [
            [1.0, a, 0.0, -b, da * vx - db * vy],
            [0.0, c, 0.0, -s, -dt * (s * vx + c * vy)],
            [0.0, b, 1.0, a, db * vx + da * vy],
            [0.0, s, 0.0, c, dt * (c * vx - s * vy)],
            [0.0, 0.0, 0.0, 0.0, 1.0],
        ]
    )


def ct_process_noise(dt: float, sigma_a_mps2: float, sigma_omega_radps2: float) -> FloatArray:
    """The CT process noise ``G diag(sa^2, sa^2, sw^2) G'`` over ``dt``."""
    h = 0.5 * dt * dt
    G = np.array([[h, 0, 0], [dt, 0, 0], [0, h, 0], [0, dt, 0], [0, 0, dt]], dtype=float)
    D = np.diag([sigma_a_mps2**2, sigma_a_mps2**2, sigma_omega_radps2**2])
    Q: FloatArray = G @ D @ G.T
    return Q


# -- batched models -----------------------------------------------------------------------


def cv_transition_matrix_batch(dt: FloatArray) -> FloatArray:
    """CV transition matrices ``(N, 5, 5)`` for steps ``dt`` of shape ``(N,)``."""
    dt = np.asarray(dt, dtype=float)
    F = np.zeros((dt.shape[0], STATE_DIM, STATE_DIM))
    F[:, [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    F[:, 0, 1] = F[:, 2, 3] = dt
    F[:, 4, 4] = dt == 0.0
    return F


def cv_process_noise_batch(dt: FloatArray, sigma_mps2: float) -> FloatArray:
    """CV process noise matrices ``(N, 5, 5)``."""
    dt = np.asarray(dt, dtype=float)
    q = sigma_mps2**2
    Q = np.zeros((dt.shape[0], STATE_DIM, STATE_DIM))
    for i, j in ((0, 1), (2, 3)):
        Q[:, i, i] = q * dt**4 / 4.0
        Q[:, i, j] = Q[:, j, i] = q * dt**3 / 2.0
        Q[:, j, j] = q * dt**2
    return Q


def ct_transition_batch(x: FloatArray, dt: FloatArray) -> FloatArray:
    """CT transitions of states ``(N, 5)`` over ``dt`` ``(N,)``."""
    x = np.asarray(x, dtype=float)
    k = ct_coefficients(x[:, 4], np.asarray(dt, dtype=float))
    vx, vy = x[:, 1], x[:, 3]
    out = np.empty_like(x)
    out[:, 0] = x[:, 0] + k.a * vx - k.b * vy
    out[:, 1] = k.c * vx - k.s * vy
    out[:, 2] = x[:, 2] + k.b * vx + k.a * vy
    out[:, 3] = k.s * vx + k.c * vy
    out[:, 4] = x[:, 4]
    return out


def ct_jacobian_batch(x: FloatArray, dt: FloatArray) -> FloatArray:
    """CT Jacobians ``(N, 5, 5)`` at states ``(N, 5)``."""
    x = np.asarray(x, dtype=float)
    dt = np.asarray(dt, dtype=float)
    k = ct_coefficients(x[:, 4], dt)
    vx, vy = x[:, 1], x[:, 3]
    F = np.zeros((x.shape[0], STATE_DIM, STATE_DIM))
    F[:, 0, 0] = F[:, 2, 2] = F[:, 4, 4] = 1.0
    F[:, 0, 1] = F[:, 2, 3] = k.a
    F[:, 0, 3] = -k.b
    F[:, 2, 1] = k.b
    F[:, 1, 1] = F[:, 3, 3] = k.c
    F[:, 1, 3] = -k.s
    F[:, 3, 1] = k.s
    F[:, 0, 4] = k.da * vx - k.db * vy
    F[:, 1, 4] = -dt * (k.s * vx + k.c * vy)
    F[:, 2, 4] = k.db * vx + k.da * vy
    F[:, 3, 4] = dt * (k.c * vx - k.s * vy)
    return F


def ct_process_noise_batch(
    dt: FloatArray, sigma_a_mps2: float, sigma_omega_radps2: float
) -> FloatArray:
    """CT process noise matrices ``(N, 5, 5)``."""
    Q = cv_process_noise_batch(dt, sigma_a_mps2)
    Q[:, 4, 4] = sigma_omega_radps2**2 * np.asarray(dt, dtype=float) ** 2
    return Q


# -- parameters -----------------------------------------------------------------------------


def _default_transition() -> FloatArray:
    return np.array([[0.95, 0.05], [0.10, 0.90]])


@dataclass(frozen=True, eq=False)
class IMMParams:
    """Models, Markov transition matrix (row-stochastic), noises and prior of the IMM.

    ``models`` are ``"cv"``, ``"ct"`` and any fixed-rate ``"ct@<deg/s>"``; the fixed-rate
    models take the CT acceleration noise ``sigma_ct_mps2``.
    """

    transition: FloatArray = field(default_factory=_default_transition)
    sigma_cv_mps2: float = 1.0
    sigma_ct_mps2: float = 1.0
    sigma_omega_radps2: float = 0.2
    mu0: tuple[float, ...] = (0.8, 0.2)
    models: tuple[str, ...] = ("cv", "ct")

    def __post_init__(self) -> None:
        M = np.array(self.transition, dtype=float, copy=True)
        M.setflags(write=False)
        object.__setattr__(self, "transition", M)
        object.__setattr__(self, "mu0", tuple(float(v) for v in self.mu0))
        object.__setattr__(self, "models", tuple(self.models))
        m = len(self.models)
        if m == 0:
            raise ValueError("at least one model is needed")
        for name in self.models:
            rate = fixed_turn_rate(name)
            if name not in MODEL_KINDS and rate is None:
                raise ValueError(
                    f"unknown model {name!r}: expected one of {MODEL_KINDS} or 'ct@<deg/s>'"
                )
            if rate is not None and abs(math.degrees(rate)) > MAX_FIXED_TURN_DEGPS:
                raise ValueError(f"{name}: a fixed turn rate is at most 180 deg/s")
        if M.shape != (m, m):
            raise ValueError(f"transition must be {m} x {m} for {m} model(s), got {M.shape}")
        if not np.all(np.isfinite(M)) or np.any(M < 0.0):
            raise ValueError("transition entries must be finite and >= 0")
        if not np.allclose(M.sum(axis=1), 1.0, rtol=0.0, atol=1e-12):
            raise ValueError("transition must be row-stochastic (rows sum to 1)")
        if len(self.mu0) != m:
            raise ValueError(f"mu0 must have {m} entries, got {len(self.mu0)}")
        mu = np.asarray(self.mu0)
        if not np.all(np.isfinite(mu)) or np.any(mu < 0.0) or abs(mu.sum() - 1.0) > 1e-12:
            raise ValueError("mu0 must be probabilities summing to 1")
        for name in ("sigma_cv_mps2", "sigma_ct_mps2", "sigma_omega_radps2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")

    @classmethod
    def with_turns(
        cls,
        turns_degps: tuple[float, ...] | list[float] = (),
        stay_cv: float = 0.95,
        stay_ct: float = 0.90,
        **noises: float,
    ) -> IMMParams:
        """CV, the CT EKF and a fixed-rate pair (``ct@+r``, ``ct@-r``) for each rate ``r``.

        CV stays CV with probability ``stay_cv`` and each CT model stays with ``stay_ct``;
        what leaves is spread evenly over the other models, and the initial mode
        probabilities are uniform. No rates gives the two-model IMM with the transition
        ``[[stay_cv, 1 - stay_cv], [1 - stay_ct, stay_ct]]``.
        """
        rates = [float(r) for r in turns_degps]
        if any(not (math.isfinite(r) and 0.0 < r <= MAX_FIXED_TURN_DEGPS) for r in rates):
            raise ValueError("turn rates must be in (0, 180] deg/s (each gives a +/- pair)")
        models = ("cv", "ct", *(f"ct@{sign}{r:g}" for r in rates for sign in "+-"))
        m = len(models)
        M = np.full((m, m), (1.0 - stay_ct) / (m - 1))
        M[0, :] = (1.0 - stay_cv) / (m - 1)
        np.fill_diagonal(M, stay_ct)
        M[0, 0] = stay_cv
        return cls(transition=M, mu0=tuple(np.full(m, 1.0 / m)), models=models, **noises)

    @classmethod
    def single(cls, model: str, **noises: float) -> IMMParams:
        """Parameters of one plain filter: ``"cv"`` (KF-CV) or ``"ct"`` (EKF-CT)."""
        return cls(transition=np.array([[1.0]]), mu0=(1.0,), models=(model,), **noises)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, IMMParams):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def _key(self) -> tuple[Any, ...]:
        return (
            self.transition.shape,
            self.transition.tobytes(),
            self.sigma_cv_mps2,
            self.sigma_ct_mps2,
            self.sigma_omega_radps2,
            self.mu0,
            self.models,
        )


def initial_state(
    z: FloatArray, R: FloatArray, speed_sigma_mps: float, omega_sigma_radps: float
) -> tuple[FloatArray, FloatArray]:
    """One-point initiation: the position of a first fix, zero velocity and turn rate.

    ``x0 = [z_x, 0, z_y, 0, 0]``; ``P0`` holds the fix covariance ``R`` on the position and
    ``speed_sigma^2`` / ``omega_sigma^2`` on the velocity components and the turn rate.
    """
    k = z.shape[0]
    x0 = np.zeros((k, STATE_DIM))
    x0[:, 0] = z[:, 0]
    x0[:, 2] = z[:, 1]
    P0 = np.zeros((k, STATE_DIM, STATE_DIM))
    P0[:, 0, 0] = R[:, 0, 0]
    P0[:, 0, 2] = P0[:, 2, 0] = R[:, 0, 1]
    P0[:, 2, 2] = R[:, 1, 1]
    P0[:, 1, 1] = P0[:, 3, 3] = speed_sigma_mps**2
    P0[:, 4, 4] = omega_sigma_radps**2
    return x0, P0
