"""Service settings: the environment under the command line, each service its own prefix,
and refusals that name the field."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from gateway.settings import GatewaySettings
from services.api.settings import ApiSettings
from services.parking.settings import ParkingSettings
from services.runtime.bus import BusSettings
from services.runtime.settings import SettingsError, load_settings
from services.tracking.settings import TrackingSettings
from shared.keys import SiteKeys

KEYS = SiteKeys("uab-campus")


@pytest.fixture(autouse=True)
def _hermetic_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("PARKWISE_") or name == "DATABASE_URL":
            monkeypatch.delenv(name)


def test_the_command_line_overrides_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PARKWISE_GATEWAY_SHARDS", "4")
    monkeypatch.setenv("PARKWISE_GATEWAY_INSTANCE", "gw-a")
    assert load_settings(GatewaySettings).shards == 4
    given = load_settings(GatewaySettings, shards=2, instance=None)
    assert (given.shards, given.instance) == (2, "gw-a")  # None is "not given"


def test_each_service_reads_its_own_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PARKWISE_TRACKING_SHARD", "1,2")
    monkeypatch.setenv("PARKWISE_TRACKING_SHARDS", "3")
    monkeypatch.setenv("PARKWISE_API_PORT", "8123")
    monkeypatch.setenv("DATABASE_URL", "postgresql+psycopg://db/parkwise")
    tracking = TrackingSettings()
    assert tracking.shard == [1, 2] and tracking.instance == "tracking-1-2"
    assert ApiSettings().port == 8123
    assert ParkingSettings().database_url == "postgresql+psycopg://db/parkwise"
    assert GatewaySettings().shards == 1  # nobody else's variables


@pytest.mark.parametrize(
    ("cls", "given", "named"),
    [
        (GatewaySettings, {"shards": 0}, "shards"),
        (GatewaySettings, {"instance": "a/b"}, "instance"),
        (GatewaySettings, {"limits": {"max_readings": 0}}, "limits"),
        (TrackingSettings, {"shard": [2], "shards": 2}, "shard [2] must be in [0, 2)"),
        (TrackingSettings, {"instance": "shard-0"}, "owner tokens"),
        (ParkingSettings, {"log_level": "LOUD"}, "log_level"),
        (ApiSettings, {"stats_interval_s": 0}, "stats_interval_s"),
    ],
)
def test_bad_settings_are_refused_with_the_field_named(
    cls: type[GatewaySettings], given: dict[str, object], named: str
) -> None:
    with pytest.raises(SettingsError, match=re.escape(named)):
        load_settings(cls, **given)


def test_the_settings_page_names_every_setting() -> None:
    page = (Path(__file__).resolve().parents[2] / "docs" / "settings.md").read_text()
    for cls in (GatewaySettings, TrackingSettings, ParkingSettings, ApiSettings, BusSettings):
        prefix = cls.model_config.get("env_prefix", "")
        for name in cls.model_fields:
            assert f"`{(prefix + name).upper()}`" in page, (cls.__name__, name)
