"""Fixtures shared by the test packages, the Hypothesis profiles and the unit/integration split.

Hypothesis profiles, chosen by ``HYPOTHESIS_PROFILE`` (``make test``, ``make check`` and CI
set ``ci``; a plain ``pytest`` runs ``dev``):

- ``ci``: derandomized (the same examples on every run, so a red run is reproducible and a
  green one stays green), no example database, the failing example's blob printed, no
  deadline and no too-slow health check (both measure wall time, which the shared
  machine's load decides);
- ``dev``: random examples and the example database in ``.hypothesis/``, to go on finding
  new cases while working.

Every test is marked ``unit`` or ``integration`` by where it lives (``INTEGRATION``):
integration tests start processes, servers, a browser or a database server, or talk over
a real Zenoh network; the rest are unit tests, which ``make check`` runs. A new test file
in a unit directory is a unit test unless it is listed here, so the split keeps itself.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from shared.site import Site, load_site

TESTS = Path(__file__).resolve().parent
CAMPUS = TESTS.parent / "deploy" / "sites" / "uab-campus.geojson"

settings.register_profile(
    "ci",
    derandomize=True,
    database=None,
    print_blob=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

# directories (every file below them) and single files, relative to tests/
INTEGRATION = (
    "integration/",  # the platform's processes
    "web/",  # Chromium
    "parking_db/",  # PostgreSQL
    "field/test_replay_live.py",  # replay processes over Zenoh
    "gateway/test_hostile.py",  # the hostile-traffic run, processes
    "runtime/test_zenoh_bus.py",  # Zenoh sessions, a child process, a router restart
    "deploy/test_zenoh_acl.py",  # a Zenoh router with the ACL config
    "api/test_ws.py",  # a uvicorn server
    "api/test_schemathesis.py",  # a uvicorn server under schemathesis
    "bench/",  # the benchmarks' own runs
    "tracking/test_refit_worker.py",  # refit worker processes
)


def _is_integration(path: Path) -> bool:
    rel = path.resolve().relative_to(TESTS).as_posix()
    return any(rel.startswith(p) if p.endswith("/") else rel == p for p in INTEGRATION)


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """With ``-m unit`` (``make check``), integration files are not even imported."""
    if config.getoption("markexpr", "") == "unit" and collection_path.is_relative_to(TESTS):
        if collection_path.is_file() and _is_integration(collection_path):
            return True
        if collection_path.is_dir() and _is_integration(collection_path / "_"):
            return True
    return None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        kind = "integration" if _is_integration(item.path) else "unit"
        item.add_marker(getattr(pytest.mark, kind))


@pytest.fixture(scope="module")
def site() -> Site:
    """The uab-campus site (``deploy/sites/uab-campus.geojson``)."""
    return load_site(CAMPUS)
