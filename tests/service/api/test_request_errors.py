"""Clear refusals of odd requests: a non-finite wait, a bad ``Last-Event-ID``, a too-long
``by``, a compressed body, duplicate object keys; each a problem document naming the field,
and nothing stored changes."""

from __future__ import annotations

import gzip
import json
from typing import Any

import pytest
from api_support import ANSWER, BRIDGE, Api, make_event

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"


def _expect(api: Api, r: Any, status: int, field: str, before: list[Any]) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    doc: dict[str, Any] = r.json()
    assert field in [e["field"] for e in doc.get("errors", [])], doc
    assert api.stored_state() == before
    return doc


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf"])
async def test_a_wait_must_be_a_finite_number(api: Api, value: str) -> None:
    before = api.stored_state()
    r = await api.client.get(f"/v1/alarms?wait_s={value}", headers=api.auth("read"))
    doc = _expect(api, r, 422, "wait_s", before)
    assert "finite number" in doc["errors"][0]["message"], doc
    r = await api.client.get(f"/v1/alarms/stream?close_after_s={value}", headers=api.auth("read"))
    doc = _expect(api, r, 422, "close_after_s", before)
    assert "finite number" in doc["errors"][0]["message"], doc


@pytest.mark.parametrize("value", ["abc", "-1", "1" * 19, "١٢"])
async def test_a_bad_last_event_id_names_the_header(api: Api, value: str) -> None:
    before = api.stored_state()
    r = await api.client.get(
        "/v1/alarms/stream",
        headers={**api.auth("read"), "Last-Event-ID": value.encode()},
    )
    _expect(api, r, 422, "Last-Event-ID", before)
    r = await api.client.get(f"/v1/alarms/stream?after={value}", headers=api.auth("read"))
    _expect(api, r, 422, "after", before)


async def test_a_cursor_past_the_newest_change_is_refused(api: Api) -> None:
    """A cursor this database never handed out (e.g. of a database since restored) had been
    echoed back as next_cursor with an empty feed: the client would wait for ever. It is a
    422 that states the newest cursor; the newest cursor itself is fine."""
    before = api.stored_state()
    r = await api.client.get("/v1/alarms?after=999999999999999999", headers=api.auth("read"))
    doc = _expect(api, r, 422, "after", before)
    assert "newest cursor 0" in doc["errors"][0]["message"], doc
    r = await api.client.get(
        "/v1/alarms/stream?close_after_s=0.2",
        headers={**api.auth("read"), "Last-Event-ID": "7"},
    )
    _expect(api, r, 422, "Last-Event-ID", before)
    r = await api.client.get("/v1/alarms?after=0", headers=api.auth("read"))
    assert r.status_code == 200 and r.json() == {"changes": [], "next_cursor": 0}, r.text


@pytest.mark.parametrize("path", ["/v1/alarms", "/v1/alarms/stream", "/v1/dashboard/alarms"])
async def test_an_unknown_bridge_filter_names_bridge_id(api: Api, path: str) -> None:
    before = api.stored_state()
    r = await api.client.get(f"{path}?bridge_id=nob", headers=api.auth("read"))
    _expect(api, r, 404, "bridge_id", before)


async def test_a_long_by_is_counted_in_characters(api: Api) -> None:
    for action in ("ack", "resolve"):
        for body, field, most in (({"by": "x" * 201}, "by", 200), ({"comment": "x" * 2001},
                                  "comment", 2000)):  # fmt: skip
            before = api.stored_state()
            r = await api.client.post(f"/v1/alarms/1/{action}", json=body, headers=api.auth())
            doc = _expect(api, r, 422, field, before)
            assert doc["errors"][0]["message"] == f"String should have at most {most} characters"


def _routes() -> list[tuple[str, str, str, bytes]]:
    """(role, method, path, a valid JSON body) of every route that takes a JSON body."""
    return [
        ("ingest", "POST", "/v1/bridges/b1/events", json.dumps(make_event(1)).encode()),
        ("ingest", "POST", "/v1/bridges/b1/events:bulk", json.dumps([make_event(1)]).encode()),
        ("admin", "PUT", "/v1/bridges/b2", json.dumps(BRIDGE).encode()),
        ("read", "POST", "/v1/bridges/b1/score", json.dumps(ANSWER).encode()),
        ("admin", "POST", "/v1/alarms/1/ack", b'{"by": "inspector"}'),
        ("admin", "POST", "/v1/alarms/1/resolve", b'{"by": "inspector"}'),
    ]


@pytest.mark.parametrize("encoding", ["gzip", "deflate", "br", "identity, gzip"])
async def test_a_compressed_body_is_refused_as_such(api: Api, encoding: str) -> None:
    """Not "not valid JSON": the service decodes no Content-Encoding and says so (415)."""
    failures = []
    for role, method, path, body in _routes():
        before = api.stored_state()
        r = await api.client.request(
            method,
            path,
            content=gzip.compress(body),
            headers={**api.auth(role), "Content-Type": "application/json",
                     "Content-Encoding": encoding},
        )  # fmt: skip
        try:
            doc = _expect(api, r, 415, "Content-Encoding", before)
            assert "Content-Encoding" in doc["detail"] and "not supported" in doc["detail"]
            assert r.headers["accept-encoding"] == "identity"
        except AssertionError as exc:
            failures.append(f"{method} {path}: {exc}")
    assert failures == []


async def test_identity_is_no_encoding(api: Api) -> None:
    r = await api.client.post(
        "/v1/bridges/b1/events",
        json=make_event(1),
        headers={**api.auth("ingest"), "Content-Encoding": "identity"},
    )
    assert r.status_code == 201, r.text


def _twice(body: bytes, key: str, value: str) -> bytes:
    """``body`` (a JSON object) with ``"key": value`` added in front: the key twice."""
    assert body.startswith(b"{") and f'"{key}"'.encode() in body
    return b'{"' + key.encode() + b'": ' + value.encode() + b", " + body[1:]


async def test_duplicate_keys_are_refused_on_every_json_route(api: Api) -> None:
    """Which of two values counts would be a guess (the last one won): a 400 naming the key."""
    event = json.dumps(make_event(1)).encode()
    cases = [
        ("ingest", "POST", "/v1/bridges/b1/events", _twice(event, "sequence", "5"), "sequence"),
        ("ingest", "POST", "/v1/bridges/b1/events", _twice(event, "event_id", '"x"'), "event_id"),
        ("ingest", "POST", "/v1/bridges/b1/events",
         event.replace(b'"speed_m_s"', b'"speed_m_s": 31.0, "\\u0073peed_m_s"'), "speed_m_s"),
        ("ingest", "POST", "/v1/bridges/b1/events:bulk",
         b"[" + json.dumps(make_event(2)).encode() + b", " + _twice(event, "sequence", "5") + b"]",
         "[1].sequence"),
        ("admin", "PUT", "/v1/bridges/b2", _twice(json.dumps(BRIDGE).encode(), "name", '"x"'),
         "name"),
        ("admin", "PUT", "/v1/bridges/b2",
         json.dumps(BRIDGE).encode().replace(b'"engine_options": {',
                                             b'"engine_options": {"seed": 1, "seed": 2, '),
         "engine_options.seed"),
        ("read", "POST", "/v1/bridges/b1/score",
         _twice(json.dumps(ANSWER).encode(), "onset_sequence", "3"), "onset_sequence"),
        ("read", "POST", "/v1/bridges/b1/score",
         json.dumps(ANSWER).encode().replace(b'"scoured": f', b'"scoured": true, "scoured": f'),
         "events[0].scoured"),
        ("admin", "POST", "/v1/alarms/1/ack", b'{"by": "a", "by": "b"}', "by"),
        ("admin", "POST", "/v1/alarms/1/resolve", b'{"comment": "a", "comment": "b"}', "comment"),
    ]  # fmt: skip
    failures = []
    for role, method, path, body, field in cases:
        before = api.stored_state()
        r = await api.client.request(
            method,
            path,
            content=body,
            headers={**api.auth(role), "Content-Type": "application/json"},
        )
        try:
            doc = _expect(api, r, 400, field, before)
            assert doc["errors"] == [{"field": field, "message": "duplicate key"}], doc
            assert f"'{field}' appears twice" in doc["detail"], doc
        except AssertionError as exc:
            failures.append(f"{method} {path} {field}: {exc}")
    assert failures == []


async def test_a_lone_surrogate_in_a_named_field_is_echoed_escaped(api: Api) -> None:
    """JSON may carry a lone surrogate (``\\udc00``), which UTF-8 cannot encode; a problem that
    names such a key had failed into a 500. It is a 4xx naming the key, written back escaped."""
    options = (
        json.dumps(BRIDGE)
        .encode()
        .replace(b'"engine_options": {', b'"engine_options": {"\\udc00x": 1, ')
    )
    cases = [
        ("PUT", "/v1/bridges/b2", options, 422, "engine_options.\udc00x"),
        ("PUT", "/v1/bridges/b2", b'{"\\ud800": 1, "\\ud800": 2}', 400, "\ud800"),
        ("POST", "/v1/bridges/b1/score", b'{"\\ud800": 1, "\\ud800": 2}', 400, "\ud800"),
        ("POST", "/v1/alarms/1/resolve", b'{"\\udc00": 1, "\\udc00": 2}', 400, "\udc00"),
    ]
    for method, path, body, status, field in cases:
        before = api.stored_state()
        r = await api.client.request(
            method, path, content=body, headers={**api.auth(), "Content-Type": "application/json"}
        )
        _expect(api, r, status, field, before)
        assert b"\\u" in r.content, r.content  # the surrogate escaped, the rest UTF-8


async def test_a_duplicate_key_refuses_only_its_ndjson_line(api: Api) -> None:
    lines = [json.dumps(make_event(1)).encode(), _twice(json.dumps(make_event(2)).encode(),
             "sequence", "7"), json.dumps(make_event(3)).encode()]  # fmt: skip
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk",
        content=b"\n".join(lines),
        headers={**api.auth("ingest"), "Content-Type": "application/x-ndjson"},
    )
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [x["status"] for x in results] == [201, 400, 201]
    assert results[1]["errors"] == [{"field": "sequence", "message": "duplicate key"}]
    assert results[1]["event_id"] == "b1-000002" and results[1]["sequence"] is None
    status = await api.status("b1")
    assert status["events_stored"] == 2


async def test_equal_keys_in_different_objects_are_fine(api: Api) -> None:
    """Keys repeat across objects (every event of a bulk, every event of an answer key)."""
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk",
        json=[make_event(1), make_event(2)],
        headers=api.auth("ingest"),
    )
    assert r.status_code == 200 and r.json()["stored"] == 2, r.text
    r = await api.client.post("/v1/bridges/b1/score", json=ANSWER, headers=api.auth("read"))
    assert r.status_code == 200, r.text
