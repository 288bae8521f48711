"""2-D and 1-D track filters: motion models, the batched IMM engine, the filterpy reference.

- ``models``: the CV and CT motion models (scalar and batched) and ``IMMParams``;
- ``imm``: ``BatchedIMM``, the vectorized IMM (or plain KF-CV / EKF-CT) over track slots;
- ``reference``: ``ReferenceIMM`` / ``ReferenceBank``, the same filters on filterpy;
- ``kalman1d``: ``BatchedKF1D``, a nearly-constant-velocity KF along a road.
"""

from services.tracking.filters.imm import BatchedIMM, IMMBank
from services.tracking.filters.kalman1d import BatchedKF1D
from services.tracking.filters.models import IMMParams, initial_state

__all__ = ["BatchedIMM", "BatchedKF1D", "IMMBank", "IMMParams", "initial_state"]
