"""Every endpoint declares its roles; each is called with each wrong role and with none."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.routing import APIRoute

from services.api import routes as api_routes
from services.api.auth import Access
from services.api.routes import PUBLIC
from tests.api.conftest import SITE, stack

pytestmark = pytest.mark.anyio


def _access_of(route: APIRoute) -> Access | None:
    found = [d.call for d in route.dependant.dependencies if isinstance(d.call, Access)]
    assert len(found) <= 1, route.path
    return found[0] if found else None


def _fill(path: str, vehicle: str, panel: str) -> str:
    return (
        path.replace("{site}", SITE.id)
        .replace("{vehicle}", vehicle)
        .replace("{panel}", panel)
        .replace("{zone}", "Z1")
        .replace("{spot}", "A01")
        .replace("{sensor}", "S01")
        .replace("{entity_id}", f"urn:ngsi-ld:ParkingSpot:{SITE.id}:A01")
    )


async def test_every_endpoint_declares_roles_and_refuses_the_others(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        routers = (
            api_routes.auth_router,
            api_routes.api_router,
            api_routes.standards_router,
            api_routes.ops_router,
        )
        routes = [r for router in routers for r in router.routes if isinstance(r, APIRoute)]
        # every operation of the published spec is one of these routes
        spec = s.app.openapi()["paths"]
        published = {(m.upper(), p) for p, ops in spec.items() for m in ops}
        assert published == {(m, r.path) for r in routes for m in r.methods}
        assert len(routes) > 25
        creds: dict[str, dict[str, str]] = {
            "operator": s.operator,
            "driver": s.driver("car-1"),
            "panel": s.panel,
        }
        checked = 0
        for route in routes:
            for method in route.methods:
                access = _access_of(route)
                if access is None:
                    assert (method, route.path) in PUBLIC, f"{method} {route.path} has no role"
                    continue
                assert (method, route.path) not in PUBLIC
                url = _fill(route.path, "car-1", "P1")
                kwargs: dict[str, Any] = {}
                none = await s.client.request(method, url, **kwargs)
                assert none.status_code == 401, (method, url, none.status_code)
                bad_token = await s.client.request(
                    method, url, headers={"Authorization": "Bearer not-a-jwt"}
                )
                assert bad_token.status_code == 401
                bad_key = await s.client.request(method, url, headers={"X-API-Key": "wrong"})
                assert bad_key.status_code == 401
                for role, headers in creds.items():
                    r = await s.client.request(method, url, headers=headers)
                    if role in access.roles:
                        assert r.status_code not in (401, 403), (role, method, url, r.text)
                    else:
                        assert r.status_code == 403, (role, method, url, r.status_code)
                # a driver or panel allowed here may read only its own vehicle or panel
                if access.own == "vehicle":
                    other = _fill(route.path, "car-2", "P1")
                    r = await s.client.request(method, other, headers=creds["driver"])
                    assert r.status_code == 403, (method, other)
                if access.own == "panel":
                    other = _fill(route.path, "car-1", "P2")
                    r = await s.client.request(method, other, headers=creds["panel"])
                    assert r.status_code == 403, (method, other)
                checked += 1
        assert checked >= 23


async def test_a_forged_or_expired_token_is_refused(tmp_path: Path) -> None:
    import jwt

    async with stack(tmp_path) as s:
        forged = jwt.encode(
            {"sub": "mallory", "role": "operator", "aud": SITE.id, "iss": "parkwise", "exp": 2**40},
            "another-secret-of-sufficient-length-xxxx",
            algorithm="HS256",
        )
        r = await s.client.get("/api/v1/zones", headers={"Authorization": f"Bearer {forged}"})
        assert r.status_code == 401
        expired, _ = s.authority.issue("operator", "alice", -10)
        r = await s.client.get("/api/v1/zones", headers={"Authorization": f"Bearer {expired}"})
        assert r.status_code == 401
        panel_token, _ = s.authority.issue("panel", "P1", 600)  # type: ignore[arg-type]
        r = await s.client.get(
            "/api/v1/panels/P1", headers={"Authorization": f"Bearer {panel_token}"}
        )
        assert r.status_code == 401  # panels use their key, never a token


def test_production_mode_refuses_default_secrets() -> None:
    from pydantic import ValidationError

    from services.api.settings import ApiSettings

    with pytest.raises(ValidationError, match="development secret"):
        ApiSettings(mode="production")
    with pytest.raises(ValidationError, match="at least 32"):
        ApiSettings(mode="production", secret_key="short")
    with pytest.raises(ValidationError, match="argon2"):
        ApiSettings(operators={"alice": "plain-text"})
    with pytest.raises(ValidationError, match="at least 16"):
        ApiSettings(mode="production", secret_key="x" * 40, panel_keys={"P1": "short"})
    ok = ApiSettings(mode="production", secret_key="x" * 40, panel_keys={"P1": "k" * 20})
    assert ok.mode == "production"


def test_the_api_command_refuses_to_start_with_a_default_secret_in_production() -> None:
    import os
    import subprocess
    import sys

    env = {**os.environ, "PARKWISE_API_MODE": "production"}
    p = subprocess.run(
        [sys.executable, "-m", "services.cli", "api"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and "development secret" in p.stderr
