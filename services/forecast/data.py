"""Car-park counts as arrays: ``META.csv`` and ``FREE.csv`` (plain or gzip) read into numpy.

``META.csv`` has the columns ``place_id,name,capacity,lat,lon`` (``lat``/``lon`` may be
empty); ``FREE.csv`` has ``slot_utc,<place_id>...``, one row per slot at a fixed step
(``2025-03-01T00:15Z``, UTC), each cell a free-space count or empty. An empty cell is kept
as NaN: what it means (no change reported, or a feed that was down) is for
``services.forecast.faults`` to decide.

Errors are ``ForecastDataError``, raised with the file and line where the layout is broken.
"""

from __future__ import annotations

import csv
import gzip
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = [
    "DRESDEN",
    "CarparkData",
    "ForecastDataError",
    "format_utc",
    "load_carparks",
    "load_meta",
    "parse_utc",
    "write_carparks",
]

FloatArray = npt.NDArray[np.float64]
TimeArray = npt.NDArray[np.datetime64]

# the Dresden archive shipped with the repository (data/README.md names its source)
DRESDEN = Path(__file__).resolve().parents[2] / "data" / "dresden-carparks"

META_COLUMNS = ("place_id", "name", "capacity", "lat", "lon")


class ForecastDataError(ValueError):
    """A META or FREE file that does not have the expected layout."""


@dataclass(frozen=True)
class Meta:
    """The places of ``META.csv``, in file order."""

    place_ids: tuple[str, ...]
    names: tuple[str, ...]
    capacity: FloatArray
    lat: FloatArray
    lon: FloatArray


@dataclass(frozen=True, eq=False)
class CarparkData:
    """Free-space counts of ``P`` places over ``T`` slots at ``step_s`` seconds.

    ``slots`` are the slot starts (UTC, ``datetime64[s]``), ``free`` is ``(T, P)`` with NaN
    for an empty cell, ``capacity`` the stated capacity of each place.
    """

    place_ids: tuple[str, ...]
    names: tuple[str, ...]
    capacity: FloatArray
    slots: TimeArray
    free: FloatArray
    step_s: int

    def __post_init__(self) -> None:
        n_places = len(self.place_ids)
        if self.free.shape != (len(self.slots), n_places):
            raise ForecastDataError(
                f"free is {self.free.shape}, expected ({len(self.slots)}, {n_places})"
            )
        if self.capacity.shape != (n_places,):
            raise ForecastDataError(f"capacity is {self.capacity.shape}, expected ({n_places},)")

    @property
    def n_slots(self) -> int:
        return len(self.slots)

    @property
    def n_places(self) -> int:
        return len(self.place_ids)

    def index_of(self, when: np.datetime64) -> int:
        """The index of the first slot at or after ``when`` (``n_slots`` if none)."""
        return int(np.searchsorted(self.slots, when.astype("datetime64[s]"), side="left"))

    def head(self, stop: int) -> CarparkData:
        """The first ``stop`` slots."""
        return self.window(0, stop)

    def window(self, start: int, stop: int) -> CarparkData:
        """Slots ``start`` to ``stop`` (exclusive)."""
        return CarparkData(
            self.place_ids,
            self.names,
            self.capacity,
            self.slots[start:stop],
            self.free[start:stop],
            self.step_s,
        )

    def select(self, place_ids: Sequence[str]) -> CarparkData:
        """The same slots for some places, in the order given."""
        cols = [self.place_ids.index(p) for p in place_ids]
        return CarparkData(
            tuple(place_ids),
            tuple(self.names[c] for c in cols),
            self.capacity[cols].copy(),
            self.slots,
            np.ascontiguousarray(self.free[:, cols]),
            self.step_s,
        )

    def with_free(self, free: FloatArray) -> CarparkData:
        """The same places and slots with other counts."""
        return CarparkData(self.place_ids, self.names, self.capacity, self.slots, free, self.step_s)


def parse_utc(text: str) -> np.datetime64:
    """An ISO time in UTC (``2026-04-06T00:00Z``, ``+00:00`` or no zone) as ``datetime64[s]``."""
    value = text.strip()
    for suffix in ("Z", "z", "+00:00"):
        if value.endswith(suffix):
            value = value[: -len(suffix)]
            break
    else:
        if "+" in value[10:] or value[10:].count("-") > 0:
            raise ForecastDataError(f"{text!r}: only UTC times are accepted")
    try:
        return np.datetime64(value, "s")
    except ValueError as exc:
        raise ForecastDataError(f"{text!r} is not an ISO time") from exc


def format_utc(when: np.datetime64) -> str:
    """``2026-04-06T00:15Z``: minutes, UTC."""
    return f"{np.datetime_as_string(when.astype('datetime64[m]'), unit='m')}Z"


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ForecastDataError(f"{path}: {exc.strerror}") from exc
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise ForecastDataError(f"{path}: broken gzip data") from exc
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ForecastDataError(f"{path}: not UTF-8 text") from exc


def _number(text: str, path: Path, line: int, column: str) -> float:
    if not text.strip():
        return float("nan")
    try:
        return float(text)
    except ValueError as exc:
        raise ForecastDataError(f"{path}:{line}: {column} {text!r} is not a number") from exc


def load_meta(path: Path) -> Meta:
    """The places of a ``META.csv`` (``place_id,name,capacity,lat,lon``)."""
    rows = list(csv.reader(io.StringIO(_read_text(path))))
    if not rows or tuple(c.strip() for c in rows[0][: len(META_COLUMNS)]) != META_COLUMNS:
        raise ForecastDataError(f"{path}: the header is not {','.join(META_COLUMNS)}")
    ids: list[str] = []
    names: list[str] = []
    numbers: list[tuple[float, float, float]] = []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) < len(META_COLUMNS):
            raise ForecastDataError(f"{path}:{line}: {len(row)} fields, expected 5")
        place = row[0].strip()
        if not place or place in ids:
            raise ForecastDataError(f"{path}:{line}: empty or repeated place_id {place!r}")
        capacity = _number(row[2], path, line, "capacity")
        if not np.isfinite(capacity) or capacity <= 0:
            raise ForecastDataError(f"{path}:{line}: capacity must be positive")
        ids.append(place)
        names.append(row[1].strip())
        numbers.append(
            (capacity, _number(row[3], path, line, "lat"), _number(row[4], path, line, "lon"))
        )
    table = np.array(numbers, dtype=float).reshape(-1, 3)
    return Meta(tuple(ids), tuple(names), table[:, 0], table[:, 1], table[:, 2])


def _load_free(path: Path) -> tuple[tuple[str, ...], TimeArray, FloatArray]:
    lines = _read_text(path).splitlines()
    if not lines:
        raise ForecastDataError(f"{path}: empty file")
    header = [c.strip() for c in lines[0].split(",")]
    if header[0] != "slot_utc" or len(header) < 2:
        raise ForecastDataError(f"{path}: the header must be slot_utc,<place_id>...")
    places = tuple(header[1:])
    if len(set(places)) != len(places):
        raise ForecastDataError(f"{path}: a place_id is repeated in the header")
    width = len(header)
    times: list[str] = []
    cells: list[list[str]] = []
    for line, text in enumerate(lines[1:], start=2):
        if not text.strip():
            continue
        fields = text.split(",")
        if len(fields) != width:
            raise ForecastDataError(f"{path}:{line}: {len(fields)} fields, expected {width}")
        times.append(fields[0])
        cells.append(fields[1:])
    if not times:
        raise ForecastDataError(f"{path}: no slots")
    slots = np.array([parse_utc(t) for t in times], dtype="datetime64[s]")
    grid = np.array(cells, dtype=object).reshape(len(times), width - 1)
    grid[grid == ""] = "nan"
    try:
        free = grid.astype(float)
    except ValueError as exc:
        raise ForecastDataError(f"{path}: a cell is not a number ({exc})") from exc
    if np.any(free[np.isfinite(free)] < 0):
        raise ForecastDataError(f"{path}: a negative count")
    return places, slots, free


def _step(slots: TimeArray, path: Path) -> int:
    if len(slots) < 2:
        raise ForecastDataError(f"{path}: at least two slots are needed")
    steps = np.diff(slots).astype("timedelta64[s]").astype(np.int64)
    step = int(steps[0])
    if step <= 0 or np.any(steps != step):
        bad = int(np.flatnonzero(steps != step)[0]) if np.any(steps != step) else 0
        raise ForecastDataError(
            f"{path}: slots must be regular; slot {bad + 1} is {steps[bad]} s after the one before"
        )
    return step


def load_carparks(
    meta_path: Path, free_path: Path, places: Sequence[str] | None = None
) -> CarparkData:
    """Counts of every place of ``FREE.csv`` (or of ``places``) with their ``META.csv`` rows."""
    meta = load_meta(meta_path)
    columns, slots, free = _load_free(free_path)
    step = _step(slots, free_path)
    wanted = tuple(places) if places is not None else columns
    by_column = {p: i for i, p in enumerate(columns)}
    by_meta = {p: i for i, p in enumerate(meta.place_ids)}
    missing = [p for p in wanted if p not in by_column or p not in by_meta]
    if missing:
        raise ForecastDataError(f"places without both a META row and a FREE column: {missing}")
    cols = [by_column[p] for p in wanted]
    rows = [by_meta[p] for p in wanted]
    return CarparkData(
        place_ids=wanted,
        names=tuple(meta.names[i] for i in rows),
        capacity=meta.capacity[rows].copy(),
        slots=slots,
        free=np.ascontiguousarray(free[:, cols]),
        step_s=step,
    )


def _cell(value: float) -> str:
    if not np.isfinite(value):
        return ""
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def write_carparks(data: CarparkData, meta_path: Path, free_path: Path) -> None:
    """``META.csv`` and ``FREE.csv`` of ``data`` (gzip when ``free_path`` ends in ``.gz``)."""
    meta = io.StringIO()
    writer = csv.writer(meta, lineterminator="\n")
    writer.writerow(META_COLUMNS)
    for place, name, capacity in zip(data.place_ids, data.names, data.capacity, strict=True):
        writer.writerow([place, name, _cell(float(capacity)), "", ""])
    meta_path.write_text(meta.getvalue(), encoding="utf-8")
    lines = ["slot_utc," + ",".join(data.place_ids)]
    for when, row in zip(data.slots, data.free, strict=True):
        lines.append(format_utc(when) + "," + ",".join(_cell(float(v)) for v in row))
    text = ("\n".join(lines) + "\n").encode("utf-8")
    free_path.write_bytes(gzip.compress(text, mtime=0) if free_path.suffix == ".gz" else text)
