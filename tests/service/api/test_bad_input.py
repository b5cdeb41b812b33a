"""Bad input gets a clear 4xx problem naming the field, and nothing stored changes."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from api_support import Api, make_event

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"


def _with(**changes: Any) -> Callable[[dict[str, Any]], bytes]:
    def build(event: dict[str, Any]) -> bytes:
        event = dict(event)
        for key, value in changes.items():
            if value is _DROP:
                event.pop(key)
            else:
                event[key] = value
        return json.dumps(event).encode()

    return build


_DROP = object()


def _raw(fn: Callable[[str], str]) -> Callable[[dict[str, Any]], bytes]:
    return lambda event: fn(json.dumps(event)).encode()


# (name, body builder, expected status, field named in the problem or None)
CASES: list[tuple[str, Callable[[dict[str, Any]], bytes], int, str | None]] = [
    (
        "nan sample",
        _raw(lambda s: s.replace('"accel_m_s2": [', '"accel_m_s2": [NaN, ', 1)),
        422,
        "accel_m_s2[0]",
    ),
    (
        "infinite sample",
        _raw(lambda s: s.replace('"accel_m_s2": [', '"accel_m_s2": [1e999, ', 1)),
        422,
        "accel_m_s2[0]",
    ),
    (
        "string sample",
        _raw(lambda s: s.replace('"accel_m_s2": [', '"accel_m_s2": ["0.1", ', 1)),
        422,
        "accel_m_s2[0]",
    ),
    (
        "null sample",
        _raw(lambda s: s.replace('"accel_m_s2": [', '"accel_m_s2": [null, ', 1)),
        422,
        "accel_m_s2[0]",
    ),
    (
        "float32 overflow",
        _raw(lambda s: s.replace('"accel_m_s2": [', '"accel_m_s2": [1e300, ', 1)),
        422,
        "accel_m_s2[0]",
    ),
    ("empty record", _with(accel_m_s2=[]), 422, "accel_m_s2"),
    ("too short for the bridge", _with(accel_m_s2=[0.0] * 500), 422, "accel_m_s2"),
    ("samples not a list", _with(accel_m_s2="1,2,3"), 422, "accel_m_s2"),
    ("sample rate zero", _with(sample_rate_hz=0.0), 422, "sample_rate_hz"),
    ("sample rate negative", _with(sample_rate_hz=-400.0), 422, "sample_rate_hz"),
    ("sample rate too low for 15 Hz", _with(sample_rate_hz=25.0), 422, "sample_rate_hz"),
    ("sample rate as string", _with(sample_rate_hz="400"), 422, "sample_rate_hz"),
    ("speed zero", _with(speed_m_s=0.0), 422, "speed_m_s"),
    ("speed negative", _with(speed_m_s=-30.0), 422, "speed_m_s"),
    ("speed absurd", _with(speed_m_s=3000.0), 422, "speed_m_s"),
    ("unknown field", _with(temperature_c=21.0), 422, "temperature_c"),
    ("wrong format field", _with(format="scour-events/2"), 422, "format"),
    ("recorded_at not ISO-8601 Z", _with(recorded_at="2026-01-01 06:00"), 422, "recorded_at"),
    ("missing event_id", _with(event_id=_DROP), 422, "event_id"),
    ("bad event_id", _with(event_id="../etc/passwd"), 422, "event_id"),
    ("sequence zero", _with(sequence=0), 422, "sequence"),
    ("sequence out of range", _with(sequence=2**40), 422, "sequence"),
    ("sequence not an integer", _with(sequence=2.5), 422, "sequence"),
    ("sequence as bool", _with(sequence=True), 422, "sequence"),
    ("array instead of object", lambda e: json.dumps([e]).encode(), 422, "body"),
    ("malformed JSON", _raw(lambda s: s[:-10]), 400, "body"),
    ("not JSON at all", lambda e: b"event=1", 400, "body"),
]


@pytest.fixture
async def seeded(api: Api) -> AsyncIterator[Api]:
    """b1 with events 1-2 stored, so conflicts have something to collide with."""
    for seq in (1, 2):
        r = await api.client.post(
            "/v1/bridges/b1/events", json=make_event(seq), headers=api.auth("ingest")
        )
        assert r.status_code == 201, r.text
    yield api


async def _expect_problem(
    api: Api, response: Any, status: int, field: str | None, before: list[Any]
) -> None:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(PROBLEM)
    doc = response.json()
    assert {"type", "title", "status", "detail", "instance"} <= set(doc)
    assert doc["status"] == status
    assert "Traceback" not in response.text
    if field is not None:
        fields = [e["field"] for e in doc.get("errors", [])]
        assert field in fields, doc
    assert api.stored_state() == before


async def test_bad_events_are_refused_and_nothing_changes(seeded: Api) -> None:
    """Every case of CASES, one after the other on the same database (keeps the suite fast)."""
    api = seeded
    failures = []
    for name, build, status, field in CASES:
        before = api.stored_state()
        body = build(make_event(3))
        r = await api.client.post(
            "/v1/bridges/b1/events",
            content=body,
            headers={**api.auth("ingest"), "Content-Type": "application/json"},
        )
        try:
            await _expect_problem(api, r, status, field, before)
        except AssertionError as exc:
            failures.append(f"{name}: {exc}")
    assert failures == []
    assert len(CASES) >= 25


async def test_repeated_sequence_is_a_conflict(seeded: Api) -> None:
    before = seeded.stored_state()
    event = make_event(2, seed=9)
    event["event_id"] = "b1-other"
    r = await seeded.client.post("/v1/bridges/b1/events", json=event, headers=seeded.auth("ingest"))
    await _expect_problem(seeded, r, 409, "sequence", before)


async def test_same_event_id_other_content_is_a_conflict(seeded: Api) -> None:
    before = seeded.stored_state()
    event = make_event(2, seed=9)  # same id b1-000002, other samples
    r = await seeded.client.post("/v1/bridges/b1/events", json=event, headers=seeded.auth("ingest"))
    await _expect_problem(seeded, r, 409, "event_id", before)


async def test_exact_duplicate_is_200_and_changes_nothing(seeded: Api) -> None:
    before = seeded.stored_state()
    r = await seeded.client.post(
        "/v1/bridges/b1/events", json=make_event(2), headers=seeded.auth("ingest")
    )
    assert r.status_code == 200 and r.json()["status"] == "duplicate"
    assert seeded.stored_state() == before


async def test_wrong_content_type(seeded: Api) -> None:
    before = seeded.stored_state()
    r = await seeded.client.post(
        "/v1/bridges/b1/events",
        content=json.dumps(make_event(3)).encode(),
        headers={**seeded.auth("ingest"), "Content-Type": "text/plain"},
    )
    await _expect_problem(seeded, r, 415, "Content-Type", before)


async def test_unknown_bridge(seeded: Api) -> None:
    before = seeded.stored_state()
    r = await seeded.client.post(
        "/v1/bridges/nope/events", json=make_event(3), headers=seeded.auth("ingest")
    )
    await _expect_problem(seeded, r, 404, None, before)


async def test_too_large_declared(api_factory: Callable[..., Any]) -> None:
    api: Api = await api_factory(max_event_bytes=10_000)
    await api.client.put("/v1/bridges/b1", json=_bridge(), headers=api.auth())
    before = api.stored_state()
    r = await api.client.post(
        "/v1/bridges/b1/events", json=make_event(1), headers=api.auth("ingest")
    )
    await _expect_problem(api, r, 413, None, before)


async def test_too_large_chunked(api_factory: Callable[..., Any]) -> None:
    api: Api = await api_factory(max_event_bytes=10_000)
    await api.client.put("/v1/bridges/b1", json=_bridge(), headers=api.auth())
    before = api.stored_state()
    body = json.dumps(make_event(1)).encode()

    async def chunks() -> AsyncIterator[bytes]:  # no Content-Length: chunked transfer
        for i in range(0, len(body), 4096):
            yield body[i : i + 4096]

    r = await api.client.post(
        "/v1/bridges/b1/events",
        content=chunks(),
        headers={**api.auth("ingest"), "Content-Type": "application/json"},
    )
    await _expect_problem(api, r, 413, None, before)


async def test_bulk_over_the_event_limit(api_factory: Callable[..., Any]) -> None:
    api: Api = await api_factory(max_bulk_events=2)
    await api.client.put("/v1/bridges/b1", json=_bridge(), headers=api.auth())
    before = api.stored_state()
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk",
        json=[make_event(i) for i in (1, 2, 3)],
        headers=api.auth("ingest"),
    )
    await _expect_problem(api, r, 413, None, before)


async def test_bulk_reports_each_bad_event_and_stores_the_good(seeded: Api) -> None:
    good = make_event(3)
    bad = make_event(4)
    bad["speed_m_s"] = -1.0
    conflict = make_event(2, seed=5)
    r = await seeded.client.post(
        "/v1/bridges/b1/events:bulk", json=[good, bad, conflict], headers=seeded.auth("ingest")
    )
    assert r.status_code == 200, r.text
    statuses = [item["status"] for item in r.json()["results"]]
    assert statuses == [201, 422, 409]
    assert r.json()["results"][1]["errors"][0]["field"] == "speed_m_s"


BAD_BRIDGES: list[tuple[dict[str, Any], str]] = [
    ({"spans_m": []}, "spans_m"),
    ({"spans_m": [20.0, -1.0]}, "spans_m[1]"),
    ({"baseline_events": 0}, "baseline_events"),
    ({"pier_positions_m": [40.0, 20.0]}, "pier_positions_m"),
    ({"engine_options": {"no_such_setting": 1}}, "engine_options.no_such_setting"),
    ({"batch_sizes": [5, 5]}, "batch_sizes"),
    ({"colour": "red"}, "colour"),
    # PostgreSQL cannot store U+0000 in text or JSON (a 500 there before it was refused)
    ({"name": "Six-span\x00viaduct"}, "name"),
    ({"wavelet": "cmor1.0-1.5\x00"}, "wavelet"),
    ({"engine_options": {"calibration_replicates": 1, "note": ["\x00"]}}, "engine_options"),
    # engine settings the engine cannot run with: refused here, not accepted and then the
    # bridge silently never processed
    ({"wavelet": "haar", "batch_sizes": [5]}, "wavelet"),
    ({"wavelet": "cmorx-y"}, "wavelet"),
    ({"wavelet": "cmor0-1.5"}, "wavelet"),
    ({"engine_options": {"speed_degree": -1}}, "engine_options.speed_degree"),
    ({"engine_options": {"speed_degree": 50}}, "engine_options.speed_degree"),
    ({"engine_options": {"working_rate_factor": 0}}, "engine_options.working_rate_factor"),
    ({"engine_options": {"ewma_lambda": True}}, "engine_options.ewma_lambda"),
    ({"engine_options": {"record_step_m": "0.25"}}, "engine_options.record_step_m"),
    ({"engine_options": {"calibration_replicates": 0}}, "engine_options.calibration_replicates"),
    # too small a baseline for the improved indicator's limits (it gave null limits)
    ({"baseline_events": 5, "batch_sizes": [5]}, "baseline_events"),
]


async def test_bad_bridges_are_refused(api: Api) -> None:
    failures = []
    for change, field in BAD_BRIDGES:
        before = api.stored_state()
        r = await api.client.put("/v1/bridges/b2", json={**_bridge(), **change}, headers=api.auth())
        try:
            await _expect_problem(api, r, 422, field, before)
        except AssertionError as exc:
            failures.append(f"{change}: {exc}")
    assert failures == []


async def test_alarm_actions_refuse_nul(api: Api) -> None:
    """The ack body is validated before the alarm is looked up (no alarm needed)."""
    for body in ({"by": "in\x00spector"}, {"comment": "ok\x00"}):
        before = api.stored_state()
        r = await api.client.post("/v1/alarms/1/ack", json=body, headers=api.auth())
        await _expect_problem(api, r, 422, next(iter(body)), before)


def _bridge() -> dict[str, Any]:
    from api_support import BRIDGE

    return dict(BRIDGE)


async def test_other_bodies_have_their_own_limit(api_factory: Callable[..., Any]) -> None:
    api: Api = await api_factory(max_other_bytes=1_000)
    before = api.stored_state()
    big = {**_bridge(), "name": "x" * 150, "spans_m": [1.0] * 190, "pier_positions_m": []}
    r = await api.client.put("/v1/bridges/b9", json=big, headers=api.auth())
    await _expect_problem(api, r, 413, None, before)
