"""Track slots: which columns of a filter bank hold a track, and growing the bank."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from shared.arrays import FloatArray, IntArray

__all__ = ["SlotBank", "SlotPool", "grown"]


class SlotPool:
    """Hands out the lowest free slots; the capacity at least doubles when it must grow."""

    def __init__(self, capacity: int) -> None:
        self.used = np.zeros(max(int(capacity), 1), dtype=bool)

    @property
    def capacity(self) -> int:
        return int(self.used.shape[0])

    def take(self, n: int) -> tuple[IntArray, int]:
        """``n`` slots marked used, and the capacity needed for them (>= the old one)."""
        if n < 0:
            raise ValueError("n must be >= 0")
        free = np.flatnonzero(~self.used)
        if free.shape[0] < n:
            old = self.capacity
            cap = max(old + n - free.shape[0], 2 * old)
            used = np.zeros(cap, dtype=bool)
            used[:old] = self.used
            self.used = used
            free = np.flatnonzero(~self.used)
        idx: IntArray = free[:n].astype(np.intp)
        self.used[idx] = True
        return idx, self.capacity

    def give_back(self, idx: npt.ArrayLike) -> None:
        """Free slots for reuse."""
        self.used[np.asarray(idx, dtype=np.intp).reshape(-1)] = False


def grown(a: FloatArray, capacity: int) -> FloatArray:
    """``a`` with its last (slot) axis zero-padded to ``capacity``."""
    if a.shape[-1] >= capacity:
        return a
    out = np.zeros((*a.shape[:-1], capacity))
    out[..., : a.shape[-1]] = a
    return out


class SlotBank:
    """A filter bank's slots: the state arrays named in ``_banked`` (the slot on their
    last axis) grow together when slots are taken."""

    _banked: tuple[str, ...] = ()
    _slots: SlotPool

    @property
    def capacity(self) -> int:
        """The number of slots currently held (grows on demand)."""
        return self._slots.capacity

    def allocate(self, n: int) -> IntArray:
        """Reserve ``n`` free slots (lowest first); grows the storage if needed."""
        idx, cap = self._slots.take(n)
        for name in self._banked:
            setattr(self, name, grown(getattr(self, name), cap))
        return idx
