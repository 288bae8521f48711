"""API settings, from the environment (prefix ``PARKWISE_API_``).

Maps are JSON, e.g. ``PARKWISE_API_OPERATORS='{"alice": "$argon2id$..."}'`` (hashes from
``parkwise hash-password``) and ``PARKWISE_API_PANEL_KEYS='{"P1": "a-long-random-key"}'``.

In ``development`` mode (the default, for ``make run`` on one machine), with no operators
configured there is one, ``operator`` with password ``parkwise``, and a panel with no key
configured has the key ``dev-<panel id>``; both are logged at start. Never in production.

In ``production`` mode the service refuses to start with the development secret, a secret
shorter than 32 characters, a panel key shorter than 16, or an operator whose password is
not an argon2 hash: a city deployment cannot run on defaults by accident.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import SettingsConfigDict

from services.runtime.settings import ServiceSettings, StrList

__all__ = ["DEV_OPERATOR", "DEV_PASSWORD", "DEV_SECRET", "ApiSettings"]

DEV_SECRET = "parkwise-development-secret-do-not-use-in-production"
DEV_OPERATOR = "operator"
DEV_PASSWORD = "parkwise"
WEB_DIST = Path(__file__).resolve().parents[2] / "web" / "dist"


def _built_web_clients() -> Path | None:
    """The web clients built in this checkout (``make web``), if they are."""
    return WEB_DIST if (WEB_DIST / "index.html").is_file() else None


class ApiSettings(ServiceSettings):
    """Everything the API process is configured with."""

    model_config = SettingsConfigDict(env_prefix="PARKWISE_API_")

    instance: str = Field(
        default_factory=lambda: f"pid-{os.getpid()}",
        description="This replica's name (its health token); pid-<process id> by default",
    )
    mode: Literal["development", "production"] = "development"
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    secret_key: SecretStr = SecretStr(DEV_SECRET)
    operators: dict[str, SecretStr] = Field(
        default_factory=dict, description="operator user -> argon2 password hash"
    )
    panel_keys: dict[str, SecretStr] = Field(
        default_factory=dict, description="panel id -> API key of that panel"
    )
    operator_token_ttl_s: int = Field(default=8 * 3600, ge=60, le=7 * 86400)
    driver_token_ttl_s: int = Field(default=12 * 3600, ge=60, le=30 * 86400)
    cors_origins: StrList = Field(default_factory=list)
    max_body_bytes: int = Field(default=64 * 1024, ge=1024, le=16 * 1024 * 1024)
    ws_queue: int = Field(default=256, ge=1, le=100_000, description="frames kept per client")
    ws_heartbeat_s: float = Field(default=15.0, gt=0, le=600)
    ws_max_clients: int = Field(default=20_000, ge=1)
    ws_compression: bool = Field(
        default=False,
        description="permessage-deflate: smaller frames, but compressed once per client",
    )
    query_timeout_s: float = Field(default=3.0, gt=0, le=60)
    vehicle_max_age_s: float = Field(default=120.0, gt=0, description="latest estimates kept")
    static_dir: Path | None = Field(
        default_factory=_built_web_clients, description="web clients to serve at / (built ones)"
    )
    tile_url: str | None = Field(default=None, description="map tile URL template (optional)")

    @model_validator(mode="after")
    def _check_production(self) -> ApiSettings:
        for user, hashed in self.operators.items():
            if not user or not hashed.get_secret_value().startswith("$argon2"):
                raise ValueError(
                    f"operator {user!r}: the password must be an argon2 hash "
                    "(make one with `parkwise hash-password`)"
                )
        if self.mode == "production":
            secret = self.secret_key.get_secret_value()
            if secret == DEV_SECRET:
                raise ValueError("the development secret_key cannot be used in production mode")
            if len(secret) < 32:
                raise ValueError("secret_key must be at least 32 characters in production mode")
            for panel, key in self.panel_keys.items():
                if len(key.get_secret_value()) < 16:
                    raise ValueError(f"panel {panel!r}: its key must be at least 16 characters")
            if "*" in self.cors_origins:
                raise ValueError("CORS origin '*' is not allowed in production mode")
        return self
