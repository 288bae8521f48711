"""Who may call what: operators, panels and drivers.

- **operator**: OAuth2 password flow (``POST /api/v1/auth/token``) against the users of
  the settings (argon2 hashes), issuing a bearer JWT with ``role: operator``.
- **panel**: an API key per panel (``X-API-Key`` header, or ``key`` on the WebSocket URL);
  it reads only that panel's content and feed.
- **driver**: a bearer JWT issued when a phone pairs with a vehicle
  (``POST /api/v1/auth/pair`` with the vehicle id and the pairing code the in-vehicle unit
  shows, an HMAC of the id under the service secret); it reads only that vehicle.

Every endpoint declares its roles with an ``Access`` dependency; ``Access.roles`` is what
the role tests enumerate. No credentials: 401; a valid principal of another role, or a
driver or panel asking for someone else's vehicle or panel: 403.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import time
from dataclasses import dataclass
from typing import Annotated, Literal

import jwt
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader, OAuth2PasswordBearer

from services.api.settings import DEV_OPERATOR, DEV_PASSWORD, ApiSettings
from services.api.state import ApiState

__all__ = [
    "ANY",
    "OPERATOR",
    "PANEL",
    "VEHICLE",
    "Access",
    "Authority",
    "Principal",
    "Role",
]

Role = Literal["operator", "driver", "panel"]
ROLES: tuple[Role, ...] = ("operator", "driver", "panel")
ALGORITHM = "HS256"
ISSUER = "parkwise"

_hasher = PasswordHasher()
# verified against when the user is unknown, so that a wrong user name costs the same time
_DUMMY_HASH = _hasher.hash("not-a-password")


@dataclass(frozen=True, slots=True)
class Principal:
    """The caller: its role and what it is (operator name, vehicle id or panel id)."""

    role: Role
    subject: str


class Authority:
    """Credentials of one API process: checks passwords and keys, issues and reads tokens."""

    def __init__(self, settings: ApiSettings, site_id: str, panels: tuple[str, ...] = ()) -> None:
        self.settings = settings
        self.site_id = site_id
        self._secret = settings.secret_key.get_secret_value().encode()
        self._operators = {u: h.get_secret_value() for u, h in settings.operators.items()}
        self._panel_keys = {
            panel: key.get_secret_value().encode() for panel, key in settings.panel_keys.items()
        }
        self.dev_defaults: list[str] = []
        if settings.mode == "development":
            if not self._operators:
                self._operators[DEV_OPERATOR] = _hasher.hash(DEV_PASSWORD)
                self.dev_defaults.append(f"operator {DEV_OPERATOR!r} / {DEV_PASSWORD!r}")
            for panel in panels:
                if panel not in self._panel_keys:
                    self._panel_keys[panel] = f"dev-{panel}".encode()
                    self.dev_defaults.append(f"panel {panel!r} key 'dev-{panel}'")

    # -- operators -----------------------------------------------------------------------

    def check_password(self, user: str, password: str) -> bool:
        hashed = self._operators.get(user)
        target = _DUMMY_HASH if hashed is None else hashed
        try:
            ok: bool = _hasher.verify(target, password)
        except (VerificationError, InvalidHashError):
            ok = False
        return ok and hashed is not None

    # -- drivers -------------------------------------------------------------------------

    def pairing_code(self, vehicle: str) -> str:
        """The code an in-vehicle unit shows for pairing: 8 base32 characters, as XXXX-XXXX."""
        mac = hmac.new(self._secret, f"pair/{self.site_id}/{vehicle}".encode(), hashlib.sha256)
        text = base64.b32encode(mac.digest()).decode()[:8]
        return f"{text[:4]}-{text[4:]}"

    def check_pairing(self, vehicle: str, code: str) -> bool:
        given = code.strip().upper().replace(" ", "")
        if "-" not in given and len(given) == 8:
            given = f"{given[:4]}-{given[4:]}"
        return hmac.compare_digest(given.encode(), self.pairing_code(vehicle).encode())

    # -- panels --------------------------------------------------------------------------

    def panel_of_key(self, key: str) -> str | None:
        found = None
        given = key.encode()
        for panel, expected in self._panel_keys.items():  # every key compared: no early exit
            if hmac.compare_digest(given, expected):
                found = panel
        return found

    # -- tokens --------------------------------------------------------------------------

    def issue(self, role: Role, subject: str, ttl_s: int) -> tuple[str, int]:
        now = int(time.time())
        claims = {
            "iss": ISSUER,
            "aud": self.site_id,
            "sub": subject,
            "role": role,
            "iat": now,
            "exp": now + ttl_s,
        }
        return jwt.encode(claims, self._secret, algorithm=ALGORITHM), now + ttl_s

    def read(self, token: str) -> Principal | None:
        try:
            claims = jwt.decode(
                token,
                self._secret,
                algorithms=[ALGORITHM],
                audience=self.site_id,
                issuer=ISSUER,
                options={"require": ["exp", "sub", "role", "aud", "iss"]},
            )
        except jwt.PyJWTError:
            return None
        role, subject = claims.get("role"), claims.get("sub")
        if role not in ("operator", "driver") or not isinstance(subject, str):
            return None  # panels authenticate with their key, never with a token
        return Principal(role, subject)

    def principal(self, token: str | None, key: str | None) -> Principal | None:
        """The principal a bearer token or a panel key proves, if any."""
        if token:
            return self.read(token)
        if key:
            panel = self.panel_of_key(key)
            return None if panel is None else Principal("panel", panel)
        return None


oauth2 = OAuth2PasswordBearer(
    tokenUrl="/api/v1/auth/token",
    auto_error=False,
    description="Operators: password flow. Drivers: the token from /api/v1/auth/pair.",
)
api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="A panel's key")


async def authority(request: Request) -> Authority:  # async: no thread hop per request
    return ApiState(request.app).authority


class Access:
    """A dependency declaring the roles an endpoint admits (and whose resource it is).

    ``own="vehicle"``: a driver only for the ``{vehicle}`` in the path that it paired with;
    ``own="panel"``: a panel only for its own ``{panel}``. Operators are never restricted.
    """

    def __init__(self, *roles: Role, own: Literal["vehicle", "panel"] | None = None) -> None:
        self.roles = frozenset(roles)
        self.own = own

    def __repr__(self) -> str:
        return f"Access({', '.join(sorted(self.roles))}, own={self.own})"

    async def __call__(
        self,
        request: Request,
        auth: Annotated[Authority, Depends(authority)],
        token: Annotated[str | None, Depends(oauth2)],
        key: Annotated[str | None, Depends(api_key)],
    ) -> Principal:
        who = auth.principal(token, key)
        if who is None:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "missing or invalid credentials",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if who.role not in self.roles:
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"not allowed for role {who.role}")
        if self.own is not None and who.role != "operator":
            wanted = request.path_params.get(self.own)
            if who.role == ("driver" if self.own == "vehicle" else "panel"):
                if wanted != who.subject:
                    raise HTTPException(
                        status.HTTP_403_FORBIDDEN, f"this {who.role} may read only its own"
                    )
            else:
                raise HTTPException(status.HTTP_403_FORBIDDEN, f"not allowed for role {who.role}")
        return who


OPERATOR = Access("operator")
ANY = Access("operator", "driver", "panel")
VEHICLE = Access("operator", "driver", own="vehicle")
PANEL = Access("operator", "panel", own="panel")
SITE_READERS = Access("operator", "driver")
