"""A batched 1-D Kalman filter along a road: nearly constant velocity, position measured.

State ``[s, v]``: the along-road coordinate (m) and speed along the road (m/s). Over a step
``T`` (per slot)::

    F = [[1, T], [0, 1]]        Q = G sigma^2 G',  G = [T^2/2, T]'
    z = s + noise,  noise ~ N(0, r)  (a variance r per measurement)

Update with ``S = P00 + r``, ``K = [P00, P01]' / S``, ``y = z - s``: ``x += K y`` and
``P -= K S K'`` (``P00 -= P00^2/S``, ``P01 -= P00 P01/S``, ``P11 -= P01^2/S``). Storage is
component-major, ``x (2, capacity)`` and the packed covariance ``[P00, P01, P11]``
``(3, capacity)``, so that every operation is a row operation over the selected slots.
``export_state`` / ``import_state`` carry the used slots' columns for a snapshot.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from services.tracking.filters.slots import SlotBank, SlotPool
from services.tracking.snapshot import PartState
from shared.arrays import FloatArray, IntArray

__all__ = ["BatchedKF1D"]


class BatchedKF1D(SlotBank):
    """Nearly-constant-velocity KFs along roads, one per slot, vectorized."""

    _banked = ("_x", "_P")

    def __init__(self, sigma_mps2: float, capacity: int = 1024) -> None:
        if not (np.isfinite(sigma_mps2) and sigma_mps2 > 0.0):
            raise ValueError("sigma_mps2 must be positive")
        self.sigma_mps2 = float(sigma_mps2)
        cap = max(int(capacity), 1)
        self._x: FloatArray = np.zeros((2, cap))
        self._P: FloatArray = np.zeros((3, cap))
        self._slots = SlotPool(cap)

    def release(self, idx: npt.ArrayLike) -> None:
        """Free slots for reuse."""
        ix = self._index(idx)
        self._slots.give_back(ix)
        self._x[:, ix] = 0.0
        self._P[:, ix] = 0.0

    def _index(self, idx: npt.ArrayLike) -> IntArray:
        ix = np.asarray(idx, dtype=np.intp).reshape(-1)
        if ix.shape[0] and (int(ix.min()) < 0 or int(ix.max()) >= self.capacity):
            raise IndexError("slot index out of range")
        return ix

    def initiate(self, idx: npt.ArrayLike, x0: FloatArray, P0: FloatArray) -> None:
        """Start tracks at ``x0 (k, 2)`` with covariance ``P0 (k, 2, 2)``."""
        ix = self._index(idx)
        x0 = np.asarray(x0, dtype=float)
        P0 = np.asarray(P0, dtype=float)
        k = ix.shape[0]
        if x0.shape != (k, 2) or P0.shape != (k, 2, 2):
            raise ValueError(f"x0 must be ({k}, 2) and P0 ({k}, 2, 2)")
        self._x[:, ix] = x0.T
        self._P[0, ix] = P0[:, 0, 0]
        self._P[1, ix] = 0.5 * (P0[:, 0, 1] + P0[:, 1, 0])
        self._P[2, ix] = P0[:, 1, 1]

    def predict(self, idx: npt.ArrayLike, dt: npt.ArrayLike) -> None:
        """Predict each slot over its own step ``dt (k,)``."""
        ix = self._index(idx)
        T = np.asarray(dt, dtype=float).reshape(-1)
        if T.shape != ix.shape:
            raise ValueError(f"dt must have {ix.shape[0]} entries")
        if bool((T < 0.0).any()):
            raise ValueError("dt must be >= 0")
        s, v = self._x[:, ix]
        p00, p01, p11 = self._P[:, ix]
        q = self.sigma_mps2**2
        T2 = T * T
        self._x[0, ix] = s + T * v
        self._P[0, ix] = p00 + T * (2.0 * p01 + T * p11) + 0.25 * q * T2 * T2
        self._P[1, ix] = p01 + T * p11 + 0.5 * q * T2 * T
        self._P[2, ix] = p11 + q * T2

    def predicted_measurement(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Predicted position ``(k,)`` and its variance ``H P H'`` ``(k,)`` (without ``r``)."""
        ix = self._index(idx)
        return self._x[0, ix].copy(), self._P[0, ix].copy()

    def update(self, idx: npt.ArrayLike, z: npt.ArrayLike, r: npt.ArrayLike) -> FloatArray:
        """Update with positions ``z (k,)`` of variances ``r (k,)``; returns the NIS ``(k,)``."""
        ix = self._index(idx)
        zz = np.asarray(z, dtype=float).reshape(-1)
        rr = np.asarray(r, dtype=float).reshape(-1)
        if zz.shape != ix.shape or rr.shape != ix.shape:
            raise ValueError(f"z and r must have {ix.shape[0]} entries")
        s, v = self._x[:, ix]
        p00, p01, p11 = self._P[:, ix]
        S = p00 + rr
        y = zz - s
        k0 = p00 / S
        k1 = p01 / S
        self._x[0, ix] = s + k0 * y
        self._x[1, ix] = v + k1 * y
        self._P[0, ix] = p00 - k0 * p00
        self._P[1, ix] = p01 - k0 * p01
        self._P[2, ix] = p11 - k1 * p01
        nis: FloatArray = y * y / S
        return nis

    def estimate(self, idx: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """States ``(k, 2)`` and covariances ``(k, 2, 2)``."""
        ix = self._index(idx)
        x = np.ascontiguousarray(self._x[:, ix].T)
        p00, p01, p11 = self._P[:, ix]
        P = np.empty((ix.shape[0], 2, 2))
        P[:, 0, 0] = p00
        P[:, 0, 1] = P[:, 1, 0] = p01
        P[:, 1, 1] = p11
        return x, P

    def export_state(self) -> PartState:
        """The used slots and their states, for a snapshot."""
        slots = np.flatnonzero(self._slots.used)
        return PartState(
            meta={"capacity": self.capacity},
            arrays={"slots": slots, "x": self._x[:, slots], "P": self._P[:, slots]},
        )

    def import_state(self, state: PartState) -> None:
        """Replace every slot by those of ``export_state`` (the storage resized to match)."""
        cap = int(state.meta["capacity"])
        slots = np.asarray(state.arrays["slots"], dtype=np.intp)
        pool = SlotPool(cap)
        x, P = np.zeros((2, pool.capacity)), np.zeros((3, pool.capacity))
        pool.used[slots] = True
        x[:, slots] = state.arrays["x"]
        P[:, slots] = state.arrays["P"]
        self._slots, self._x, self._P = pool, x, P
