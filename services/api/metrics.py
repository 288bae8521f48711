"""Prometheus metrics of one API process (its own registry, served at ``/metrics``)."""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["ApiMetrics"]


class ApiMetrics:
    """Request latency, WebSocket clients and frames, bus traffic, rejects, and the parking
    service's recovery state (database backlog and outages, journal gaps)."""

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()

        def counter(name: str, doc: str, *labels: str) -> Counter:
            return Counter(f"parkwise_{name}", doc, labels, registry=r)

        def gauge(name: str, doc: str, *labels: str) -> Gauge:
            return Gauge(f"parkwise_{name}", doc, labels, registry=r)

        self.request_seconds = Histogram(
            "parkwise_api_request_seconds",
            "HTTP request latency by route template, method and status",
            ["route", "method", "status"],
            buckets=(0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5),
            registry=r,
        )
        self.ws_clients = gauge("api_ws_clients", "Connected WebSocket clients by role", "role")
        self.ws_frames_sent = counter(
            "api_ws_frames_sent_total", "Frames sent to WebSocket clients"
        )
        self.ws_frames_dropped = counter(
            "api_ws_frames_dropped_total", "Frames dropped from full client queues (oldest first)"
        )
        self.bus_in = counter(
            "api_bus_messages_in_total", "Bus publications received, by kind", "kind"
        )
        self.bus_bad = counter(
            "api_bus_messages_bad_total",
            "Bus publications received that were not valid JSON objects, by kind",
            "kind",
        )
        self.bus_queries = counter(
            "api_bus_queries_total",
            "Queries sent on the bus, by topic and outcome",
            "topic",
            "outcome",
        )
        # the parking service's recovery state, asked of it at each scrape
        self.parking_up = gauge("parking_up", "Whether the parking service answered this scrape")
        self.writer_backlog = gauge(
            "parking_db_backlog", "Database writes the parking service holds, not yet committed"
        )
        self.db_down = gauge(
            "parking_db_down", "Whether the parking service cannot reach its database right now"
        )
        self.db_outages = gauge(
            "parking_db_outages", "Database outages the parking service waited out since it started"
        )
        self.journal = gauge(
            "parking_journal_entries",
            "Occupancy journal entries since the parking service started, by outcome"
            " (recovered after a gap, unrecoverable, duplicate)",
            "outcome",
        )
        self.journal_lag = gauge(
            "parking_journal_lag",
            "Entries a gateway's journal holds that the parking service has not applied yet",
            "gateway",
        )
        self.rejects = counter(
            "api_field_rejects_total",
            "Refused field messages seen on the bus, by kind and reason",
            "kind",
            "reason",
        )

    def set_parking(self, journal: dict[str, Any] | None) -> None:
        """The parking service's ``query/state/journal`` answer (None: it did not answer)."""
        self.parking_up.set(journal is not None)
        if journal is None:
            return
        writer = journal.get("writer", {})
        self.writer_backlog.set(writer.get("backlog", 0))
        self.db_down.set(writer.get("down_s") is not None)
        self.db_outages.set(writer.get("outages", 0))
        for outcome in ("recovered", "unrecoverable", "duplicates"):
            self.journal.labels(outcome).set(journal.get(outcome, 0))
        for c in journal.get("cursors", []):
            self.journal_lag.labels(c["gateway"]).set(max(c["head_seen"] - c["applied"], 0))
