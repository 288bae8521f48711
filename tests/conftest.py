"""Fixtures shared by the test packages."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.site import Site, load_site

CAMPUS = Path(__file__).resolve().parents[1] / "deploy" / "sites" / "uab-campus.geojson"


@pytest.fixture(scope="module")
def site() -> Site:
    """The uab-campus site (``deploy/sites/uab-campus.geojson``)."""
    return load_site(CAMPUS)
