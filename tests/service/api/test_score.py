"""``POST /v1/bridges/{id}/score`` takes an answer key (``scour-events-answer/1``) with strict
JSON types: a bad type was a 500 (or was scored: ``"25"`` as 25, ``true`` as 1), a missing
field was scored as a healthy bridge."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from api_support import ANSWER, Api

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"
SCHEMAS = Path(__file__).resolve().parents[3] / "docs" / "schemas"

_DROP = object()


def _with(**changes: Any) -> dict[str, Any]:
    out = json.loads(json.dumps(ANSWER))
    for key, value in changes.items():
        if value is _DROP:
            out.pop(key)
        else:
            out[key] = value
    return out


def _event(**changes: Any) -> dict[str, Any]:
    return _with(events=[{**ANSWER["events"][0], **changes}])


# (name, raw JSON body, field named in the 422)
BAD: list[tuple[str, str, str]] = [
    ("onset a string", json.dumps(_with(onset_sequence="abc")), "onset_sequence"),
    ("onset a numeric string", json.dumps(_with(onset_sequence="25")), "onset_sequence"),
    ("onset a list", json.dumps(_with(onset_sequence=[1])), "onset_sequence"),
    ("onset a boolean", json.dumps(_with(onset_sequence=True)), "onset_sequence"),
    ("onset negative", json.dumps(_with(onset_sequence=-5)), "onset_sequence"),
    ("onset zero", json.dumps(_with(onset_sequence=0)), "onset_sequence"),
    ("onset a float", json.dumps(_with(onset_sequence=25.0)), "onset_sequence"),
    ("onset too large", json.dumps(_with(onset_sequence=2**31)), "onset_sequence"),
    ("onset 1e400", json.dumps(_with(onset_sequence=7)).replace(": 7,", ": 1e400,", 1),
     "onset_sequence"),
    ("onset missing", json.dumps(_with(onset_sequence=_DROP)), "onset_sequence"),
    ("start a string", json.dumps(_with(bridge_start_m="x")), "bridge_start_m"),
    ("start an object", json.dumps(_with(bridge_start_m={})), "bridge_start_m"),
    ("start missing", json.dumps(_with(bridge_start_m=_DROP)), "bridge_start_m"),
    ("pier a string", json.dumps(_with(pier_position_m="x")), "pier_position_m"),
    ("pier NaN", json.dumps(_with(pier_position_m=float("nan"))), "pier_position_m"),
    ("pier Infinity", json.dumps(_with(pier_position_m=float("inf"))), "pier_position_m"),
    ("severity 1", json.dumps(_with(severity=1.0)), "severity"),
    ("seed a string", json.dumps(_with(seed="1")), "seed"),
    ("length zero", json.dumps(_with(bridge_length_m=0.0)), "bridge_length_m"),
    ("events missing", json.dumps(_with(events=_DROP)), "events"),
    ("event sequence a string", json.dumps(_event(sequence="1")), "events[0].sequence"),
    ("event scoured a number", json.dumps(_event(scoured=1)), "events[0].scoured"),
    ("event field missing", json.dumps(_with(events=[{"sequence": 1}])), "events[0].speed_m_s"),
    ("wrong format", json.dumps(_with(format="scour-events-answer/2")), "format"),
    ("format alone", json.dumps({"format": "scour-events-answer/1"}), "onset_sequence"),
    ("not an object", json.dumps([ANSWER]), "body"),
]  # fmt: skip


async def test_bad_answers_are_422_naming_the_field(api: Api) -> None:
    failures = []
    for name, body, field in BAD:
        before = api.stored_state()
        r = await api.client.post(
            "/v1/bridges/b1/score",
            content=body.encode(),
            headers={**api.auth("read"), "Content-Type": "application/json"},
        )
        try:
            assert r.status_code == 422, r.text
            assert r.headers["content-type"].startswith(PROBLEM)
            assert field in [e["field"] for e in r.json()["errors"]], r.json()
            assert api.stored_state() == before
        except AssertionError as exc:
            failures.append(f"{name}: {exc}")
    assert failures == []


async def test_a_valid_answer_is_scored(api: Api) -> None:
    """No alarms yet: a scoured answer is not detected; a healthy one (onset and pier null, as
    the simulator writes it) has no false alarm; integers are valid numbers."""
    schema = json.loads((SCHEMAS / "scour-events-1.answer.schema.json").read_text())
    for answer in (ANSWER, _with(onset_sequence=None, pier_position_m=None, severity=0)):
        r = await api.client.post("/v1/bridges/b1/score", json=answer, headers=api.auth("read"))
        jsonschema.Draft202012Validator(schema).validate(answer)  # what the schema describes
        assert r.status_code == 200, r.text
        doc = r.json()
        assert doc["detected"] is False and doc["false_alarms_before_onset"] == 0
        assert doc["alarms"] == 0 and doc["bridge_start_error_m"] is None
