"""Bad input gets a clear 4xx problem naming the field, and nothing stored changes."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from api_support import ANSWER, Api, make_event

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
    (
        "a sensor fault within the float32 range",
        _raw(lambda s: s.replace('"accel_m_s2": [', '"accel_m_s2": [1e30, ', 1)),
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
    ("speed below walking pace", _with(speed_m_s=0.5), 422, "speed_m_s"),
    # a record would need more samples than a float counts (was an endless search)
    ("speed 1e-300 m/s", _with(speed_m_s=1e-300), 422, "speed_m_s"),
    ("speed subnormal", _with(speed_m_s=1e-310), 422, "speed_m_s"),
    ("unknown field", _with(temperature_c=21.0), 422, "temperature_c"),
    ("wrong format field", _with(format="scour-events/2"), 422, "format"),
    ("recorded_at not ISO-8601 Z", _with(recorded_at="2026-01-01 06:00"), 422, "recorded_at"),
    ("recorded_at 30 February", _with(recorded_at="2026-02-30T00:00:00Z"), 422, "recorded_at"),
    ("recorded_at 29 February 2026", _with(recorded_at="2026-02-29T06:00:00Z"), 422, "recorded_at"),
    ("recorded_at 25:61:99", _with(recorded_at="2026-01-01T25:61:99Z"), 422, "recorded_at"),
    ("recorded_at minute 60", _with(recorded_at="2026-01-01T06:60:00Z"), 422, "recorded_at"),
    ("recorded_at month 13", _with(recorded_at="2026-13-01T06:00:00Z"), 422, "recorded_at"),
    ("recorded_at day 00", _with(recorded_at="2026-01-00T06:00:00Z"), 422, "recorded_at"),
    ("recorded_at year 0", _with(recorded_at="0000-01-01T06:00:00Z"), 422, "recorded_at"),
    (
        "recorded_at fullwidth digit",
        _with(recorded_at="\uff12026-01-01T06:00:00Z"),
        422,
        "recorded_at",
    ),
    (
        "recorded_at Arabic-Indic digits",
        _with(recorded_at="\u0662\u0660\u0662\u0666-01-01T06:00:00Z"),
        422,
        "recorded_at",
    ),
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
    assert len(CASES) >= 32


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


async def test_real_recorded_at_is_stored_as_received(seeded: Api) -> None:
    """A real date-time (a leap day, a fraction of a second) is stored and echoed as sent, and
    its order against other events is not checked (an earlier time than event 2's is fine)."""
    for seq, recorded_at in ((3, "2024-02-29T23:59:59.123456789Z"), (4, "2026-01-01T05:00:00Z")):
        event = {**make_event(seq), "recorded_at": recorded_at}
        r = await seeded.client.post(
            "/v1/bridges/b1/events", json=event, headers=seeded.auth("ingest")
        )
        assert r.status_code == 201, r.text
        with seeded.db.read() as session:
            from storage import repository

            stored = repository.find_event_by_event_id(
                session=session, bridge_id="b1", event_id=event["event_id"]
            )
            assert stored is not None and stored.recorded_at == recorded_at


async def test_wrong_content_type(seeded: Api) -> None:
    before = seeded.stored_state()
    r = await seeded.client.post(
        "/v1/bridges/b1/events",
        content=json.dumps(make_event(3)).encode(),
        headers={**seeded.auth("ingest"), "Content-Type": "text/plain"},
    )
    await _expect_problem(seeded, r, 415, "Content-Type", before)


#: every route with a JSON body but the event routes (tested above), with a valid body
JSON_BODY_ROUTES: list[tuple[str, str, dict[str, Any]]] = [
    ("PUT", "/v1/bridges/b2", {"name": "Six-span viaduct", "spans_m": [20.0] * 6,
                               "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0],
                               "baseline_events": 10}),
    ("POST", "/v1/alarms/1/ack", {"by": "inspector"}),
    ("POST", "/v1/alarms/1/resolve", {"by": "inspector"}),
    ("POST", "/v1/bridges/b1/score", ANSWER),
]  # fmt: skip


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded", None])
async def test_wrong_content_type_on_every_json_route(
    seeded: Api, content_type: str | None
) -> None:
    """A JSON body under another (or no) Content-Type is a 415, as on the event routes."""
    failures = []
    for method, path, body in JSON_BODY_ROUTES:
        before = seeded.stored_state()
        headers = seeded.auth()
        if content_type is not None:
            headers["Content-Type"] = content_type
        r = await seeded.client.request(
            method, path, content=json.dumps(body).encode(), headers=headers
        )
        try:
            await _expect_problem(seeded, r, 415, "Content-Type", before)
        except AssertionError as exc:
            failures.append(f"{method} {path}: {exc}")
    assert failures == []


async def test_json_routes_take_json_and_ack_needs_no_body(seeded: Api) -> None:
    """The check lets JSON (also +json) through, and ack/resolve without a body need no
    Content-Type (the unknown alarm is a 404, so the check passed)."""
    r = await seeded.client.request(
        "PUT",
        "/v1/bridges/b2",
        content=json.dumps(JSON_BODY_ROUTES[0][2]).encode(),
        headers={**seeded.auth(), "Content-Type": "application/json; charset=utf-8"},
    )
    assert r.status_code == 201, r.text
    for action in ("ack", "resolve"):
        r = await seeded.client.post(f"/v1/alarms/1/{action}", headers=seeded.auth())
        assert r.status_code == 404, r.text
        r = await seeded.client.post(
            f"/v1/alarms/1/{action}",
            content=b'{"by": "inspector"}',
            headers={**seeded.auth(), "Content-Type": "application/merge-patch+json"},
        )
        assert r.status_code == 404, r.text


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


async def test_a_declared_length_over_every_limit_names_the_routes_own(
    api_factory: Callable[..., Any],
) -> None:
    """A Content-Length far over both event limits: the single-event route's 413 names its
    own limit, not the bulk route's larger one (the bug hunt's 99999999999 bytes)."""
    api: Api = await api_factory(max_event_bytes=10_000, max_bulk_bytes=50_000)
    await api.client.put("/v1/bridges/b1", json=_bridge(), headers=api.auth())
    before = api.stored_state()
    for path, limit in (("/v1/bridges/b1/events", 10_000), ("/v1/bridges/b1/events:bulk", 50_000)):
        r = await api.client.post(
            path,
            content=b"{}",
            headers={
                **api.auth("ingest"),
                "Content-Type": "application/json",
                "Content-Length": str(99_999_999_999),
            },
        )
        await _expect_problem(api, r, 413, None, before)
        assert f"over the limit of {limit} bytes" in r.json()["detail"], (path, r.json())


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
    # geometry that contradicts itself: the piers are the interior span boundaries, and
    # length_m is the sum of the spans
    ({"pier_positions_m": [25.0, 40.0, 60.0, 80.0, 100.0]}, "pier_positions_m"),
    ({"pier_positions_m": [20.0, 40.0]}, "pier_positions_m"),
    ({"pier_positions_m": []}, "pier_positions_m"),
    ({"pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0, 110.0]}, "pier_positions_m"),
    ({"pier_positions_m": [20.0, 40.0, 60.0, 80.0, 120.0]}, "pier_positions_m"),
    ({"pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.00001]}, "pier_positions_m"),
    ({"spans_m": [1e308, 1e308], "pier_positions_m": [1e308]}, "spans_m"),  # sum overflows
    # a span shorter than the 1 m grid step holds no grid point (1e-300 m had been registered)
    ({"spans_m": [1e-300, 1e-300], "pier_positions_m": [1e-300]}, "spans_m"),
    ({"spans_m": [20.0, 0.5, 20.0], "pier_positions_m": [20.0, 20.5]}, "spans_m"),
    ({"length_m": 130.0}, "length_m"),
    ({"length_m": 110.0}, "length_m"),
    ({"f_min_hz": 5.0, "f_max_hz": 4.0}, "f_min_hz"),
    ({"engine_options": {"no_such_setting": 1}}, "engine_options.no_such_setting"),
    ({"batch_sizes": [5, 5]}, "batch_sizes"),
    ({"colour": "red"}, "colour"),
    # strict JSON types, as for events: no strings or booleans for numbers, no floats for ints
    ({"baseline_events": "20"}, "baseline_events"),
    ({"baseline_events": True}, "baseline_events"),
    ({"baseline_events": 20.0}, "baseline_events"),
    ({"spans_m": ["20"] * 6}, "spans_m[0]"),
    ({"seed": "5"}, "seed"),
    ({"f_max_hz": "15"}, "f_max_hz"),
    ({"f_max_hz": True}, "f_max_hz"),
    ({"batch_sizes": ["20"]}, "batch_sizes[0]"),
    ({"batch_sizes": [20.0]}, "batch_sizes[0]"),
    ({"length_m": "120"}, "length_m"),
    ({"name": 5}, "name"),
    # engine_options: each given EngineConfig field has its JSON type, named by its path
    ({"engine_options": {"ewma_lambda": "x"}}, "engine_options.ewma_lambda"),
    ({"engine_options": {"ewma_lambda": True}}, "engine_options.ewma_lambda"),
    ({"engine_options": {"ewma_lambda": None}}, "engine_options.ewma_lambda"),
    ({"engine_options": {"speed_degree": 2.0}}, "engine_options.speed_degree"),
    ({"engine_options": {"calibration_replicates": "1"}}, "engine_options.calibration_replicates"),
    ({"engine_options": {"record_step_m": [0.25]}}, "engine_options.record_step_m"),
    # ... and none that has a top-level field of its own, whether or not that is given
    ({"engine_options": {"baseline_events": 10}}, "engine_options.baseline_events"),
    (
        {"batch_sizes": None, "engine_options": {"batch_sizes": [5, 10]}},
        "engine_options.batch_sizes",
    ),
    ({"engine_options": {"seed": 1}}, "engine_options.seed"),
    # PostgreSQL cannot store U+0000 in text or JSON (a 500 there before it was refused)
    ({"name": "Six-span\x00viaduct"}, "name"),
    # a name nobody could tell the bridge by (a blank one had been registered)
    ({"name": "   "}, "name"),
    ({"name": "a\x01b"}, "name"),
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
    # settings beyond the engine's resource bounds: each was a 201 and then a MemoryError on
    # every event, or no event that could ever be accepted, or hours of calibration
    (
        {"baseline_events": 3, "indicator": "paper", "f_step_hz": 1e-9},  # 1.45e10 frequencies
        "f_step_hz",
    ),
    ({"f_step_hz": 1e-320}, "f_step_hz"),  # subnormal: a 500 (OverflowError) before
    # an EWMA the engine cannot calibrate: a 201, then processing halted at the baseline
    ({"engine_options": {"ewma_lambda": 1e-3}}, "engine_options.ewma_lambda"),
    ({"f_max_hz": 1e6}, "f_max_hz"),  # needs 4.2 MHz sampling
    ({"f_min_hz": 1e-300}, "f_min_hz"),
    ({"target_arl_trains": 1e308}, "target_arl_trains"),
    ({"engine_options": {"position_step_m": 1e-6}}, "engine_options.position_step_m"),
    ({"engine_options": {"record_step_m": 1e-6}}, "engine_options.record_step_m"),
    # coarse steps: 1e308 was a 201 and then a 500 (an overflow) on every event; 1e300 asked
    # every event for 10^300 samples
    ({"engine_options": {"record_step_m": 1e308}}, "engine_options.record_step_m"),
    ({"engine_options": {"record_step_m": 1e300}}, "engine_options.record_step_m"),
    ({"engine_options": {"position_step_m": 1e300}}, "engine_options.position_step_m"),
    ({"engine_options": {"record_step_m": 5.01}}, "engine_options.record_step_m"),
    (
        {"engine_options": {"calibration_replicates": 10**8}},
        "engine_options.calibration_replicates",
    ),
    (
        {"engine_options": {"calibration_stream_events": 10**9}},
        "engine_options.calibration_stream_events",
    ),
    ({"engine_options": {"working_rate_factor": 1e300}}, "engine_options.working_rate_factor"),
    # a 1 cm grid over the 120 m bridge: 146 × 12,001 cells per event matrix
    ({"engine_options": {"position_step_m": 0.01}}, "engine_options.position_step_m"),
    ({"batch_sizes": [5, 100_000]}, "batch_sizes"),  # 4 × B calibration events, the ring buffer
    ({"baseline_events": 100_000}, "baseline_events"),  # the bootstrap pool
    # within the bounds, but its minimum sampling rate (225 kHz) is above the service's
    # max_sample_rate_hz (100 kHz): no event could be accepted
    ({"f_max_hz": 1000.0, "f_step_hz": 1.0, "wavelet": "cmor0.0001-1.5"}, "f_max_hz"),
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


@pytest.mark.parametrize(
    "geometry",
    [
        {"spans_m": [20.0] * 6, "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0]},
        {"spans_m": [20.0] * 6, "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0000001],
         "length_m": 120.0000001},
        {"spans_m": [1.1] * 3, "pier_positions_m": [1.1, 2.2]},  # 1.1 + 1.1 + 1.1 != 3.3
        {"spans_m": [35.5], "pier_positions_m": [], "length_m": 35.5},
        # a short span with a grid fine enough to hold a point in it
        {"spans_m": [20.0, 0.5, 20.0], "pier_positions_m": [20.0, 20.5],
         "engine_options": {"position_step_m": 0.5}},
    ],
)  # fmt: skip
async def test_consistent_geometry_is_accepted(api: Api, geometry: dict[str, Any]) -> None:
    r = await api.client.put("/v1/bridges/b2", json={**_bridge(), **geometry}, headers=api.auth())
    assert r.status_code == 201, r.text
    assert r.json()["pier_positions_m"] == geometry["pier_positions_m"]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"f_max_hz": 200.0}, "f_max_hz"),  # 846 Hz needed
        ({"wavelet": "cmor0.001-1.5"}, "wavelet"),  # 1088 Hz needed with f_max_hz 15
    ],
)
async def test_settings_no_event_could_meet_are_refused(
    api_factory: Callable[..., Any], change: dict[str, Any], field: str
) -> None:
    """The engine's minimum sampling rate above the service's max_sample_rate_hz: every event
    would be refused, so the registration is."""
    api: Api = await api_factory(max_sample_rate_hz=500.0)
    before = api.stored_state()
    r = await api.client.put("/v1/bridges/b2", json={**_bridge(), **change}, headers=api.auth())
    await _expect_problem(api, r, 422, field, before)
    assert "max_sample_rate_hz 500 Hz" in r.json()["errors"][0]["message"]
    r = await api.client.put("/v1/bridges/b2", json=_bridge(), headers=api.auth())
    assert r.status_code == 201, r.text  # 63.5 Hz with the defaults


async def test_engine_option_type_errors_are_plain(api: Api) -> None:
    """A type error in engine_options names the option, without a Python message."""
    bridge = {**_bridge(), "engine_options": {"ewma_lambda": "x"}}
    r = await api.client.put("/v1/bridges/b2", json=bridge, headers=api.auth())
    assert r.status_code == 422, r.text
    [error] = r.json()["errors"]
    assert error == {
        "field": "engine_options.ewma_lambda",
        "message": "Input should be a valid number",
    }


async def test_numbers_of_the_right_type_are_accepted(api: Api) -> None:
    """An integer is a valid float, top-level and in engine_options; stored as sent."""
    bridge = {**_bridge(), "f_max_hz": 15, "length_m": 120, "spans_m": [20] * 6,
              "engine_options": {**_bridge()["engine_options"], "ewma_lambda": 1}}  # fmt: skip
    r = await api.client.put("/v1/bridges/b2", json=bridge, headers=api.auth())
    assert r.status_code == 201, r.text
    assert r.json()["engine_config"]["f_max_hz"] == 15.0
    assert r.json()["engine_config"]["ewma_lambda"] == 1


async def test_a_single_frequency_band_is_accepted(api: Api) -> None:
    """f_min_hz = f_max_hz is one CWT frequency, which the engine accepts (the schema refused
    it with f_min_hz and f_max_hz given, and accepted it with f_min_hz alone at 15 Hz)."""
    for band in ({"f_min_hz": 10.0, "f_max_hz": 10.0}, {"f_min_hz": 15.0}):
        r = await api.client.put("/v1/bridges/b3", json={**_bridge(), **band}, headers=api.auth())
        assert r.status_code in (200, 201), r.text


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


async def test_other_bodies_chunked_over_the_limit_are_413(api_factory: Callable[..., Any]) -> None:
    """Without a Content-Length the body is streamed: over the limit it is a 413 on every JSON
    route, as with a declared length (FastAPI turned the middleware's refusal into a 400)."""
    api: Api = await api_factory(max_other_bytes=1_000)
    failures = []
    for method, path, body in JSON_BODY_ROUTES:
        data = json.dumps({**body, "comment": "x" * 2_000}).encode()

        async def chunks(data: bytes = data) -> AsyncIterator[bytes]:
            for i in range(0, len(data), 300):
                yield data[i : i + 300]

        before = api.stored_state()
        r = await api.client.request(
            method,
            path,
            content=chunks(),
            headers={**api.auth(), "Content-Type": "application/json"},
        )
        try:
            await _expect_problem(api, r, 413, None, before)
        except AssertionError as exc:
            failures.append(f"{method} {path}: {exc}")
    assert failures == []
    # a chunked body within the limit still reaches the route
    data = json.dumps(JSON_BODY_ROUTES[0][2]).encode()

    async def small() -> AsyncIterator[bytes]:
        for i in range(0, len(data), 50):
            yield data[i : i + 50]

    r = await api.client.put(
        "/v1/bridges/b2",
        content=small(),
        headers={**api.auth(), "Content-Type": "application/json"},
    )
    assert r.status_code == 201, r.text


async def test_a_bridge_named_events_has_the_ordinary_limit(
    api_factory: Callable[..., Any],
) -> None:
    """The event limit is for POST …/{id}/events and …/events:bulk only: PUT of a bridge whose
    id is ``events`` (or ``events:bulk``) was read under the 128 MiB event limit."""
    api: Api = await api_factory(max_other_bytes=1_000)
    big = {**_bridge(), "name": "x" * 150, "spans_m": [1.0] * 190, "pier_positions_m": []}
    for bridge_id in ("events", "events:bulk"):
        before = api.stored_state()
        r = await api.client.put(f"/v1/bridges/{bridge_id}", json=big, headers=api.auth())
        await _expect_problem(api, r, 413, None, before)
    r = await api.client.put("/v1/bridges/events", json=_bridge(), headers=api.auth())
    assert r.status_code == 201, r.text
    r = await api.client.post(
        "/v1/bridges/events/events", json=make_event(1), headers=api.auth("ingest")
    )
    assert r.status_code == 201, r.text


async def test_json_beyond_the_parser_s_limits_names_the_body(seeded: Api) -> None:
    """Valid JSON that Python's parser refuses (an integer of 5000 digits, 5000 nested lists)
    was a bare 400 without ``errors`` on the routes FastAPI parses."""
    huge_int = (
        b'{"name": "x", "spans_m": [20], "pier_positions_m": [], "baseline_events": '
        + (b"9" * 5000)
        + b"}"
    )
    deep = b'{"by": ' + b"[" * 5000 + b"]" * 5000 + b"}"
    failures = []
    for method, path, body in (
        ("PUT", "/v1/bridges/b2", huge_int),
        ("POST", "/v1/bridges/b1/score", huge_int),
        ("POST", "/v1/alarms/1/ack", deep),
        ("PUT", "/v1/bridges/b2", deep),
    ):
        before = seeded.stored_state()
        r = await seeded.client.request(
            method,
            path,
            content=body,
            headers={**seeded.auth(), "Content-Type": "application/json"},
        )
        try:
            await _expect_problem(seeded, r, 400, "body", before)
        except AssertionError as exc:
            failures.append(f"{method} {path}: {exc}")
    assert failures == []


async def test_a_null_body_to_an_alarm_action_is_refused(seeded: Api) -> None:
    """A JSON null was taken as "no body" and the alarm acknowledged; it is a 422 naming the
    body, like any other body that is not an object, and the alarm is unchanged."""
    for action in ("ack", "resolve"):
        for text in ("null", " null\n", "[1]"):
            before = seeded.stored_state()
            r = await seeded.client.post(
                f"/v1/alarms/1/{action}",
                content=text,
                headers={**seeded.auth(), "Content-Type": "application/json"},
            )
            await _expect_problem(seeded, r, 422, "body", before)
