"""Motion models of a track, one strategy each behind ``MotionModel`` (``base``).

- ``raw``: ``RawMotion``, the fix itself, no filter;
- ``planar``: ``PlanarMotion``, the 2-D filter bank (the CV/CT IMM, or CV or CT alone);
- ``along_road``: ``AlongRoadMotion``, a 1-D nearly-constant-velocity KF along the road.
"""

from services.tracking.motion.along_road import AlongRoadMotion
from services.tracking.motion.base import Correction, Gate, Kinematics, MotionModel, MotionTuning
from services.tracking.motion.planar import PlanarMotion
from services.tracking.motion.raw import RawMotion

__all__ = [
    "AlongRoadMotion",
    "Correction",
    "Gate",
    "Kinematics",
    "MotionModel",
    "MotionTuning",
    "PlanarMotion",
    "RawMotion",
]
