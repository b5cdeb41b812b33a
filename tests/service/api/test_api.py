"""The HTTP API in-process (httpx.ASGITransport) on SQLite and PostgreSQL."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

import anyio.to_thread
import numpy as np
import pytest
from api_support import BRIDGE, Api, make_event
from sqlalchemy import text

pytestmark = pytest.mark.anyio


async def _post_all(api: Api, events: list[dict[str, Any]]) -> None:
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200, r.text
    assert r.json()["rejected"] == 0, r.json()


async def _process(api: Api) -> Any:
    return await anyio.to_thread.run_sync(api.process)


async def test_bridge_registration_and_status(api: Api) -> None:
    r = await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    assert r.status_code == 200  # update of an existing bridge
    r = await api.client.get("/v1/bridges", headers=api.auth("read"))
    [b] = r.json()["bridges"]
    assert b["id"] == "b1" and b["length_m"] == 120.0 and b["baseline_state"] == "collecting"
    assert b["events_stored"] == 0 and b["processed_through_sequence"] == 0
    assert b["engine_config"]["batch_sizes"] == [5, 10]
    assert (await api.client.get("/v1/bridges/zz", headers=api.auth("read"))).status_code == 404


async def test_events_are_stored_as_float32_and_hashed(api: Api) -> None:
    event = make_event(1)
    r = await api.client.post("/v1/bridges/b1/events", json=event, headers=api.auth("ingest"))
    assert r.status_code == 201
    doc = r.json()
    assert doc["status"] == "stored" and doc["n_samples"] == len(event["accel_m_s2"])
    with api.db.read() as session:
        raw, sha = session.execute(text("SELECT accel_f32, content_sha256 FROM events")).one()
    stored = np.frombuffer(raw, "<f4")
    np.testing.assert_array_equal(stored, np.asarray(event["accel_m_s2"], dtype=np.float32))
    assert sha == doc["content_sha256"] and len(sha) == 64


async def test_bulk_ndjson_and_idempotent_retries(api: Api) -> None:
    events = [make_event(i) for i in (1, 2, 3)]
    body = "\n".join(json.dumps(e) for e in events).encode()
    headers = {**api.auth("ingest"), "Content-Type": "application/x-ndjson"}
    r = await api.client.post("/v1/bridges/b1/events:bulk", content=body, headers=headers)
    assert [x["status"] for x in r.json()["results"]] == [201, 201, 201]
    r = await api.client.post("/v1/bridges/b1/events:bulk", content=body, headers=headers)
    assert [x["status"] for x in r.json()["results"]] == [200, 200, 200]
    assert r.json()["duplicates"] == 3


async def test_processing_gives_the_engine_results_on_stored_samples(api: Api) -> None:
    """The service's S.I. series equals a direct Engine run on the float32-rounded samples."""
    from service.detection.pipeline import BridgeGeometry, Engine, EngineConfig, EventInput

    events = [make_event(i) for i in range(1, 21)]
    await _post_all(api, events)
    result = await _process(api)
    assert result.processed == 20
    engine = Engine(
        BridgeGeometry(spans_m=(20.0,) * 6, pier_positions_m=(20.0, 40.0, 60.0, 80.0, 100.0)),
        EngineConfig(
            baseline_events=10,
            batch_sizes=(5, 10),
            calibration_stream_events=200,
            calibration_replicates=1,
        ),
    )
    expected = []
    for e in events:
        x = np.asarray(e["accel_m_s2"], dtype=np.float32).astype(np.float64)
        res = engine.process(
            EventInput(
                sequence=e["sequence"],
                sample_rate_hz=e["sample_rate_hz"],
                speed_m_s=e["speed_m_s"],
                accel_m_s2=x,
            )
        )
        expected += [(p.sequence, p.indicator, p.chart, p.si, p.location_m) for p in res.points]
    got = []
    for b in (5, 10):
        r = await api.client.get(
            f"/v1/bridges/b1/indicator?batch_size={b}", headers=api.auth("read")
        )
        assert r.status_code == 200
        assert r.json()["provenance"]["engine_version"] == Engine.ENGINE_VERSION
        got += [
            (p["sequence"], p["indicator"], p["chart"], p["si"], p["location_m"])
            for p in r.json()["points"]
        ]
    assert sorted(got) == sorted((s, i, c, si, loc) for s, i, c, si, loc in expected)
    status = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    assert status["baseline_state"] == "established"
    assert status["processed_through_sequence"] == 20
    ends = status["bridge_ends"]
    assert ends["bridge_end_m"] - ends["bridge_start_m"] == pytest.approx(120.0)
    base = (await api.client.get("/v1/bridges/b1/baseline", headers=api.auth("read"))).json()
    assert base["state"] == "established" and base["n_frequencies"] > 10
    assert base["provenance"]["wavelet"] == "cmor1.0-1.5"
    # the baseline's provenance says how its ends and limits were found (the engine's own)
    assert base["provenance"]["bridge_ends_method"] == "estimated"
    assert base["provenance"]["bridge_ends_estimator"] in ("track-line", "moduli-box")
    assert base["provenance"]["engine_version"] == Engine.ENGINE_VERSION
    assert "calibration" in base["provenance"]
    # settings can no longer change once events are processed
    changed = {**BRIDGE, "batch_sizes": [5, 20]}
    r = await api.client.put("/v1/bridges/b1", json=changed, headers=api.auth())
    assert r.status_code == 409
    # ... but spelling out defaults changes nothing: 200, the stored settings kept as they were
    stored_config = status["engine_config"]
    spelled = {**BRIDGE, "f_max_hz": 15.0, "indicator": "improved", "name": "renamed",
               "engine_options": {**BRIDGE["engine_options"], "ewma_lambda": 0.2}}  # fmt: skip
    r = await api.client.put("/v1/bridges/b1", json=spelled, headers=api.auth())
    assert r.status_code == 200, r.text
    assert r.json()["engine_config"] == stored_config and r.json()["name"] == "renamed"
    after = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    assert after["processed_through_sequence"] == 20 and after["last_error"] is None


async def test_gap_holds_later_events_until_it_arrives(api: Api) -> None:
    await _post_all(api, [make_event(i) for i in (1, 2, 4, 5)])
    await _process(api)
    status = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    assert status["processed_through_sequence"] == 2
    assert status["waiting_for_sequence"] == 3
    await _post_all(api, [make_event(3)])
    await _process(api)
    status = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    assert status["processed_through_sequence"] == 5 and status["waiting_for_sequence"] is None


async def test_gap_timeout_declares_the_sequence_lost(api_factory: Callable[..., Any]) -> None:
    api: Api = await api_factory(gap_timeout_s=0.2)
    await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    await _post_all(api, [make_event(i) for i in (1, 2, 4, 5)])
    await _process(api)
    await asyncio.sleep(0.4)
    await _process(api)
    status = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    assert status["processed_through_sequence"] == 5
    assert [x["sequence"] for x in status["lost_sequences"]] == [3]
    assert "gap timeout" in status["lost_sequences"][0]["reason"]
    r = await api.client.post("/v1/bridges/b1/events", json=make_event(3), headers=api.auth())
    assert r.status_code == 409 and "lost" in r.json()["detail"]


async def test_alarm_lifecycle_feed_and_stream(api: Api) -> None:
    events = [make_event(i, scour=0.3 if i > 20 else 0.0) for i in range(1, 31)]
    await _post_all(api, events)
    poll = asyncio.create_task(api.client.get("/v1/alarms?wait_s=30", headers=api.auth("read")))
    await asyncio.sleep(0.3)
    assert not poll.done()  # long-polling: nothing yet
    result = await _process(api)
    api.app.state.notifier.notify()
    assert result.alarm_changes >= 1
    first = (await poll).json()
    assert first["changes"] and first["changes"][0]["change"] == "raised"
    feed = (await api.client.get("/v1/alarms?limit=1000", headers=api.auth("read"))).json()
    cursors = [c["cursor"] for c in feed["changes"]]
    assert cursors == sorted(cursors) and len(set(cursors)) == len(cursors)
    alarm = feed["changes"][0]["alarm"]
    assert alarm["status"] == "firing" and alarm["raised_at_sequence"] > 20
    assert alarm["labels"]["bridge"] == "b1" and len(alarm["fingerprint"]) == 16
    assert alarm["starts_at"] == events[alarm["raised_at_sequence"] - 1]["recorded_at"]
    assert 0.0 <= alarm["location_m"] <= 120.0
    pier = alarm["nearest_pier_m"]
    assert pier in BRIDGE["pier_positions_m"]
    assert alarm["annotations"]["inspect"].startswith(f"the pier at {pier:g} m first, then its")
    status = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    assert any(a["id"] == alarm["id"] for a in status["open_alarms"])
    r = await api.client.post(f"/v1/alarms/{alarm['id']}/ack", headers=api.auth())
    assert r.status_code == 200 and r.json()["status"] == "acknowledged"
    r = await api.client.post(
        f"/v1/alarms/{alarm['id']}/resolve", json={"by": "inspector"}, headers=api.auth()
    )
    assert r.json()["status"] == "resolved" and r.json()["ends_at"] is not None
    assert r.json()["resolved_by"] == "inspector"
    r = await api.client.post(f"/v1/alarms/{alarm['id']}/ack", headers=api.auth())
    assert r.status_code == 409
    after = (
        await api.client.get(f"/v1/alarms?after={feed['next_cursor']}", headers=api.auth("read"))
    ).json()
    assert [c["change"] for c in after["changes"]] == ["acknowledged", "resolved"]
    assert after["changes"][0]["cursor"] == feed["next_cursor"] + 1
    # the same feed as Server-Sent Events, resumable with Last-Event-ID
    r = await api.client.get(
        "/v1/alarms/stream?close_after_s=0.5",
        headers={**api.auth("read"), "Last-Event-ID": str(feed["next_cursor"])},
    )
    assert r.headers["content-type"].startswith("text/event-stream")
    ids = [int(line[4:]) for line in r.text.splitlines() if line.startswith("id: ")]
    assert ids == [c["cursor"] for c in after["changes"]]
    assert "event: resolved" in r.text
    assert (await api.client.post("/v1/alarms/999999/ack", headers=api.auth())).status_code == 404


_POINTS = text(
    "SELECT sequence, batch_size, indicator, chart, si, location_m FROM "
    "indicator_points ORDER BY sequence, batch_size, indicator, chart"
)


def _points(api: Api) -> list[tuple[Any, ...]]:
    with api.db.read() as session:
        return [tuple(r) for r in session.execute(_POINTS).all()]


async def _points_processed_afresh(api_factory: Callable[..., Any]) -> list[tuple[Any, ...]]:
    """Every result deleted and the stored events processed again from event 1, in a new
    processor: the S.I. points of a run that never stopped."""
    reference: Api = await api_factory(with_tokens=False)
    with reference.db.write() as session:
        for table in ("indicator_points", "alarm_changes", "alarms", "checkpoints", "baselines"):
            session.execute(text(f"DELETE FROM {table}"))
        session.execute(text("UPDATE bridge_processing SET processed_through_sequence = 0"))
    reference.app.state.processor._cache.clear()
    await anyio.to_thread.run_sync(reference.process)
    return _points(reference)


async def test_restart_rebuilds_engine_state_from_the_database(
    api_factory: Callable[..., Any],
) -> None:
    """A fresh processor (new process) continues exactly where the first one stopped."""
    first: Api = await api_factory(checkpoint_every_events=7)
    await first.client.put("/v1/bridges/b1", json=BRIDGE, headers=first.auth())
    events = [make_event(i, scour=0.3 if i > 18 else 0.0) for i in range(1, 26)]
    await _post_all(first, events[:16])
    await anyio.to_thread.run_sync(first.process)
    second: Api = await api_factory(with_tokens=False, checkpoint_every_events=7)
    await second.client.post("/v1/bridges/b1/events:bulk", json=events[16:], headers=first.auth())
    await anyio.to_thread.run_sync(second.process)
    got = _points(second)
    assert len(got) > 0 and got == await _points_processed_afresh(api_factory)


async def test_metrics_and_openapi(api: Api) -> None:
    await api.client.post("/v1/bridges/b1/events", json=make_event(1), headers=api.auth("ingest"))
    r = await api.client.get("/metrics", headers=api.auth("read"))
    assert r.status_code == 200 and "scourwatch_events_received_total 1.0" in r.text
    schema = (await api.client.get("/openapi.json")).json()
    assert "/v1/bridges/{bridge_id}/events:bulk" in schema["paths"]
    body = schema["paths"]["/v1/bridges/{bridge_id}/events"]["post"]["requestBody"]
    assert "accel_m_s2" in json.dumps(body)


async def test_a_damaged_checkpoint_is_rebuilt_from_the_stored_events(
    api_factory: Callable[..., Any],
) -> None:
    """A checkpoint is a cache of the stored events: one whose bytes are damaged (a flipped
    byte fails the archive's CRC) had raised out of Engine.restore and halted the bridge; the
    next processor now rebuilds the engine from the events and gets the results of a run that
    never stopped."""
    first: Api = await api_factory(checkpoint_every_events=7)
    await first.client.put("/v1/bridges/b1", json=BRIDGE, headers=first.auth())
    events = [make_event(i, scour=0.3 if i > 18 else 0.0) for i in range(1, 26)]
    await _post_all(first, events[:16])
    await anyio.to_thread.run_sync(first.process)
    with first.db.write() as session:
        rows = session.execute(text("SELECT sequence, data FROM checkpoints")).all()
        assert rows, "the first pass made checkpoints"
        for sequence, data in rows:
            damaged = bytearray(data)
            damaged[len(damaged) // 2] ^= 0xFF
            session.execute(
                text("UPDATE checkpoints SET data = :d WHERE sequence = :q"),
                {"d": bytes(damaged), "q": sequence},
            )
    second: Api = await api_factory(with_tokens=False, checkpoint_every_events=7)
    await second.client.post("/v1/bridges/b1/events:bulk", json=events[16:], headers=first.auth())
    await anyio.to_thread.run_sync(second.process)
    status = (await second.client.get("/v1/bridges/b1", headers=first.auth())).json()
    assert status["processed_through_sequence"] == 25 and status["last_error"] is None, status
    got = _points(second)
    assert got and got == await _points_processed_afresh(api_factory)
