"""A batch of reports as its heard readings only: the city-scale form of ``rssi (N, n)``.

A report hears a few dozen sensors of the thousands a city has; ``Readings`` keeps, per
report, the sensor index and RSSI of what it heard, ``(N, K)`` padded with index -1 and NaN
(K the widest report of the batch). Every positioning function takes it where it takes a
dense ``rssi (N, n_sensors)``; work then scales with the readings, not the sensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.arrays import FloatArray, IntArray

__all__ = ["Readings"]


@dataclass(frozen=True)
class Readings:
    """Heard readings of N reports: ``idx`` (N, K) sensor index (-1 pad), ``rssi`` (N, K)."""

    idx: IntArray
    rssi: FloatArray
    n_sensors: int

    def __post_init__(self) -> None:
        if self.idx.shape != self.rssi.shape or self.idx.ndim != 2:
            raise ValueError(f"Readings: idx {self.idx.shape} and rssi {self.rssi.shape}")

    def __len__(self) -> int:
        return int(self.idx.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """``(N, n_sensors)``: the shape of the dense batch it stands for."""
        return (len(self), self.n_sensors)

    @property
    def heard(self) -> npt.NDArray[np.bool_]:
        """(N, K) whether each slot holds a reading."""
        return (self.idx >= 0) & np.isfinite(self.rssi)

    @classmethod
    def from_lists(cls, rows: Sequence[Sequence[tuple[int, float]]], n_sensors: int) -> Readings:
        """From per-report ``(sensor index, rssi)`` lists (the strongest kept on repeats)."""
        width = max((len(r) for r in rows), default=0)
        idx = np.full((len(rows), max(width, 1)), -1, dtype=np.intp)
        rssi = np.full((len(rows), max(width, 1)), np.nan)
        for i, row in enumerate(rows):
            if not row:
                continue
            seen: dict[int, int] = {}
            for col, value in row:
                slot = seen.get(col)
                if slot is None:
                    slot = seen[col] = len(seen)
                    idx[i, slot] = col
                    rssi[i, slot] = value
                elif value > rssi[i, slot]:
                    rssi[i, slot] = value
        return cls(idx, rssi, n_sensors)

    @classmethod
    def from_flat(
        cls, counts: npt.ArrayLike, cols: npt.ArrayLike, values: npt.ArrayLike, n_sensors: int
    ) -> Readings:
        """From the readings of N reports laid end to end: ``counts[i]`` of report i, each
        a sensor index in ``cols`` (-1: unknown, dropped) and an RSSI in ``values`` (a
        non-finite one dropped); a sensor heard twice in a report keeps its strongest."""
        from services.tracking.localization import kernels

        idx, rssi = kernels.from_flat(
            np.ascontiguousarray(counts, dtype=np.intp),
            np.ascontiguousarray(cols, dtype=np.intp),
            np.ascontiguousarray(values, dtype=float),
        )
        return cls(idx, rssi, n_sensors)

    @classmethod
    def from_dense(cls, rssi: npt.ArrayLike) -> Readings:
        """From a dense ``(N, n)`` batch (NaN where not heard)."""
        r = np.asarray(rssi, dtype=float)
        if r.ndim == 1:
            r = r[None, :]
        heard = np.isfinite(r)
        width = max(int(heard.sum(axis=1).max(initial=0)), 1)
        order = np.argsort(~heard, axis=1, kind="stable")[:, :width]
        keep = np.take_along_axis(heard, order, axis=1)
        idx = np.where(keep, order, -1).astype(np.intp)
        vals = np.where(keep, np.take_along_axis(r, order, axis=1), np.nan)
        return cls(idx, vals, r.shape[1])

    def dense(self) -> FloatArray:
        """The ``(N, n_sensors)`` batch, NaN where not heard."""
        out = np.full(self.shape, np.nan)
        rows, cols = np.nonzero(self.heard)
        out[rows, self.idx[rows, cols]] = self.rssi[rows, cols]
        return out

    def take(self, rows: npt.ArrayLike) -> Readings:
        """The readings of a subset of reports."""
        sel = np.asarray(rows)
        return Readings(self.idx[sel], self.rssi[sel], self.n_sensors)

    def strongest(self, k: int) -> Readings:
        """Only the ``k`` strongest readings of each report."""
        if k < 1:
            raise ValueError("strongest: k must be >= 1")
        if k >= self.idx.shape[1]:
            return self
        key = np.where(self.heard, self.rssi, -np.inf)
        top = np.argpartition(-key, k - 1, axis=1)[:, :k]
        idx = np.take_along_axis(self.idx, top, axis=1)
        rssi = np.take_along_axis(self.rssi, top, axis=1)
        lost = ~np.isfinite(np.take_along_axis(key, top, axis=1))
        return Readings(np.where(lost, -1, idx), np.where(lost, np.nan, rssi), self.n_sensors)

    def gather(self, values: npt.ArrayLike) -> FloatArray:
        """Per-sensor ``values`` (n, ...) at each slot: (N, K, ...), 0 where padded."""
        v = np.asarray(values, dtype=float)
        out = v[np.maximum(self.idx, 0)]
        out[self.idx < 0] = 0.0
        return np.asarray(out)

    @classmethod
    def concat(cls, parts: Sequence[Readings], n_sensors: int | None = None) -> Readings:
        """The reports of ``parts`` one after the other, padded to the widest."""
        n = parts[0].n_sensors if parts else n_sensors
        if n is None:
            raise ValueError("concat: no parts and no n_sensors")
        if any(p.n_sensors != n for p in parts):
            raise ValueError("concat: parts of different sites")
        width = max((p.idx.shape[1] for p in parts), default=1)
        rows = sum(len(p) for p in parts)
        idx = np.full((rows, width), -1, dtype=np.intp)
        rssi = np.full((rows, width), np.nan)
        at = 0
        for p in parts:
            k, w = p.idx.shape
            idx[at : at + k, :w] = p.idx
            rssi[at : at + k, :w] = p.rssi
            at += k
        return cls(idx, rssi, n)

    def trimmed(self) -> Readings:
        """The same readings, padded only to the widest report (moved to the first slots)."""
        heard = self.heard
        width = max(int(heard.sum(axis=1).max(initial=0)), 1)
        if width == self.idx.shape[1]:
            return self
        order = np.argsort(~heard, axis=1, kind="stable")[:, :width]
        keep = np.take_along_axis(heard, order, axis=1)
        idx = np.where(keep, np.take_along_axis(self.idx, order, axis=1), -1)
        rssi = np.where(keep, np.take_along_axis(self.rssi, order, axis=1), np.nan)
        return Readings(idx.astype(np.intp), rssi, self.n_sensors)

    def flat(self) -> tuple[IntArray, IntArray, FloatArray]:
        """The heard readings laid end to end: report row, sensor index and RSSI."""
        row, slot = np.nonzero(self.heard)
        return row.astype(np.intp), self.idx[row, slot], self.rssi[row, slot]
