"""The message bus port: a ``Bus`` protocol, a Zenoh adapter and an in-memory one.

``base`` holds the protocol, its values and errors; ``memory`` the in-memory bus for unit
tests; ``zenoh_bus`` the Zenoh adapter; ``settings`` its configuration; ``router`` the
local router process. ``ZenohBus`` is not imported here, so that importing the port does
not load Zenoh (services that only need the types, and their unit tests, stay light).
"""

from .base import (
    Bus,
    BusClosed,
    BusConfigError,
    BusConnectError,
    BusError,
    KeyExprError,
    LivelinessEvent,
    Query,
    Queryable,
    QueryFailed,
    QueryHandler,
    QueryRefused,
    QueryTimeout,
    Reply,
    Sample,
    SubscriberWatch,
    Subscription,
    Token,
)
from .memory import MemoryBus, MemoryNetwork
from .settings import BusSettings

__all__ = [
    "Bus",
    "BusClosed",
    "BusConfigError",
    "BusConnectError",
    "BusError",
    "BusSettings",
    "KeyExprError",
    "LivelinessEvent",
    "MemoryBus",
    "MemoryNetwork",
    "Query",
    "QueryFailed",
    "QueryHandler",
    "QueryRefused",
    "QueryTimeout",
    "Queryable",
    "Reply",
    "Sample",
    "SubscriberWatch",
    "Subscription",
    "Token",
]
