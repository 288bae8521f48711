"""Guidance panels: what each shows, for each zone it lists its arrow, free count and
status from the zone counter."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from services.parking.zones import ZoneCounter, ZoneStatus

if TYPE_CHECKING:
    from shared.site import Panel, Site

__all__ = ["PanelBoard", "PanelDisplay", "PanelLine"]


@dataclass(frozen=True, slots=True)
class PanelLine:
    """One line of a panel: a zone, its arrow, its free spots and status."""

    zone: str
    arrow: str
    free: int
    status: ZoneStatus


@dataclass(frozen=True, slots=True)
class PanelDisplay:
    """What a panel shows."""

    panel: str
    name: str
    lines: tuple[PanelLine, ...]


class PanelBoard:
    """The site's guidance panels and which zones each shows."""

    def __init__(self, panels: Sequence[Panel]) -> None:
        self._panels = {p.id: p for p in panels}
        self._by_zone: dict[str, list[str]] = {}
        for p in panels:
            for line in p.zones:
                self._by_zone.setdefault(line.zone, []).append(p.id)

    @classmethod
    def from_site(cls, site: Site) -> PanelBoard:
        """The panels of a loaded site."""
        return cls(site.panels)

    @property
    def panel_ids(self) -> tuple[str, ...]:
        """Ids of the panels."""
        return tuple(self._panels)

    def display(self, panel: str, counter: ZoneCounter) -> PanelDisplay:
        """What a panel shows now: per zone, its arrow, free count and status."""
        p = self._panels[panel]
        lines = tuple(
            PanelLine(z.zone, z.arrow, counter.free(z.zone), counter.status(z.zone))
            for z in p.zones
        )
        return PanelDisplay(p.id, p.name, lines)

    def displays(self, counter: ZoneCounter) -> list[PanelDisplay]:
        """What every panel shows now."""
        return [self.display(pid, counter) for pid in self._panels]

    def affected(self, zones: Iterable[str]) -> list[str]:
        """Panels showing any of ``zones`` (those to refresh after their counts change)."""
        out: dict[str, None] = {}
        for z in zones:
            for pid in self._by_zone.get(z, ()):
                out[pid] = None
        return list(out)
