"""SQLAlchemy 2 typed models of the monitoring service's database.

Raw signals are stored once, compactly (float32 little-endian bytes), and never altered after
they are accepted. Every derived result (baseline, S.I. points, alarms) points at a
:class:`Provenance` row that records how it was made (engine version, wavelet, band, batch
sizes, ...).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

#: Auto-incrementing 64-bit key that SQLite also treats as its ROWID.
BigId = BigInteger().with_variant(Integer(), "sqlite")


class Base(DeclarativeBase):
    """Declarative base of every scourwatch table."""

    type_annotation_map = {  # noqa: RUF012
        dict[str, Any]: JSON,
        list[Any]: JSON,
        dt.datetime: DateTime(timezone=True),
        bytes: LargeBinary,
    }


class Bridge(Base):
    """A monitored bridge and the engine settings its results are computed with."""

    __tablename__ = "bridges"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    length_m: Mapped[float] = mapped_column(Float)
    spans_m: Mapped[list[Any]] = mapped_column(JSON)
    pier_positions_m: Mapped[list[Any]] = mapped_column(JSON)
    baseline_events: Mapped[int] = mapped_column(Integer)
    #: known distance from the recording start to the bridge start [m] (e.g. from the position
    #: of the recording trigger); NULL: the engine estimates the bridge ends from the baseline
    bridge_start_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    #: keyword arguments of ``EngineConfig`` (JSON scalars and lists)
    engine_config: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime]
    updated_at: Mapped[dt.datetime]


class BridgeProcessing(Base):
    """Processing state of one bridge; its row is the lock that serialises processing."""

    __tablename__ = "bridge_processing"

    bridge_id: Mapped[str] = mapped_column(
        String(64), ForeignKey("bridges.id", ondelete="CASCADE"), primary_key=True
    )
    processed_through_sequence: Mapped[int] = mapped_column(Integer, default=0)
    baseline_sequence: Mapped[int | None] = mapped_column(Integer, nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(String(80), nullable=True)
    lease_until: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    updated_at: Mapped[dt.datetime]


class Event(Base):
    """One accepted train crossing, exactly as received (samples as float32 bytes)."""

    __tablename__ = "events"
    __table_args__ = (
        UniqueConstraint("bridge_id", "event_id", name="uq_events_bridge_event_id"),
        UniqueConstraint("bridge_id", "sequence", name="uq_events_bridge_sequence"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    bridge_id: Mapped[str] = mapped_column(String(64), ForeignKey("bridges.id", ondelete="CASCADE"))
    event_id: Mapped[str] = mapped_column(String(128))
    sequence: Mapped[int] = mapped_column(Integer)
    recorded_at: Mapped[str] = mapped_column(String(40))
    sample_rate_hz: Mapped[float] = mapped_column(Float)
    speed_m_s: Mapped[float] = mapped_column(Float)
    n_samples: Mapped[int] = mapped_column(Integer)
    #: little-endian float32 samples [m/s²]
    accel_f32: Mapped[bytes] = mapped_column(LargeBinary)
    #: SHA-256 (hex) of the canonical received content, for the idempotency check
    content_sha256: Mapped[str] = mapped_column(String(64))
    received_at: Mapped[dt.datetime]


class LostSequence(Base):
    """A sequence number given up on (gap timeout) or refused by the engine; skipped."""

    __tablename__ = "lost_sequences"

    bridge_id: Mapped[str] = mapped_column(
        String(64), ForeignKey("bridges.id", ondelete="CASCADE"), primary_key=True
    )
    sequence: Mapped[int] = mapped_column(Integer, primary_key=True)
    reason: Mapped[str] = mapped_column(Text)
    declared_at: Mapped[dt.datetime]


class ExcludedEvent(Base):
    """A processed event after the baseline that entered no batch: its train ran slower or
    faster than every baseline train (the engine's ``out_of_range_speeds`` "exclude")."""

    __tablename__ = "excluded_events"

    bridge_id: Mapped[str] = mapped_column(
        String(64), ForeignKey("bridges.id", ondelete="CASCADE"), primary_key=True
    )
    sequence: Mapped[int] = mapped_column(Integer, primary_key=True)
    speed_m_s: Mapped[float] = mapped_column(Float)
    reason: Mapped[str] = mapped_column(Text)


class Provenance(Base):
    """How a derived result was made: engine version, wavelet, band, batch sizes, ..."""

    __tablename__ = "provenances"

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    data: Mapped[dict[str, Any]] = mapped_column(JSON)


class Baseline(Base):
    """The healthy baseline of a bridge: estimated ends, mean moduli and control limits."""

    __tablename__ = "baselines"

    bridge_id: Mapped[str] = mapped_column(
        String(64), ForeignKey("bridges.id", ondelete="CASCADE"), primary_key=True
    )
    sequence: Mapped[int] = mapped_column(Integer)
    bridge_start_m: Mapped[float] = mapped_column(Float)
    bridge_end_m: Mapped[float] = mapped_column(Float)
    n_frequencies: Mapped[int] = mapped_column(Integer)
    n_positions: Mapped[int] = mapped_column(Integer)
    #: float64 little-endian, shape (n_frequencies,) [Hz]
    frequencies_hz: Mapped[bytes] = mapped_column(LargeBinary)
    #: float64 little-endian, shape (n_positions,) [m]
    positions_m: Mapped[bytes] = mapped_column(LargeBinary)
    #: float64 little-endian, shape (n_frequencies, n_positions) [m/s²]
    mean_moduli: Mapped[bytes] = mapped_column(LargeBinary)
    #: [{"batch_size", "indicator", "chart", "limit"}, ...]
    limits: Mapped[list[Any]] = mapped_column(JSON)
    provenance_id: Mapped[int] = mapped_column(ForeignKey("provenances.id"))
    created_at: Mapped[dt.datetime]


class IndicatorPoint(Base):
    """One S.I. value of one moving batch after one event."""

    __tablename__ = "indicator_points"
    __table_args__ = (
        UniqueConstraint(
            "bridge_id", "batch_size", "indicator", "chart", "sequence", name="uq_points_series"
        ),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    bridge_id: Mapped[str] = mapped_column(String(64), ForeignKey("bridges.id", ondelete="CASCADE"))
    sequence: Mapped[int] = mapped_column(Integer)
    batch_size: Mapped[int] = mapped_column(Integer)
    indicator: Mapped[str] = mapped_column(String(32))
    chart: Mapped[str] = mapped_column(String(32))
    si: Mapped[float] = mapped_column(Float)
    location_m: Mapped[float] = mapped_column(Float)
    limit: Mapped[float | None] = mapped_column(Float, nullable=True)
    provenance_id: Mapped[int] = mapped_column(ForeignKey("provenances.id"))


class Alarm(Base):
    """A control-chart alarm; open until a person resolves it (scour does not heal)."""

    __tablename__ = "alarms"
    __table_args__ = (
        UniqueConstraint(
            "bridge_id",
            "batch_size",
            "indicator",
            "chart",
            "raised_at_sequence",
            name="uq_alarms_episode",
        ),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    bridge_id: Mapped[str] = mapped_column(String(64), ForeignKey("bridges.id", ondelete="CASCADE"))
    fingerprint: Mapped[str] = mapped_column(String(64), index=True)
    batch_size: Mapped[int] = mapped_column(Integer)
    indicator: Mapped[str] = mapped_column(String(32))
    chart: Mapped[str] = mapped_column(String(32))
    raised_at_sequence: Mapped[int] = mapped_column(Integer)
    #: "firing" | "acknowledged" | "resolved"
    status: Mapped[str] = mapped_column(String(16))
    #: "active" (out of control) | "cleared" (the engine saw it back in control)
    engine_state: Mapped[str] = mapped_column(String(16))
    cleared_at_sequence: Mapped[int | None] = mapped_column(Integer, nullable=True)
    starts_at: Mapped[str] = mapped_column(String(40))
    ends_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    si: Mapped[float] = mapped_column(Float)
    limit: Mapped[float] = mapped_column(Float)
    location_m: Mapped[float] = mapped_column(Float)
    nearest_pier_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    annotations: Mapped[dict[str, Any]] = mapped_column(JSON)
    acknowledged_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    acknowledged_by: Mapped[str | None] = mapped_column(String(200), nullable=True)
    resolved_by: Mapped[str | None] = mapped_column(String(200), nullable=True)
    provenance_id: Mapped[int] = mapped_column(ForeignKey("provenances.id"))


class AlarmChange(Base):
    """The alarm feed: one row per change, in strict cursor order (commit order)."""

    __tablename__ = "alarm_changes"
    __table_args__ = (Index("ix_alarm_changes_bridge_cursor", "bridge_id", "cursor"),)

    cursor: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    alarm_id: Mapped[int] = mapped_column(ForeignKey("alarms.id", ondelete="CASCADE"))
    bridge_id: Mapped[str] = mapped_column(String(64))
    #: "raised" | "cleared" | "acknowledged" | "resolved"
    kind: Mapped[str] = mapped_column(String(16))
    sequence: Mapped[int | None] = mapped_column(Integer, nullable=True)
    at: Mapped[dt.datetime]
    #: the alarm as it was right after this change
    alarm: Mapped[dict[str, Any]] = mapped_column(JSON)


class FeedCounter(Base):
    """Single-row counter whose row lock orders feed cursors by commit."""

    __tablename__ = "feed_counter"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    last_cursor: Mapped[int] = mapped_column(BigInteger, default=0)


class Checkpoint(Base):
    """An engine snapshot after ``sequence`` (``Engine.snapshot()`` bytes)."""

    __tablename__ = "checkpoints"

    bridge_id: Mapped[str] = mapped_column(
        String(64), ForeignKey("bridges.id", ondelete="CASCADE"), primary_key=True
    )
    sequence: Mapped[int] = mapped_column(Integer, primary_key=True)
    engine_version: Mapped[str] = mapped_column(String(64))
    data: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[dt.datetime]


#: the longest token name stored [characters] (the column's length, as in migration 0001)
TOKEN_NAME_CHARS = 200


class ApiToken(Base):
    """A bearer token, stored as its SHA-256 only."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    name: Mapped[str] = mapped_column(String(TOKEN_NAME_CHARS))
    created_at: Mapped[dt.datetime]
    revoked_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
