"""Site files: the shipped sites and the city-grid generator."""

from __future__ import annotations

from pathlib import Path

__all__ = ["SITES_DIR", "resolve_site_path"]

SITES_DIR = Path(__file__).resolve().parents[2] / "deploy" / "sites"


def resolve_site_path(site: str | Path) -> Path:
    """A site file path, or the id of a site shipped in ``deploy/sites``."""
    p = Path(site)
    if p.exists():
        return p
    shipped = SITES_DIR / f"{site}.geojson"
    if shipped.exists():
        return shipped
    raise FileNotFoundError(f"no site file {str(site)!r} and no shipped site of that id")
