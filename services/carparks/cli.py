"""``parkwise carparks``: car-park counts from the cities' DATEX II publications.

``import-datex STATIC.xml REALTIME.xml`` reads a table publication and its status
publication and prints what it read: a table, or with ``--json`` one JSON object per car
park per line (``id``, ``name``, ``capacity``, ``free``, ``occupied``, ``status``, ``lat``,
``lon``, ``time`` in ISO 8601 UTC) on stdout. Refused records (``refused ID: CODE:
REASON``) and notes on accepted ones (``note ID: ...``) go to stderr. A document that
cannot be read or is refused as a whole exits with code 2.
"""

from __future__ import annotations

import sys
from datetime import datetime
from pathlib import Path
from typing import Annotated

import orjson
import typer
from rich.console import Console
from rich.table import Table

from services.carparks.datex import (
    CarParkRecord,
    DatexError,
    ImportResult,
    Publication,
    match_publications,
    read_publication,
)

__all__ = ["carparks_app", "record_json"]

carparks_app = typer.Typer(
    help="Off-street car parks: counts from DATEX II publications.", no_args_is_help=True
)


@carparks_app.callback()
def carparks() -> None:
    """Off-street car parks: counts from DATEX II publications."""


def _utc_iso(moment: datetime | None) -> str | None:
    return None if moment is None else moment.isoformat().replace("+00:00", "Z")


def record_json(record: CarParkRecord) -> dict[str, object]:
    """The JSON object of one car park, as ``import-datex --json`` prints it."""
    return {
        "id": record.id,
        "name": record.name,
        "capacity": record.capacity,
        "free": record.free,
        "occupied": record.occupied,
        "status": record.status.value,
        "lat": record.lat,
        "lon": record.lon,
        "time": _utc_iso(record.time),
    }


@carparks_app.command("import-datex")
def import_datex(
    static: Annotated[Path, typer.Argument(help="Table publication (XML)", metavar="STATIC.xml")],
    realtime: Annotated[
        Path, typer.Argument(help="Status publication (XML)", metavar="REALTIME.xml")
    ],
    json_lines: Annotated[
        bool, typer.Option("--json", help="One JSON object per car park per line")
    ] = False,
    grid: Annotated[
        str | None,
        typer.Option(
            help="CRS of positions given in metres, not degrees (e.g. EPSG:25832, "
            "ETRS89 / UTM zone 32N); without it such positions are left out"
        ),
    ] = None,
) -> None:
    """Read a DATEX II table and status publication pair and print the car parks."""
    try:
        table = _read(static, "STATIC")
        status = _read(realtime, "REALTIME")
        result = match_publications(table, status, grid=grid)
    except DatexError as exc:
        typer.echo(f"refused: {exc.reason}", err=True)
        raise typer.Exit(2) from exc
    if json_lines:
        out = sys.stdout
        for record in result.records:
            out.write(orjson.dumps(record_json(record)).decode() + "\n")
        out.flush()
    else:
        console = Console()
        if not console.is_terminal:  # piped: the whole rows, not squeezed into 80 columns
            console = Console(width=200)
        console.print(_table(result))
    for refusal in result.refused:
        typer.echo(f"refused {refusal.id}: {refusal.code.value}: {refusal.reason}", err=True)
    for record in result.records:
        for note in record.notes:
            typer.echo(f"note {record.id}: {note}", err=True)


def _read(path: Path, label: str) -> Publication:
    try:
        return read_publication(path)
    except DatexError as exc:
        raise DatexError(f"{label} {path}: {exc.reason}") from exc


def _table(result: ImportResult) -> Table:
    table = Table(
        title=f"{result.kind.value}: {len(result.records)} car parks, {len(result.refused)} refused"
    )
    for column in ("id", "name", "capacity", "free", "occupied", "status", "lat", "lon"):
        left = column in ("id", "name", "status")
        table.add_column(column, justify="left" if left else "right")
    table.add_column("time (UTC)")
    for record in result.records:
        table.add_row(
            record.id,
            record.name or "",
            *(_cell(v) for v in (record.capacity, record.free, record.occupied)),
            record.status.value,
            *("" if v is None else f"{v:.6f}" for v in (record.lat, record.lon)),
            _utc_iso(record.time) or "",
        )
    return table


def _cell(value: int | None) -> str:
    return "" if value is None else str(value)
