"""The two clocks of the platform: wall time for what is stamped on messages, monotonic time
for timers, both in integer milliseconds."""

from __future__ import annotations

import time

__all__ = ["monotonic_ms", "wall_ms"]


def wall_ms() -> int:
    """Milliseconds since the Unix epoch (UTC): the clock reports and estimates carry."""
    return time.time_ns() // 1_000_000


def monotonic_ms() -> int:
    """Monotonic milliseconds: timers and timeouts, never compared with a report's clock."""
    return time.monotonic_ns() // 1_000_000
