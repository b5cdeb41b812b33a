"""Prometheus metrics of one app instance (its own registry; per worker process)."""

from __future__ import annotations

from dataclasses import dataclass, field

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram


@dataclass
class Metrics:
    """The service's metrics, registered on a private registry."""

    registry: CollectorRegistry = field(default_factory=CollectorRegistry)

    def __post_init__(self) -> None:
        r = self.registry
        self.requests = Counter(
            "scourwatch_http_requests", "HTTP requests.", ["method", "route", "status"], registry=r
        )
        self.request_seconds = Histogram(
            "scourwatch_http_request_duration_seconds",
            "HTTP request duration. [s]",
            ["method", "route"],
            registry=r,
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
        )
        self.events_ingested = Counter(
            "scourwatch_events_ingested", "Events posted, by outcome.", ["outcome"], registry=r
        )
        self.events_processed = Counter(
            "scourwatch_events_processed", "Events processed by the engine.", registry=r
        )
        self.events_lost = Counter(
            "scourwatch_sequences_lost", "Sequences declared lost or refused.", registry=r
        )
        self.alarm_changes = Counter(
            "scourwatch_alarm_changes", "Alarm feed changes written.", ["kind"], registry=r
        )
        self.process_seconds = Histogram(
            "scourwatch_processing_batch_seconds",
            "Wall time of one processing transaction. [s]",
            registry=r,
        )
        self.engine_rebuilds = Counter(
            "scourwatch_engine_rebuilds", "Engine state rebuilt from the database.", registry=r
        )
        self.backlog = Gauge(
            "scourwatch_backlog_events",
            "Stored but unprocessed events per bridge (as last seen by this worker).",
            ["bridge_id"],
            registry=r,
        )
