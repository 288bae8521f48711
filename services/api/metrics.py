"""Prometheus metrics of one API process (its own registry, served at ``/metrics``)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["ApiMetrics"]


class ApiMetrics:
    """Request latency, WebSocket clients and frames, bus traffic, rejects."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.request_seconds = Histogram(
            "parkwise_api_request_seconds",
            "HTTP request latency by route template, method and status",
            ["route", "method", "status"],
            buckets=(0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5),
            registry=r,
        )
        self.ws_clients = Gauge(
            "parkwise_api_ws_clients", "Connected WebSocket clients by role", ["role"], registry=r
        )
        self.ws_frames_sent = Counter(
            "parkwise_api_ws_frames_sent_total", "Frames sent to WebSocket clients", registry=r
        )
        self.ws_frames_dropped = Counter(
            "parkwise_api_ws_frames_dropped_total",
            "Frames dropped from full client queues (oldest first)",
            registry=r,
        )
        self.bus_in = Counter(
            "parkwise_api_bus_messages_in_total",
            "Bus publications received, by kind",
            ["kind"],
            registry=r,
        )
        self.bus_bad = Counter(
            "parkwise_api_bus_messages_bad_total",
            "Bus publications received that were not valid JSON objects, by kind",
            ["kind"],
            registry=r,
        )
        self.bus_queries = Counter(
            "parkwise_api_bus_queries_total",
            "Queries sent on the bus, by topic and outcome",
            ["topic", "outcome"],
            registry=r,
        )
        self.rejects = Counter(
            "parkwise_api_field_rejects_total",
            "Refused field messages seen on the bus, by kind and reason",
            ["kind", "reason"],
            registry=r,
        )
