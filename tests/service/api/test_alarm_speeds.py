"""Trains outside the baseline's speeds. By default (``out_of_range_speeds`` "exclude") they
enter no batch, and the status and the event say so; with "include" a raised alarm says when
its batch held one: on a long healthy run every false alarm of the 1.1 engine, which took every
train in, was raised while its batch held one (docs/algorithms.md §7)."""

from __future__ import annotations

from typing import Any

import anyio.to_thread
import pytest
from api_support import BRIDGE, Api, make_event

from storage import repository

pytestmark = pytest.mark.anyio


def _speed(sequence: int) -> float:
    """29-31 m/s (every value in the 10-event baseline); event 21 at 27 m/s, slower than all."""
    return 27.0 if sequence == 21 else 29.0 + 0.5 * (sequence % 5)


async def test_the_speeds_annotation_names_the_trains_outside_the_baselines_range(
    api: Api,
) -> None:
    include = {
        **BRIDGE,
        "engine_options": {**BRIDGE["engine_options"], "out_of_range_speeds": "include"},
    }  # type: ignore[dict-item]
    r = await api.client.put("/v1/bridges/b1", json=include, headers=api.auth())
    assert r.status_code == 200, r.text
    events = [
        make_event(i, scour=0.3 if i > 20 else 0.0, speed_m_s=_speed(i)) for i in range(1, 31)
    ]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["rejected"] == 0, r.text
    await anyio.to_thread.run_sync(api.process)
    r = await api.client.get("/v1/alarms?limit=1000", headers=api.auth("read"))
    raised: list[dict[str, Any]] = [
        c["alarm"] for c in r.json()["changes"] if c["change"] == "raised"
    ]
    assert raised, "the synthetic scour raises alarms"
    with_21 = 0
    for alarm in raised:
        b, at = int(alarm["labels"]["batch_size"]), alarm["raised_at_sequence"]
        notes = alarm["annotations"]
        if at - b + 1 <= 21 <= at:  # the raising batch holds the slow train
            with_21 += 1
            assert notes["speeds"].startswith(
                f"1 of the {b} trains of the batch that raised this alarm ran outside the "
                "baseline's speeds (29.00 to 31.00 m/s): event 21 at 27.00 m/s."
            ), notes
        else:
            assert "speeds" not in notes, notes
    assert with_21 >= 1, [(a["labels"], a["raised_at_sequence"]) for a in raised]


async def test_by_default_such_trains_enter_no_batch_and_the_status_says_so(api: Api) -> None:
    events = [
        make_event(i, scour=0.3 if i > 20 else 0.0, speed_m_s=_speed(i)) for i in range(1, 31)
    ]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["rejected"] == 0, r.text
    await anyio.to_thread.run_sync(api.process)
    doc = await api.status("b1")
    assert doc["engine_config"].get("out_of_range_speeds", "exclude") == "exclude"
    assert doc["baseline_speed_range_m_s"] == [29.0, 31.0]
    assert doc["events_excluded"] == 1
    assert doc["excluded_recent"] == [{"sequence": 21, "speed_m_s": 27.0}]
    assert doc["events_processed"] == 30 and doc["speed_warning"] is None
    r = await api.client.get("/v1/bridges/b1/events/b1-000021", headers=api.auth("read"))
    assert r.json()["processing"] == "processed"
    assert "slower than every baseline train (29.00 to 31.00 m/s)" in r.json()["excluded_reason"]
    r = await api.client.get("/v1/bridges/b1/events/b1-000022", headers=api.auth("read"))
    assert r.json()["excluded_reason"] is None
    # no point at the excluded event, a point at every other
    r = await api.client.get(
        "/v1/bridges/b1/indicator?batch_size=5&chart=moving&indicator=improved",
        headers=api.auth("read"),
    )
    assert r.status_code == 200, r.text
    sequences = [p["sequence"] for p in r.json()["points"]]
    assert 21 not in sequences and {20, 22, 30} <= set(sequences)
    r = await api.client.get("/v1/alarms?limit=1000", headers=api.auth("read"))
    raised = [c["alarm"] for c in r.json()["changes"] if c["change"] == "raised"]
    assert raised and all("speeds" not in a["annotations"] for a in raised)
    # then a run of slow trains (a speed restriction, say): the status warns
    slow = [make_event(i, speed_m_s=27.0) for i in range(31, 41)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=slow, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["rejected"] == 0, r.text
    await anyio.to_thread.run_sync(api.process)
    doc = await api.status("b1")
    assert doc["events_excluded"] == 11
    assert doc["speed_warning"].startswith(
        "11 of the last 30 processed trains ran outside the baseline's speeds (29.00 to 31.00 "
        "m/s) and entered no batch"
    ), doc["speed_warning"]


async def test_a_migrated_bridge_re_registered_with_its_old_body_keeps_include(
    api: Api,
) -> None:
    """Migration 0003 writes out_of_range_speeds "include" into the bridges analysed before
    engine 1.2; their clients' unchanged registration (without the setting) stays idempotent."""
    events = [make_event(i, speed_m_s=_speed(i)) for i in range(1, 16)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200, r.text
    with api.db.write() as session:  # what the migration does
        bridge = repository.get_bridge(session=session, bridge_id="b1")
        assert bridge is not None
        bridge.engine_config = {**dict(bridge.engine_config), "out_of_range_speeds": "include"}
    await anyio.to_thread.run_sync(api.process)
    r = await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    assert r.status_code == 200, r.text
    assert r.json()["engine_config"]["out_of_range_speeds"] == "include"
    # a change of the setting is refused like any other once events are processed
    exclude = {
        **BRIDGE,
        "engine_options": {**BRIDGE["engine_options"], "out_of_range_speeds": "exclude"},  # type: ignore[dict-item]
    }
    r = await api.client.put("/v1/bridges/b1", json=exclude, headers=api.auth())
    assert r.status_code == 409, r.text
