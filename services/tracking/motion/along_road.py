"""The along-road motion model: a 1-D nearly-constant-velocity KF on the road under the track.

State ``[s, v]`` along the track's road (``services.tracking.filters.kalman1d``); the fix's
along-road coordinate ``s`` is measured with variance ``max(var_along, 0.05)``, and only a
fix on the track's road is usable. A track starts at ``[s, 0]`` with ``P = diag(var_along,
sigma_v^2)``. At a junction (the fix on another road) the state is carried over: the
position ``p(s)`` and velocity ``v t`` are projected onto the new road (``s'`` its
coordinate there, ``v' = v t . t'``), keeping ``P``. The 2-D estimate is the road point with
``C = P_ss t t' + c^2 n n'`` (``c`` the across-road standard deviation).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.tracking.filters import BatchedKF1D
from services.tracking.lifecycle import TrackRecord
from services.tracking.localization.base import FixBatch
from services.tracking.motion.base import BankMotion, Correction, Kinematics, Round
from shared.arrays import FloatArray, IntArray

__all__ = ["AlongRoadMotion"]


class AlongRoadMotion(BankMotion[BatchedKF1D]):
    """Tracks along the roads in a ``BatchedKF1D``."""

    needs_road = True

    def start(self, fx: FixBatch, rows: IntArray) -> tuple[IntArray, IntArray]:
        k = len(rows)
        slots = self.bank.allocate(k)
        x0 = np.column_stack([fx.along[rows], np.zeros(k)])
        P0 = np.zeros((k, 2, 2))
        P0[:, 0, 0] = np.maximum(fx.var_along[rows], 0.05)
        P0[:, 1, 1] = self.tuning.init_speed_sigma_mps**2
        self.bank.initiate(slots, x0, P0)
        return slots.astype(np.int64), fx.road[rows].copy()

    def _switch_roads(self, tracks: Sequence[TrackRecord], fx: FixBatch, rows: IntArray) -> int:
        """Carry each track whose fix is on another road onto it (its position and velocity
        projected onto the new road, its covariance kept), all of them at once; how many
        were."""
        new = fx.road[rows].astype(np.int64)
        cur = np.array([t.road for t in tracks], dtype=np.int64)
        moved = np.flatnonzero((new >= 0) & (new != cur) & fx.ok[rows])
        if moved.size == 0:
            return 0
        slots = np.array([tracks[int(i)].slot for i in moved], dtype=np.int64)
        x, P = self.bank.estimate(slots)
        pos, tan = self.network.point_at(cur[moved], x[:, 0])
        proj = self.network.project_onto(new[moved], pos)
        v_new = np.einsum("ij,ij->i", tan * x[:, 1:2], proj.tangent)
        self.bank.initiate(slots, np.column_stack([proj.along_m, v_new]), P)
        for i in moved:
            tracks[int(i)].road = int(new[i])
        return int(moved.size)

    def correct(self, r: Round) -> Correction:
        tracks, fx, rows, dt, gate = r.tracks, r.fx, r.rows, r.dt, r.gate
        bank = self.bank
        slots = np.array([t.slot for t in tracks], dtype=np.int64)
        ok = fx.ok[rows].copy()
        changes = self._switch_roads(tracks, fx, rows)
        bank.predict(slots, dt)
        zhat, hph = bank.predicted_measurement(slots)
        z = fx.along[rows]
        rvar = np.maximum(fx.var_along[rows], 0.05)
        nis = (z - zhat) ** 2 / (hph + rvar)
        ok &= fx.road[rows] == np.array([t.road for t in tracks])
        accepted = ok & ~gate(tracks, nis)
        if np.any(accepted):
            bank.update(slots[accepted], z[accepted], rvar[accepted])
        return Correction(ok=ok, accepted=accepted, road_changes=changes)

    def coast(self, slots: IntArray, dt: FloatArray) -> None:
        self.bank.predict(slots, dt)

    def kinematics(
        self, tracks: Sequence[TrackRecord], fx: FixBatch | None, rows: IntArray | None
    ) -> Kinematics:
        road = np.array([t.road for t in tracks], dtype=np.int64)
        slots = np.array([t.slot for t in tracks])
        x, P = self.bank.estimate(slots)
        pos, tan = self.network.point_at(road, x[:, 0])
        nrm = np.column_stack([-tan[:, 1], tan[:, 0]])
        cov = (
            P[:, 0, 0, None, None] * tan[:, :, None] * tan[:, None, :]
            + (self.tuning.across_road_m**2) * nrm[:, :, None] * nrm[:, None, :]
        )
        return Kinematics(
            pos=pos,
            vel=tan * x[:, 1:2],
            cov=cov,
            probs=[{"cv": 1.0, "ct": 0.0} for _ in range(len(tracks))],
            road=road,
            along=x[:, 0],
        )
