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
    }
    received = dt.datetime.fromisoformat(str(doc["received_at"]))
    assert abs((dt.datetime.now(dt.UTC) - received).total_seconds()) < 60
    # a duplicate POST points at the same resource
    again = await api.client.post("/v1/bridges/b1/events", json=event, headers=api.auth("ingest"))
    assert again.status_code == 200 and again.headers["location"] == location


async def test_processing_state_pending_processed_lost(api: Api) -> None:
    """With a given bridge start (60 m, the bridge ends at 180 m) the engine refuses, after the
    baseline, a record covering only 150 m, which the ingest check (the bridge's 120 m) let in:
    that stored event is lost, with the engine's reason."""
    bridge = {**BRIDGE, "bridge_start_m": 60.0}
    assert (await api.client.put("/v1/bridges/b3", json=bridge, headers=api.auth())).status_code
    events = [make_event(s, bridge_id="b3") for s in range(1, 12)]
    events[10]["accel_m_s2"] = events[10]["accel_m_s2"][:2000]  # 150 m at 30 m/s, 400 Hz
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
    assert lost["processing"] == "lost" and lost["n_samples"] == 2000
    assert "accel_m_s2" in str(lost["lost_reason"]) and "180.0 m" in str(lost["lost_reason"])
    assert (await state("b3-000012"))["processing"] == "pending"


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
