"""The vehicles parking knows of: each one's latest track estimate, and a sampled history.

An estimate is kept as received (bytes) and parsed in full only when it is used, or when it
is sampled into the history (one point per ``interval_ms`` and vehicle); a vehicle not
heard for ``max_age_ms`` is forgotten.
"""

from __future__ import annotations

from collections import Counter

import orjson

from shared.contracts import ContractError, TrackEstimate, confidence_radius_m, decode
from shared.replies import HistoryPoint

__all__ = ["VehicleBook"]


class VehicleBook:
    """Latest estimates by vehicle, and the history points sampled since the last take."""

    def __init__(self, counters: Counter[str], *, interval_ms: int, max_age_ms: int) -> None:
        self.counters = counters
        self.interval_ms = interval_ms
        self.max_age_ms = max_age_ms
        self.latest_raw: dict[str, tuple[int, bytes]] = {}  # vehicle -> (ts_ms, estimate)
        self._sampled_ms: dict[str, int] = {}
        self._history: list[HistoryPoint] = []

    def __len__(self) -> int:
        return len(self.latest_raw)

    @property
    def ids(self) -> tuple[str, ...]:
        """The vehicles kept, in the order first heard."""
        return tuple(self.latest_raw)

    def offer(self, payload: bytes) -> None:
        """Keep a vehicle's estimate if it is its newest; sample it into the history when due."""
        try:
            head = orjson.loads(payload)
            vehicle, ts_ms = head["vehicle"], head["ts_ms"]
        except (orjson.JSONDecodeError, KeyError, TypeError):
            self.counters["bad_track"] += 1
            return
        if not isinstance(vehicle, str) or not isinstance(ts_ms, int):
            self.counters["bad_track"] += 1
            return
        old = self.latest_raw.get(vehicle)
        if old is not None and ts_ms < old[0]:
            return
        last = self._sampled_ms.get(vehicle)
        sample = last is None or ts_ms - last >= self.interval_ms or ts_ms < last
        if sample or old is None:
            try:
                est = decode(TrackEstimate, payload)
            except ContractError:
                self.counters["bad_track"] += 1
                return
            if est.vehicle != vehicle:
                self.counters["bad_track"] += 1
                return
        self.latest_raw[vehicle] = (ts_ms, payload)
        if sample:
            self._sampled_ms[vehicle] = ts_ms
            self._history.append(
                HistoryPoint(
                    vehicle=est.vehicle,
                    ts_ms=est.ts_ms,
                    lat=est.lat,
                    lon=est.lon,
                    x_m=est.x_m,
                    y_m=est.y_m,
                    speed_mps=est.speed_mps,
                    heading_deg=est.heading_deg,
                    radius_m=confidence_radius_m(est.cov_xy_m2),
                    status=est.status,
                    road=est.road,
                )
            )

    def latest(self, vehicle: str) -> TrackEstimate | None:
        """A vehicle's latest estimate, validated; None if none (or it does not validate)."""
        entry = self.latest_raw.get(vehicle)
        if entry is None:
            return None
        try:
            return decode(TrackEstimate, entry[1])
        except ContractError:
            self.counters["bad_track"] += 1
            del self.latest_raw[vehicle]
            return None

    def take_history(self) -> list[HistoryPoint]:
        """The points sampled since the last take (the caller writes them)."""
        points, self._history = self._history, []
        return points

    def expire(self, now_ms: int) -> None:
        """Forget the vehicles not heard for ``max_age_ms``."""
        stale = [v for v, e in self.latest_raw.items() if now_ms - e[0] > self.max_age_ms]
        for v in stale:
            del self.latest_raw[v]
