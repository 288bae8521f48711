"""``app.state``, typed: ``create_app`` fills it (its lifespan adds ``bus`` and ``live``),
and everything reads it through ``ApiState``, never attribute by attribute."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Generic, Self, TypeVar, cast, overload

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

T = TypeVar("T")


class _Entry(Generic[T]):
    """One entry of ``app.state``, read as a ``T`` (the attribute's name is the entry's)."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, state: None, owner: type) -> Self: ...

    @overload
    def __get__(self, state: ApiState, owner: type | None = None) -> T: ...

    def __get__(self, state: ApiState | None, owner: type | None = None) -> T | Self:
        if state is None:  # on the class, as a property is
            return self
        return cast("T", getattr(state._state, self.name))


class ApiState:
    """``app.state``, typed: what ``create_app`` and its lifespan put there."""

    __slots__ = ("_state",)

    settings: _Entry[ApiSettings] = _Entry()
    site: _Entry[Site] = _Entry()
    keys: _Entry[SiteKeys] = _Entry()
    metrics: _Entry[ApiMetrics] = _Entry()
    hub: _Entry[Hub] = _Entry()
    authority: _Entry[Authority] = _Entry()
    sensor_of_spot: _Entry[dict[str, Sensor]] = _Entry()
    zone_names: _Entry[dict[str, str]] = _Entry()
    # set by the lifespan: the bus, and what the API follows on it
    bus: _Entry[Bus] = _Entry()
    live: _Entry[LiveState] = _Entry()

    def __init__(self, app: FastAPI) -> None:
        self._state = app.state

    @property
    def ready_cache(self) -> tuple[float, Any]:
        return cast("tuple[float, Any]", self._state.ready_cache)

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
