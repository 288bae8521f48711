"""Following the gateways' occupancy journals: nothing missed, nothing applied twice.

Every gateway numbers the occupancy reports it accepts, ``n = 1, 2, ...`` within one run
(its ``epoch``), and publishes a heartbeat with the newest ``n`` (the head). The parking
service keeps, per gateway, a cursor: the epoch and the number ``applied`` up to which it
has applied every entry, persisted with the changes they made. ``JournalFollower`` decides,
for each entry, heartbeat and recovered page, what to apply and what to ask for:

- the next entry (``n == applied + 1``) is applied, and so are the entries waiting behind it;
- an entry already applied (``n <= applied``) is dropped: applying twice changes nothing;
- an entry beyond the next one reveals a gap: it waits, and the gap is to be recovered
  from the gateway's journal (``recovery()`` says from where);
- a heartbeat whose head stays beyond ``applied`` for ``grace_ms`` reveals a gap at the
  tail (the last entries before a quiet spell were lost);
- a recovered page is applied in order; an incomplete one (the gateway no longer held
  every entry) still carries the newest report of every sensor since, so every spot gets
  its current state back, and the intermediate changes it could not give are counted;
- a new epoch (the gateway restarted) while entries of the old one were known to be
  missing, or a gateway gone while they were, cannot be recovered: the sensors last heard
  through that gateway are to be marked unknown until their next report
  (``Decision.doubt_gateways``), never left showing a state that may be stale. So does a
  new epoch replacing a cursor restored from the database before anything of its own
  epoch was heard: the gateway restarted while this service was down, and what it
  accepted last before that is unknowable. (What a gateway published after its last
  heartbeat and before a crash, if the link lost it too, is not known to be missing: a
  heartbeat a second bounds that window.)

The follower is pure: the service does the I/O (queries, the database) and feeds it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from shared.contracts import JournalHead, JournalPage, OccupancyEntry

__all__ = ["Cursor", "Decision", "JournalFollower"]


@dataclass
class Cursor:
    """Where one gateway's journal has been applied up to (persisted)."""

    gateway: str
    epoch: int
    applied: int = 0
    head_seen: int = 0  # the newest head known for this epoch (heartbeats, entries)


@dataclass
class Decision:
    """What to do after an input: entries to apply (in order), sensors to mark unknown."""

    apply: list[OccupancyEntry] = field(default_factory=list)
    doubt_gateways: list[str] = field(default_factory=list)  # gateways whose sensors to doubt


@dataclass
class _Follow:
    cursor: Cursor
    pending: dict[int, OccupancyEntry] = field(default_factory=dict)
    behind_since_ms: int | None = None  # when a head beyond ``applied`` was first seen
    checked: bool = False  # the cursor's epoch has been confirmed live (or replaced)


class JournalFollower:
    """The cursors of every gateway, and the decisions that keep them gap-free."""

    def __init__(
        self, cursors: Iterable[Cursor] = (), *, grace_ms: int = 1_500, max_pending: int = 100_000
    ) -> None:
        self.grace_ms = grace_ms
        self.max_pending = max_pending
        self._follow: dict[str, _Follow] = {c.gateway: _Follow(c) for c in cursors}
        self.duplicates = 0
        self.recovered = 0
        self.unrecoverable = 0  # entries known to be lost (not their spots' current state)
        self.epoch_changes = 0

    def cursors(self) -> list[Cursor]:
        """Every gateway's cursor (to persist)."""
        return [f.cursor for f in self._follow.values()]

    def cursor(self, gateway: str) -> Cursor | None:
        f = self._follow.get(gateway)
        return None if f is None else f.cursor

    # -- inputs ---------------------------------------------------------------------------

    def _start(self, gateway: str, epoch: int, out: Decision) -> _Follow:
        """Follow ``gateway`` at ``epoch`` from its start; doubt what an old epoch left."""
        old = self._follow.get(gateway)
        if old is not None:
            self.epoch_changes += 1
            c = old.cursor
            # entries of the old run known to be missing, or a run never heard from since
            # the cursor was restored (its last entries may have come while this service
            # was down): lost with it, or maybe
            if c.applied < c.head_seen or old.pending or not old.checked:
                self.unrecoverable += max(c.head_seen - c.applied, 0)
                out.doubt_gateways.append(gateway)
        f = _Follow(Cursor(gateway, epoch), checked=True)
        self._follow[gateway] = f
        return f

    def _heard(self, gateway: str, epoch: int, n: int, out: Decision) -> _Follow | None:
        """The follow of ``gateway``'s run ``epoch``, which has reached at least ``n`` (a
        newer run starts a new follow); ``None`` for a run older than the one followed."""
        f = self._follow.get(gateway)
        if f is None or epoch > f.cursor.epoch:
            f = self._start(gateway, epoch, out)
        elif epoch < f.cursor.epoch:
            return None
        f.checked = True
        f.cursor.head_seen = max(f.cursor.head_seen, n)
        return f

    def on_entry(self, entry: OccupancyEntry, now_ms: int) -> Decision:
        """A live entry."""
        out = Decision()
        f = self._heard(entry.gateway, entry.epoch, entry.n, out)
        if f is None:
            out.apply.append(entry)  # a late entry of an older run: the book sorts it out
            return out
        c = f.cursor
        if entry.n <= c.applied:
            self.duplicates += 1
        elif entry.n == c.applied + 1:
            out.apply.append(entry)
            c.applied = entry.n
            self._drain(f, out)
        elif len(f.pending) < self.max_pending:
            f.pending[entry.n] = entry
            if f.behind_since_ms is None:
                f.behind_since_ms = now_ms - self.grace_ms  # a jump in n: recover at once
        else:  # too far behind to hold more: recovery will bring them back
            f.behind_since_ms = f.behind_since_ms or now_ms - self.grace_ms
        return out

    def on_head(self, head: JournalHead, now_ms: int) -> Decision:
        """A gateway's heartbeat."""
        out = Decision()
        f = self._heard(head.gateway, head.epoch, head.head, out)
        if f is None:  # an older run
            return out
        c = f.cursor
        if c.head_seen > c.applied:
            if f.behind_since_ms is None:
                f.behind_since_ms = now_ms
        else:
            f.behind_since_ms = None
        return out

    def recovery(self, now_ms: int) -> list[tuple[str, int, int]]:
        """The gaps to ask for now: ``(gateway, epoch, after)`` for each gateway behind its
        head (or missing entries) for at least ``grace_ms``, and for each cursor whose
        epoch has not been confirmed since it was loaded."""
        asks = []
        for g, f in self._follow.items():
            c = f.cursor
            due = f.behind_since_ms is not None and now_ms - f.behind_since_ms >= self.grace_ms
            if due or not f.checked:
                asks.append((g, c.epoch, c.applied))
        return asks

    def on_page(self, page: JournalPage, asked_epoch: int, now_ms: int) -> Decision:
        """A page of a gateway's journal, asked after the cursor of ``asked_epoch``."""
        out = Decision()
        f = self._follow.get(page.gateway)
        if f is None or page.epoch > f.cursor.epoch:
            f = self._start(page.gateway, page.epoch, out)
        elif page.epoch < f.cursor.epoch or asked_epoch != f.cursor.epoch:
            return out  # an answer about a run already replaced
        f.checked = True
        c = f.cursor
        c.head_seen = max(c.head_seen, page.head)
        entries = [e for e in page.entries if e.n > c.applied]
        self.recovered += sum(e.n not in f.pending for e in entries)  # not held already
        if not page.complete and entries:
            self.unrecoverable += max(entries[-1].n - c.applied - len(entries), 0)
        for e in entries:
            out.apply.append(e)
            c.applied = e.n
        for n in [n for n in f.pending if n <= c.applied]:
            del f.pending[n]
        if not page.more and not entries and not page.complete:
            # nothing newer for any sensor: everything up to the head is accounted for
            self.unrecoverable += max(page.head - c.applied, 0)
            c.applied = max(c.applied, page.head)
        self._drain(f, out)
        f.behind_since_ms = None if c.applied >= c.head_seen and not f.pending else now_ms
        return out

    def more_after(self, gateway: str) -> int | None:
        """Where to ask the next page from, once a page said ``more``."""
        f = self._follow.get(gateway)
        return None if f is None else f.cursor.applied

    def unreachable(self, gateway: str) -> Decision:
        """The gateway does not answer and is not alive: its gap (or a restored cursor's
        unknown tail) cannot be recovered, and it is not asked again."""
        out = Decision()
        f = self._follow.get(gateway)
        if f is None:
            return out
        if f.cursor.applied < f.cursor.head_seen or f.pending or not f.checked:
            self.unrecoverable += max(f.cursor.head_seen - f.cursor.applied, 0)
            out.doubt_gateways.append(gateway)
        # nothing more to ask it: what comes next from it (its run, or a new one) is new
        f.cursor.head_seen = f.cursor.applied
        f.pending.clear()
        f.behind_since_ms = None
        f.checked = True
        return out

    def _drain(self, f: _Follow, out: Decision) -> None:
        c = f.cursor
        while (nxt := f.pending.pop(c.applied + 1, None)) is not None:
            out.apply.append(nxt)
            c.applied = nxt.n
        if not f.pending and c.applied >= c.head_seen:
            f.behind_since_ms = None
