"""Jumps in ``sequence``: an implausible one is refused at ingest, a long gap is declared lost
in one step, the status stays small, and shutdown does not wait for a long pass."""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import anyio.to_thread
import pytest
from api_support import BRIDGE, Api, make_event

from service.app import Scheduler

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"


def _event(sequence: int) -> dict[str, Any]:
    """``make_event`` with a valid ``recorded_at`` for any sequence."""
    return {**make_event(sequence), "recorded_at": "2026-01-01T06:00:00Z"}


async def _post(api: Api, sequence: int) -> Any:
    return await api.client.post(
        "/v1/bridges/b1/events", json=_event(sequence), headers=api.auth("ingest")
    )


async def test_a_sequence_far_past_the_highest_stored_is_refused(api: Api) -> None:
    """A recorder posting a timestamp as its sequence (the reviewer's case): the default
    max_sequence_gap refuses it with a 422 naming ``sequence``, and nothing is stored."""
    assert (await _post(api, 1)).status_code == 201
    before = api.stored_state()
    r = await _post(api, 1_767_247_200)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    [error] = r.json()["errors"]
    assert error["field"] == "sequence"
    assert "highest stored sequence 1" in error["message"] and "10000" in error["message"]
    assert api.stored_state() == before
    assert (await _post(api, 1 + 10_000)).status_code == 201  # the limit itself is accepted


async def test_the_gap_counts_from_zero_and_from_earlier_events_of_a_bulk(
    api_factory: Callable[..., Any],
) -> None:
    api: Api = await api_factory(max_sequence_gap=5)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    r = await _post(api, 6)  # an empty bridge: past 0
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "sequence", r.text
    assert "0 (no event is stored)" in r.json()["errors"][0]["message"]
    assert (await _post(api, 5)).status_code == 201
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk",
        json=[_event(i) for i in (9, 14, 20)],
        headers=api.auth("ingest"),
    )
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [x["status"] for x in results] == [201, 201, 422]
    assert results[2]["errors"][0]["field"] == "sequence"
    status = await api.status("b1")
    assert status["max_sequence"] == 14 and status["events_stored"] == 3


async def _post_bulk(api: Api, sequences: list[int]) -> None:
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk",
        json=[_event(i) for i in sequences],
        headers=api.auth("ingest"),
    )
    assert r.status_code == 200 and r.json()["stored"] == len(sequences), r.text


async def test_time_the_service_was_down_does_not_count_towards_the_gap_timeout(
    api_factory: Callable[..., Any],
) -> None:
    """An outage longer than the gap timeout (the bug hunt's case): events 6 … 8 were in
    flight when the service died, 9 was stored. The restarted service (a new processor) gives
    the clients still retrying the whole timeout from its start, instead of declaring the
    hole lost at its first sweep; a processor that was up all along times it out as before."""
    from service.processing import Processor

    # The timeout is generous: the restarted processor's first pass and the retries must
    # land within it also on a loaded machine (0.3 s was not, with every core busy).
    api: Api = await api_factory(gap_timeout_s=2.0)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    await _post_bulk(api, [1, 2, 3, 4, 5, 9])
    await asyncio.sleep(2.2)  # the outage: longer than the timeout since 9 arrived
    restarted = Processor(api.app.state.processor.db, gap_timeout_s=2.0)
    result = restarted.process_bridge("b1")
    assert (result.processed, result.lost) == (5, 0)  # 6 … 8 still awaited
    await _post_bulk(api, [6, 7])  # the retries land within the timeout
    await asyncio.sleep(2.2)  # 8 never comes
    result = restarted.process_bridge("b1")
    assert (result.processed, result.lost) == (3, 1), result  # 6, 7, 9 processed; 8 lost
    status = await api.status("b1")
    assert [x["sequence"] for x in status["lost_sequences"]] == [8]
    assert status["processed_through_sequence"] == 9


async def test_a_processor_that_stayed_up_times_the_gap_out(
    api_factory: Callable[..., Any],
) -> None:
    api: Api = await api_factory(gap_timeout_s=0.3)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    await _post_bulk(api, [1, 2, 3, 4, 5, 9])
    await asyncio.sleep(0.5)
    result = api.process()  # the app's processor, started before event 9 arrived
    assert (result.processed, result.lost) == (6, 3)
    # the status and the baseline's progress count the events taken in, not the sequences
    status = await api.status("b1")
    assert (status["processed_through_sequence"], status["events_processed"]) == (9, 6)
    r = await api.client.get("/v1/bridges/b1/baseline/moduli", headers=api.auth("read"))
    assert r.status_code == 409, r.text
    assert f"(6 of {BRIDGE['baseline_events']} events processed)" in r.json()["detail"], r.json()


async def test_a_long_gap_is_declared_lost_in_one_transaction(
    api_factory: Callable[..., Any], caplog: pytest.LogCaptureFixture
) -> None:
    """Every missing sequence below the next stored one is declared lost in one step (it was
    one transaction per sequence, re-reading every lost one: minutes for 10 000), and the
    engine's results after the gap carry their wire sequences."""
    api: Api = await api_factory(gap_timeout_s=0.2)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    await _post_bulk(api, [1, 2, 3, 4, 5])
    assert api.process().processed == 5
    await _post_bulk(api, list(range(1006, 1016)))  # 1000 missing: 6 … 1005
    assert api.process().processed == 0  # held back until the gap times out
    await asyncio.sleep(0.4)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="scourwatch.processing"):
        result = api.process()
    assert (result.processed, result.lost) == (10, 1000)
    skipped = [r for r in caplog.records if "skipped" in r.getMessage()]
    assert [r.getMessage() for r in skipped] == [
        "sequences 6 to 1005 of b1 skipped: gap timeout: not received within 0.2 s of a later event"
    ]
    transactions = [r for r in caplog.records if r.getMessage().startswith("processed ")]
    assert len(transactions) == 2  # the gap, then the 10 events (chunks of 25)
    status = await api.status("b1")
    assert status["processed_through_sequence"] == 1015 and status["last_error"] is None
    # the status stays small: the count, the run and the 100 most recent sequences
    reason = "gap timeout: not received within 0.2 s of a later event"
    assert status["lost_count"] == 1000
    assert status["lost_ranges"] == [{"first": 6, "last": 1005, "reason": reason}]
    assert [x["sequence"] for x in status["lost_sequences"]] == list(range(906, 1006))
    assert {x["reason"] for x in status["lost_sequences"]} == {reason}
    assert status["baseline_state"] == "established"
    assert {p["sequence"] for p in status["latest"]} == {1015}
    r = await api.client.get("/v1/bridges/b1/baseline", headers=api.auth("read"))
    assert r.json()["sequence"] == 1010  # the 10th received event, by its wire sequence


async def test_shutdown_ends_a_long_pass_between_transactions(
    api_factory: Callable[..., Any],
) -> None:
    """``Scheduler.stop`` (the server's lifespan end, on SIGTERM/SIGINT) no longer waits for
    the whole pass: it ends after the transaction in progress, and what is committed stays."""
    api: Api = await api_factory(process_chunk_events=1)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    await _post_bulk(api, list(range(1, 41)))
    processor = api.app.state.processor
    committed = threading.Event()
    count = processor._on_processed

    def on_processed(report: Any) -> None:
        count(report)
        committed.set()

    processor._on_processed = on_processed
    scheduler = Scheduler(
        processor,
        notifier=api.app.state.notifier,
        metrics=api.app.state.metrics,
        sweep_interval_s=60.0,
        enabled=True,
    )
    scheduler.kick("b1")
    assert await anyio.to_thread.run_sync(committed.wait, 60.0)  # the pass is running
    start = time.perf_counter()
    await scheduler.stop()
    assert time.perf_counter() - start < 10.0
    status = await api.status("b1")
    assert 1 <= status["processed_through_sequence"] < 40, status["processed_through_sequence"]
    assert status["last_error"] is None
    assert api.process().processed == 0  # a stopped processor starts no pass


async def test_each_chunk_reads_only_the_lost_sequences_it_has_not_seen(
    api_factory: Callable[..., Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every chunk needs the lost sequences (to number events for the engine); it used to read
    all of them each time, O(total lost) per chunk. Declared lost, a sequence never changes,
    so after the gap the processor reads only those above what it has seen: here the 1000
    lost rows are read once over the 100 events after them (5 chunks of 25), and once more
    by a new processor (a restart), whose results continue the same numbering."""
    from storage import repository

    api: Api = await api_factory(gap_timeout_s=0.2)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    await _post_bulk(api, [1, 2, 3, 4, 5])
    assert api.process().processed == 5
    await _post_bulk(api, list(range(1006, 1056)))  # 1000 missing: 6 … 1005
    await asyncio.sleep(0.4)
    rows_read: list[int] = []
    read = repository.lost_sequence_numbers

    def counting(**kwargs: Any) -> list[int]:
        out = read(**kwargs)
        rows_read.append(len(out))
        return out

    monkeypatch.setattr(repository, "lost_sequence_numbers", counting)
    result = api.process()
    assert (result.processed, result.lost) == (50, 1000)
    await _post_bulk(api, list(range(1056, 1106)))
    assert api.process().processed == 50
    assert sum(rows_read) == 1000, rows_read  # not 1000 per chunk after the gap
    assert len(rows_read) >= 5

    # a restarted processor reads them all once, then continues the engine's numbering
    from service.processing import Processor

    processor = api.app.state.processor
    fresh = Processor(processor.db, gap_timeout_s=0.2)
    rows_read.clear()
    await _post_bulk(api, list(range(1106, 1131)))
    assert fresh.process_bridge("b1").processed == 25
    assert sum(rows_read) == 1000, rows_read
    status = await api.status("b1")
    assert status["processed_through_sequence"] == 1130 and status["last_error"] is None
    assert status["lost_count"] == 1000
    assert {p["sequence"] for p in status["latest"]} == {1130}
