"""Migration 0003 (table ``excluded_events``; engine 1.2's ``out_of_range_speeds``) on real
SQLite and real PostgreSQL. A database at 0002 keeps every row through the upgrade; a bridge
with results past its baseline keeps the engine it was analysed with ("include"), one still
collecting takes the new default; the downgrade drops the table and the setting, and is
refused while a bridge has results computed with "exclude"."""

from __future__ import annotations

import pytest
import sqlalchemy as sa

from storage import migrate, repository
from storage.db import make_engine, open_database
from tests.storage.test_migration_0002 import BRIDGE_ROW, BRIDGES, NOW, PROCESSING, _fill_0001


def _tables(url: str) -> list[str]:
    engine = make_engine(url, write=False)
    try:
        with engine.connect() as conn:
            return sorted(sa.inspect(conn).get_table_names())
    finally:
        engine.dispose()


def _configs(url: str) -> dict[str, dict[str, object]]:
    engine = make_engine(url, write=False)
    try:
        with engine.connect() as conn:
            return {
                str(i): dict(c)
                for i, c in conn.execute(sa.select(BRIDGES.c.id, BRIDGES.c.engine_config))
            }
    finally:
        engine.dispose()


def _add_analysed_bridge(
    url: str, bridge_id: str, processed: int = 20, lost: tuple[int, ...] = (), **config: object
) -> None:
    """A bridge with a 10-event baseline, processed through sequence ``processed`` (default
    20: past its baseline), ``lost`` skipped."""
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            row = {**BRIDGE_ROW, "id": bridge_id}
            row["engine_config"] = {**BRIDGE_ROW["engine_config"], **config}  # type: ignore[dict-item]
            conn.execute(sa.insert(BRIDGES).values(**row))
            conn.execute(
                sa.insert(PROCESSING).values(
                    bridge_id=bridge_id, processed_through_sequence=processed, updated_at=NOW
                )
            )
            for q in lost:
                conn.execute(
                    sa.text(
                        "INSERT INTO lost_sequences (bridge_id, sequence, reason, declared_at) "
                        "VALUES (:b, :q, 'gap timeout', :t)"
                    ),
                    {"b": bridge_id, "q": q, "t": NOW},
                )
    finally:
        engine.dispose()


def test_upgrade_keeps_analysed_bridges_on_their_engine_and_the_downgrade_undoes_it(
    database_url: str,
) -> None:
    migrate.upgrade(database_url, "0001")
    _fill_0001(database_url)  # b1: 1 of its 10 baseline events processed
    migrate.upgrade(database_url, "0002")
    _add_analysed_bridge(database_url, "b2")
    before = _configs(database_url)
    assert "excluded_events" not in _tables(database_url)

    migrate.upgrade(database_url)
    assert migrate.current_revision(database_url) == migrate.head_revision() == "0003"
    assert "excluded_events" in _tables(database_url)
    after = _configs(database_url)
    assert after["b1"] == before["b1"]  # still collecting: the new default
    assert after["b2"] == {**before["b2"], "out_of_range_speeds": "include"}
    db = open_database(database_url)
    try:
        with db.write() as session:
            repository.add_excluded_events(
                session=session, bridge_id="b1", rows=[(1, 24.5, "slower than every baseline")]
            )
        with db.read() as session:
            assert repository.count_excluded(session=session, bridge_id="b1") == 1
            assert repository.count_excluded(session=session, bridge_id="b1", after=1) == 0
            [row] = repository.latest_excluded(session=session, bridge_id="b1", limit=5)
            assert (row.sequence, row.speed_m_s) == (1, 24.5)
    finally:
        db.dispose()

    # nothing analysed with "exclude": the downgrade goes ahead and restores the 0002 configs
    assert migrate.downgrade_losses(database_url, "0002") == []
    migrate.downgrade(database_url, "0002")
    assert migrate.current_revision(database_url) == "0002"
    assert "excluded_events" not in _tables(database_url)
    assert _configs(database_url) == before


def test_a_downgrade_is_refused_while_results_were_computed_with_exclude(
    database_url: str,
) -> None:
    migrate.upgrade(database_url)
    _add_analysed_bridge(database_url, "b3")  # registered under 0003: the default, exclude
    _add_analysed_bridge(database_url, "b4", out_of_range_speeds="exclude")
    _add_analysed_bridge(database_url, "b5", out_of_range_speeds="include")
    with pytest.raises(migrate.DataLossError, match=r"'exclude' of 2 bridge\(s\) \(b3, b4\)"):
        migrate.downgrade(database_url, "0002")
    assert migrate.current_revision(database_url) == "0003"
    migrate.downgrade(database_url, "0002", discard_data=True)
    assert migrate.current_revision(database_url) == "0002"
    assert all("out_of_range_speeds" not in c for c in _configs(database_url).values())


def test_a_bridge_counts_as_analysed_once_its_baseline_events_are_all_processed(
    database_url: str,
) -> None:
    """Its results exist from the event that completes the baseline on; lost sequences are no
    baseline events."""
    migrate.upgrade(database_url, "0002")
    _add_analysed_bridge(database_url, "exactly", processed=10)
    _add_analysed_bridge(database_url, "short", processed=9)
    _add_analysed_bridge(database_url, "gaps", processed=12, lost=(3, 4, 5))
    _add_analysed_bridge(database_url, "gaps-done", processed=13, lost=(3, 4, 5))
    migrate.upgrade(database_url)
    configs = _configs(database_url)
    assert configs["exactly"].get("out_of_range_speeds") == "include"
    assert configs["gaps-done"].get("out_of_range_speeds") == "include"
    assert "out_of_range_speeds" not in configs["short"]
    assert "out_of_range_speeds" not in configs["gaps"]
    # the downgrade check counts the same way: "short" and "gaps" (the new default) lose nothing
    assert migrate.downgrade_losses(database_url, "0002") == []


def test_a_downgrade_is_refused_while_a_collecting_bridge_chose_include(database_url: str) -> None:
    """0002 holds no out_of_range_speeds, and the upgrade back gives a bridge still collecting
    its baseline the default "exclude": an explicit "include" on such a bridge would be lost
    silently by a downgrade and upgrade (it had been), so the downgrade names it; the same
    choice on an analysed bridge comes back with the upgrade and loses nothing."""
    migrate.upgrade(database_url)
    _add_analysed_bridge(database_url, "new", processed=3, out_of_range_speeds="include")
    _add_analysed_bridge(database_url, "new-default", processed=3)
    _add_analysed_bridge(database_url, "done", out_of_range_speeds="include")
    assert migrate.downgrade_losses(database_url, "0002") == [
        "the out_of_range_speeds 'include' registered for 1 bridge(s) (new) still collecting "
        "their baseline: revision 0002 cannot hold it, and an upgrade back gives them the "
        "default 'exclude'"
    ]
    with pytest.raises(migrate.DataLossError, match=r"'include' registered for 1 bridge"):
        migrate.downgrade(database_url, "0002")
    assert migrate.current_revision(database_url) == "0003"
    assert _configs(database_url)["new"]["out_of_range_speeds"] == "include"
    # told to discard: the round trip gives "new" the default and keeps "done" on "include"
    migrate.downgrade(database_url, "0002", discard_data=True)
    migrate.upgrade(database_url)
    configs = _configs(database_url)
    assert "out_of_range_speeds" not in configs["new"]
    assert configs["done"]["out_of_range_speeds"] == "include"
