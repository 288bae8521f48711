"""The MotionModel role: a track's state between fixes, kept in slots of a filter bank.

The pipeline (``services.tracking.pipeline``) owns the lifecycle and asks the motion model
to ``start`` tracks on fixes, ``correct`` them with the next fixes (predict over each
track's own ``dt``, then update where the ``Gate`` lets the fix through), ``coast`` them
forward and report their ``kinematics``: position, velocity and their 2-D covariance in
the local frame, mode probabilities, and the road under the estimate. Each model exports
and imports its own state for a snapshot.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt

from services.tracking.lifecycle import TrackRecord
from services.tracking.localization.base import FixBatch
from services.tracking.snapshot import PartState
from shared.arrays import BoolArray, FloatArray, IntArray
from shared.roads import RoadNetwork

__all__ = [
    "BankMotion",
    "Correction",
    "FilterBank",
    "Gate",
    "Kinematics",
    "MotionModel",
    "MotionTuning",
    "Round",
]


# which fixes are outliers, given the tracks and the fixes' normalised innovations squared
Gate = Callable[[Sequence[TrackRecord], FloatArray], BoolArray]


@dataclass(frozen=True)
class MotionTuning:
    """What the filters take from the tracker's configuration beside their own parameters:
    a road fix's spread across the road, how near a road the estimate's road is, and the
    spread of a new track's speed and turn rate."""

    across_road_m: float
    road_snap_m: float
    init_speed_sigma_mps: float
    init_omega_sigma_radps: float


@dataclass(frozen=True)
class Round:
    """One round of a batch for a motion model: ``tracks`` and their fixes
    ``fx[rows]``, the time since each track's last update, and the gate on innovations."""

    tracks: Sequence[TrackRecord]
    fx: FixBatch
    rows: IntArray
    dt: FloatArray
    gate: Gate


@dataclass(frozen=True)
class Correction:
    """Of each fix offered: whether it was usable (``ok``) and whether it was applied."""

    ok: BoolArray
    accepted: BoolArray
    road_changes: int = 0  # tracks carried onto another road (at a junction)


@dataclass(frozen=True)
class Kinematics:
    """Estimates of ``k`` tracks in the local frame."""

    pos: FloatArray  # (k, 2)
    vel: FloatArray  # (k, 2)
    cov: FloatArray  # (k, 2, 2) of the position
    probs: list[dict[str, float]]  # mode probabilities by model family
    road: IntArray  # (k,) road index, -1 off the roads
    along: FloatArray  # (k,) along-road coordinate, NaN off the roads


@runtime_checkable
class MotionModel(Protocol):
    """A motion model over the tracks of one pipeline."""

    @property
    def needs_road(self) -> bool:
        """Whether a track can only start on a fix with a road under it."""
        ...

    def start(self, fx: FixBatch, rows: IntArray) -> tuple[IntArray, IntArray]:
        """Start tracks on the fixes ``rows``: their slots (-1: no state) and roads."""
        ...

    def release(self, slot: int) -> None:
        """Free a track's slot."""
        ...

    def correct(self, r: Round) -> Correction:
        """Predict each track over ``r.dt`` and update it with its fix where ``r.gate``
        allows."""
        ...

    def coast(self, slots: IntArray, dt: FloatArray) -> None:
        """Predict tracks over ``dt`` with no measurement."""
        ...

    def kinematics(
        self, tracks: Sequence[TrackRecord], fx: FixBatch | None, rows: IntArray | None
    ) -> Kinematics:
        """The estimates of ``tracks``; a model with no state reads them off ``fx[rows]``."""
        ...

    def export_state(self) -> PartState:
        """Everything needed to go on exactly from here."""
        ...

    def import_state(self, state: PartState) -> None:
        """Go on from a state of ``export_state``."""
        ...


class FilterBank(Protocol):
    """What ``BankMotion`` needs of a filter bank beside the model's own calls."""

    def release(self, idx: npt.ArrayLike) -> None:
        """Free the slots ``idx``."""
        ...

    def export_state(self) -> PartState:
        """The bank's state for a snapshot."""
        ...

    def import_state(self, state: PartState) -> None:
        """Take over a snapshot's state."""
        ...


B = TypeVar("B", bound=FilterBank)


class BankMotion(Generic[B]):
    """A motion model whose tracks are the slots of one filter bank, on the roads of
    ``network``: a released track frees its slot, and the bank is the snapshot."""

    def __init__(self, bank: B, network: RoadNetwork, tuning: MotionTuning) -> None:
        self.bank = bank
        self.network = network
        self.tuning = tuning

    def release(self, slot: int) -> None:
        self.bank.release(np.array([slot]))

    def export_state(self) -> PartState:
        return self.bank.export_state()

    def import_state(self, state: PartState) -> None:
        self.bank.import_state(state)
