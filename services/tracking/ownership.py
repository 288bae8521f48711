"""Shard ownership through liveliness: at most one owner per shard, and a standby behind it.

Every instance that wants a shard declares a *candidate* token
``alive/tracking-candidate/shard-<k>/<start_ms>-<nonce>-<instance>`` and watches the
candidates of the shard and its *owner* token ``alive/tracking/shard-<k>`` (the token the
rest of the platform already watches). Ranked by ``(start_ms, instance, nonce)`` (the
random nonce separates two instances of the same name started in the same millisecond),
an instance claims the shard when

1. it has watched for ``settle_ms`` since it declared its candidate token, so it has seen
   the candidates that were there before it (Zenoh delivers them as the watch's history);
2. it ranks first among the live candidates;
3. no owner token is alive (the previous owner has gone, or has let go).

It then declares the owner token and only then publishes estimates. Zenoh withdraws the
tokens of a process that dies (a kill -9 closes its connection at once; a silent network
partition takes the transport lease), so the next candidate claims as soon as it sees the
owner token go, and the earlier start always wins: a standby started after the owner stays
behind it, and an instance restarted after a crash joins as the last.

Two instances started together both see each other's candidate within the settle time
and agree on the same first. If their views still differ (a declaration slower than
``settle_ms``, or clocks skewed between machines so that a newcomer ranks first), the
owner that finds a better-ranked candidate steps down: it hands its last snapshot over and
withdraws its owner token, and the other claims only once that token is gone. So estimates
of a shard come from one instance at a time, except while two claims cross within one
declaration's propagation delay.

This module decides only; the service declares the tokens and acts (``Claim.decide``).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["Candidate", "Claim", "Decision"]

Decision = Literal["claim", "release"] | None


@dataclass(frozen=True, order=True)
class Candidate:
    """One instance's candidacy; candidates compare by rank (the lowest owns)."""

    start_ms: int
    instance: str
    nonce: str = field(default_factory=lambda: secrets.token_hex(4))

    def __post_init__(self) -> None:
        if self.start_ms < 0 or not self.instance or not self.nonce.isalnum():
            raise ValueError(f"bad candidate {self!r}")

    @property
    def chunk(self) -> str:
        """The last chunk of its token's key: ``<start_ms>-<nonce>-<instance>``."""
        return f"{self.start_ms}-{self.nonce}-{self.instance}"

    @classmethod
    def parse(cls, chunk: str) -> Candidate:
        """The candidate a key chunk names; ``ValueError`` if it names none."""
        start, nonce, instance = chunk.split("-", 2)
        if not start.isdigit():
            raise ValueError(f"not a candidate: {chunk!r}")
        return cls(int(start), instance, nonce)


@dataclass
class Claim:
    """One instance's view of one shard: the live candidates and the owner token."""

    me: Candidate
    declared_ms: int
    settle_ms: int = 500
    others: set[Candidate] = field(default_factory=set)
    owner_alive: bool = False  # the owner token (this instance's own included)
    owning: bool = False

    def candidate(self, who: Candidate, alive: bool) -> None:
        """A candidate token appeared or went away."""
        if who == self.me:
            return
        if alive:
            self.others.add(who)
        else:
            self.others.discard(who)

    def owner(self, alive: bool) -> None:
        """The owner token appeared or went away."""
        self.owner_alive = alive

    @property
    def first(self) -> bool:
        """Whether this instance ranks first among the live candidates."""
        return all(self.me < other for other in self.others)

    def settled(self, now_ms: int) -> bool:
        """Whether it has watched long enough to know the candidates before it."""
        return now_ms - self.declared_ms >= self.settle_ms

    def decide(self, now_ms: int) -> Decision:
        """``claim`` the shard, ``release`` it, or nothing to do (the module doc's rules)."""
        if self.owning:
            return None if self.first else "release"
        if self.settled(now_ms) and self.first and not self.owner_alive:
            return "claim"
        return None

    def claimed(self) -> None:
        """The instance now owns the shard (its owner token is declared)."""
        self.owning = True
        self.owner_alive = True

    def released(self) -> None:
        """The instance let the shard go (its owner token is withdrawn)."""
        self.owning = False
