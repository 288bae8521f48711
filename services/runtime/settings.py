"""Service settings: one pydantic-settings class per service, from the environment.

Every service subclasses ``ServiceSettings`` with an environment prefix of its own
(``PARKWISE_GATEWAY_``, ``PARKWISE_TRACKING_``, ``PARKWISE_PARKING_``, ``PARKWISE_API_``),
and the command line's options override the environment (``load_settings(cls, **given)``:
an option left out, ``None``, does not override). The bus session has its own class,
``BusSettings`` (``PARKWISE_BUS_``), shared by every process.

Settings fail fast: an unknown or invalid value stops the process before it opens the bus,
with every offending field named (``SettingsError``).
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BeforeValidator, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from shared.keys import KeySpaceError, check_chunk

__all__ = [
    "IntList",
    "LogLevel",
    "ServiceSettings",
    "SettingsError",
    "StrList",
    "load_settings",
    "split_list",
]

S = TypeVar("S", bound="ServiceSettings")


def split_list(value: object) -> object:
    """A list as the environment gives it: JSON (``["a", "b"]``) or comma-separated (``a,b``)."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            return json.loads(text)
        return [part.strip() for part in text.split(",") if part.strip()]
    return value


LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]
StrList = Annotated[list[str], NoDecode, BeforeValidator(split_list)]
IntList = Annotated[list[int], NoDecode, BeforeValidator(split_list)]


class SettingsError(ValueError):
    """Settings that cannot be used: the message names every invalid field."""


class ServiceSettings(BaseSettings):
    """What every service is configured with."""

    model_config = SettingsConfigDict(extra="forbid", frozen=True)

    site: str = Field(default="uab-campus", description="Site file or shipped site id")
    instance: str = Field(
        default="0",
        description="This instance's name: its liveliness token and stats; unique per service",
    )
    log_level: LogLevel = Field(default="INFO", description="DEBUG, INFO, WARNING or ERROR")
    stats_interval_s: float = Field(
        default=10.0, gt=0, le=3600, description="How often the service logs its counters"
    )

    @field_validator("instance")
    @classmethod
    def _instance_is_a_chunk(cls, value: str) -> str:
        try:
            return check_chunk(value, "instance")
        except KeySpaceError as exc:
            raise ValueError(str(exc)) from exc

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value


def load_settings(cls: type[S], **given: Any) -> S:
    """``cls`` from the environment, with the options given (not None) on top."""
    try:
        return cls(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as exc:
        fields = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or cls.__name__}: {e['msg']}" for e in exc.errors()
        )
        raise SettingsError(f"invalid {cls.__name__}: {fields}") from exc
