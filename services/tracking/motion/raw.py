"""The raw motion model: each estimate is its fix, with no velocity and no filter state."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.tracking.lifecycle import TrackRecord
from services.tracking.localization.base import FixBatch
from services.tracking.motion.base import Correction, Kinematics, Round
from services.tracking.snapshot import PartState
from shared.arrays import FloatArray, IntArray

__all__ = ["RawMotion"]


class RawMotion:
    """Fixes as estimates: a fix is applied when there is one, nothing is gated."""

    needs_road = False

    def start(self, fx: FixBatch, rows: IntArray) -> tuple[IntArray, IntArray]:
        k = len(rows)
        return np.full(k, -1, dtype=np.int64), np.full(k, -1, dtype=np.int64)

    def release(self, slot: int) -> None:
        return None

    def correct(self, r: Round) -> Correction:
        fx, rows = r.fx, r.rows
        ok = fx.ok[rows].copy()
        return Correction(ok=ok, accepted=ok)

    def coast(self, slots: IntArray, dt: FloatArray) -> None:
        return None

    def kinematics(
        self, tracks: Sequence[TrackRecord], fx: FixBatch | None, rows: IntArray | None
    ) -> Kinematics:
        if fx is None or rows is None:
            raise ValueError("raw estimates are the fixes: pass them")
        road = fx.road[rows]
        return Kinematics(
            pos=fx.xy[rows],
            vel=np.zeros((len(rows), 2)),
            cov=fx.cov[rows],
            probs=[{} for _ in range(len(rows))],
            road=road,
            along=np.where(road >= 0, fx.along[rows], np.nan),
        )

    def export_state(self) -> PartState:
        return PartState()

    def import_state(self, state: PartState) -> None:
        return None
