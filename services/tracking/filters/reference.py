"""The reference filters, built on filterpy: one object per vehicle, for tests and benchmarks.

``ReferenceIMM`` is one vehicle's IMM on filterpy's ``IMMEstimator`` (or, for a single
model, one plain filterpy filter), with the models of ``services.tracking.filters.models``:

- CV: a filterpy ``KalmanFilter`` on the padded state ``[x, vx, y, vy, omega]``, its ``F`` and
  ``Q`` set before every prediction (irregular steps);
- CT: ``CoordinatedTurnEKF``, a small ``ExtendedKalmanFilter`` subclass. The stock EKF
  cannot run inside ``IMMEstimator`` (the IMM calls ``predict()`` without a control input
  and ``update(z)`` without ``HJacobian``/``Hx``): the subclass's ``predict`` applies the
  nonlinear CT transition with the Jacobian (including d/d omega) evaluated at the mixed
  prior, and its ``update`` binds the linear ``H``;
- CT at a fixed rate (``"ct@<deg/s>"``): ``FixedTurnEKF``, the same with the turn rate set
  and its variance zeroed before each prediction.

Measurements go in as ``(2, 1)`` columns: filterpy's ``ExtendedKalmanFilter.update`` does
not reshape ``z``, and a ``(2,)`` vector silently yields a ``(5, 2)`` state.

filterpy's IMM has no missed update. ``skip`` sets ``mu <- cbar`` (the predicted mode
probabilities recorded at the last ``predict``) and recomputes filterpy's mixing
probabilities and combined estimate, as the batched engine does. The predicted measurement
is ``cbar``-weighted, like the engine's (see ``services.tracking.filters.imm``).

``ReferenceBank`` holds one ``ReferenceIMM`` per slot behind the interface of
``BatchedIMM`` and loops over them, so that one test body runs over both implementations.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from filterpy.kalman import ExtendedKalmanFilter, IMMEstimator, KalmanFilter

from services.tracking.filters.models import (
    MEASUREMENT_MATRIX,
    STATE_DIM,
    IMMParams,
    ct_jacobian,
    ct_process_noise,
    ct_transition,
    cv_process_noise,
    cv_transition_matrix,
    fixed_turn_rate,
)
from services.tracking.filters.slots import SlotPool
from shared.arrays import FloatArray, IntArray

__all__ = ["CoordinatedTurnEKF", "FixedTurnEKF", "ReferenceBank", "ReferenceIMM"]


class CoordinatedTurnEKF(ExtendedKalmanFilter):  # type: ignore[misc]
    """filterpy EKF with the CT model, usable inside ``IMMEstimator``."""

    def __init__(self, sigma_a_mps2: float, sigma_omega_radps2: float) -> None:
        super().__init__(dim_x=STATE_DIM, dim_z=2)
        self.x: FloatArray = np.zeros((STATE_DIM, 1))
        self.dt = 0.0
        self.sigma_a_mps2 = sigma_a_mps2
        self.sigma_omega_radps2 = sigma_omega_radps2
        self.H = np.array(MEASUREMENT_MATRIX)

    def predict_x(self, u: Any = 0) -> None:
        """The nonlinear CT transition of the state over ``self.dt``."""
        self.x = ct_transition(self.x[:, 0], self.dt).reshape(STATE_DIM, 1)

    def predict(self, u: Any = 0) -> None:
        """Jacobian and process noise at the current (mixed) prior, then filterpy's predict."""
        self.F = ct_jacobian(self.x[:, 0], self.dt)
        self.Q = ct_process_noise(self.dt, self.sigma_a_mps2, self.sigma_omega_radps2)
        super().predict(u)

    def update(
        self,
        z: FloatArray,
        HJacobian: Any = None,
        Hx: Any = None,
        R: Any = None,
        args: Any = (),
        hx_args: Any = (),
        residual: Any = np.subtract,
    ) -> None:
        """filterpy's EKF update with the linear position measurement bound."""
        H = self.H
        super().update(
            z,
            HJacobian if HJacobian is not None else (lambda _x: H),
            Hx if Hx is not None else (lambda x: H @ x),
            R=R,
            args=args,
            hx_args=hx_args,
            residual=residual,
        )


class FixedTurnEKF(CoordinatedTurnEKF):
    """The CT model at a fixed turn rate (``"ct@<deg/s>"``): the rate is set, with no
    variance, before each prediction of a step longer than zero, so that no update moves it."""

    def __init__(self, sigma_a_mps2: float, rate_radps: float) -> None:
        super().__init__(sigma_a_mps2, 0.0)
        self.rate_radps = rate_radps

    def predict(self, u: Any = 0) -> None:
        if self.dt > 0.0:  # a step of zero length stays the identity, as for CV
            self.x[4, 0] = self.rate_radps
            self.P[4, :] = 0.0
            self.P[:, 4] = 0.0
        super().predict(u)


class ReferenceIMM:
    """One vehicle's IMM (or plain KF-CV / EKF-CT) on filterpy."""

    def __init__(self, params: IMMParams, x0: FloatArray, P0: FloatArray) -> None:
        self.params = params
        x0 = np.asarray(x0, dtype=float).reshape(STATE_DIM, 1)
        P0 = np.asarray(P0, dtype=float)
        P0 = 0.5 * (P0 + P0.T)
        self.filters: list[Any] = []
        for kind in params.models:
            f: Any
            rate = fixed_turn_rate(kind)
            if kind == "cv":
                f = KalmanFilter(dim_x=STATE_DIM, dim_z=2)
                f.H = np.array(MEASUREMENT_MATRIX)
            elif rate is not None:
                f = FixedTurnEKF(params.sigma_ct_mps2, rate)
            else:
                f = CoordinatedTurnEKF(params.sigma_ct_mps2, params.sigma_omega_radps2)
            f.x = x0.copy()
            f.P = P0.copy()
            self.filters.append(f)
        self.imm: Any = None
        if len(self.filters) > 1:
            self.imm = IMMEstimator(self.filters, np.array(params.mu0), np.array(params.transition))
            self.cbar: FloatArray = np.array(self.imm.cbar, dtype=float)
        else:
            self.cbar = np.ones(1)

    def predict(self, dt: float) -> None:
        """Set each filter's step, then filterpy's (IMM) predict."""
        prm = self.params
        for f, kind in zip(self.filters, prm.models, strict=True):
            if kind == "cv":
                f.F = cv_transition_matrix(dt)
                f.Q = cv_process_noise(dt, prm.sigma_cv_mps2)
            else:
                f.dt = dt
        if self.imm is None:
            self.filters[0].predict()
            return
        self.cbar = np.array(self.imm.cbar, dtype=float)
        self.imm.predict()

    def predicted_measurement(self) -> tuple[FloatArray, FloatArray]:
        """Combined (``cbar``-weighted) predicted position ``(2,)`` and ``H P H'`` ``(2, 2)``."""
        H = MEASUREMENT_MATRIX
        zs = [H @ f.x[:, 0] for f in self.filters]
        zhat = sum((w * zj for w, zj in zip(self.cbar, zs, strict=True)), np.zeros(2))
        S = np.zeros((2, 2))
        for w, f, zj in zip(self.cbar, self.filters, zs, strict=True):
            e = zj - zhat
            S += w * (H @ f.P @ H.T + np.outer(e, e))
        return zhat, S

    def update(self, z: FloatArray, R: FloatArray) -> float:
        """Update with ``z (2,)`` and ``R (2, 2)``; the NIS of the combined prediction."""
        z = np.asarray(z, dtype=float).reshape(2)
        R = np.asarray(R, dtype=float)
        zhat, S = self.predicted_measurement()
        e = z - zhat
        nis = float(e @ np.linalg.solve(S + R, e))
        for f in self.filters:
            f.R = R.copy()
        zc = z.reshape(2, 1)
        if self.imm is None:
            self.filters[0].update(zc)
        else:
            self.imm.cbar = self.cbar.copy()
            self.imm.update(zc)
        return nis

    def skip(self) -> None:
        """A missed update: ``mu <- cbar``, then filterpy's mixing probabilities and estimate."""
        if self.imm is None:
            return
        self.imm.mu = self.cbar.copy()
        self.imm._compute_mixing_probabilities()
        self.imm._compute_state_estimate()

    def estimate(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Combined ``x (5,)``, ``P (5, 5)``, ``mu (m,)`` (filterpy's own combination)."""
        if self.imm is None:
            f = self.filters[0]
            return np.array(f.x[:, 0]), np.array(f.P), np.ones(1)
        return np.array(self.imm.x[:, 0]), np.array(self.imm.P), np.array(self.imm.mu)

    def model_estimates(self) -> tuple[FloatArray, FloatArray]:
        """Each model's ``x (m, 5)`` and ``P (m, 5, 5)``."""
        return (
            np.array([f.x[:, 0] for f in self.filters]),
            np.array([f.P for f in self.filters]),
        )


class ReferenceBank:
    """``BatchedIMM``'s interface over one ``ReferenceIMM`` per slot (a Python loop)."""

    def __init__(self, params: IMMParams, capacity: int = 1024) -> None:
        self._params = params
        self._slots_in_use = SlotPool(capacity)
        self._tracks: list[ReferenceIMM | None] = [None] * self._slots_in_use.capacity

    @property
    def params(self) -> IMMParams:
        """The parameters of the filters."""
        return self._params

    @property
    def capacity(self) -> int:
        """The number of slots currently held."""
        return len(self._tracks)

    def allocate(self, n: int) -> IntArray:
        """Reserve ``n`` free slots, lowest first (the same slots as ``BatchedIMM``)."""
        idx, cap = self._slots_in_use.take(n)
        self._tracks.extend([None] * (cap - len(self._tracks)))
        return idx

    def release(self, idx: npt.ArrayLike) -> None:
        """Free slots for reuse."""
        for i in self._slots(idx):
            self._tracks[i] = None
        self._slots_in_use.give_back(idx)

    @staticmethod
    def _slots(idx: npt.ArrayLike) -> list[int]:
        return [int(i) for i in np.asarray(idx, dtype=np.intp).reshape(-1)]

    def _track(self, i: int) -> ReferenceIMM:
        t = self._tracks[i]
        if t is None:
            raise KeyError(f"slot {i} holds no track")
        return t

    def initiate(self, idx: npt.ArrayLike, x0: FloatArray, P0: FloatArray) -> None:
        """Start one ``ReferenceIMM`` per slot."""
        for row, i in enumerate(self._slots(idx)):
            self._tracks[i] = ReferenceIMM(self._params, x0[row], P0[row])

    def predict(self, idx: npt.ArrayLike, dt: npt.ArrayLike) -> None:
        """Predict each slot over its own step."""
        steps = np.asarray(dt, dtype=float).reshape(-1)
        for i, T in zip(self._slots(idx), steps, strict=True):
            self._track(i).predict(float(T))

    def predicted_measurement(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Predicted positions ``(k, 2)`` and ``H P H'`` ``(k, 2, 2)``."""
        out = [self._track(i).predicted_measurement() for i in self._slots(idx)]
        if not out:
            return np.zeros((0, 2)), np.zeros((0, 2, 2))
        return np.array([o[0] for o in out]), np.array([o[1] for o in out])

    def update(self, idx: npt.ArrayLike, z: FloatArray, R: FloatArray) -> FloatArray:
        """Update each slot; NIS ``(k,)``."""
        return np.array(
            [self._track(i).update(z[row], R[row]) for row, i in enumerate(self._slots(idx))],
            dtype=float,
        )

    def skip(self, idx: npt.ArrayLike) -> None:
        """A missed update for each slot."""
        for i in self._slots(idx):
            self._track(i).skip()

    def estimate(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Combined ``x (k, 5)``, ``P (k, 5, 5)``, ``mu (k, m)``."""
        m = len(self._params.models)
        out = [self._track(i).estimate() for i in self._slots(idx)]
        if not out:
            return np.zeros((0, STATE_DIM)), np.zeros((0, STATE_DIM, STATE_DIM)), np.zeros((0, m))
        return (
            np.array([o[0] for o in out]),
            np.array([o[1] for o in out]),
            np.array([o[2] for o in out]),
        )

    def model_estimates(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Each model's ``x (k, m, 5)`` and ``P (k, m, 5, 5)``."""
        m = len(self._params.models)
        out = [self._track(i).model_estimates() for i in self._slots(idx)]
        if not out:
            return np.zeros((0, m, STATE_DIM)), np.zeros((0, m, STATE_DIM, STATE_DIM))
        return np.array([o[0] for o in out]), np.array([o[1] for o in out])
