"""docker-compose.yml, checked without a Docker engine.

- it is valid against the published Compose Specification schema;
- every Parkwise service runs a real ``parkwise`` command with valid options (parsed by
  the CLI itself), and the environment it is given (with ``.env.example``) builds valid
  settings objects for it;
- it starts the same entry points with the same options as ``make run``
  (``services.launcher.platform_services``);
- the Dockerfile it builds exists and its healthchecks use real commands.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import typer
import yaml
from dotenv import dotenv_values
from sqlalchemy.engine import make_url
from typer._click.exceptions import UsageError  # the click that typer parses with

from services.api.settings import ApiSettings
from services.cli import app
from services.launcher import platform_services
from services.runtime.bus import BusSettings

ROOT = Path(__file__).resolve().parents[2]
SCHEMA = ROOT / "tests" / "fixtures" / "schemas" / "compose-spec.json"  # see its README
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
ENV = {k: v for k, v in dotenv_values(ROOT / ".env.example").items() if v is not None}
OURS = {
    name: svc for name, svc in COMPOSE["services"].items() if svc.get("image") == "parkwise:latest"
}


def _interpolate(value: str) -> str:
    """Compose interpolation (``${VAR}``, ``:-``, ``:?`` and ``$$``) from .env.example."""

    def sub(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        if name in ENV and (ENV[name] or op != ":-"):
            return ENV[name]
        if op == ":-":
            return arg or ""
        raise AssertionError(f"{name} is not set in .env.example")

    return re.sub(r"\$\{([A-Z0-9_]+)(?:(:-|:\?)([^}]*))?\}", sub, value).replace("$$", "$")


def _env(svc: dict[str, Any]) -> dict[str, str]:
    return {k: _interpolate(str(v)) for k, v in (svc.get("environment") or {}).items()}


def test_the_compose_file_is_valid_against_the_compose_specification() -> None:
    validator = jsonschema.Draft7Validator(json.loads(SCHEMA.read_text()))  # its $schema
    validator.validate(COMPOSE)
    broken = {**COMPOSE, "services": {"api": {"image": "x", "ports": {"not": "a list"}}}}
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(broken)


def test_every_service_the_issue_names_is_there_with_healthchecks_and_conditions() -> None:
    services = COMPOSE["services"]
    for name in (
        "zenoh",
        "postgres",
        "gateway",
        "tracking-0",
        "tracking-1",
        "parking",
        "api",
        "replayer",
    ):
        assert name in services, name
    assert services["zenoh"]["image"] == "eclipse/zenoh:1.10.2"
    assert services["api"]["ports"] == ["8000:8000"]
    for name in ("postgres", "gateway", "tracking-0", "tracking-1", "parking", "api"):
        assert "healthcheck" in services[name], name
    assert (
        services["parking"]["depends_on"]["migrate"]["condition"]
        == "service_completed_successfully"
    )
    assert services["parking"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert services["api"]["depends_on"]["parking"]["condition"] == "service_healthy"
    assert (ROOT / services["migrate"]["build"]["dockerfile"]).is_file()
    for vol in services["zenoh"]["volumes"]:
        assert (ROOT / vol.split(":")[0]).exists()


def _parse(args: list[str]) -> Any:
    """Parse a ``parkwise`` command line the way the CLI does (raises on a bad one)."""
    group: Any = typer.main.get_command(app)
    with group.make_context("parkwise", list(args), resilient_parsing=False) as ctx:
        name, cmd, rest = group.resolve_command(ctx, list(args))
        assert cmd is not None, args
        return cmd.make_context(name or "", rest, parent=ctx)


def _local(args: list[str]) -> list[str]:
    """Paths inside the image (/app/...) are the repository's."""
    return [str(ROOT / a.removeprefix("/app/")) if a.startswith("/app/") else a for a in args]


@pytest.mark.parametrize("name", sorted(OURS))
def test_each_service_runs_a_real_command_with_valid_settings(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = OURS[name]
    args = _local([str(a) for a in svc["command"]])
    if args[0] == "replay":
        pytest.importorskip("field.replay")
        if not Path(args[1]).exists():
            from field.replay.demo import ensure_demo_traces

            ensure_demo_traces(Path(args[1]).parent)
    ctx = _parse(args)
    assert ctx.command.name == args[0]
    env = _env(svc)
    for key in list(os.environ):
        if key.startswith(("PARKWISE_", "DATABASE_URL")):
            monkeypatch.delenv(key)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    if args[0] != "db-migrate":  # every service but the one-shot migration is on the bus
        bus = BusSettings()
        assert bus.connect == ["tcp/zenoh:7447"] and bus.user is not None
        users_file = (ROOT / "deploy/zenoh/users.txt").read_text()
        users = dict(line.split(":", 1) for line in users_file.split())
        assert bus.password is not None and users[bus.user] == bus.password.get_secret_value()
    if args[0] in ("parking", "db-migrate"):
        url = make_url(env["DATABASE_URL"])
        assert url.drivername == "postgresql+psycopg" and url.host == "postgres"
    if args[0] == "api":
        api = ApiSettings()
        assert api.mode == "production" and api.host == "0.0.0.0" and api.operators
    for probe in (svc.get("healthcheck") or {}).get("test", [])[1:2]:
        if probe == "parkwise":
            _parse([str(a) for a in svc["healthcheck"]["test"][2:]])


def test_bad_commands_are_refused_by_the_same_parser() -> None:
    with pytest.raises(UsageError):
        _parse(["gateway", "uab-campus", "--shardz", "2"])
    with pytest.raises(UsageError):
        _parse(["no-such-command"])


def test_make_run_and_compose_start_the_same_entry_points_with_the_same_options() -> None:
    local = {
        s.name: list(s.args)
        for s in platform_services("uab-campus", "tcp/127.0.0.1:7447", shards=2)
    }
    compose = {name: [str(a) for a in svc["command"]] for name, svc in OURS.items()}
    for name in ("gateway", "tracking-0", "tracking-1", "parking", "api"):
        assert compose[name] == local[name], name
    # each shard's standby: the owner's command under an instance name of its own
    for shard in ("0", "1"):
        standby = compose[f"tracking-{shard}-standby"]
        assert standby == [*local[f"tracking-{shard}"], "--instance", f"tracking-{shard}-standby"]
        _parse(standby)
    # the field traffic: simulated live by make run, the looping demo trace in compose;
    # the router: the Python router locally, zenohd with the ACL config in compose
    assert local["feed"][0] == "feed" and compose["replayer"][0] == "replay"
    assert local["router"][0] == "router" and "zenoh" not in OURS


def test_the_dockerfile_copies_what_exists_and_runs_parkwise() -> None:
    lines = (ROOT / "deploy" / "Dockerfile").read_text().splitlines()
    copies = [ln.split()[1:-1] for ln in lines if ln.startswith("COPY ") and "--from" not in ln]
    assert copies
    for sources in copies:
        for src in sources:
            assert (ROOT / src).exists(), src
    assert 'ENTRYPOINT ["parkwise"]' in lines
    # the runtime lock, exactly, then the project without resolving anything; no benchmarks
    installs = [ln for ln in lines if ln.startswith("RUN pip install")]
    assert installs[0] == "RUN pip install --no-deps -r requirements/runtime.txt", installs
    assert all("--no-deps" in ln for ln in installs), installs
    assert ["requirements/runtime.txt", "./requirements/"] in [ln.split()[1:] for ln in lines]
    assert not any(src.startswith("bench") for sources in copies for src in sources)
