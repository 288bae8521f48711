"""Tracker configuration, and its strings parsed once into the parts the tracker is built of.

``TrackerConfig`` names the pipeline: positioning (``ml``, ``wapm``, ``wapm-study``,
``multilat``), road constraint (``none``, ``project``, ``road-ml``) and motion model
(``raw``, ``cv``, ``ct``, ``imm``, ``kf1d``). ``build_locator`` and ``build_motion`` turn
them into a ``Locator`` and a ``MotionModel``; nothing after that looks at the strings.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from services.tracking.filters import BatchedIMM, BatchedKF1D, IMMParams
from services.tracking.lifecycle import LifecycleParams
from services.tracking.localization.base import Locator
from services.tracking.localization.locators import (
    MLLocator,
    RangeMultilaterationLocator,
    StrongestKLocator,
    WAPMLocator,
)
from services.tracking.localization.road_constraint import RoadMLLocator, RoadProjectionLocator
from services.tracking.motion import (
    AlongRoadMotion,
    MotionModel,
    MotionTuning,
    PlanarMotion,
    RawMotion,
)
from shared.arrays import FloatArray
from shared.roads import RoadNetwork

__all__ = [
    "Motion",
    "Positioning",
    "RoadMode",
    "TrackerConfig",
    "build_locator",
    "build_motion",
    "channel_insensitive_config",
]

Positioning = Literal["ml", "wapm", "wapm-study", "multilat"]
RoadMode = Literal["none", "project", "road-ml"]
Motion = Literal["raw", "cv", "ct", "imm", "kf1d"]

BANK_SLOTS = 256  # the slots a filter bank starts with (it grows on demand)


@dataclass(frozen=True)
class TrackerConfig:
    """How reports become tracks; the defaults are the most accurate pipeline."""

    positioning: Positioning = "ml"
    road: RoadMode = "road-ml"
    motion: Motion = "kf1d"
    strongest_k: int | None = None
    imm: IMMParams = field(default_factory=IMMParams)
    sigma_1d_mps2: float = 1.0
    across_road_m: float = 1.5
    fix_var_scale: float = 4.0
    candidate_road_m: float = 25.0
    road_snap_m: float = 25.0
    init_speed_sigma_mps: float = 12.0
    init_omega_sigma_radps: float = 0.3
    lifecycle: LifecycleParams = field(default_factory=LifecycleParams)
    self_calibrate: bool = True
    calibrate_every: int = 100
    calibration_min_readings: int = 1000

    def __post_init__(self) -> None:
        if self.motion == "kf1d" and self.road == "none":
            raise ValueError(
                "motion 'kf1d' tracks along a road: choose road 'project' or 'road-ml'"
            )
        if self.strongest_k is not None and self.strongest_k < 1:
            raise ValueError("strongest_k must be >= 1")

    @property
    def imm_params(self) -> IMMParams:
        """The 2-D filter: the IMM, or one of its models alone for ``cv`` / ``ct``."""
        p = self.imm
        if self.motion in ("cv", "ct"):
            return IMMParams.single(
                self.motion,
                sigma_cv_mps2=p.sigma_cv_mps2,
                sigma_ct_mps2=p.sigma_ct_mps2,
                sigma_omega_radps2=p.sigma_omega_radps2,
            )
        return p

    @property
    def fix_method(self) -> str:
        """The pipeline's name on its estimates: ``positioning+road+motion``."""
        return f"{self.positioning}+{self.road}+{self.motion}"


def channel_insensitive_config(lifecycle: LifecycleParams | None = None) -> TrackerConfig:
    """Linear-power WAPM, road projection and a 1-D KF: positions that need no P0 or gamma."""
    return TrackerConfig(
        positioning="wapm",
        road="project",
        motion="kf1d",
        lifecycle=lifecycle or LifecycleParams(),
        self_calibrate=False,
    )


_POSITIONING: dict[Positioning, Callable[[FloatArray, float], Locator]] = {
    "ml": MLLocator,
    "wapm": lambda anchors, scale: WAPMLocator(anchors, scale, "linear"),
    "wapm-study": lambda anchors, scale: WAPMLocator(anchors, scale, "study"),
    "multilat": RangeMultilaterationLocator,
}


def build_locator(config: TrackerConfig, anchors: FloatArray, network: RoadNetwork) -> Locator:
    """The locator of ``config``: positioning, then the road constraint, on the strongest k."""
    loc = _POSITIONING[config.positioning](anchors, config.fix_var_scale)
    if config.road == "project":
        loc = RoadProjectionLocator(loc, network, config.road_snap_m)
    elif config.road == "road-ml":
        loc = RoadMLLocator(
            loc,
            network,
            config.road_snap_m,
            anchors=anchors,
            candidate_m=config.candidate_road_m,
            var_scale=config.fix_var_scale,
        )
    if config.strongest_k is not None:
        loc = StrongestKLocator(loc, config.strongest_k)
    return loc


def build_motion(config: TrackerConfig, network: RoadNetwork) -> MotionModel:
    """The motion model of ``config``."""
    if config.motion == "raw":
        return RawMotion()
    tuning = MotionTuning(
        across_road_m=config.across_road_m,
        road_snap_m=config.road_snap_m,
        init_speed_sigma_mps=config.init_speed_sigma_mps,
        init_omega_sigma_radps=config.init_omega_sigma_radps,
    )
    if config.motion == "kf1d":
        return AlongRoadMotion(BatchedKF1D(config.sigma_1d_mps2, BANK_SLOTS), network, tuning)
    return PlanarMotion(BatchedIMM(config.imm_params, BANK_SLOTS), network, tuning)
