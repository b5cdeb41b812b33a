"""Durability under concurrency: an event acknowledged with 201 is never skipped or lost."""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable
from typing import Any

import pytest
from api_support import BRIDGE, Api, make_event, scrape, value
from sqlalchemy import select

from service.api import ingest
from service.processing import Processor
from service.schemas import WireEvent
from storage import repository
from storage.models import IndicatorPoint

pytestmark = pytest.mark.anyio


def _finished_or_waiting_for_a_lock(api: Api, thread: threading.Thread) -> None:
    """Return when ``thread`` has ended or (PostgreSQL) another session waits for a row lock;
    on SQLite, where a blocked writer cannot be seen, after 0.5 s."""
    import time

    from sqlalchemy import text

    deadline = time.monotonic() + (20.0 if api.db.is_postgresql else 0.5)
    while thread.is_alive() and time.monotonic() < deadline:
        if api.db.is_postgresql:
            with api.db.read() as session:
                waiting = session.scalar(
                    text(
                        "SELECT count(*) FROM pg_stat_activity WHERE datname = "
                        "current_database() AND wait_event_type = 'Lock'"
                    )
                )
            if waiting:
                return
        thread.join(0.05)


async def test_an_event_stored_while_its_gap_times_out_is_processed_not_lost(
    api_factory: Callable[..., Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The processor decides a gap has timed out from one read and writes the lost sequences
    in a later transaction. An event of the gap stored (201) in between used to be declared
    lost all the same: acknowledged, stored, and never processed. The processor now re-checks
    under its lock and discards its decision; the next pass processes the event."""
    api: Api = await api_factory(gap_timeout_s=0.0)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    for s in (1, 3):
        r = await api.client.post(
            "/v1/bridges/b1/events", json=make_event(s), headers=api.auth("ingest")
        )
        assert r.status_code == 201, r.text
    stored: list[Any] = []
    engine_for = Processor._engine_for

    def late_arrival(self: Processor, bridge: Any, start: int, lost: list[int]) -> Any:
        if start == 1 and not stored:  # the gap's decision is made: sequence 2 arrives now
            item = WireEvent.model_validate(make_event(2))
            stored.extend(
                ingest.store(api.db, bridge_id="b1", items=[item], settings=api.app.state.settings)
            )
        return engine_for(self, bridge, start, lost)

    monkeypatch.setattr(Processor, "_engine_for", late_arrival)
    await asyncio.sleep(0.01)
    api.process()
    api.process()
    assert [o.status for o in stored] == [201]
    r = await api.client.get("/v1/bridges/b1/events/b1-000002", headers=api.auth("read"))
    assert r.status_code == 200, r.text
    assert r.json()["processing"] == "processed", r.json()
    status = await api.status("b1")
    assert status["lost_count"] == 0
    assert status["processed_through_sequence"] == 3


async def test_an_event_committed_beside_its_gap_timing_out_is_processed_not_lost(
    api_factory: Callable[..., Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same race with both transactions open at once: ingest has stored sequence 2 but not
    committed yet while the processor writes the gap below 3 as lost. On PostgreSQL the
    processor did not wait for the ingest (it saw no event 2, committed the gap, and the
    ingest then committed and answered 201); ingest now holds the processing row
    (``FOR KEY SHARE``), so the processor's commit waits, sees the event and discards."""
    api: Api = await api_factory(gap_timeout_s=3600.0)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    for s in (1, 3):
        r = await api.client.post(
            "/v1/bridges/b1/events", json=make_event(s), headers=api.auth("ingest")
        )
        assert r.status_code == 201, r.text
    assert api.process().processed == 1  # 2 is missing: 3 waits
    api.app.state.processor.gap_timeout_s = 0.0  # now the gap times out
    inside, release = threading.Event(), threading.Event()
    add_event = repository.add_event

    def slow_add_event(**kwargs: Any) -> Any:
        row = add_event(**kwargs)
        inside.set()
        release.wait(10.0)  # the transaction stays open (uncommitted) meanwhile
        return row

    monkeypatch.setattr(repository, "add_event", slow_add_event)
    stored: list[Any] = []
    settings = api.app.state.settings
    item = WireEvent.model_validate(make_event(2))
    ingesting = threading.Thread(
        target=lambda: stored.extend(
            ingest.store(api.db, bridge_id="b1", items=[item], settings=settings)
        )
    )
    ingesting.start()
    assert inside.wait(10.0)
    processing = threading.Thread(target=api.process)
    processing.start()
    _finished_or_waiting_for_a_lock(api, processing)  # it may write the gap now (must not)
    release.set()
    ingesting.join(10.0)
    processing.join(10.0)
    assert [o.status for o in stored] == [201]
    api.process()
    r = await api.client.get("/v1/bridges/b1/events/b1-000002", headers=api.auth("read"))
    assert r.json()["processing"] == "processed", r.json()
    status = await api.status("b1")
    assert (status["lost_count"], status["processed_through_sequence"]) == (0, 3)


async def test_a_re_registration_beside_a_processing_commit_cannot_change_settings_in_use(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Settings are fixed once events are processed. The registration read the processing
    row without a lock: on PostgreSQL a processing commit between that read and the
    registration's commit left results of the old settings stored and the bridge registered
    with new ones (200). Now one of the two waits: the registration is refused (409), or it
    commits first and the processor discards its work and runs under the new settings."""
    small = {**BRIDGE, "baseline_events": 3, "indicator": "paper", "batch_sizes": [2, 3]}
    r = await api.client.put("/v1/bridges/c1", json=small, headers=api.auth())
    assert r.status_code == 201, r.text
    await api.post_events("c1", range(1, 9))
    put_bridge = repository.put_bridge
    processing = threading.Thread(target=api.process, args=("c1",))

    def processing_meanwhile(**kwargs: Any) -> Any:
        processing.start()
        # it may commit now (it must not: the check above would be stale)
        _finished_or_waiting_for_a_lock(api, processing)
        return put_bridge(**kwargs)

    monkeypatch.setattr(repository, "put_bridge", processing_meanwhile)
    r = await api.client.put(
        "/v1/bridges/c1", json={**small, "batch_sizes": [2]}, headers=api.auth()
    )
    monkeypatch.setattr(repository, "put_bridge", put_bridge)
    processing.join(10.0)
    api.process("c1")
    status = await api.status("c1")
    with api.db.read() as session:
        sizes = set(session.scalars(select(IndicatorPoint.batch_size).distinct()))
    if r.status_code == 200:  # registered before any processing: its settings only
        assert status["engine_config"]["batch_sizes"] == [2] and sizes == {2}, (
            status["engine_config"]["batch_sizes"],
            sizes,
        )
    else:
        assert r.status_code == 409, r.text
        assert status["engine_config"]["batch_sizes"] == [2, 3] and sizes == {2, 3}, sizes
    assert status["processed_through_sequence"] == 8


@pytest.mark.parametrize(
    "reason", ["database or disk is full", "attempt to write a readonly database"]
)
async def test_an_unusable_database_is_a_503_to_retry_and_keeps_what_is_stored(
    api: Api, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, reason: str
) -> None:
    """A database that cannot be used (full disk, read-only file, unreachable server: the
    driver's OperationalError) was an 'unexpected server error' 500; it is a 503 problem
    with Retry-After, and nothing stored before is lost: once the database is back, the
    client's retry stores the event."""
    import sqlite3

    from sqlalchemy.exc import OperationalError

    await api.post_events("b1", range(1, 3))
    add_event = repository.add_event

    def unusable(**kwargs: Any) -> Any:
        raise OperationalError("INSERT INTO events …", {}, sqlite3.OperationalError(reason))

    monkeypatch.setattr(repository, "add_event", unusable)
    headers = api.auth("ingest")
    r = await api.client.post("/v1/bridges/b1/events", json=make_event(3), headers=headers)
    assert r.status_code == 503, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.headers["retry-after"] == "5"
    assert r.json()["type"].endswith("/database-unavailable")
    assert "retry" in r.json()["detail"]
    with caplog.at_level(logging.INFO, logger="scourwatch.ingest"):
        r = await api.client.post(
            "/v1/bridges/b1/events:bulk", json=[make_event(3), make_event(4)], headers=headers
        )
    assert r.status_code == 503, r.text
    # the events were not refused but not stored: counted apart from refusals (an alert on
    # refusals had fired on a database blip), and the log says the status answered
    samples = await scrape(api)
    assert value(samples, "scourwatch_events_rejected_total", reason="unavailable", field="") == 3
    assert value(samples, "scourwatch_events_rejected_total", reason="other", field="") == 0
    logged = [r for r in caplog.records if r.getMessage() in ("event refused", "bulk refused")]
    assert [getattr(r, "status", None) for r in logged] == [503]
    monkeypatch.setattr(repository, "add_event", add_event)
    r = await api.client.post("/v1/bridges/b1/events", json=make_event(3), headers=headers)
    assert r.status_code == 201, r.text
    status = await api.status("b1")
    assert (status["events_stored"], status["max_sequence"]) == (3, 3)


async def test_a_read_only_postgresql_is_a_503_and_the_retry_is_stored(api: Api) -> None:
    """The same with a real PostgreSQL turned read-only (as a hot standby after a fail-over
    is): the write is refused by the server, 503, and stored once it is writable again."""
    if not api.db.is_postgresql:
        pytest.skip("PostgreSQL only")
    from sqlalchemy import text

    name = api.db.write_engine.url.database

    def read_only(on: bool) -> None:
        with api.db.write_engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            value = "on" if on else "off"
            conn.execute(text("SET default_transaction_read_only = off"))  # this session
            conn.execute(
                text(f'ALTER DATABASE "{name}" SET default_transaction_read_only = {value}')
            )
        api.db.dispose()  # new connections take the setting

    await api.post_events("b1", range(1, 3))
    headers = api.auth("ingest")
    read_only(True)
    try:
        r = await api.client.post("/v1/bridges/b1/events", json=make_event(3), headers=headers)
        assert r.status_code == 503, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
    finally:
        read_only(False)
    r = await api.client.post("/v1/bridges/b1/events", json=make_event(3), headers=headers)
    assert r.status_code == 201, r.text
    assert (await api.status("b1"))["events_stored"] == 3


async def test_the_same_event_posted_twice_at_once_is_stored_once_and_a_duplicate(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A client retry after a timeout can arrive while the first attempt commits. On
    PostgreSQL an exact duplicate committed between ingest's look-up by event_id and its
    look-up by sequence was refused as 409 'sequence … already holds event <the same id>'
    (observed once in 80 concurrent pairs): the client was told its stored event was refused.
    It is a duplicate (200)."""
    if api.db.is_sqlite:
        pytest.skip("SQLite serialises ingest transactions (BEGIN IMMEDIATE)")
    settings = api.app.state.settings
    item = WireEvent.model_validate(make_event(1))
    first: list[Any] = []
    started = threading.Event()

    def meanwhile() -> None:
        if started.is_set():
            return
        started.set()
        # the other attempt stores and commits now, between this one's two look-ups
        other = threading.Thread(
            target=lambda: first.extend(
                ingest.store(api.db, bridge_id="b1", items=[item], settings=settings)
            )
        )
        other.start()
        other.join(10.0)

    for name in ("find_events_by_event_ids", "find_sequences"):
        look_up = getattr(repository, name)

        def hooked(*, _look_up: Any = look_up, **kwargs: Any) -> Any:
            out = _look_up(**kwargs)
            meanwhile()
            return out

        monkeypatch.setattr(repository, name, hooked)
    [outcome] = ingest.store(api.db, bridge_id="b1", items=[item], settings=settings)
    assert [o.status for o in first] == [201]
    assert (outcome.status, outcome.error) == (200, None), outcome.error
    assert (await api.status("b1"))["events_stored"] == 1


async def test_an_ack_beside_a_processing_commit_neither_deadlocks_nor_loses_its_comment(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An engineer acknowledges an alarm while processing clears it (and moves it to the
    episode's robust location). Processing took the feed counter before it touched the alarm
    row, ack the alarm row before the counter: on PostgreSQL the two deadlocked and the
    server aborted the ack (observed: DeadlockDetected, the alarm stayed 'firing', the
    comment gone). Processing had also read the alarm without a lock, so an ack committed
    between its read and its write lost its comment to the annotations written back. The
    processor now locks each alarm row as it reads it, and the feed counter last."""
    from service import processing
    from service.api import alarms

    events = [make_event(i, scour=0.3 if 20 < i <= 30 else 0.0) for i in range(1, 61)]
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk", json=events[:30], headers=api.auth("ingest")
    )
    assert r.status_code == 200, r.text
    api.process()
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk", json=events[30:], headers=api.auth("ingest")
    )
    assert r.status_code == 200, r.text
    acked: list[int] = []
    failures: list[BaseException] = []
    locate = processing._locate

    def ack(alarm_id: int) -> None:
        try:
            alarms._act(api.db, alarm_id, "acknowledged", "diver", "pier 40 inspected")
        except Exception as exc:
            failures.append(exc)

    def ack_meanwhile(alarm: Any, *args: Any) -> None:
        if not acked:  # the alarm is read and about to move: the ack comes now
            acked.append(int(alarm.id))
            acking = threading.Thread(target=ack, args=(int(alarm.id),))
            acking.start()
            _finished_or_waiting_for_a_lock(api, acking)  # it may commit now (before this)
        locate(alarm, *args)

    monkeypatch.setattr(processing, "_locate", ack_meanwhile)
    api.process()
    await asyncio.sleep(0.2)
    assert acked and not failures, failures
    r = await api.client.get(f"/v1/alarms/{acked[0]}", headers=api.auth("read"))
    doc = r.json()
    assert doc["status"] == "acknowledged" and doc["acknowledged_by"] == "diver", doc
    assert doc["annotations"].get("acknowledged_comment") == "pier 40 inspected", doc


async def test_two_registrations_creating_one_bridge_at_once_both_succeed(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A deploy script run on two hosts registers a new bridge twice at once. On PostgreSQL
    the second insert of the bridge failed on its primary key: a 500 (observed in 30 of 30
    concurrent pairs). The registration that lost the race is now an update (200)."""
    from sqlalchemy.orm import Session

    from service.api import bridges
    from storage.models import Bridge

    other: list[Any] = []
    add = Session.add

    def created_meanwhile(self: Session, instance: object, *args: Any) -> None:
        # this registration found no bridge and is about to insert it: the other one
        # inserts and commits it now
        if isinstance(instance, Bridge) and not other:
            body = bridges.BridgeIn.model_validate(BRIDGE)
            settings = api.app.state.settings
            first = threading.Thread(
                target=lambda: other.append(bridges._put_bridge(api.db, "n1", body, settings))
            )
            other.append(first)
            first.start()
            _finished_or_waiting_for_a_lock(api, first)
        add(self, instance, *args)

    monkeypatch.setattr(Session, "add", created_meanwhile)
    r = await api.client.put("/v1/bridges/n1", json=BRIDGE, headers=api.auth())
    other[0].join(10.0)
    assert r.status_code in (200, 201), r.text
    assert sorted([r.status_code == 201, other[1][1]]) == [False, True]  # one created it
    assert (await api.status("n1"))["name"] == BRIDGE["name"]


async def test_ingest_does_not_wait_for_a_processing_commit_that_declares_nothing_lost(
    api_factory: Callable[..., Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ingest holds the processing row FOR KEY SHARE, so that no gap is declared lost beside
    it; every processing commit took the row FOR UPDATE, so on PostgreSQL every ingest waited
    for every processing commit (a checkpoint's 15 MB included): single-event ingest at 50
    events/s went from p50 53 ms to 2.4 s in `make bench`. A commit that declares no gap lost
    now takes FOR NO KEY UPDATE, which excludes other processing commits and registrations
    but not ingest."""
    api: Api = await api_factory(gap_timeout_s=3600.0)
    if not api.db.is_postgresql:
        pytest.skip("SQLite serialises every writer")
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    await api.post_events("b1", range(1, 4))
    inside, release = threading.Event(), threading.Event()
    add_points = repository.add_points

    def slow_add_points(**kwargs: Any) -> Any:
        out = add_points(**kwargs)
        inside.set()
        release.wait(20.0)  # the processing commit stays open, holding its row lock
        return out

    monkeypatch.setattr(repository, "add_points", slow_add_points)
    processing = threading.Thread(target=api.process)
    processing.start()
    try:
        assert inside.wait(20.0)
        stored: list[Any] = []
        settings = api.app.state.settings
        item = WireEvent.model_validate(make_event(4))
        ingesting = threading.Thread(
            target=lambda: stored.extend(
                ingest.store(api.db, bridge_id="b1", items=[item], settings=settings)
            )
        )
        ingesting.start()
        ingesting.join(5.0)
        assert not ingesting.is_alive(), "ingest waited for the processing commit"
        assert processing.is_alive()  # still holding its lock
        assert [o.status for o in stored] == [201]
    finally:
        release.set()
        processing.join(20.0)
    monkeypatch.setattr(repository, "add_points", add_points)
    api.process()
    status = await api.status("b1")
    assert (status["processed_through_sequence"], status["lost_count"]) == (4, 0)
