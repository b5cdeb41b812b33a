"""Migration 0002 (``bridges.bridge_start_m``) on real SQLite and real PostgreSQL: a database
created at 0001 with data keeps every row through the upgrade (the new column reads NULL) and
through the downgrade."""

from __future__ import annotations

import datetime as dt

import pytest
import sqlalchemy as sa

from storage import migrate
from storage.db import make_engine, open_database
from storage.models import Bridge

NOW = dt.datetime(2026, 1, 1, 6, 0, tzinfo=dt.UTC)
#: the 0001 tables as they were (Core tables, so the test does not use today's models)
BRIDGES = sa.table(
    "bridges",
    sa.column("id", sa.String),
    sa.column("name", sa.String),
    sa.column("length_m", sa.Float),
    sa.column("spans_m", sa.JSON),
    sa.column("pier_positions_m", sa.JSON),
    sa.column("baseline_events", sa.Integer),
    sa.column("engine_config", sa.JSON),
    sa.column("created_at", sa.DateTime(timezone=True)),
    sa.column("updated_at", sa.DateTime(timezone=True)),
)
PROCESSING = sa.table(
    "bridge_processing",
    sa.column("bridge_id", sa.String),
    sa.column("processed_through_sequence", sa.Integer),
    sa.column("updated_at", sa.DateTime(timezone=True)),
)
EVENTS = sa.table(
    "events",
    sa.column("bridge_id", sa.String),
    sa.column("event_id", sa.String),
    sa.column("sequence", sa.Integer),
    sa.column("recorded_at", sa.String),
    sa.column("sample_rate_hz", sa.Float),
    sa.column("speed_m_s", sa.Float),
    sa.column("n_samples", sa.Integer),
    sa.column("accel_f32", sa.LargeBinary),
    sa.column("content_sha256", sa.String),
    sa.column("received_at", sa.DateTime(timezone=True)),
)
BRIDGE_ROW = {
    "id": "b1",
    "name": "Six-span viaduct",
    "length_m": 120.0,
    "spans_m": [20.0] * 6,
    "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0],
    "baseline_events": 10,
    "engine_config": {"baseline_events": 10, "batch_sizes": [5, 10]},
    "created_at": NOW,
    "updated_at": NOW,
}


def _fill_0001(url: str) -> None:
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(sa.insert(BRIDGES).values(**BRIDGE_ROW))
            conn.execute(
                sa.insert(PROCESSING).values(
                    bridge_id="b1", processed_through_sequence=1, updated_at=NOW
                )
            )
            conn.execute(
                sa.insert(EVENTS).values(
                    bridge_id="b1",
                    event_id="b1-000001",
                    sequence=1,
                    recorded_at="2026-01-01T06:00:00Z",
                    sample_rate_hz=400.0,
                    speed_m_s=30.0,
                    n_samples=2,
                    accel_f32=b"\x00\x00\x80\x3f\x00\x00\x00\x40",
                    content_sha256="0" * 64,
                    received_at=NOW,
                )
            )
    finally:
        engine.dispose()


def _rows(url: str) -> tuple[list[dict[str, object]], int, int, list[str]]:
    engine = make_engine(url, write=False)
    try:
        with engine.connect() as conn:
            bridges = [dict(r._mapping) for r in conn.execute(sa.text("SELECT * FROM bridges"))]
            n_events = conn.execute(sa.text("SELECT count(*) FROM events")).scalar_one()
            n_proc = conn.execute(sa.text("SELECT count(*) FROM bridge_processing")).scalar_one()
            columns = [c["name"] for c in sa.inspect(conn).get_columns("bridges")]
            conn.rollback()
    finally:
        engine.dispose()
    return bridges, int(n_events), int(n_proc), columns


def test_upgrade_from_0001_keeps_rows_and_adds_a_null_bridge_start(database_url: str) -> None:
    migrate.upgrade(database_url, "0001")
    assert migrate.current_revision(database_url) == "0001"
    _fill_0001(database_url)
    before, _, _, columns = _rows(database_url)
    assert "bridge_start_m" not in columns

    migrate.upgrade(database_url, "0002")
    assert migrate.current_revision(database_url) == "0002"
    after, n_events, n_proc, columns = _rows(database_url)
    assert "bridge_start_m" in columns
    assert (n_events, n_proc) == (1, 1)
    [row] = after
    assert row.pop("bridge_start_m") is None
    assert row == before[0]
    # the ORM reads the old row as "estimated" and can give it a start
    db = open_database(database_url)
    try:
        with db.write() as session:
            bridge = session.get(Bridge, "b1")
            assert bridge is not None and bridge.bridge_start_m is None
            assert bridge.engine_config == BRIDGE_ROW["engine_config"]
            bridge.bridge_start_m = 61.5
        with db.read() as session:
            bridge = session.get(Bridge, "b1")
            assert bridge is not None and bridge.bridge_start_m == 61.5
    finally:
        db.dispose()

    # back: the given start would be lost, so the downgrade is refused and changes nothing
    # (also spelt -1), unless told to discard it
    for target in ("0001", "-1"):
        with pytest.raises(migrate.DataLossError, match=r"bridge_start_m of 1 bridge\(s\) \(b1\)"):
            migrate.downgrade(database_url, target)
    assert migrate.current_revision(database_url) == "0002"
    assert _rows(database_url)[0][0]["bridge_start_m"] == 61.5
    # and back: the column goes, the bridge, its processing row and its event stay
    migrate.downgrade(database_url, "0001", discard_data=True)
    assert migrate.current_revision(database_url) == "0001"
    again, n_events, n_proc, columns = _rows(database_url)
    assert "bridge_start_m" not in columns
    assert (len(again), n_events, n_proc) == (1, 1, 1)


def test_a_downgrade_without_given_starts_loses_nothing_and_goes_ahead(database_url: str) -> None:
    """Bridges that estimate their ends (NULL start) lose nothing when the column goes."""
    migrate.upgrade(database_url, "0001")
    _fill_0001(database_url)
    migrate.upgrade(database_url, "0002")
    assert migrate.downgrade_losses(database_url, "0001") == []
    migrate.downgrade(database_url, "0001")
    assert migrate.current_revision(database_url) == "0001"
    assert _rows(database_url)[1] == 1


def test_a_downgrade_to_base_with_data_is_refused_unless_discarded(database_url: str) -> None:
    """``base`` drops every table: with rows in them it is refused (nothing changed) and names
    what it would delete; ``discard_data`` goes ahead. An empty schema goes down freely
    (tests/storage/test_storage.py)."""
    migrate.upgrade(database_url, "0001")
    _fill_0001(database_url)
    migrate.upgrade(database_url, "0002")
    for target in ("base", "-2"):
        with pytest.raises(migrate.DataLossError, match="every table, with 1 bridges, 1 events"):
            migrate.downgrade(database_url, target)
    assert migrate.current_revision(database_url) == "0002"
    assert _rows(database_url)[1] == 1
    migrate.downgrade(database_url, "base", discard_data=True)
    assert migrate.current_revision(database_url) is None
