"""Prometheus metrics of one app instance (its own registry; per worker process).

Two kinds of metric live here:

* **Counters and histograms of this worker** (``*_total``, ``*_seconds``): what this process
  received, refused, processed and served. With several workers, sum them over the workers.
* **Gauges read from the database at scrape time** (:class:`DatabaseCollector`): backlog,
  processing lag and alarms by state, per bridge. Every worker reports the same values (they
  describe the shared database), so aggregate them with ``max``, not ``sum``.

Every label takes values from a small fixed set (or the registered bridge ids); nothing a
client sends becomes a label value. See docs/operations.md for the table of metrics.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

if TYPE_CHECKING:
    from prometheus_client.metrics_core import Metric

    from storage.db import Database

logger = logging.getLogger("scourwatch.metrics")

#: ``reason`` of ``scourwatch_events_rejected_total`` (one event refused)
EVENT_REJECTION_REASONS = (
    "malformed",  # 400: not JSON
    "invalid",  # 422: a field fails the schema or the limits (see the field label)
    "event_id_conflict",  # 409: same event_id, other content
    "sequence_taken",  # 409: the sequence holds another event
    "sequence_lost",  # 409: arrived after its sequence was declared lost (too late)
    "unknown_bridge",  # 404
    "unavailable",  # 503: the database could not be used; not stored, the client retries it
    "other",  # anything else (not expected)
)
#: ``field`` of ``scourwatch_events_rejected_total`` (the first offending field of "invalid")
WIRE_FIELDS = (
    "event_id",
    "sequence",
    "recorded_at",
    "sample_rate_hz",
    "speed_m_s",
    "accel_m_s2",
    "body",
)
#: ``reason`` of ``scourwatch_ingest_requests_rejected_total`` (refused before reading events)
REQUEST_REJECTION_REASONS = {
    400: "malformed",
    401: "unauthorized",
    403: "forbidden",
    404: "unknown_bridge",
    413: "too_large",
    415: "media_type",
    422: "invalid",
}
#: ``state`` of ``scourwatch_alarms`` (the alarm's ``status``; open = firing + acknowledged)
ALARM_STATES = ("firing", "acknowledged", "resolved")
#: ``kind`` of ``scourwatch_alarm_changes_total`` (the feed's ``change``)
ALARM_CHANGE_KINDS = ("raised", "cleared", "relocated", "acknowledged", "resolved")


def field_label(field_path: str | None) -> str:
    """A bounded ``field`` label: ``"accel_m_s2[17]"`` -> ``"accel_m_s2"``; unknown -> other."""
    if not field_path:
        return "body"
    base = field_path.split("[", 1)[0].split(".", 1)[0]
    return base if base in WIRE_FIELDS else "other"


@dataclass(frozen=True)
class BridgeGauges:
    """What :func:`read_bridge_gauges` finds for one bridge."""

    backlog_events: int
    lag_s: float
    alarms: dict[str, int]


def read_bridge_gauges(db: Database) -> dict[str, BridgeGauges]:
    """Backlog, lag and alarm counts per bridge, from three grouped queries.

    The backlog counts stored events beyond the bridge's ``processed_through_sequence`` (a
    missing sequence is not counted: it is not stored). The lag is the age of the oldest of
    them by receipt time (0 when there is none). [events], [s]
    """
    from sqlalchemy import func, select

    from storage import repository
    from storage.models import Alarm, Bridge, BridgeProcessing, Event

    with db.read() as session:
        bridge_ids = list(session.scalars(select(Bridge.id).order_by(Bridge.id)))
        pending = session.execute(
            select(Event.bridge_id, func.count(), func.min(Event.received_at))
            .join(BridgeProcessing, BridgeProcessing.bridge_id == Event.bridge_id)
            .where(Event.sequence > BridgeProcessing.processed_through_sequence)
            .group_by(Event.bridge_id)
        ).all()
        alarm_rows = session.execute(
            select(Alarm.bridge_id, Alarm.status, func.count()).group_by(
                Alarm.bridge_id, Alarm.status
            )
        ).all()
    now = repository.utcnow()
    out = {b: BridgeGauges(0, 0.0, dict.fromkeys(ALARM_STATES, 0)) for b in bridge_ids}
    for bridge_id, n, oldest in pending:
        if bridge_id not in out:
            continue
        lag = max(0.0, (now - repository.as_utc(oldest)).total_seconds()) if oldest else 0.0
        out[bridge_id] = BridgeGauges(int(n), lag, out[bridge_id].alarms)
    for bridge_id, status, n in alarm_rows:
        if bridge_id in out and status in ALARM_STATES:
            out[bridge_id].alarms[status] = int(n)
    return out


class DatabaseCollector(Collector):
    """Per-bridge gauges computed from the database on every scrape (same in every worker)."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def describe(self) -> list[Metric]:
        """No description up front: a registry would otherwise query the database at once."""
        return []

    def collect(self) -> Iterator[Metric]:
        """Query the database; on failure, log and report ``scourwatch_database_up 0``."""
        up = GaugeMetricFamily(
            "scourwatch_database_up", "1 if the last scrape could read the database, else 0."
        )
        try:
            gauges = read_bridge_gauges(self.db)
        except Exception as exc:
            logger.warning("metrics: database unreadable (%s)", type(exc).__name__)
            up.add_metric([], 0.0)
            yield up
            return
        up.add_metric([], 1.0)
        yield up
        backlog = GaugeMetricFamily(
            "scourwatch_backlog_events",
            "Stored events not processed yet, per bridge (sequence beyond "
            "processed_through_sequence; a missing sequence is not counted). [events]",
            labels=["bridge_id"],
        )
        lag = GaugeMetricFamily(
            "scourwatch_processing_lag_seconds",
            "Age of the oldest stored but unprocessed event of a bridge, by receipt time; "
            "0 when the bridge is caught up. [s]",
            labels=["bridge_id"],
        )
        alarms = GaugeMetricFamily(
            "scourwatch_alarms",
            "Alarms per bridge by state (firing, acknowledged, resolved; open = firing + "
            "acknowledged).",
            labels=["bridge_id", "state"],
        )
        for bridge_id, g in gauges.items():
            backlog.add_metric([bridge_id], float(g.backlog_events))
            lag.add_metric([bridge_id], g.lag_s)
            for state in ALARM_STATES:
                alarms.add_metric([bridge_id, state], float(g.alarms[state]))
        yield backlog
        yield lag
        yield alarms


@dataclass
class Metrics:
    """The service's metrics, registered on a private registry."""

    registry: CollectorRegistry = field(default_factory=CollectorRegistry)

    def __post_init__(self) -> None:
        r = self.registry
        self._db_collector: DatabaseCollector | None = None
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
        self.events_received = Counter(
            "scourwatch_events_received",
            "Events read from ingest requests (one per single POST, one per bulk element), "
            "whatever became of them: accepted + rejected.",
            registry=r,
        )
        self.events_accepted = Counter(
            "scourwatch_events_accepted",
            "Events accepted: result=stored (new, 201) or duplicate (exact repeat, 200).",
            ["result"],
            registry=r,
        )
        self.events_rejected = Counter(
            "scourwatch_events_rejected",
            "Events refused one by one, by reason; field: the first offending field of an "
            "invalid event (else empty).",
            ["reason", "field"],
            registry=r,
        )
        self.requests_rejected = Counter(
            "scourwatch_ingest_requests_rejected",
            "Ingest requests refused as a whole before their events were read "
            "(route: event or bulk).",
            ["route", "reason"],
            registry=r,
        )
        for result in ("stored", "duplicate"):
            self.events_accepted.labels(result=result)
        self.events_processed = Counter(
            "scourwatch_events_processed", "Events processed by the engine.", registry=r
        )
        self.events_excluded = Counter(
            "scourwatch_events_excluded",
            "Events processed but left out of the batches: their train ran outside the "
            "baseline's speeds.",
            registry=r,
        )
        self.events_lost = Counter(
            "scourwatch_sequences_lost", "Sequences declared lost or refused.", registry=r
        )
        self.alarm_changes = Counter(
            "scourwatch_alarm_changes",
            "Alarm feed changes written by this worker, by kind.",
            ["kind"],
            registry=r,
        )
        for kind in ALARM_CHANGE_KINDS:
            self.alarm_changes.labels(kind=kind)
        self.process_seconds = Histogram(
            "scourwatch_processing_batch_seconds",
            "Wall time of one processing pass over a bridge. [s]",
            registry=r,
        )
        self.event_delay_seconds = Histogram(
            "scourwatch_event_processing_delay_seconds",
            "Time from an event's receipt (commit of its POST) to the commit of its "
            "processing. [s]",
            registry=r,
            buckets=(0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 900, 3600),
        )
        self.engine_rebuilds = Counter(
            "scourwatch_engine_rebuilds", "Engine state rebuilt from the database.", registry=r
        )

    # --- ingest ---------------------------------------------------------------------------

    def event_accepted(self, *, duplicate: bool) -> None:
        """One event received and accepted (stored, or an exact duplicate)."""
        self.events_received.inc()
        self.events_accepted.labels(result="duplicate" if duplicate else "stored").inc()

    def event_rejected(self, *, reason: str, field_path: str | None = None, n: int = 1) -> None:
        """``n`` events received and refused for ``reason`` (one of EVENT_REJECTION_REASONS)."""
        if reason not in EVENT_REJECTION_REASONS:
            reason = "other"
        label = field_label(field_path) if reason == "invalid" else ""
        self.events_received.inc(n)
        self.events_rejected.labels(reason=reason, field=label).inc(n)

    def request_rejected(self, *, route: str, status: int) -> None:
        """An ingest request refused with ``status`` before its events were read."""
        reason = REQUEST_REJECTION_REASONS.get(status, "other")
        self.requests_rejected.labels(route=route, reason=reason).inc()

    # --- database gauges ------------------------------------------------------------------

    def watch_database(self, db: Database) -> None:
        """Report the per-bridge gauges of ``db`` on every scrape."""
        self.unwatch_database()
        self._db_collector = DatabaseCollector(db)
        self.registry.register(self._db_collector)

    def unwatch_database(self) -> None:
        """Stop reporting the database gauges (at shutdown)."""
        if self._db_collector is not None:
            self.registry.unregister(self._db_collector)
            self._db_collector = None
