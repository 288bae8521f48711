"""``app.state``, typed: ``create_app`` fills it (its lifespan adds ``bus`` and ``live``),
and everything reads it through ``ApiState``, never attribute by attribute."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

from fastapi import FastAPI

from services.api.clients import GatewayClient, ParkingClient, TrackingClient

if TYPE_CHECKING:
    from services.api.auth import Authority
    from services.api.hub import Hub
    from services.api.live import LiveState
    from services.api.metrics import ApiMetrics
    from services.api.settings import ApiSettings
    from services.runtime.bus import Bus
    from shared.keys import SiteKeys
    from shared.site import Sensor, Site

__all__ = ["ApiState"]


class ApiState:
    """``app.state``, typed: what ``create_app`` and its lifespan put there."""

    __slots__ = ("_state",)

    def __init__(self, app: FastAPI) -> None:
        self._state = app.state

    def _get(self, name: str) -> Any:
        return getattr(self._state, name)

    @property
    def settings(self) -> ApiSettings:
        return cast("ApiSettings", self._get("settings"))

    @property
    def site(self) -> Site:
        return cast("Site", self._get("site"))

    @property
    def keys(self) -> SiteKeys:
        return cast("SiteKeys", self._get("keys"))

    @property
    def metrics(self) -> ApiMetrics:
        return cast("ApiMetrics", self._get("metrics"))

    @property
    def hub(self) -> Hub:
        return cast("Hub", self._get("hub"))

    @property
    def authority(self) -> Authority:
        return cast("Authority", self._get("authority"))

    @property
    def sensor_of_spot(self) -> dict[str, Sensor]:
        return cast("dict[str, Sensor]", self._get("sensor_of_spot"))

    @property
    def zone_names(self) -> dict[str, str]:
        return cast("dict[str, str]", self._get("zone_names"))

    @property
    def bus(self) -> Bus:
        """The bus (set by the lifespan)."""
        return cast("Bus", self._get("bus"))

    @property
    def live(self) -> LiveState:
        """What the API follows on the bus (set by the lifespan)."""
        return cast("LiveState", self._get("live"))

    @property
    def ready_cache(self) -> tuple[float, Any]:
        return cast("tuple[float, Any]", self._get("ready_cache"))

    @ready_cache.setter
    def ready_cache(self, value: tuple[float, Any]) -> None:
        self._state.ready_cache = value

    def _client_args(self, timeout_s: float | None, counted: bool) -> tuple[Any, ...]:
        timeout = self.settings.query_timeout_s if timeout_s is None else timeout_s
        return (self.bus, self.keys, self.metrics if counted else None, timeout)

    def parking(self, timeout_s: float | None = None, *, counted: bool = True) -> ParkingClient:
        """A client of the parking service (the settings' timeout unless given)."""
        return ParkingClient(*self._client_args(timeout_s, counted))

    def gateway(self, timeout_s: float | None = None, *, counted: bool = True) -> GatewayClient:
        """A client of the gateway."""
        return GatewayClient(*self._client_args(timeout_s, counted))

    def tracking(self, timeout_s: float | None = None, *, counted: bool = True) -> TrackingClient:
        """A client of the tracking instances."""
        return TrackingClient(*self._client_args(timeout_s, counted))
