"""Tracking settings (environment prefix ``PARKWISE_TRACKING_``; the owned shards as JSON
or comma-separated, e.g. ``PARKWISE_TRACKING_SHARD=0,1``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from services.runtime.settings import IntList, ServiceSettings, split_list
from services.tracking.calibration.worker import RefitMode

__all__ = ["TrackingSettings"]


class TrackingSettings(ServiceSettings):
    """Everything a tracking instance is configured with."""

    model_config = SettingsConfigDict(env_prefix="PARKWISE_TRACKING_")

    instance: str = Field(
        default="tracking-0",
        description="This instance's name (its health token and stats); tracking-<shards>"
        " when not given",
    )
    shard: IntList = Field(
        default_factory=lambda: [0], description="The shard(s) this instance wants to own"
    )
    shards: int = Field(default=1, ge=1, le=4096, description="Total number of shards")
    tick_ms: int = Field(default=20, ge=1, le=1000, description="Batching tick")
    self_calibrate: bool = Field(
        default=True, description="Refit the radio channel from live reports"
    )
    refit: RefitMode = Field(
        default="process",
        description="Where self-calibration refits run: process (a worker process), thread,"
        " or inline (in the tick, which it stalls)",
    )
    standby: bool = Field(
        default=True,
        description="Keep an owner's snapshots and recent reports to take over without a gap",
    )
    state_dir: Path | None = Field(
        default=None, description="Write each owned shard's snapshot here; resume from it"
    )
    snapshot_ms: int = Field(default=500, ge=10, le=60_000, description="Snapshot period")
    settle_ms: int = Field(
        default=500, ge=0, le=60_000, description="Watch the other candidates this long"
    )
    queue_size: int = Field(default=200_000, ge=1, description="Measurements queued per shard")

    @model_validator(mode="before")
    @classmethod
    def _default_instance(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("instance") is None and "shard" in data:
            shard = split_list(data["shard"])
            if isinstance(shard, list):
                data = {**data, "instance": "tracking-" + "-".join(map(str, shard))}
        return data

    @model_validator(mode="after")
    def _check(self) -> TrackingSettings:
        if not self.shard or any(not 0 <= k < self.shards for k in self.shard):
            raise ValueError(f"shard {self.shard} must be in [0, {self.shards})")
        if self.instance.startswith("shard-"):
            raise ValueError("instance names starting with 'shard-' are the owner tokens'")
        return self
