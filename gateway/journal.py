"""The gateway's occupancy journal: every accepted occupancy report, numbered, kept a while.

The gateway numbers the occupancy reports it accepts ``1, 2, 3, ...`` within one run (an
*epoch*, its start time) and publishes each as an ``OccupancyEntry``. Plain publish and
subscribe loses what is sent while a link is down (a router restart, a consumer that is
restarting), so the journal keeps the newest ``capacity`` entries and, for every sensor,
its newest entry whatever its age. A consumer that sees ``n`` jump, or a heartbeat head
beyond what it has, asks for the entries after the last one it applied:

- if the journal still holds them all, it gets them all, in order (``complete``);
- if not (evicted, or asked about another epoch), it gets the newest entry of every sensor
  reported since, which restores the current state of every spot; only the intermediate
  changes are gone, and the answer says so.

Answers are paged (``limit`` entries at most): ``more`` says to ask again after the last
``n`` given. The journal is pure (no I/O) and O(1) per entry; a page costs O(limit) for
complete answers and O(sensors) for the fallback.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from itertools import islice

__all__ = ["Journal", "JournalSlice", "entry_bytes", "page_bytes", "report_bytes"]


@dataclass(frozen=True, slots=True)
class JournalSlice:
    """A page of the journal: ``(n, sensor, report bytes)`` entries in ``n`` order."""

    epoch: int
    head: int
    complete: bool
    more: bool
    entries: tuple[tuple[int, str, bytes], ...]


class Journal:
    """Numbered occupancy reports of one gateway run."""

    def __init__(self, epoch: int, capacity: int = 200_000) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.epoch = epoch
        self.capacity = capacity
        self.head = 0
        self._recent: deque[tuple[int, str, bytes]] = deque(maxlen=capacity)
        self._latest: dict[str, tuple[int, str, bytes]] = {}

    def append(self, sensor: str, report: bytes) -> int:
        """Record an accepted report; its number."""
        self.head += 1
        entry = (self.head, sensor, report)
        self._recent.append(entry)
        self._latest[sensor] = entry
        return self.head

    @property
    def oldest(self) -> int:
        """The number of the oldest entry still held in full (head + 1 when empty)."""
        return self._recent[0][0] if self._recent else self.head + 1

    def after(self, after: int, epoch: int | None = None, limit: int = 5_000) -> JournalSlice:
        """The entries after ``after`` of ``epoch`` (this one when None), at most ``limit``."""
        limit = max(1, limit)
        same_epoch = epoch is None or epoch == self.epoch
        if same_epoch and after >= self.head:
            return JournalSlice(self.epoch, self.head, True, False, ())
        if same_epoch and after >= 0 and after + 1 >= self.oldest:
            start = after + 1 - self.oldest  # n is contiguous in the deque
            stop = min(start + limit, len(self._recent))
            entries = tuple(islice(self._recent, start, stop))
            return JournalSlice(self.epoch, self.head, True, stop < len(self._recent), entries)
        # not held in full: the newest entry of every sensor reported after ``after``
        floor = after if same_epoch else 0
        newest = sorted(e for e in self._latest.values() if e[0] > floor)
        page = tuple(newest[:limit])
        return JournalSlice(self.epoch, self.head, False, len(newest) > limit, page)


def entry_bytes(gateway: str, epoch: int, n: int, report: bytes) -> bytes:
    """The ``OccupancyEntry`` wire form around an accepted (already validated) report."""
    return b'{"v":1,"gateway":"%s","epoch":%d,"n":%d,"report":%s}' % (
        gateway.encode(),
        epoch,
        n,
        report,
    )


def report_bytes(entry: bytes) -> bytes:
    """The report inside an ``entry_bytes`` entry, byte for byte as the gateway accepted it."""
    head = entry.index(b',"report":') + len(b',"report":')
    if not entry.endswith(b"}"):
        raise ValueError("not an occupancy entry")
    return entry[head:-1]


def page_bytes(gateway: str, page: JournalSlice) -> bytes:
    """The ``JournalPage`` wire form of a slice."""
    entries = b",".join(entry_bytes(gateway, page.epoch, n, r) for n, _, r in page.entries)
    return b'{"v":1,"gateway":"%s","epoch":%d,"head":%d,"complete":%s,"more":%s,"entries":[%s]}' % (
        gateway.encode(),
        page.epoch,
        page.head,
        b"true" if page.complete else b"false",
        b"true" if page.more else b"false",
        entries,
    )
