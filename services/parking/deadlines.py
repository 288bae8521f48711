"""Deadlines in a heap of ``(time_ms, ...)`` tuples: taking out those that are due."""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from typing import Any, TypeVar

__all__ = ["pop_due"]

E = TypeVar("E", bound=tuple[Any, ...])


def pop_due(heap: list[E], now_ms: int) -> Iterator[E]:
    """Pop the entries whose time is at or before ``now_ms``, earliest first."""
    while heap and heap[0][0] <= now_ms:
        yield heapq.heappop(heap)
