"""``GET /metrics``: exact counts of received, accepted and refused events by reason, the
backlog and processing lag per bridge, and alarms by state, as the service goes along."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable
from typing import Any

import anyio.to_thread
import pytest
from api_support import BRIDGE, Api, make_event, scrape, total, value
from sqlalchemy import select

from storage import repository
from storage.models import Event

pytestmark = pytest.mark.anyio


async def _process(api: Api) -> Any:
    return await anyio.to_thread.run_sync(api.process)


@pytest.fixture
async def small(api_factory: Callable[..., Any]) -> Api:
    a: Api = await api_factory(max_bulk_events=5)
    r = await a.client.put("/v1/bridges/b1", json=BRIDGE, headers=a.auth())
    assert r.status_code == 201, r.text
    return a


async def test_ingest_outcomes_backlog_and_lag(small: Api) -> None:
    api = small
    ingest = api.auth("ingest")
    before = await scrape(api)
    assert value(before, "scourwatch_events_received_total") == 0
    assert value(before, "scourwatch_backlog_events", bridge_id="b1") == 0
    assert value(before, "scourwatch_processing_lag_seconds", bridge_id="b1") == 0
    assert value(before, "scourwatch_database_up") == 1

    post = api.client.post
    one = make_event(1)
    assert (await post("/v1/bridges/b1/events", json=one, headers=ingest)).status_code == 201
    assert (await post("/v1/bridges/b1/events", json=one, headers=ingest)).status_code == 200
    other_content = {**one, "speed_m_s": 31.0}
    r = await post("/v1/bridges/b1/events", json=other_content, headers=ingest)
    assert r.status_code == 409
    taken = {**make_event(1), "event_id": "b1-other"}
    assert (await post("/v1/bridges/b1/events", json=taken, headers=ingest)).status_code == 409
    too_fast = {**make_event(9), "speed_m_s": 999.0}
    assert (await post("/v1/bridges/b1/events", json=too_fast, headers=ingest)).status_code == 422
    r = await post(
        "/v1/bridges/b1/events",
        content=b'{"event_id": ',
        headers={**ingest, "Content-Type": "application/json"},
    )
    assert r.status_code == 400
    # refused before the event is read: counted per request, not per event
    assert (await post("/v1/bridges/b1/events", json=make_event(2))).status_code == 401
    r = await post("/v1/bridges/b1/events", json=make_event(2), headers=api.auth("read"))
    assert r.status_code == 403
    r = await post(
        "/v1/bridges/b1/events",
        content=json.dumps(make_event(2)).encode(),
        headers={**ingest, "Content-Type": "text/plain"},
    )
    assert r.status_code == 415
    six = [make_event(i) for i in range(2, 8)]
    assert (await post("/v1/bridges/b1/events:bulk", json=six, headers=ingest)).status_code == 413
    r = await post("/v1/bridges/b1/events:bulk", json={"not": "an array"}, headers=ingest)
    assert r.status_code == 422
    # a bulk request: three stored, one sample out of range, one unknown field
    bad_sample = make_event(6)
    bad_sample["accel_m_s2"][17] = "x"
    unknown_field = {**make_event(7), "colour": "red"}
    bulk = [make_event(2), make_event(3), make_event(5), bad_sample, unknown_field]
    r = await post("/v1/bridges/b1/events:bulk", json=bulk, headers=ingest)
    assert r.status_code == 200 and (r.json()["stored"], r.json()["rejected"]) == (3, 2), r.text
    r = await post("/v1/bridges/nope/events:bulk", json=bulk[:2], headers=ingest)
    assert r.status_code == 404

    m = await scrape(api)
    rejected = {
        (dict(labels)["reason"], dict(labels)["field"]): v
        for (name, labels), v in m.items()
        if name == "scourwatch_events_rejected_total"
    }
    assert rejected == {
        ("event_id_conflict", ""): 1,
        ("sequence_taken", ""): 1,
        ("invalid", "speed_m_s"): 1,
        ("malformed", ""): 1,
        ("invalid", "accel_m_s2"): 1,
        ("invalid", "other"): 1,
        ("unknown_bridge", ""): 2,
    }
    assert value(m, "scourwatch_events_accepted_total", result="stored") == 4
    assert value(m, "scourwatch_events_accepted_total", result="duplicate") == 1
    assert value(m, "scourwatch_events_received_total") == 4 + 1 + 8
    requests = {
        (dict(labels)["route"], dict(labels)["reason"]): v
        for (name, labels), v in m.items()
        if name == "scourwatch_ingest_requests_rejected_total"
    }
    assert requests == {
        ("event", "unauthorized"): 1,
        ("event", "forbidden"): 1,
        ("event", "media_type"): 1,
        ("bulk", "too_large"): 1,
        ("bulk", "invalid"): 1,
    }
    # stored 1, 2, 3, 5; nothing processed; 4 is missing and not counted
    assert value(m, "scourwatch_backlog_events", bridge_id="b1") == 4
    assert value(m, "scourwatch_processing_lag_seconds", bridge_id="b1") > 0
    assert total(m, "scourwatch_backlog_events") == 4  # only registered bridges

    result = await _process(api)
    assert result.processed == 3  # 4 holds 5 back
    # event 5 arrived 100 s ago (as far as the database knows)
    with api.db.write() as session:
        five = session.scalars(
            select(Event).where(Event.bridge_id == "b1", Event.sequence == 5)
        ).one()
        five.received_at = repository.utcnow() - dt.timedelta(seconds=100)
    m = await scrape(api)
    assert value(m, "scourwatch_backlog_events", bridge_id="b1") == 1
    assert 100 <= value(m, "scourwatch_processing_lag_seconds", bridge_id="b1") < 160
    assert value(m, "scourwatch_events_processed_total") == 3
    assert value(m, "scourwatch_event_processing_delay_seconds_count") == 3

    r = await post("/v1/bridges/b1/events", json=make_event(4), headers=ingest)
    assert r.status_code == 201
    await _process(api)
    m = await scrape(api)
    assert value(m, "scourwatch_backlog_events", bridge_id="b1") == 0
    assert value(m, "scourwatch_processing_lag_seconds", bridge_id="b1") == 0
    assert value(m, "scourwatch_events_processed_total") == 5
    assert value(m, "scourwatch_event_processing_delay_seconds_count") == 5
    assert value(m, "scourwatch_event_processing_delay_seconds_sum") >= 100
    assert value(m, "scourwatch_events_accepted_total", result="stored") == 5


async def test_alarms_by_state_and_alarm_changes(api: Api) -> None:
    m = await scrape(api)
    for state in ("firing", "acknowledged", "resolved"):
        assert value(m, "scourwatch_alarms", bridge_id="b1", state=state) == 0
    for kind in ("raised", "cleared", "acknowledged", "resolved"):
        assert value(m, "scourwatch_alarm_changes_total", kind=kind) == 0

    events = [make_event(i, scour=0.3 if i > 20 else 0.0) for i in range(1, 31)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth())
    assert r.json()["stored"] == 30
    await _process(api)
    feed = (await api.client.get("/v1/alarms?limit=1000", headers=api.auth("read"))).json()
    kinds = [c["change"] for c in feed["changes"]]
    raised = kinds.count("raised")
    assert raised >= 2, kinds  # at least two batch sizes went out of control

    m = await scrape(api)
    assert value(m, "scourwatch_alarm_changes_total", kind="raised") == raised
    assert value(m, "scourwatch_alarm_changes_total", kind="cleared") == kinds.count("cleared")
    assert value(m, "scourwatch_alarms", bridge_id="b1", state="firing") == raised
    assert value(m, "scourwatch_alarms", bridge_id="b1", state="acknowledged") == 0

    first, second = [c["alarm"]["id"] for c in feed["changes"] if c["change"] == "raised"][:2]
    assert (await api.client.post(f"/v1/alarms/{first}/ack", headers=api.auth())).status_code == 200
    # a repeated ack changes nothing and is not counted
    assert (await api.client.post(f"/v1/alarms/{first}/ack", headers=api.auth())).status_code == 200
    r = await api.client.post(f"/v1/alarms/{second}/resolve", headers=api.auth())
    assert r.status_code == 200
    m = await scrape(api)
    assert value(m, "scourwatch_alarm_changes_total", kind="acknowledged") == 1
    assert value(m, "scourwatch_alarm_changes_total", kind="resolved") == 1
    assert value(m, "scourwatch_alarms", bridge_id="b1", state="firing") == raised - 2
    assert value(m, "scourwatch_alarms", bridge_id="b1", state="acknowledged") == 1
    assert value(m, "scourwatch_alarms", bridge_id="b1", state="resolved") == 1
