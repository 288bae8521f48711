"""Parking settings (environment prefix ``PARKWISE_PARKING_``; the database URL also as
``DATABASE_URL``, as the compose deployment sets it)."""

from __future__ import annotations

from pydantic import AliasChoices, Field
from pydantic_settings import SettingsConfigDict

from services.runtime.settings import ServiceSettings

__all__ = ["ParkingSettings"]


class ParkingSettings(ServiceSettings):
    """Everything the parking service is configured with."""

    model_config = SettingsConfigDict(env_prefix="PARKWISE_PARKING_", populate_by_name=True)

    database_url: str = Field(
        default="sqlite:///var/parkwise.db",
        validation_alias=AliasChoices(
            "database_url", "PARKWISE_PARKING_DATABASE_URL", "DATABASE_URL"
        ),
        description="SQLAlchemy URL (a SQLite file by default, PostgreSQL by URL)",
    )
    history_interval_ms: int = Field(
        default=2_000, ge=100, description="One track point per vehicle this often"
    )
    history_retention_ms: int = Field(
        default=24 * 3_600_000, ge=60_000, description="How long track points are kept"
    )
    low_battery_v: float = Field(default=2.7, gt=0, description="Sensor battery alarm level")
    vehicle_max_age_ms: int = Field(
        default=120_000, ge=1_000, description="A vehicle estimate older than this is dropped"
    )
    journal_grace_ms: int = Field(
        default=1_500,
        ge=0,
        description="How long a journal head may stay ahead before the gap is asked for",
    )
    journal_page: int = Field(default=5_000, ge=1, le=50_000, description="Entries per ask")
    unreachable_after_ms: int = Field(
        default=5_000,
        ge=100,
        description="A gone gateway whose journal cannot answer this long is given up",
    )
