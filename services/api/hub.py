"""WebSocket fan-out: topics, bounded per-client queues, and nothing a slow client can stall.

A frame is published once to a tuple of topics; every client subscribed to any of them
gets it offered to its own queue. A batch (the positions of one tracking tick) is offered
as one frame a client, holding the items of the batch on any of that client's topics, in
order (a ``deque`` with a maximum length: when it is full, the
oldest frame is dropped and counted for that client). Offering never blocks, so the bus
consumer that publishes never waits on a socket; each client has its own sender that
drains its queue at the pace its socket takes.

Topics: ``vehicle:<id>`` (estimates of one vehicle), ``zone:<id>`` (the zone's state and its
spots' changes), ``panel:<id>`` (what the panel shows), ``vehicles`` (every estimate),
``rejects`` (refused field messages) and ``all`` (everything).
"""

from __future__ import annotations

import asyncio
import itertools
from collections import deque
from collections.abc import Iterable, Sequence

from services.api.auth import Principal

__all__ = ["Client", "Hub", "batch_frame", "topic_allowed"]


def batch_frame(kind: str, items: Sequence[str]) -> str:
    """One server frame ``{"type": kind, "data": [item, ...]}`` of items already JSON."""
    return '{"type":"' + kind + '","data":[' + ",".join(items) + "]}"


class Client:
    """One WebSocket client's subscriptions and queue."""

    _ids = itertools.count(1)

    def __init__(self, principal: Principal, queue_size: int) -> None:
        self.id = next(self._ids)
        self.principal = principal
        self.queue: deque[str] = deque(maxlen=queue_size)
        self.ready = asyncio.Event()
        self.topics: set[str] = set()
        self.dropped = 0
        self.dropped_reported = 0  # how many of them the metrics have counted
        self.offered = 0
        self.sent = 0

    def offer(self, frame: str) -> None:
        """Queue a frame; when the queue is full the oldest frame is dropped (and counted)."""
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1
        self.queue.append(frame)
        self.offered += 1
        self.ready.set()

    async def next_frames(self) -> list[str]:
        """Wait for frames; take every queued one."""
        while not self.queue:
            self.ready.clear()
            await self.ready.wait()
        frames = list(self.queue)
        self.queue.clear()
        return frames


def topic_allowed(principal: Principal, topic: str) -> bool:
    """Whether a principal may subscribe to a topic."""
    if principal.role == "operator":
        return True
    kind, _, item = topic.partition(":")
    if principal.role == "driver":
        return (kind == "vehicle" and item == principal.subject) or kind == "zone"
    return kind == "panel" and item == principal.subject


class Hub:
    """Topic -> clients, and the fan-out of frames to them."""

    def __init__(self) -> None:
        self.clients: set[Client] = set()
        self._index: dict[str, set[Client]] = {}
        self.frames_in = 0
        self.frames_offered = 0

    def add(self, client: Client) -> None:
        self.clients.add(client)

    def remove(self, client: Client) -> None:
        for topic in list(client.topics):
            self.unsubscribe(client, topic)
        self.clients.discard(client)

    def subscribe(self, client: Client, topic: str) -> None:
        client.topics.add(topic)
        self._index.setdefault(topic, set()).add(client)

    def unsubscribe(self, client: Client, topic: str) -> None:
        client.topics.discard(topic)
        members = self._index.get(topic)
        if members is not None:
            members.discard(client)
            if not members:
                del self._index[topic]

    def subscribers(self, topics: Iterable[str]) -> set[Client]:
        out: set[Client] = set()
        for t in topics:
            members = self._index.get(t)
            if members:
                out |= members
        return out

    def publish(self, topics: tuple[str, ...], frame: str) -> int:
        """Offer a frame to every client of any of ``topics``; how many got it."""
        self.frames_in += 1
        index = self._index
        if len(topics) == 1 or sum(1 for t in topics if t in index) <= 1:
            for t in topics:
                members = index.get(t)
                if members:
                    for c in members:
                        c.offer(frame)
                    self.frames_offered += len(members)
                    return len(members)
            return 0
        targets = self.subscribers(topics)
        for c in targets:
            c.offer(frame)
        self.frames_offered += len(targets)
        return len(targets)

    def publish_batch(self, kind: str, items: Sequence[tuple[tuple[str, ...], str]]) -> int:
        """Offer each client one ``batch_frame`` of the items (topics, JSON text) published
        to any of its topics, in their order; how many clients got one."""
        self.frames_in += len(items)
        per_client: dict[Client, list[str]] = {}
        for topics, item in items:
            for c in self.subscribers(topics):
                per_client.setdefault(c, []).append(item)
        for c, mine in per_client.items():
            c.offer(batch_frame(kind, mine))
        self.frames_offered += len(per_client)
        return len(per_client)

    @property
    def dropped(self) -> int:
        return sum(c.dropped for c in self.clients)
