"""The planar motion model: the batched 2-D filter bank (the CV/CT IMM, or CV or CT alone).

State ``[x vx y vy omega]`` per model (``services.tracking.filters.imm``). A fix ``z`` with
covariance ``C`` off the roads is measured as it is; a road fix with along-road variance
``s2`` and across-road standard deviation ``c`` as the road point with
``R = s2 t t' + c^2 n n'`` (``t``, ``n`` the road's unit tangent and normal, ``s2`` at least
0.05 m^2). A track starts at its first fix with zero velocity and turn rate
(``filters.models.initial_state``); NIS ``d' (H P H' + R)^-1 d`` of the combined prediction.
The road under an estimate is the nearest within ``MotionTuning.road_snap_m``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.tracking.filters import BatchedIMM, initial_state
from services.tracking.filters.models import model_family
from services.tracking.lifecycle import TrackRecord
from services.tracking.localization.base import FixBatch
from services.tracking.motion.base import BankMotion, Correction, Kinematics, MotionTuning, Round
from shared.arrays import FloatArray, IntArray
from shared.roads import RoadNetwork

__all__ = ["PlanarMotion"]


class PlanarMotion(BankMotion[BatchedIMM]):
    """2-D tracks in a ``BatchedIMM`` (one model alone is a plain KF-CV or EKF-CT)."""

    needs_road = False

    def __init__(self, bank: BatchedIMM, network: RoadNetwork, tuning: MotionTuning) -> None:
        super().__init__(bank, network, tuning)
        self._families = [model_family(n) for n in bank.params.models]  # fixed-rate CT is CT

    def measurement(self, fx: FixBatch, rows: IntArray) -> tuple[FloatArray, FloatArray]:
        """2-D measurement and covariance of the fixes ``rows`` (road-aware where on a road)."""
        z = fx.xy[rows]
        R = fx.cov[rows].copy()
        on = fx.road[rows] >= 0
        if np.any(on):
            t = fx.tangent[rows][on]
            n = np.column_stack([-t[:, 1], t[:, 0]])
            s2 = np.maximum(fx.var_along[rows][on], 0.05)
            c2 = self.tuning.across_road_m**2
            R[on] = s2[:, None, None] * t[:, :, None] * t[:, None, :] + c2 * (
                n[:, :, None] * n[:, None, :]
            )
        return z, R

    def start(self, fx: FixBatch, rows: IntArray) -> tuple[IntArray, IntArray]:
        slots = self.bank.allocate(len(rows))
        z, R = self.measurement(fx, rows)
        t = self.tuning
        x0, P0 = initial_state(z, R, t.init_speed_sigma_mps, t.init_omega_sigma_radps)
        self.bank.initiate(slots, x0, P0)
        return slots.astype(np.int64), fx.road[rows].copy()

    def correct(self, r: Round) -> Correction:
        tracks, fx, rows, dt, gate = r.tracks, r.fx, r.rows, r.dt, r.gate
        bank = self.bank
        slots = np.array([t.slot for t in tracks], dtype=np.int64)
        ok = fx.ok[rows].copy()
        bank.predict(slots, dt)
        zhat, hph = bank.predicted_measurement(slots)
        z, R = self.measurement(fx, rows)
        d = z - zhat
        nis = np.einsum("ki,kij,kj->k", d, np.linalg.inv(hph + R), d)
        accepted = ok & ~gate(tracks, nis)
        if np.any(accepted):
            bank.update(slots[accepted], z[accepted], R[accepted])
        if np.any(~accepted):
            bank.skip(slots[~accepted])
        return Correction(ok=ok, accepted=accepted)

    def coast(self, slots: IntArray, dt: FloatArray) -> None:
        self.bank.predict(slots, dt)
        self.bank.skip(slots)

    def kinematics(
        self, tracks: Sequence[TrackRecord], fx: FixBatch | None, rows: IntArray | None
    ) -> Kinematics:
        slots = np.array([t.slot for t in tracks])
        x5, P5, mu = self.bank.estimate(slots)
        pos = x5[:, [0, 2]]
        probs = []
        for m in mu:
            d: dict[str, float] = {}
            for j, f in enumerate(self._families):
                d[f] = d.get(f, 0.0) + float(m[j])
            probs.append(d)
        proj = self.network.project(pos)
        near = proj.distance_m <= self.tuning.road_snap_m
        return Kinematics(
            pos=pos,
            vel=x5[:, [1, 3]],
            cov=P5[:, [0, 2]][:, :, [0, 2]],
            probs=probs,
            road=np.where(near, proj.road_idx, -1).astype(np.int64),
            along=np.where(near, proj.along_m, np.nan),
        )
