"""What the commands show on the terminal while they work: progress on stderr (rich), so
that tables and JSON lines on stdout stay clean. Nothing is drawn when stderr is not a
terminal (CI logs).

    with phase("guidance queries", total=20_000) as advance:
        for q in range(20_000):
            ...
            advance()
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import orjson
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
)

__all__ = ["emit_json_line", "phase"]


@contextmanager
def phase(description: str, total: float | None = None) -> Iterator[Callable[..., None]]:
    """A progress bar (a spinner when ``total`` is None) while the block runs; yields
    ``advance(n=1, *, completed=None, description=None)`` (``completed`` sets the count)."""
    columns = [SpinnerColumn(), TextColumn("{task.description}"), BarColumn()]
    if total is not None:
        columns.append(MofNCompleteColumn())
    columns.append(TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as progress:
        task = progress.add_task(description, total=total)

        def advance(
            n: float = 1, *, completed: float | None = None, description: str | None = None
        ) -> None:
            step = None if completed is not None else n
            progress.update(task, advance=step, completed=completed, description=description)

        yield advance


def emit_json_line(payload: dict[str, object]) -> None:
    """The last line of a benchmark or a replay command: one JSON object on stdout."""
    sys.stdout.write(orjson.dumps(payload).decode() + "\n")
    sys.stdout.flush()
