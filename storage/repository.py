"""Repository functions: every query the service runs, keyword-only, on a given session.

They neither commit nor open transactions; the caller owns the transaction (see
:class:`storage.db.Database`). Nothing here knows the detection engine: results arrive as
plain values.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from collections.abc import Sequence
from typing import Any

from sqlalchemy import Select, delete, func, insert, select, update
from sqlalchemy.orm import Session, defer

from storage.models import (
    Alarm,
    AlarmChange,
    ApiToken,
    Baseline,
    Bridge,
    BridgeProcessing,
    Checkpoint,
    Event,
    ExcludedEvent,
    FeedCounter,
    IndicatorPoint,
    LostSequence,
    Provenance,
)


def utcnow() -> dt.datetime:
    """The current time, timezone-aware UTC."""
    return dt.datetime.now(dt.UTC)


def as_utc(value: dt.datetime) -> dt.datetime:
    """A stored datetime in UTC: SQLite returns naive datetimes (stored as UTC), PostgreSQL
    aware ones in the session's timezone (the server's or database's ``timezone`` setting,
    not always UTC), which are converted."""
    return value.astimezone(dt.UTC) if value.tzinfo is not None else value.replace(tzinfo=dt.UTC)


# --- tokens -------------------------------------------------------------------------------


def hash_token(token: str) -> str:
    """SHA-256 (hex) of a bearer token; tokens are high-entropy, so no salt is needed."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def add_token(*, session: Session, token: str, role: str, name: str) -> ApiToken:
    """Store (the hash of) a new token."""
    row = ApiToken(token_hash=hash_token(token), role=role, name=name, created_at=utcnow())
    session.add(row)
    session.flush()
    return row


def find_token(*, session: Session, token: str) -> ApiToken | None:
    """The live token row for ``token``, or ``None``."""
    return session.scalar(
        select(ApiToken).where(
            ApiToken.token_hash == hash_token(token), ApiToken.revoked_at.is_(None)
        )
    )


def token_row(*, session: Session, token: str) -> ApiToken | None:
    """The row of ``token`` (live or revoked), or ``None``."""
    return session.scalar(select(ApiToken).where(ApiToken.token_hash == hash_token(token)))


def count_tokens(*, session: Session, include_revoked: bool = False) -> int:
    """How many live tokens exist (with ``include_revoked``: how many were ever created, the
    revoked ones too, which is what decides open loopback mode)."""
    query = select(func.count()).select_from(ApiToken)
    if not include_revoked:
        query = query.where(ApiToken.revoked_at.is_(None))
    return int(session.scalar(query) or 0)


def list_tokens(*, session: Session) -> Sequence[ApiToken]:
    """All tokens (hashes only)."""
    return session.scalars(select(ApiToken).order_by(ApiToken.id)).all()


def revoke_token(*, session: Session, token_id: int) -> bool:
    """Revoke a token by id; whether it existed."""
    result = session.execute(
        update(ApiToken)
        .where(ApiToken.id == token_id, ApiToken.revoked_at.is_(None))
        .values(revoked_at=utcnow())
    )
    return bool(result.rowcount)  # type: ignore[attr-defined]


# --- bridges ------------------------------------------------------------------------------


def get_bridge(*, session: Session, bridge_id: str) -> Bridge | None:
    """The bridge ``bridge_id`` or ``None``."""
    return session.get(Bridge, bridge_id)


def list_bridges(*, session: Session) -> Sequence[Bridge]:
    """Every bridge, by id."""
    return session.scalars(select(Bridge).order_by(Bridge.id)).all()


def put_bridge(
    *,
    session: Session,
    bridge_id: str,
    name: str,
    length_m: float,
    spans_m: list[float],
    pier_positions_m: list[float],
    baseline_events: int,
    engine_config: dict[str, Any],
    bridge_start_m: float | None = None,
) -> tuple[Bridge, bool]:
    """Create or update a bridge; returns ``(bridge, created)``.

    ``bridge_start_m`` is the known distance from the recording start to the bridge start [m]
    (``None``: estimated from the baseline).
    """
    now = utcnow()
    bridge = session.get(Bridge, bridge_id, with_for_update=True)
    created = bridge is None
    if bridge is None:
        bridge = Bridge(id=bridge_id, created_at=now)
        session.add(bridge)
    bridge.name = name
    bridge.length_m = length_m
    bridge.spans_m = list(spans_m)
    bridge.pier_positions_m = list(pier_positions_m)
    bridge.baseline_events = baseline_events
    bridge.engine_config = dict(engine_config)
    bridge.bridge_start_m = bridge_start_m
    bridge.updated_at = now
    if created:
        session.flush()
        session.add(
            BridgeProcessing(bridge_id=bridge_id, processed_through_sequence=0, updated_at=now)
        )
    session.flush()
    return bridge, created


def get_processing(
    *,
    session: Session,
    bridge_id: str,
    for_update: bool = False,
    key_share: bool = False,
    no_key_update: bool = False,
) -> BridgeProcessing | None:
    """The processing row of a bridge (PostgreSQL row locks; SQLite's ``BEGIN IMMEDIATE``
    already serialises writers): ``for_update`` for the processing commit, ``key_share``
    (``FOR KEY SHARE``) for ingest, which must not interleave with a commit that declares
    sequences lost but neither with the lease updates nor with other ingests;
    ``no_key_update`` (``FOR NO KEY UPDATE``) for a processing commit that declares no gap
    lost: it excludes other processing commits and registrations, not ingest."""
    stmt = select(BridgeProcessing).where(BridgeProcessing.bridge_id == bridge_id)
    if for_update and no_key_update:
        stmt = stmt.with_for_update(key_share=True)
    elif for_update:
        stmt = stmt.with_for_update()
    elif key_share:
        stmt = stmt.with_for_update(read=True, key_share=True)
    return session.scalar(stmt)


def try_take_lease(
    *,
    session: Session,
    bridge_id: str,
    owner: str,
    seconds: float,
    from_owner: str | None = None,
) -> bool:
    """Take (or renew) the processing lease of a bridge; an optimisation, not the guarantee.

    The lease is free, expired or already ``owner``'s; or it is held by ``from_owner`` (a
    holder the caller knows to be gone), taken only if that one still holds it."""
    now = utcnow()
    free = (
        (BridgeProcessing.lease_owner.is_(None))
        | (BridgeProcessing.lease_owner == owner)
        | (BridgeProcessing.lease_until < now)
    )
    if from_owner is not None:
        free = free | (BridgeProcessing.lease_owner == from_owner)
    result = session.execute(
        update(BridgeProcessing)
        .where(BridgeProcessing.bridge_id == bridge_id, free)
        .values(lease_owner=owner, lease_until=now + dt.timedelta(seconds=seconds))
        # not evaluated on the session's objects: SQLite gives their lease_until back naive
        .execution_options(synchronize_session=False)
    )
    return bool(result.rowcount)  # type: ignore[attr-defined]


def renew_lease(*, session: Session, bridge_id: str, owner: str, seconds: float) -> bool:
    """Extend ``owner``'s lease to ``seconds`` from now; False if the lease is not ``owner``'s
    (anymore)."""
    result = session.execute(
        update(BridgeProcessing)
        .where(BridgeProcessing.bridge_id == bridge_id, BridgeProcessing.lease_owner == owner)
        .values(lease_until=utcnow() + dt.timedelta(seconds=seconds))
        .execution_options(synchronize_session=False)
    )
    return bool(result.rowcount)  # type: ignore[attr-defined]


def release_lease(*, session: Session, bridge_id: str, owner: str) -> None:
    """Give a lease back."""
    session.execute(
        update(BridgeProcessing)
        .where(BridgeProcessing.bridge_id == bridge_id, BridgeProcessing.lease_owner == owner)
        .values(lease_owner=None, lease_until=None)
    )


# --- events -------------------------------------------------------------------------------


def find_event_by_event_id(*, session: Session, bridge_id: str, event_id: str) -> Event | None:
    """The stored event with this ``event_id`` on this bridge."""
    return session.scalar(
        select(Event).where(Event.bridge_id == bridge_id, Event.event_id == event_id)
    )


def event_metadata(*, session: Session, bridge_id: str, event_id: str) -> Event | None:
    """The stored event with this ``event_id``, without loading its samples (``accel_f32``
    is loaded only if read)."""
    return session.scalar(
        select(Event)
        .options(defer(Event.accel_f32))
        .where(Event.bridge_id == bridge_id, Event.event_id == event_id)
    )


def find_events_by_event_ids(
    *, session: Session, bridge_id: str, event_ids: Sequence[str]
) -> dict[str, tuple[int, str]]:
    """``event_id -> (sequence, content_sha256)`` for the stored ones among ``event_ids``."""
    out: dict[str, tuple[int, str]] = {}
    ids = list(event_ids)
    for i in range(0, len(ids), 500):
        rows = session.execute(
            select(Event.event_id, Event.sequence, Event.content_sha256).where(
                Event.bridge_id == bridge_id, Event.event_id.in_(ids[i : i + 500])
            )
        )
        for event_id, sequence, sha in rows:
            out[event_id] = (sequence, sha)
    return out


def find_sequences(*, session: Session, bridge_id: str, sequences: Sequence[int]) -> dict[int, str]:
    """``sequence -> event_id`` for the stored ones among ``sequences``."""
    out: dict[int, str] = {}
    seqs = list(sequences)
    for i in range(0, len(seqs), 500):
        rows = session.execute(
            select(Event.sequence, Event.event_id).where(
                Event.bridge_id == bridge_id, Event.sequence.in_(seqs[i : i + 500])
            )
        )
        out.update({int(s): str(e) for s, e in rows})
    return out


def lost_among(*, session: Session, bridge_id: str, sequences: Sequence[int]) -> set[int]:
    """The sequences among ``sequences`` that were declared lost."""
    seqs = list(sequences)
    out: set[int] = set()
    for i in range(0, len(seqs), 500):
        out |= set(
            session.scalars(
                select(LostSequence.sequence).where(
                    LostSequence.bridge_id == bridge_id,
                    LostSequence.sequence.in_(seqs[i : i + 500]),
                )
            )
        )
    return out


def add_event(
    *,
    session: Session,
    bridge_id: str,
    event_id: str,
    sequence: int,
    recorded_at: str,
    sample_rate_hz: float,
    speed_m_s: float,
    accel_f32: bytes,
    content_sha256: str,
) -> Event:
    """Store one accepted event (not flushed)."""
    row = Event(
        bridge_id=bridge_id,
        event_id=event_id,
        sequence=sequence,
        recorded_at=recorded_at,
        sample_rate_hz=sample_rate_hz,
        speed_m_s=speed_m_s,
        n_samples=len(accel_f32) // 4,
        accel_f32=accel_f32,
        content_sha256=content_sha256,
        received_at=utcnow(),
    )
    session.add(row)
    return row


def events_from(
    *, session: Session, bridge_id: str, first_sequence: int, last_sequence: int
) -> Sequence[Event]:
    """Stored events with ``first_sequence <= sequence <= last_sequence``, in order."""
    return session.scalars(
        select(Event)
        .where(
            Event.bridge_id == bridge_id,
            Event.sequence >= first_sequence,
            Event.sequence <= last_sequence,
        )
        .order_by(Event.sequence)
    ).all()


def pending_event_metadata(
    *, session: Session, bridge_id: str, after_sequence: int
) -> Sequence[Any]:
    """``(sequence, event_id, sample_rate_hz, speed_m_s, n_samples)`` of the stored events
    after ``after_sequence`` (not processed yet), in order; no samples are loaded."""
    return session.execute(
        select(
            Event.sequence, Event.event_id, Event.sample_rate_hz, Event.speed_m_s, Event.n_samples
        )
        .where(Event.bridge_id == bridge_id, Event.sequence > after_sequence)
        .order_by(Event.sequence)
    ).all()


def earliest_received_after(
    *, session: Session, bridge_id: str, sequence: int
) -> dt.datetime | None:
    """When the first event beyond ``sequence`` arrived (``None``: none has)."""
    value = session.scalar(
        select(func.min(Event.received_at)).where(
            Event.bridge_id == bridge_id, Event.sequence > sequence
        )
    )
    return as_utc(value) if value is not None else None


def count_events(*, session: Session, bridge_id: str) -> int:
    """How many events of a bridge are stored."""
    return int(
        session.scalar(select(func.count()).select_from(Event).where(Event.bridge_id == bridge_id))
        or 0
    )


def max_sequence(*, session: Session, bridge_id: str) -> int:
    """The highest stored sequence (0: none)."""
    return int(
        session.scalar(select(func.max(Event.sequence)).where(Event.bridge_id == bridge_id)) or 0
    )


def add_lost_sequence(*, session: Session, bridge_id: str, sequence: int, reason: str) -> None:
    """Record that ``sequence`` is skipped and why."""
    session.add(
        LostSequence(bridge_id=bridge_id, sequence=sequence, reason=reason, declared_at=utcnow())
    )


def add_lost_sequences(
    *, session: Session, bridge_id: str, lost: Sequence[tuple[int, str]]
) -> None:
    """Record that each ``(sequence, reason)`` of ``lost`` is skipped (one bulk insert)."""
    if not lost:
        return
    now = utcnow()
    session.execute(
        insert(LostSequence),
        [
            {"bridge_id": bridge_id, "sequence": s, "reason": reason, "declared_at": now}
            for s, reason in lost
        ],
    )


def lost_sequence_numbers(
    *, session: Session, bridge_id: str, after: int | None = None
) -> list[int]:
    """The skipped sequences of a bridge, ascending (the numbers only); with ``after``, only
    those above it."""
    query = select(LostSequence.sequence).where(LostSequence.bridge_id == bridge_id)
    if after is not None:
        query = query.where(LostSequence.sequence > after)
    return [int(s) for s in session.scalars(query.order_by(LostSequence.sequence))]


def taken_in_speeds(
    *,
    session: Session,
    bridge_id: str,
    through: int,
    limit: int,
    newest: bool,
    batch_only: bool = True,
) -> list[tuple[int, float]]:
    """``(sequence, speed_m_s)`` of the stored events at or below ``through`` that were not
    skipped (lost or refused) and, with ``batch_only``, not excluded from the batches (speed
    outside the baseline's): the ``limit`` newest (``newest``) or oldest, ascending."""
    skipped = select(LostSequence.sequence).where(LostSequence.bridge_id == bridge_id)
    left_out = select(ExcludedEvent.sequence).where(ExcludedEvent.bridge_id == bridge_id)
    order = Event.sequence.desc() if newest else Event.sequence.asc()
    where = [
        Event.bridge_id == bridge_id,
        Event.sequence <= through,
        Event.sequence.not_in(skipped),
    ]
    if batch_only:
        where.append(Event.sequence.not_in(left_out))
    rows = session.execute(
        select(Event.sequence, Event.speed_m_s).where(*where).order_by(order).limit(limit)
    ).all()
    return sorted((int(q), float(v)) for q, v in rows)


def add_excluded_events(
    *, session: Session, bridge_id: str, rows: Sequence[tuple[int, float, str]]
) -> None:
    """Record each ``(sequence, speed_m_s, reason)`` of ``rows`` as processed but left out of
    the batches (one bulk insert)."""
    if not rows:
        return
    session.execute(
        insert(ExcludedEvent),
        [
            {"bridge_id": bridge_id, "sequence": q, "speed_m_s": v, "reason": reason}
            for q, v, reason in rows
        ],
    )


def count_excluded(*, session: Session, bridge_id: str, after: int = 0) -> int:
    """How many processed events of a bridge above sequence ``after`` entered no batch."""
    return int(
        session.scalar(
            select(func.count())
            .select_from(ExcludedEvent)
            .where(ExcludedEvent.bridge_id == bridge_id, ExcludedEvent.sequence > after)
        )
        or 0
    )


def latest_excluded(*, session: Session, bridge_id: str, limit: int) -> list[ExcludedEvent]:
    """The ``limit`` highest excluded events of a bridge, ascending."""
    rows = session.scalars(
        select(ExcludedEvent)
        .where(ExcludedEvent.bridge_id == bridge_id)
        .order_by(ExcludedEvent.sequence.desc())
        .limit(limit)
    ).all()
    return list(reversed(rows))


def excluded_between(*, session: Session, bridge_id: str, first: int, last: int) -> set[int]:
    """The excluded sequences in ``[first, last]``."""
    return {
        int(q)
        for q in session.scalars(
            select(ExcludedEvent.sequence).where(
                ExcludedEvent.bridge_id == bridge_id,
                ExcludedEvent.sequence >= first,
                ExcludedEvent.sequence <= last,
            )
        )
    }


def get_excluded(*, session: Session, bridge_id: str, sequence: int) -> ExcludedEvent | None:
    return session.get(ExcludedEvent, (bridge_id, sequence))


def count_lost(*, session: Session, bridge_id: str) -> int:
    """How many sequences of a bridge were skipped."""
    return int(
        session.scalar(
            select(func.count())
            .select_from(LostSequence)
            .where(LostSequence.bridge_id == bridge_id)
        )
        or 0
    )


def latest_lost(*, session: Session, bridge_id: str, limit: int) -> list[LostSequence]:
    """The ``limit`` highest skipped sequences of a bridge, ascending."""
    rows = session.scalars(
        select(LostSequence)
        .where(LostSequence.bridge_id == bridge_id)
        .order_by(LostSequence.sequence.desc())
        .limit(limit)
    ).all()
    return list(reversed(rows))


def latest_lost_runs(*, session: Session, bridge_id: str, limit: int) -> list[tuple[int, int, str]]:
    """The ``limit`` highest runs of consecutive skipped sequences with the same reason, as
    ``(first, last, reason)``, ascending (gaps and islands: within a run of one reason,
    ``sequence - row_number`` over that reason is constant)."""
    rank = func.row_number().over(partition_by=LostSequence.reason, order_by=LostSequence.sequence)
    numbered = (
        select(
            LostSequence.sequence, LostSequence.reason, (LostSequence.sequence - rank).label("run")
        )
        .where(LostSequence.bridge_id == bridge_id)
        .subquery()
    )
    first = func.min(numbered.c.sequence)
    rows = session.execute(
        select(first, func.max(numbered.c.sequence), numbered.c.reason)
        .group_by(numbered.c.reason, numbered.c.run)
        .order_by(first.desc())
        .limit(limit)
    ).all()
    return [(int(a), int(b), str(r)) for a, b, r in reversed(rows)]


def any_event_between(*, session: Session, bridge_id: str, first: int, last: int) -> bool:
    """Whether an event with ``first <= sequence <= last`` is stored."""
    found = session.scalar(
        select(Event.sequence)
        .where(Event.bridge_id == bridge_id, Event.sequence >= first, Event.sequence <= last)
        .limit(1)
    )
    return found is not None


def next_stored_sequence(*, session: Session, bridge_id: str, after: int) -> int | None:
    """The lowest stored sequence above ``after`` (``None``: none is stored)."""
    value = session.scalar(
        select(func.min(Event.sequence)).where(Event.bridge_id == bridge_id, Event.sequence > after)
    )
    return None if value is None else int(value)


def get_lost_sequence(*, session: Session, bridge_id: str, sequence: int) -> LostSequence | None:
    """The record of a skipped sequence, if it was skipped."""
    return session.get(LostSequence, (bridge_id, sequence))


def lost_sequences(*, session: Session, bridge_id: str) -> Sequence[LostSequence]:
    """Every skipped sequence of a bridge, in order."""
    return session.scalars(
        select(LostSequence)
        .where(LostSequence.bridge_id == bridge_id)
        .order_by(LostSequence.sequence)
    ).all()


# --- provenance, results ------------------------------------------------------------------


def provenance_id(*, session: Session, data: dict[str, Any]) -> int:
    """The id of the provenance row holding ``data`` (created when new)."""
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    sha = hashlib.sha256(canonical.encode()).hexdigest()
    found = session.scalar(select(Provenance.id).where(Provenance.sha256 == sha))
    if found is not None:
        return int(found)
    row = Provenance(sha256=sha, data=json.loads(canonical))
    session.add(row)
    session.flush()
    return int(row.id)


def get_provenance(*, session: Session, provenance_id: int) -> dict[str, Any] | None:
    """The provenance data of an id."""
    row = session.get(Provenance, provenance_id)
    return None if row is None else dict(row.data)


def put_baseline(*, session: Session, baseline: Baseline) -> None:
    """Store the baseline of a bridge."""
    session.add(baseline)


def get_baseline(*, session: Session, bridge_id: str) -> Baseline | None:
    """The baseline of a bridge, if established."""
    return session.get(Baseline, bridge_id)


def baseline_end(*, session: Session, bridge_id: str) -> tuple[int, float] | None:
    """The sequence the baseline was established at and its bridge end [m from the recording
    start], or None while it is collecting (two columns: not the moduli)."""
    row = session.execute(
        select(Baseline.sequence, Baseline.bridge_end_m).where(Baseline.bridge_id == bridge_id)
    ).one_or_none()
    return None if row is None else (int(row[0]), float(row[1]))


def add_points(*, session: Session, rows: list[dict[str, Any]]) -> None:
    """Bulk-insert indicator points (dicts of :class:`IndicatorPoint` columns)."""
    if rows:
        session.execute(insert(IndicatorPoint), rows)


def indicator_series(
    *,
    session: Session,
    bridge_id: str,
    batch_size: int,
    indicator: str | None,
    chart: str | None,
    after_sequence: int,
    limit: int,
) -> Sequence[IndicatorPoint]:
    """One page of S.I. points of one batch size (optionally one indicator/chart) after a
    sequence, ordered by (sequence, indicator, chart).

    A page never splits a sequence, so that the next page can start after the page's last
    sequence: it holds at most ``limit`` points, ending at a sequence boundary, except when
    the first sequence alone has more than ``limit`` points: then it is that whole sequence.
    """

    def points(stmt: Select[IndicatorPoint]) -> Select[IndicatorPoint]:
        stmt = stmt.where(
            IndicatorPoint.bridge_id == bridge_id, IndicatorPoint.batch_size == batch_size
        )
        if indicator is not None:
            stmt = stmt.where(IndicatorPoint.indicator == indicator)
        if chart is not None:
            stmt = stmt.where(IndicatorPoint.chart == chart)
        return stmt.order_by(
            IndicatorPoint.sequence, IndicatorPoint.indicator, IndicatorPoint.chart
        )

    rows = session.scalars(
        points(select(IndicatorPoint).where(IndicatorPoint.sequence > after_sequence)).limit(
            limit + 1
        )
    ).all()
    if len(rows) <= limit or rows[limit].sequence != rows[limit - 1].sequence:
        return rows[:limit]  # the rest, or a page that ends at a sequence boundary
    last = rows[limit - 1].sequence  # split by the limit: leave it to the next page
    page = [r for r in rows[:limit] if r.sequence != last]
    if page:
        return page
    return session.scalars(
        points(select(IndicatorPoint).where(IndicatorPoint.sequence == last))
    ).all()


def all_points(*, session: Session, bridge_id: str) -> Sequence[IndicatorPoint]:
    """Every S.I. point of a bridge, ordered."""
    return session.scalars(
        select(IndicatorPoint)
        .where(IndicatorPoint.bridge_id == bridge_id)
        .order_by(
            IndicatorPoint.sequence,
            IndicatorPoint.batch_size,
            IndicatorPoint.indicator,
            IndicatorPoint.chart,
        )
    ).all()


def latest_points(*, session: Session, bridge_id: str) -> Sequence[IndicatorPoint]:
    """The newest point of every (batch size, indicator, chart) series."""
    newest = (
        select(
            IndicatorPoint.batch_size,
            IndicatorPoint.indicator,
            IndicatorPoint.chart,
            func.max(IndicatorPoint.sequence).label("seq"),
        )
        .where(IndicatorPoint.bridge_id == bridge_id)
        .group_by(IndicatorPoint.batch_size, IndicatorPoint.indicator, IndicatorPoint.chart)
        .subquery()
    )
    return session.scalars(
        select(IndicatorPoint)
        .join(
            newest,
            (IndicatorPoint.batch_size == newest.c.batch_size)
            & (IndicatorPoint.indicator == newest.c.indicator)
            & (IndicatorPoint.chart == newest.c.chart)
            & (IndicatorPoint.sequence == newest.c.seq),
        )
        .where(IndicatorPoint.bridge_id == bridge_id)
        .order_by(IndicatorPoint.batch_size, IndicatorPoint.indicator, IndicatorPoint.chart)
    ).all()


def count_points(*, session: Session, bridge_id: str) -> int:
    """How many S.I. points a bridge has."""
    return int(
        session.scalar(
            select(func.count())
            .select_from(IndicatorPoint)
            .where(IndicatorPoint.bridge_id == bridge_id)
        )
        or 0
    )


# --- alarms and the feed ------------------------------------------------------------------


def next_cursors(*, session: Session, n: int) -> int:
    """Reserve ``n`` feed cursors; returns the first.

    The counter row stays locked until the transaction ends, so cursors are handed out in
    commit order and a reader that has seen cursor ``c`` never later finds a smaller one.
    """
    counter = session.scalar(select(FeedCounter).where(FeedCounter.id == 1).with_for_update())
    if counter is None:
        counter = FeedCounter(id=1, last_cursor=0)
        session.add(counter)
        session.flush()
    first = int(counter.last_cursor) + 1
    counter.last_cursor = int(counter.last_cursor) + n
    session.flush()
    return first


def add_alarm_change(
    *,
    session: Session,
    cursor: int,
    alarm: Alarm,
    kind: str,
    sequence: int | None,
    snapshot: dict[str, Any],
) -> AlarmChange:
    """Append one change to the feed."""
    row = AlarmChange(
        cursor=cursor,
        alarm_id=alarm.id,
        bridge_id=alarm.bridge_id,
        kind=kind,
        sequence=sequence,
        at=utcnow(),
        alarm=snapshot,
    )
    session.add(row)
    return row


def find_episode(
    *,
    session: Session,
    bridge_id: str,
    batch_size: int,
    indicator: str,
    chart: str,
    raised_at_sequence: int,
    for_update: bool = False,
) -> Alarm | None:
    """The alarm of one engine episode (``for_update``: row-locked, PostgreSQL)."""
    stmt = select(Alarm).where(
        Alarm.bridge_id == bridge_id,
        Alarm.batch_size == batch_size,
        Alarm.indicator == indicator,
        Alarm.chart == chart,
        Alarm.raised_at_sequence == raised_at_sequence,
    )
    if for_update:
        stmt = stmt.with_for_update()
    return session.scalar(stmt)


def get_alarm(*, session: Session, alarm_id: int, for_update: bool = False) -> Alarm | None:
    """An alarm by id."""
    stmt = select(Alarm).where(Alarm.id == alarm_id)
    if for_update:
        stmt = stmt.with_for_update()
    return session.scalar(stmt)


def list_alarms(
    *, session: Session, bridge_id: str | None = None, open_only: bool = False
) -> Sequence[Alarm]:
    """Alarms, oldest first."""
    stmt = select(Alarm)
    if bridge_id is not None:
        stmt = stmt.where(Alarm.bridge_id == bridge_id)
    if open_only:
        stmt = stmt.where(Alarm.status != "resolved")
    return session.scalars(stmt.order_by(Alarm.id)).all()


def feed(
    *, session: Session, after: int, bridge_id: str | None, limit: int
) -> Sequence[AlarmChange]:
    """Feed entries with ``cursor > after`` in cursor order."""
    stmt = select(AlarmChange).where(AlarmChange.cursor > after)
    if bridge_id is not None:
        stmt = stmt.where(AlarmChange.bridge_id == bridge_id)
    return session.scalars(stmt.order_by(AlarmChange.cursor).limit(limit)).all()


def last_cursor(*, session: Session) -> int:
    """The highest committed cursor (0: none)."""
    return int(session.scalar(select(func.max(AlarmChange.cursor))) or 0)


# --- checkpoints --------------------------------------------------------------------------


def save_checkpoint(
    *,
    session: Session,
    bridge_id: str,
    sequence: int,
    engine_version: str,
    data: bytes,
    keep: int = 2,
) -> None:
    """Store an engine snapshot taken after ``sequence``; keep the newest ``keep``."""
    session.add(
        Checkpoint(
            bridge_id=bridge_id,
            sequence=sequence,
            engine_version=engine_version,
            data=data,
            created_at=utcnow(),
        )
    )
    session.flush()
    old = session.scalars(
        select(Checkpoint.sequence)
        .where(Checkpoint.bridge_id == bridge_id)
        .order_by(Checkpoint.sequence.desc())
        .offset(keep)
    ).all()
    if old:
        session.execute(
            delete(Checkpoint).where(
                Checkpoint.bridge_id == bridge_id, Checkpoint.sequence.in_(old)
            )
        )


def latest_checkpoint(
    *, session: Session, bridge_id: str, at_most: int, engine_version: str
) -> Checkpoint | None:
    """The newest snapshot of this engine version taken at or before ``at_most``."""
    return session.scalar(
        select(Checkpoint)
        .where(
            Checkpoint.bridge_id == bridge_id,
            Checkpoint.sequence <= at_most,
            Checkpoint.engine_version == engine_version,
        )
        .order_by(Checkpoint.sequence.desc())
        .limit(1)
    )
