"""``GET /v1/bridges/{bridge_id}/events/{event_id}``: the ``Location`` of an event POST leads to
the stored event's metadata and its processing state (pending, processed, lost with reason)."""

from __future__ import annotations

import datetime as dt

import pytest
from api_support import BRIDGE, Api, make_event

pytestmark = pytest.mark.anyio


async def test_location_of_a_posted_event_is_readable(api: Api) -> None:
    event = make_event(1)
    r = await api.client.post("/v1/bridges/b1/events", json=event, headers=api.auth("ingest"))
    assert r.status_code == 201, r.text
    location = r.headers["location"]
    assert location == "/v1/bridges/b1/events/b1-000001"
    doc = (await api.client.get(location, headers=api.auth("read"))).json()
    assert doc == {
        "bridge_id": "b1",
        "event_id": "b1-000001",
        "sequence": 1,
        "recorded_at": event["recorded_at"],
        "received_at": doc["received_at"],
        "sample_rate_hz": 400.0,
        "speed_m_s": 30.0,
        "n_samples": len(event["accel_m_s2"]),
        "content_sha256": r.json()["content_sha256"],
        "processing": "pending",
        "lost_reason": None,
        "excluded_reason": None,
    }
    received = dt.datetime.fromisoformat(str(doc["received_at"]))
    assert abs((dt.datetime.now(dt.UTC) - received).total_seconds()) < 60
    # a duplicate POST points at the same resource
    again = await api.client.post("/v1/bridges/b1/events", json=event, headers=api.auth("ingest"))
    assert again.status_code == 200 and again.headers["location"] == location


async def test_processing_state_pending_processed_lost(api: Api) -> None:
    """With the bridge ends to estimate, a record that covers the engine's minimum (165 m here)
    but stops short of the end estimated later (about 180 m) can only be refused once the
    baseline is established: posted before that, as a replay posts it, it is stored, and then
    lost with the engine's reason."""
    assert (await api.client.put("/v1/bridges/b3", json=BRIDGE, headers=api.auth())).status_code
    events = [make_event(s, bridge_id="b3") for s in range(1, 12)]
    events[10]["accel_m_s2"] = events[10]["accel_m_s2"][:2200]  # 165 m at 30 m/s, 400 Hz
    r = await api.client.post("/v1/bridges/b3/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.json()["stored"] == 11, r.text
    api.process("b3")
    late = make_event(12, bridge_id="b3")
    r = await api.client.post("/v1/bridges/b3/events", json=late, headers=api.auth("ingest"))
    assert r.status_code == 201, r.text

    async def state(event_id: str) -> dict[str, object]:
        r = await api.client.get(f"/v1/bridges/b3/events/{event_id}", headers=api.auth("read"))
        assert r.status_code == 200, r.text
        doc: dict[str, object] = r.json()
        return doc

    assert (await state("b3-000005"))["processing"] == "processed"
    lost = await state("b3-000011")
    assert lost["processing"] == "lost" and lost["n_samples"] == 2200
    reason = str(lost["lost_reason"])
    assert "accel_m_s2" in reason and "but the bridge ends at" in reason, reason
    assert (await state("b3-000012"))["processing"] == "pending"


async def test_with_a_given_start_a_record_short_of_the_bridge_end_is_refused_at_ingest(
    api: Api,
) -> None:
    """A given start (60 m) fixes the bridge end (180 m) at registration: a record covering
    150 m is refused with a 422 naming accel_m_s2, in the baseline (the baseline could not be
    formed with it: processing would halt) and after it (the engine would refuse it). It used
    to be checked against the bridge's 120 m only, stored, and then lost or halting."""
    bridge = {**BRIDGE, "bridge_start_m": 60.0}
    assert (await api.client.put("/v1/bridges/b3", json=bridge, headers=api.auth())).status_code
    events = [make_event(s, bridge_id="b3") for s in range(1, 13)]
    for k in (2, 10):  # sequence 3 (baseline) and 11 (after it)
        events[k]["accel_m_s2"] = events[k]["accel_m_s2"][:2000]  # 150 m at 30 m/s, 400 Hz
    r = await api.client.post("/v1/bridges/b3/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [x["status"] for x in results] == [201, 201, 422] + [201] * 7 + [422, 201]
    for k in (2, 10):
        [error] = results[k]["errors"]
        assert error["field"] == "accel_m_s2", error
        assert "180" in error["message"] and "60 m" in error["message"], error["message"]
    events[2] = make_event(3, bridge_id="b3")  # the full record
    events[10] = make_event(11, bridge_id="b3")
    r = await api.client.post(
        "/v1/bridges/b3/events:bulk", json=[events[2], events[10]], headers=api.auth("ingest")
    )
    assert r.json()["stored"] == 2, r.text
    result = api.process("b3")
    assert (result.processed, result.lost) == (12, 0)
    status = await api.status("b3")
    assert status["last_error"] is None and status["processed_through_sequence"] == 12


async def test_unknown_event_or_bridge_is_404(api: Api) -> None:
    for path in ("/v1/bridges/b1/events/b1-000009", "/v1/bridges/nope/events/b1-000001"):
        before = api.stored_state()
        r = await api.client.get(path, headers=api.auth("read"))
        assert r.status_code == 404, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert api.stored_state() == before
    r = await api.client.get("/v1/bridges/b1/events/..%2Fx", headers=api.auth("read"))
    assert r.status_code in (404, 422)


async def test_reading_an_event_needs_the_read_role(api: Api) -> None:
    await api.client.post("/v1/bridges/b1/events", json=make_event(1), headers=api.auth("ingest"))
    path = "/v1/bridges/b1/events/b1-000001"
    assert (await api.client.get(path)).status_code == 401
    assert (await api.client.get(path, headers=api.auth("ingest"))).status_code == 403
    assert (await api.client.get(path, headers=api.auth("admin"))).status_code == 200
