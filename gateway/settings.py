"""Gateway settings (environment prefix ``PARKWISE_GATEWAY_``; the limits as JSON, e.g.
``PARKWISE_GATEWAY_LIMITS='{"max_readings": 32}'``)."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from gateway.validation import GatewayLimits
from services.runtime.settings import ServiceSettings

__all__ = ["GatewaySettings"]


class GatewaySettings(ServiceSettings):
    """Everything a gateway instance is configured with."""

    model_config = SettingsConfigDict(env_prefix="PARKWISE_GATEWAY_")

    shards: int = Field(default=1, ge=1, le=4096, description="Tracking shards to spread over")
    journal_capacity: int = Field(
        default=200_000, ge=1, description="Accepted occupancy reports kept in full for recovery"
    )
    queue_size: int = Field(
        default=200_000, ge=1, description="Field messages queued before they are counted lost"
    )
    frame_ms: int = Field(
        default=10,
        ge=1,
        le=1_000,
        description="How long accepted reports wait to go out in one frame a tracking shard",
    )
    frame_max_reports: int = Field(
        default=500, ge=1, le=100_000, description="A shard's frame goes out at once at this size"
    )
    heartbeat_ms: int = Field(default=1_000, ge=10, le=60_000, description="Journal head period")
    limits: GatewayLimits = Field(
        default_factory=GatewayLimits,
        description="What the gateway accepts (payload size, readings, RSSI range, clock skew,"
        " sequence window, sources remembered, station frame size and reports), as JSON",
    )
