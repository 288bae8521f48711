"""Bus settings: how a service's Zenoh session is opened, from the environment.

Every service builds one ``BusSettings()`` in its ``main`` (environment prefix
``PARKWISE_BUS_``; lists as JSON or comma-separated, e.g.
``PARKWISE_BUS_CONNECT=tcp/127.0.0.1:7447``) and passes it to ``ZenohBus.open``.

Defaults fit the one-machine platform: a client of the local router on
``tcp/127.0.0.1:7447``, multicast scouting off (it does not cross containers and makes
tests depend on the network), explicit endpoints everywhere.

Refused as nonsense, at construction: a client without a connect endpoint or with listen
endpoints (clients do not listen), a router that listens nowhere, a peer that can reach
no one (no endpoint and no scouting), a user without a password or the reverse, and
endpoints that are not ``<protocol>/<address>``.

``to_config_dict()`` is the whole Zenoh configuration as plain data, one entry per block
that ``to_zenoh_config()`` inserts (Zenoh rejects a sub-key of an unset block, so whole
objects are inserted, as JSON5 text; ``transport/link/tx`` always exists, so its two keys
are set one by one and its other defaults stay).

Losing the router, and getting it back (measured with real processes, a router killed
with SIGKILL and restarted on its port; ``parkwise bench faults``, ``router_restart``):

- A dead router's TCP connections are closed by its kernel: every client knows at once.
  It then dials again after ``reconnect_initial_s``, doubling the wait up to
  ``reconnect_max_s`` (Zenoh's ``connect/retry``), so it is back at most about
  ``reconnect_max_s`` after the router listens again (0.25 to 1 s: 0.1 to 0.6 s measured
  for every service after 2.5 s down). Zenoh then re-declares by itself every
  subscriber, queryable and liveliness token of the session; what was published while
  the link was down is lost.
- A router that goes silent without closing (a frozen process, a lost host or network)
  is noticed only when its lease expires: ``lease_s`` is the lease a node announces to
  the other end of each of its links (``transport/link/tx/lease``, a keep-alive every
  quarter of it), so the router's own setting decides how soon its clients give up on
  it, and a client's how soon the router drops the client's tokens. 3 s instead of
  Zenoh's 10 s.
- At start a client waits for its router at most ``open_timeout_s`` (dialling with the
  same backoff), then ``open`` fails; ``services.runtime.serve`` and the API try again
  until stopped, so a service started before its router waits for it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.runtime.settings import StrList

from .base import BusConfigError

__all__ = ["BusSettings", "Mode"]

Mode = Literal["client", "peer", "router"]
_ENDPOINT = re.compile(r"[a-z][a-z0-9+-]*/\S+")


class BusSettings(BaseSettings):
    """How to open a Zenoh session; see the module docstring."""

    model_config = SettingsConfigDict(env_prefix="PARKWISE_BUS_", extra="forbid", frozen=True)

    mode: Mode = "client"
    connect: StrList = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: StrList = Field(default_factory=list)
    multicast_scouting: bool = False
    user: str | None = None
    password: SecretStr | None = None
    auth_dictionary_file: Path | None = Field(
        default=None, description="user:password lines a router checks clients against"
    )
    open_timeout_s: float = Field(default=5.0, gt=0, le=3600)
    reconnect_initial_s: float = Field(default=0.25, gt=0, le=60)
    reconnect_max_s: float = Field(default=1.0, gt=0, le=600)
    lease_s: float = Field(default=3.0, ge=0.5, le=3600)
    query_timeout_s: float = Field(default=3.0, gt=0, le=3600)
    queue_size: int = Field(default=1024, ge=1, le=10_000_000)
    max_publishers: int = Field(default=8192, ge=1, le=1_000_000)

    @field_validator("connect", "listen")
    @classmethod
    def _check_endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if _ENDPOINT.fullmatch(endpoint) is None:
                raise ValueError(
                    f"endpoint {endpoint!r} is not <protocol>/<address>, e.g. tcp/127.0.0.1:7447"
                )
        return value

    @model_validator(mode="after")
    def _check_coherent(self) -> BusSettings:
        if self.mode == "client":
            if not self.connect:
                raise ValueError("a client needs at least one connect endpoint (its router)")
            if self.listen:
                raise ValueError("a client does not listen: remove the listen endpoints")
        if self.mode == "router" and not self.listen:
            raise ValueError("a router needs at least one listen endpoint")
        if (
            self.mode == "peer"
            and not self.listen
            and not self.connect
            and not self.multicast_scouting
        ):
            raise ValueError("a peer with no endpoint and no multicast scouting reaches no one")
        if (self.user is None) != (self.password is None):
            raise ValueError("user and password go together: set both or neither")
        if self.user is not None and not self.user:
            raise ValueError("user is empty")
        if self.reconnect_initial_s > self.reconnect_max_s:
            raise ValueError("reconnect_initial_s must not exceed reconnect_max_s")
        return self

    def to_config_dict(self) -> dict[str, Any]:
        """The Zenoh configuration as ``{path: whole object}``, secrets in clear."""
        conf: dict[str, Any] = {
            "mode": self.mode,
            "connect": {
                "endpoints": list(self.connect),
                "timeout_ms": round(self.open_timeout_s * 1000),
                "retry": {
                    "period_init_ms": round(self.reconnect_initial_s * 1000),
                    "period_max_ms": round(self.reconnect_max_s * 1000),
                    "period_increase_factor": 2.0,
                },
            },
            "listen": {"endpoints": list(self.listen)},
            "scouting/multicast": {"enabled": self.multicast_scouting},
            "transport/link/tx/lease": round(self.lease_s * 1000),
            "transport/link/tx/keep_alive": 4,
        }
        usrpwd: dict[str, str] = {}
        if self.user is not None and self.password is not None:
            usrpwd["user"] = self.user
            usrpwd["password"] = self.password.get_secret_value()
        if self.auth_dictionary_file is not None:
            usrpwd["dictionary_file"] = str(self.auth_dictionary_file)
        if usrpwd:
            conf["transport/auth/usrpwd"] = usrpwd
        return conf

    def to_zenoh_config(self) -> Any:
        """A ``zenoh.Config`` for these settings; ``BusConfigError`` if Zenoh refuses it."""
        import zenoh

        config = zenoh.Config()
        for path, value in self.to_config_dict().items():
            try:
                config.insert_json5(path, json.dumps(value))
            except zenoh.ZError as exc:
                raise BusConfigError(f"zenoh refused {path!r}: {exc}") from exc
        return config
