"""A known bridge start (``bridge_start_m``) through the HTTP API: registration round trip,
idempotent / conflicting re-registration, bad values (422 naming the field), given vs estimated
bridge ends in the status, and a start beyond the records halting processing without touching
the stored events until the bridge is re-registered."""

from __future__ import annotations

from typing import Any

import pytest
from api_support import BRIDGE, Api, make_event
from sqlalchemy import text

from storage import repository

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"
#: the synthetic events (api_support.make_event) carry the bridge response over 60–180 m
GIVEN = {**BRIDGE, "bridge_start_m": 60.0}


def _results(api: Api, bridge_id: str) -> tuple[list[Any], list[Any]]:
    with api.db.read() as session:
        points = [
            (p.sequence, p.batch_size, p.indicator, p.chart, p.si, p.location_m, p.limit)
            for p in repository.all_points(session=session, bridge_id=bridge_id)
        ]
        alarms = [
            (a.batch_size, a.indicator, a.chart, a.raised_at_sequence, a.location_m, a.si)
            for a in repository.list_alarms(session=session, bridge_id=bridge_id)
        ]
    return sorted(points), sorted(alarms)


def _events(api: Api, bridge_id: str) -> list[Any]:
    with api.db.read() as session:
        rows = session.execute(
            text("SELECT * FROM events WHERE bridge_id = :b ORDER BY sequence"), {"b": bridge_id}
        ).all()
    return [tuple(r) for r in rows]


async def test_round_trip_given_and_estimated(api_factory: Any) -> None:
    api: Api = await api_factory()
    r = await api.client.put("/v1/bridges/g", json=GIVEN, headers=api.auth())
    assert r.status_code == 201, r.text
    doc = r.json()
    assert doc["bridge_start_m"] == 60.0 and doc["bridge_ends_method"] == "given"
    assert doc["bridge_ends"] is None  # known only with the baseline
    # the same registration again is idempotent; an int is a number too
    again = await api.client.put(
        "/v1/bridges/g", json={**GIVEN, "bridge_start_m": 60}, headers=api.auth()
    )
    assert again.status_code == 200 and again.json()["bridge_start_m"] == 60.0
    # before processing starts it may still change, to null too
    moved = await api.client.put(
        "/v1/bridges/g", json={**GIVEN, "bridge_start_m": 0.0}, headers=api.auth()
    )
    assert moved.status_code == 200 and moved.json()["bridge_start_m"] == 0.0
    r = await api.client.put("/v1/bridges/g", json=GIVEN, headers=api.auth())
    assert r.status_code == 200 and (await api.status("g"))["bridge_start_m"] == 60.0
    r = await api.client.put("/v1/bridges/e", json=BRIDGE, headers=api.auth())
    assert r.status_code == 201 and r.json()["bridge_start_m"] is None
    assert r.json()["bridge_ends_method"] == "estimated"

    for bridge_id in ("g", "e"):
        await api.post_events(bridge_id, range(1, 13))
        api.process(bridge_id)
    given, estimated = await api.status("g"), await api.status("e")
    assert given["processed_through_sequence"] == 12 and given["last_error"] is None
    assert given["bridge_ends"] == {
        "bridge_start_m": 60.0,
        "bridge_end_m": 180.0,
        "method": "given",
        "estimator": None,
        "fit_r2": None,
        "start_interval_m": None,
        "warning": None,
    }
    assert estimated["bridge_ends"]["method"] == "estimated"
    assert estimated["bridge_ends"]["bridge_start_m"] != 60.0
    listed = await api.client.get("/v1/bridges", headers=api.auth("read"))
    by_id = {b["id"]: b for b in listed.json()["bridges"]}
    assert by_id["g"]["bridge_ends"]["method"] == "given"
    assert by_id["e"]["bridge_ends_method"] == "estimated"
    baseline = await api.client.get("/v1/bridges/g/baseline", headers=api.auth("read"))
    assert baseline.json()["bridge_ends"]["method"] == "given"
    assert baseline.json()["bridge_ends"]["bridge_start_m"] == 60.0

    # the baseline is established: the same registration is still fine, another start is not
    same = await api.client.put("/v1/bridges/g", json=GIVEN, headers=api.auth())
    assert same.status_code == 200
    for changed in ({**GIVEN, "bridge_start_m": 61.0}, BRIDGE):
        before = api.stored_state()
        r = await api.client.put("/v1/bridges/g", json=changed, headers=api.auth())
        assert r.status_code == 409 and r.headers["content-type"].startswith(PROBLEM)
        assert r.json()["errors"][0]["field"] == "bridge_start_m"
        assert api.stored_state() == before
    r = await api.client.put(
        "/v1/bridges/e", json={**BRIDGE, "bridge_start_m": 60.0}, headers=api.auth()
    )
    assert r.status_code == 409


@pytest.mark.parametrize(
    ("raw", "why"),
    [
        ("-1.0", "negative"),
        ("-1e-9", "negative"),
        ('"60"', "a string"),
        ("true", "a boolean"),
        ("[60.0]", "a list"),
        ("NaN", "not a number"),
        ("Infinity", "infinite"),
        ("1e999", "overflows to infinity"),
        # finite but beyond the longest record the engine takes (65 535.75 m): had been
        # registered, then every event POST was a 500 (an OverflowError) or a 422
        ("1e308", "the largest double"),
        ("65500.0", "the bridge end beyond the longest record"),
    ],
)
async def test_bad_bridge_start_is_422_naming_the_field(api: Api, raw: str, why: str) -> None:
    before = api.stored_state()
    import json

    body = json.dumps({**BRIDGE, "bridge_start_m": "@"}).replace('"@"', raw)
    for bridge_id in ("b1", "new"):  # an update and a creation
        r = await api.client.put(
            f"/v1/bridges/{bridge_id}",
            content=body,
            headers={**api.auth(), "Content-Type": "application/json"},
        )
        assert r.status_code == 422, (why, r.text)
        assert r.headers["content-type"].startswith(PROBLEM)
        assert [e["field"] for e in r.json()["errors"]] == ["bridge_start_m"], why
        assert "bridge_start_m" in r.json()["detail"]
    assert api.stored_state() == before


async def test_start_beyond_the_records_halts_then_resumes(api_factory: Any) -> None:
    # small chunks and checkpoints: the halted pass starts from a checkpoint made with the
    # refused start, which the resumed processing must not restore
    api: Api = await api_factory(process_chunk_events=5, checkpoint_every_events=5)
    # 200 m + 120 m lies beyond the 240 m records: ingest refuses them for that start
    far = {**BRIDGE, "bridge_start_m": 200.0}
    assert (await api.client.put("/v1/bridges/h", json=far, headers=api.auth())).status_code == 201
    r = await api.client.post(
        "/v1/bridges/h/events:bulk",
        json=[make_event(i, bridge_id="h") for i in (1, 12)],
        headers=api.auth("ingest"),
    )
    assert [x["status"] for x in r.json()["results"]] == [422, 422], r.text
    assert all("320" in x["errors"][0]["message"] for x in r.json()["results"]), r.text
    # records stored before the start was (as an older release let a registration strand
    # them): the baseline cannot be formed with it
    est = {**BRIDGE}
    assert (await api.client.put("/v1/bridges/h", json=est, headers=api.auth())).status_code == 200
    await api.post_events("h", range(1, 16))
    with api.db.write() as session:
        session.execute(text("UPDATE bridges SET bridge_start_m = 200.0 WHERE id = 'h'"))
    stored = _events(api, "h")
    result = api.process("h")
    assert result.halted is not None and "bridge_start_m" in result.halted
    status = await api.status("h")
    assert status["processed_through_sequence"] == 9  # the 10th completes the baseline
    assert status["baseline_state"] == "collecting" and status["bridge_ends"] is None
    assert status["lost_sequences"] == []  # no event is blamed
    assert status["last_error"] == result.halted
    assert "sequence 10" in status["last_error"] and "320.0 m" in status["last_error"]
    assert status["events_stored"] == 15 and _events(api, "h") == stored
    # halted: another pass does nothing; an event posted meanwhile is refused for that start
    r = await api.client.post(
        "/v1/bridges/h/events", json=make_event(16, bridge_id="h"), headers=api.auth("ingest")
    )
    assert r.status_code == 422 and "320" in r.text, r.text
    again = api.process("h")
    assert (again.processed, again.lost, again.halted) == (0, 0, None)
    assert (await api.status("h"))["processed_through_sequence"] == 9

    # the same registration does not resume; a start the records cover does
    r = await api.client.put("/v1/bridges/h", json=far, headers=api.auth())
    assert r.status_code == 200 and r.json()["last_error"] == result.halted
    r = await api.client.put("/v1/bridges/h", json=GIVEN, headers=api.auth())
    assert r.status_code == 200, r.text
    assert r.json()["last_error"] is None
    await api.post_events("h", range(16, 17))  # accepted for the start the records cover
    api.process("h")
    status = await api.status("h")
    assert status["processed_through_sequence"] == 16 and status["lost_sequences"] == []
    assert status["bridge_ends"] == {
        "bridge_start_m": 60.0,
        "bridge_end_m": 180.0,
        "method": "given",
        "estimator": None,
        "fit_r2": None,
        "start_interval_m": None,
        "warning": None,
    }
    assert _events(api, "h")[:15] == stored

    # exactly what a bridge registered with that start from the beginning gives
    assert (
        await api.client.put("/v1/bridges/ref", json=GIVEN, headers=api.auth())
    ).status_code == 201
    await api.post_events("ref", range(1, 17))
    api.process("ref")
    resumed, reference = _results(api, "h"), _results(api, "ref")
    assert resumed[0] and resumed == reference


async def test_a_start_whose_bridge_ends_within_the_longest_record_is_registered(
    api: Api,
) -> None:
    r = await api.client.put(
        "/v1/bridges/far", json={**BRIDGE, "bridge_start_m": 65000.0}, headers=api.auth()
    )
    assert r.status_code == 201, r.text
