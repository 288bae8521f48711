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

__all__ = ["Scenario", "ScenarioResult", "run", "scenarios", "summary"]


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


def _tracking_restart(work: Path, console: Console) -> ScenarioResult:
    from bench.faults_tracking import tracking_kill

    return tracking_kill(work, console, restart=True)


def scenarios() -> dict[str, Scenario]:
    """Every scenario of the suite, by name, in the order it runs."""
    from bench.faults_occupancy import (
        parking_kill,
        postgres_restart,
        router_restart_occupancy,
    )
    from bench.faults_router import router_restart

    return {
        "parking-kill": parking_kill,
        "postgres-restart": postgres_restart,
        "router-restart-occupancy": router_restart_occupancy,
        "router-restart-api": router_restart,
        "tracking-kill": _tracking_restart,
    }


def summary(results: list[ScenarioResult]) -> dict[str, Any]:
    """The suite's last JSON line."""
    recoveries = [r.recovery_s for r in results]
    return {
        "bench": "faults",
        "occupancy_lost": sum(r.lost for r in results if r.kind == "occupancy"),
        "lost": sum(r.lost for r in results),
        "max_recovery_s": None
        if any(x is None for x in recoveries)
        else round(max((x for x in recoveries if x is not None), default=0.0), 3),
        "scenarios": {r.name: r.to_json() for r in results},
    }


def run(work: Path, console: Console, only: list[str] | None = None) -> dict[str, Any]:
    """Run the scenarios (``only`` these, by name), print their table; the summary."""
    from rich.table import Table

    chosen = scenarios()
    unknown = sorted(set(only or ()) - set(chosen))
    if unknown:
        raise ValueError(f"unknown scenarios {unknown}: choose from {sorted(chosen)}")
    results: list[ScenarioResult] = []
    for name, scenario in chosen.items():
        if only and name not in only:
            continue
        console.rule(name)
        result = scenario(work / name, console)
        result.name = name
        results.append(result)
    table = Table(title="fault scenarios")
    table.add_column("scenario", no_wrap=True)
    table.add_column("kind")
    for col in ("recovery s", "sent", "accepted", "applied", "lost"):
        table.add_column(col, justify="right")
    for r in results:
        table.add_row(
            r.name,
            r.kind,
            "never" if r.recovery_s is None else f"{r.recovery_s:.3f}",
            str(r.sent),
            str(r.accepted),
            str(r.applied),
            str(r.lost),
        )
    console.print(table)
    return summary(results)
