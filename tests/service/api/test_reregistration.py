"""A re-registration must not strand events already accepted: new settings under which the
engine would refuse a stored, not yet processed event are refused (409) and change nothing."""

from __future__ import annotations

import pytest
from api_support import BRIDGE, Api, make_event

pytestmark = pytest.mark.anyio

SMALL = {**BRIDGE, "baseline_events": 3, "indicator": "paper"}


async def _registered_with_a_pending_event(api: Api) -> dict[str, object]:
    r = await api.client.put("/v1/bridges/c1", json=SMALL, headers=api.auth())
    assert r.status_code == 201, r.text
    # sequence 1 has not arrived: sequence 2 is stored and waits
    r = await api.client.post(
        "/v1/bridges/c1/events", json=make_event(2, bridge_id="c1"), headers=api.auth("ingest")
    )
    assert r.status_code == 201, r.text
    before: dict[str, object] = await api.status("c1")
    assert before["processed_through_sequence"] == 0 and before["events_stored"] == 1
    return before


@pytest.mark.parametrize(
    ("change", "field"),
    [
        # 400 Hz records; f_max_hz 100 Hz needs about 423 Hz
        ({"f_max_hz": 100.0}, "sample_rate_hz"),
        # 240 m records cannot hold a 240 m bridge and the margins to estimate its ends
        (
            {"spans_m": [40.0] * 6, "pier_positions_m": [40.0, 80.0, 120.0, 160.0, 200.0]},
            "accel_m_s2",
        ),
    ],
)
async def test_settings_that_would_refuse_a_stored_event_are_refused(
    api: Api, change: dict[str, object], field: str
) -> None:
    before = await _registered_with_a_pending_event(api)
    stored = api.stored_state()
    r = await api.client.put("/v1/bridges/c1", json={**SMALL, **change}, headers=api.auth())
    assert r.status_code == 409, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    detail = r.json()["detail"]
    assert "stored event 'c1-000002' (sequence 2, not processed yet)" in detail, detail
    assert f"{field}:" in detail
    # nothing changed: the registration and the stored events are as before
    assert await api.status("c1") == before
    assert api.stored_state() == stored
    # then sequence 1 arrives and both are processed under the kept settings
    r = await api.client.post(
        "/v1/bridges/c1/events", json=make_event(1, bridge_id="c1"), headers=api.auth("ingest")
    )
    assert r.status_code == 201, r.text
    api.process("c1")
    status = await api.status("c1")
    assert status["processed_through_sequence"] == 2 and status["lost_sequences"] == []


async def test_settings_that_suit_the_stored_events_are_taken(api: Api) -> None:
    await _registered_with_a_pending_event(api)
    r = await api.client.put(
        "/v1/bridges/c1", json={**SMALL, "f_max_hz": 12.0, "name": "renamed"}, headers=api.auth()
    )
    assert r.status_code == 200, r.text
    assert r.json()["name"] == "renamed" and r.json()["engine_config"]["f_max_hz"] == 12.0


async def test_a_new_bridge_start_may_not_strand_processed_baseline_events(api: Api) -> None:
    """While the baseline collects, ``bridge_start_m`` may change, and the engine then
    processes every stored event again: a change under which it would refuse one already
    processed (here: given start -> estimated start, which needs margins either side of the
    bridge that a 125 m record lacks) is a 409, and processing goes on as before."""
    bridge = {**SMALL, "bridge_start_m": 0.0}
    r = await api.client.put("/v1/bridges/c1", json=bridge, headers=api.auth())
    assert r.status_code == 201, r.text
    event = make_event(1, bridge_id="c1")
    n = int(125.0 / 30.0 * 400.0)  # 125 m at 30 m/s: enough for the given start's 120 m
    event["accel_m_s2"] = event["accel_m_s2"][:n]
    r = await api.client.post("/v1/bridges/c1/events", json=event, headers=api.auth("ingest"))
    assert r.status_code == 201, r.text
    api.process("c1")
    before = await api.status("c1")
    assert before["processed_through_sequence"] == 1 and before["last_error"] is None
    stored = api.stored_state()
    r = await api.client.put(
        "/v1/bridges/c1", json={**bridge, "bridge_start_m": None}, headers=api.auth()
    )
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert "stored event 'c1-000001' (sequence 1, processed, and to be processed again" in detail
    assert "accel_m_s2:" in detail
    assert await api.status("c1") == before
    assert api.stored_state() == stored
    # another given start suits the stored event: taken, and the baseline completes
    r = await api.client.put(
        "/v1/bridges/c1", json={**bridge, "bridge_start_m": 2.0}, headers=api.auth()
    )
    assert r.status_code == 200, r.text
    for seq in (2, 3, 4):
        r = await api.client.post(
            "/v1/bridges/c1/events",
            json=make_event(seq, bridge_id="c1"),
            headers=api.auth("ingest"),
        )
        assert r.status_code == 201, r.text
    api.process("c1")
    status = await api.status("c1")
    assert status["processed_through_sequence"] == 4 and status["last_error"] is None
    assert status["lost_sequences"] == []


async def test_an_event_racing_a_registration_is_checked_against_the_committed_one(
    api: Api,
) -> None:
    """PostgreSQL: ingest read the bridge before it waited for the registration's row lock,
    so it checked events against the registration being replaced. Events the new one refuses
    were answered 201 and then skipped as lost (51 of 95 races in the probe). Here the
    registration's transaction (the processing row FOR UPDATE, the new bridge start) is held
    open until the ingest waits for it, then committed: the event must be refused."""
    import asyncio
    import threading

    from sqlalchemy import text

    from storage import repository

    r = await api.client.put("/v1/bridges/c1", json=SMALL, headers=api.auth())
    assert r.status_code == 201, r.text
    locked, go = threading.Event(), threading.Event()

    def register_slowly() -> None:
        with api.db.write() as session:
            repository.get_processing(session=session, bridge_id="c1", for_update=True)
            bridge = repository.get_bridge(session=session, bridge_id="c1")
            assert bridge is not None
            bridge.bridge_start_m = 150.0  # the 240 m records end before the bridge does
            session.flush()
            locked.set()
            assert go.wait(30)

    registration = threading.Thread(target=register_slowly)
    registration.start()
    try:
        assert await asyncio.to_thread(locked.wait, 30)
        post = asyncio.create_task(
            api.client.post(
                "/v1/bridges/c1/events",
                json=make_event(1, bridge_id="c1"),
                headers=api.auth("ingest"),
            )
        )
        if api.db.url.startswith("postgresql"):
            # until the ingest waits for the registration's lock
            for _ in range(300):
                with api.db.read() as session:
                    waiting = session.scalar(
                        text("SELECT count(*) FROM pg_locks WHERE NOT granted")
                    )
                if waiting:
                    break
                await asyncio.sleep(0.02)
            assert waiting, "the ingest never waited for the registration"
        else:  # SQLite: BEGIN IMMEDIATE waits for the registration's transaction
            await asyncio.sleep(0.5)
        assert not post.done()
    finally:
        go.set()
        await asyncio.to_thread(registration.join, 30)
    r = await post
    assert r.status_code == 422, r.text
    assert "the bridge given at 150 m" in r.json()["errors"][0]["message"], r.text
    status = await api.status("c1")
    assert status["events_stored"] == 0 and status["bridge_start_m"] == 150.0
