"""Storage on real SQLite and real PostgreSQL: migrations, constraints, the feed order."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from storage import migrate, repository
from storage.db import open_database


def _bridge(session, bridge_id: str = "b1") -> None:
    repository.put_bridge(
        session=session,
        bridge_id=bridge_id,
        name="Six-span viaduct",
        length_m=120.0,
        spans_m=[20.0] * 6,
        pier_positions_m=[20.0, 40.0, 60.0, 80.0, 100.0],
        baseline_events=10,
        engine_config={"baseline_events": 10},
    )


def _event(session, *, event_id: str, sequence: int) -> None:
    samples = np.linspace(-1.0, 1.0, 50).astype("<f4").tobytes()
    repository.add_event(
        session=session,
        bridge_id="b1",
        event_id=event_id,
        sequence=sequence,
        recorded_at="2026-01-01T00:00:00Z",
        sample_rate_hz=400.0,
        speed_m_s=30.0,
        accel_f32=samples,
        content_sha256="0" * 64,
    )


def test_migrations_up_and_down(database_url: str) -> None:
    assert migrate.current_revision(database_url) is None
    with pytest.raises(migrate.SchemaOutOfDateError, match="db upgrade"):
        migrate.ensure_current(database_url, auto_upgrade=False)
    migrate.upgrade(database_url)
    assert migrate.current_revision(database_url) == migrate.head_revision()
    migrate.ensure_current(database_url, auto_upgrade=False)
    db = open_database(database_url)
    tables = set(inspect(db.write_engine).get_table_names())
    assert {"bridges", "events", "indicator_points", "alarms", "alarm_changes"} <= tables
    db.dispose()
    migrate.downgrade(database_url, "base")
    assert migrate.current_revision(database_url) is None
    migrate.ensure_current(database_url, auto_upgrade=True)
    assert migrate.current_revision(database_url) == migrate.head_revision()


def test_sqlite_connection_settings(sqlite_url: str) -> None:
    migrate.upgrade(sqlite_url)
    db = open_database(sqlite_url)
    with db.write_engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    db.dispose()


def test_event_uniqueness_and_raw_bytes(database_url: str) -> None:
    migrate.upgrade(database_url)
    db = open_database(database_url)
    with db.write() as s:
        _bridge(s)
        _event(s, event_id="e1", sequence=1)
    with pytest.raises(IntegrityError), db.write() as s:
        _event(s, event_id="e1", sequence=2)
    with pytest.raises(IntegrityError), db.write() as s:
        _event(s, event_id="e2", sequence=1)
    with db.read() as s:
        assert repository.count_events(session=s, bridge_id="b1") == 1
        ev = repository.find_event_by_event_id(session=s, bridge_id="b1", event_id="e1")
        assert ev is not None and ev.n_samples == 50
        np.testing.assert_array_equal(
            np.frombuffer(ev.accel_f32, "<f4"), np.linspace(-1.0, 1.0, 50).astype("<f4")
        )
    db.dispose()


def test_feed_cursors_are_consecutive(database_url: str) -> None:
    migrate.upgrade(database_url)
    db = open_database(database_url)
    with db.write() as s:
        assert repository.next_cursors(session=s, n=3) == 1
    with db.write() as s:
        assert repository.next_cursors(session=s, n=1) == 4
    db.dispose()


def test_checkpoints_keep_the_newest(database_url: str) -> None:
    migrate.upgrade(database_url)
    db = open_database(database_url)
    with db.write() as s:
        _bridge(s)
    for seq in (10, 20, 30):
        with db.write() as s:
            repository.save_checkpoint(
                session=s, bridge_id="b1", sequence=seq, engine_version="v", data=b"x" * seq
            )
    with db.read() as s:
        cp = repository.latest_checkpoint(session=s, bridge_id="b1", at_most=25, engine_version="v")
        assert cp is not None and cp.sequence == 20
        assert (
            repository.latest_checkpoint(session=s, bridge_id="b1", at_most=15, engine_version="v")
            is None
        )  # 10 was pruned
        n = s.execute(text("SELECT count(*) FROM checkpoints")).scalar()
        assert n == 2
    db.dispose()


def test_provenance_is_deduplicated(database_url: str) -> None:
    migrate.upgrade(database_url)
    db = open_database(database_url)
    with db.write() as s:
        a = repository.provenance_id(session=s, data={"engine": "1", "band_hz": [0.5, 15.0]})
        b = repository.provenance_id(session=s, data={"band_hz": [0.5, 15.0], "engine": "1"})
        c = repository.provenance_id(session=s, data={"engine": "2"})
    assert a == b != c
    db.dispose()


def test_lost_sequences_as_runs_and_the_latest(database_url: str) -> None:
    """The bridge status's compact view of the skipped sequences: runs of consecutive ones
    with the same reason, the highest few, and the count."""
    migrate.upgrade(database_url)
    db = open_database(database_url)
    try:
        with db.write() as session:
            _bridge(session)
            _bridge(session, "b2")
            lost = [(1, "a"), (2, "a"), (3, "b"), (4, "a"), (6, "a"), (7, "a"), (8, "b")]
            repository.add_lost_sequences(session=session, bridge_id="b1", lost=lost)
            repository.add_lost_sequences(session=session, bridge_id="b2", lost=[(5, "a")])
        with db.read() as session:
            runs = repository.latest_lost_runs(session=session, bridge_id="b1", limit=10)
            assert runs == [(1, 2, "a"), (3, 3, "b"), (4, 4, "a"), (6, 7, "a"), (8, 8, "b")]
            assert repository.latest_lost_runs(session=session, bridge_id="b1", limit=2) == [
                (6, 7, "a"),
                (8, 8, "b"),
            ]
            latest = repository.latest_lost(session=session, bridge_id="b1", limit=3)
            assert [(r.sequence, r.reason) for r in latest] == [(6, "a"), (7, "a"), (8, "b")]
            assert repository.count_lost(session=session, bridge_id="b1") == 7
            assert repository.lost_sequence_numbers(session=session, bridge_id="b1") == [
                1, 2, 3, 4, 6, 7, 8
            ]  # fmt: skip
    finally:
        db.dispose()


@pytest.mark.postgres
def test_times_read_back_in_utc_whatever_the_database_timezone(postgres_url: str) -> None:
    """PostgreSQL returns a timestamptz in the session's timezone: with a database set to
    America/New_York an event received at 14:22 UTC had been shown as 09:22…Z (as_utc kept
    the -05:00 datetime, and its wall clock was printed with a Z)."""
    import datetime as dt

    import psycopg

    from service.processing import _iso

    name = postgres_url.rsplit("/", 1)[1]
    dsn = "postgresql://" + postgres_url.split("://", 1)[1]
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f"ALTER DATABASE \"{name}\" SET timezone TO 'America/New_York'")
    migrate.upgrade(postgres_url)
    db = open_database(postgres_url)
    with db.write() as s:
        _bridge(s)
        _event(s, event_id="e1", sequence=1)
        s.execute(
            text("UPDATE events SET received_at = :t"),
            {"t": dt.datetime(2026, 12, 21, 14, 22, 3, 218170, tzinfo=dt.UTC)},
        )
    with db.read() as s:
        assert s.execute(text("SHOW timezone")).scalar() == "America/New_York"
        ev = repository.find_event_by_event_id(session=s, bridge_id="b1", event_id="e1")
        assert ev is not None and ev.received_at.utcoffset() == dt.timedelta(hours=-5)
        assert repository.as_utc(ev.received_at).utcoffset() == dt.timedelta(0)
        assert _iso(ev.received_at) == "2026-12-21T14:22:03.218170Z"
    db.dispose()


@pytest.mark.postgres
def test_concurrent_upgrades_of_one_postgresql_database_all_succeed(postgres_url: str) -> None:
    """Replicas that each start with `serve --upgrade` migrate one database at once: one of
    three had failed on a duplicate type ("pg_type_typname_nsp_index"); the migrations now hold
    an advisory lock, so the others wait and find the schema migrated."""
    import subprocess
    import sys

    code = f"from storage import migrate; migrate.upgrade({postgres_url!r})"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(4)
    ]
    results = [(p.wait(timeout=120), p.stderr.read() if p.stderr else "") for p in procs]
    assert [rc for rc, _ in results] == [0] * 4, [err[-400:] for _, err in results]
    assert migrate.current_revision(postgres_url) == migrate.head_revision()
