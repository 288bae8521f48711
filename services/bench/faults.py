"""``parkwise bench faults``: the fault scenarios, with real processes, Zenoh and PostgreSQL.

Each scenario starts what it needs as separate processes, injects one fault, measures the
recovery and counts the messages (sent, accepted, applied, lost), then stops everything.
The suite prints one table row per scenario and ends with one JSON line:
``{"bench": "faults", "occupancy_lost": .., "max_recovery_s": .., "scenarios": {..}}``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console

__all__ = ["Scenario", "ScenarioResult"]


@dataclass
class ScenarioResult:
    """What one scenario measured.

    ``recovery_s``: from the fault to the first correct output after it (None if it never
    recovered). ``lost`` counts what was accepted but never applied (occupancy changes for
    the occupancy scenarios, estimates or reports for the others: ``kind`` says which).
    """

    name: str
    kind: str  # "occupancy" | "tracking" | "websocket"
    recovery_s: float | None
    sent: int
    accepted: int
    applied: int
    lost: int
    detail: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "recovery_s": None if self.recovery_s is None else round(self.recovery_s, 3),
            "sent": self.sent,
            "accepted": self.accepted,
            "applied": self.applied,
            "lost": self.lost,
            **self.detail,
        }


# a scenario: (working directory for its logs and files, console for progress) -> result
Scenario = Callable[[Path, Console], ScenarioResult]
