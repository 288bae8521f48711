"""Tracker snapshots: a versioned binary container, and its file on disk.

A snapshot is one ``np.savez`` archive (``allow_pickle`` off both ways): a JSON header in
the uint8 array ``header``, and named numeric or string arrays. The header says what it is
(``format``, ``version``), whose state it holds (``site``, ``scope`` such as
``shard-0-of-2``, the tracker configuration's fingerprint) and when it was taken
(``taken_ms``, wall clock). ``unpack`` refuses anything else with a ``SnapshotError``
saying why: garbage, another format or version, another site, scope or configuration.

A tracker's state is a tree of ``PartState``, one per part that owns state (the track
records, the motion model's filter bank, the calibration schedule and its shadow
pipeline), each made by its owner's ``export_state`` and read back by its
``import_state``. ``pack_state`` stores the tree's scalars in the header under ``state``
and its arrays as members named by their path (``calibration.shadow.motion.x``).

On disk (``write_snapshot``) a snapshot is written to a temporary file in the same
directory, flushed to the device and renamed over the old one (``os.replace``): a reader
sees the old snapshot or the new one, never half of one, even across a crash.
"""

from __future__ import annotations

import io
import os
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import orjson

__all__ = [
    "SNAPSHOT_FORMAT",
    "SNAPSHOT_VERSION",
    "PartState",
    "SnapshotError",
    "pack",
    "pack_state",
    "peek",
    "read_snapshot",
    "snapshot_path",
    "unpack",
    "unpack_state",
    "write_snapshot",
]

SNAPSHOT_FORMAT = "parkwise-tracker-snapshot"
SNAPSHOT_VERSION = 2  # 2: the state as a tree of parts (1: one flat set of arrays)


class SnapshotError(ValueError):
    """A snapshot that cannot be used here: unreadable, or of another version, site, scope."""


@dataclass(frozen=True)
class PartState:
    """One part's state: JSON scalars in ``meta``, named arrays, and the states of its parts."""

    meta: Mapping[str, Any] = field(default_factory=dict)
    arrays: Mapping[str, npt.NDArray[Any]] = field(default_factory=dict)
    parts: Mapping[str, PartState] = field(default_factory=dict)

    def part(self, name: str) -> PartState:
        """The state of the part ``name`` (``KeyError`` when there is none)."""
        return self.parts[name]


def _flatten(state: PartState, prefix: str, arrays: dict[str, npt.NDArray[Any]]) -> Any:
    """The header tree of ``state``; its arrays added to ``arrays`` under their paths."""
    for name, a in state.arrays.items():
        arrays[f"{prefix}{name}"] = np.asarray(a)
    return {
        "meta": dict(state.meta),
        "arrays": list(state.arrays),
        "parts": {n: _flatten(p, f"{prefix}{n}.", arrays) for n, p in state.parts.items()},
    }


def _rebuild(tree: Any, prefix: str, arrays: Mapping[str, npt.NDArray[Any]]) -> PartState:
    """The ``PartState`` of a header tree; an array it names but lacks raises ``KeyError``."""
    return PartState(
        meta=dict(tree["meta"]),
        arrays={name: arrays[f"{prefix}{name}"] for name in tree["arrays"]},
        parts={n: _rebuild(t, f"{prefix}{n}.", arrays) for n, t in tree["parts"].items()},
    )


def pack_state(header: Mapping[str, Any], state: PartState) -> bytes:
    """One archive of ``header`` and the state tree ``state`` (module doc)."""
    arrays: dict[str, npt.NDArray[Any]] = {}
    tree = _flatten(state, "", arrays)
    return pack({**header, "state": tree}, arrays)


def unpack_state(data: bytes, expect: Mapping[str, Any]) -> tuple[dict[str, Any], PartState]:
    """Header and state tree of a snapshot whose header matches ``expect`` (``unpack``)."""
    head, arrays = unpack(data, expect)
    try:
        return head, _rebuild(head["state"], "", arrays)
    except (KeyError, TypeError) as exc:
        raise SnapshotError(f"inconsistent snapshot: {exc!r}") from exc


def pack(header: Mapping[str, Any], arrays: Mapping[str, npt.ArrayLike]) -> bytes:
    """One archive: ``header`` (format and version added) and the named arrays."""
    if "header" in arrays:
        raise ValueError("'header' is reserved")
    head = {"format": SNAPSHOT_FORMAT, "version": SNAPSHOT_VERSION, **header}
    members: dict[str, Any] = {k: np.asarray(v) for k, v in arrays.items()}
    members["header"] = np.frombuffer(orjson.dumps(head), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **members)
    return buf.getvalue()


def _header(archive: Any) -> dict[str, Any]:
    head = orjson.loads(archive["header"].tobytes())
    if not isinstance(head, dict):
        raise SnapshotError("snapshot header is not an object")
    if head.get("format") != SNAPSHOT_FORMAT:
        raise SnapshotError(f"not a tracker snapshot (format {head.get('format')!r})")
    if head.get("version") != SNAPSHOT_VERSION:
        raise SnapshotError(
            f"snapshot version {head.get('version')!r}, this tracker reads {SNAPSHOT_VERSION}"
        )
    return head


def _open(data: bytes) -> Any:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SnapshotError(f"unreadable snapshot: {exc}") from exc


def peek(data: bytes) -> dict[str, Any]:
    """The header of a snapshot (checked for format and version only)."""
    with _open(data) as archive:
        try:
            return _header(archive)
        except (KeyError, orjson.JSONDecodeError) as exc:
            raise SnapshotError(f"snapshot without a readable header: {exc}") from exc


def unpack(
    data: bytes, expect: Mapping[str, Any]
) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """Header and arrays of a snapshot whose header matches ``expect`` on every key given."""
    with _open(data) as archive:
        try:
            head = _header(archive)
            arrays = {k: archive[k] for k in archive.files if k != "header"}
        except (KeyError, orjson.JSONDecodeError, ValueError, zipfile.BadZipFile) as exc:
            raise SnapshotError(f"unreadable snapshot: {exc}") from exc
    for key, want in expect.items():
        if head.get(key) != want:
            raise SnapshotError(
                f"snapshot of {key} {head.get(key)!r}, this tracker is {key} {want!r}"
            )
    return head, arrays


def snapshot_path(state_dir: Path, site: str, scope: str) -> Path:
    """The file of one site and scope's snapshot in ``state_dir``."""
    return state_dir / f"{site}.{scope}.snapshot"


def write_snapshot(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (temporary file, fsync, ``os.replace``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_snapshot(path: Path, now_ms: int, max_age_ms: int) -> bytes | None:
    """The snapshot in ``path`` if there is one taken less than ``max_age_ms`` before now.

    Older than that, every track in it would have been deleted by now: starting empty is
    the same, and cheaper. A file that is not a snapshot raises ``SnapshotError``.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    taken = peek(data).get("taken_ms")
    if not isinstance(taken, int):
        raise SnapshotError(f"{path}: snapshot without taken_ms")
    return data if now_ms - taken < max_age_ms else None
