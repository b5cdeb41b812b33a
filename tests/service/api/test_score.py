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


def _healthy() -> dict[str, Any]:
    """The key of a bridge that stays healthy, as the simulator writes it."""
    out = _with(onset_sequence=None, pier_position_m=None, severity=0)
    for ev in out["events"]:
        ev["scoured"] = False
    return out


def _healthy_but_last_scoured() -> dict[str, Any]:
    out = _healthy()
    out["events"][-1]["scoured"] = True
    return out


def _flip(i: int) -> dict[str, Any]:
    out = _with()
    out["events"][i]["scoured"] = not out["events"][i]["scoured"]
    return out


def _renumber(i: int, sequence: int) -> dict[str, Any]:
    out = _with()
    out["events"][i]["sequence"] = sequence
    return out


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
    # keys that contradict themselves (the simulator never writes one)
    ("onset without a pier", json.dumps(_with(pier_position_m=None)), "pier_position_m"),
    ("onset with severity 0", json.dumps(_with(severity=0)), "severity"),
    ("onset after the last event", json.dumps(_with(onset_sequence=31)), "onset_sequence"),
    ("healthy with a pier", json.dumps({**_healthy(), "pier_position_m": 40.0}),
     "pier_position_m"),
    ("healthy with a severity", json.dumps({**_healthy(), "severity": 0.3}), "severity"),
    ("scoured before the onset", json.dumps(_flip(23)), "events[23].scoured"),
    ("healthy from the onset", json.dumps(_flip(24)), "events[24].scoured"),
    ("healthy key, a scoured event", json.dumps(_healthy_but_last_scoured()),
     "events[29].scoured"),
    ("events out of order", json.dumps(_renumber(3, 5)), "events[3].sequence"),
    # another bridge's key (b1 is 120 m, piers at 20 … 100 m)
    ("another bridge's length", json.dumps(_with(bridge_length_m=160.0)), "bridge_length_m"),
    ("a pier not on this bridge", json.dumps(_with(pier_position_m=45.0)), "pier_position_m"),
    # the bridge's baseline is its first 10 events: a scour from inside it was scored
    ("an onset inside the healthy baseline", json.dumps(_with(
        onset_sequence=10,
        events=[{**e, "scoured": e["sequence"] >= 10} for e in ANSWER["events"]],
    )), "onset_sequence"),
    ("an onset at event 1", json.dumps(_with(
        onset_sequence=1, events=[{**e, "scoured": True} for e in ANSWER["events"]],
    )), "onset_sequence"),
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
    for answer in (ANSWER, _healthy()):
        r = await api.client.post("/v1/bridges/b1/score", json=answer, headers=api.auth("read"))
        jsonschema.Draft202012Validator(schema).validate(answer)  # what the schema describes
        assert r.status_code == 200, r.text
        doc = r.json()
        assert doc["detected"] is False and doc["false_alarms_before_onset"] == 0
        assert doc["alarms"] == 0 and doc["bridge_start_error_m"] is None
        # nothing processed yet: provisional
        assert (doc["answer_events"], doc["events_analysed"], doc["complete"]) == (30, 0, False)


async def test_the_score_is_provisional_until_processing_reaches_the_keys_last_event(
    api: Api,
) -> None:
    """A score asked for while events are still being processed says so (the bug hunt's
    replay-then-score case read as final), and the key must describe every stored event."""
    from api_support import make_event

    async def post(sequences: range) -> None:
        r = await api.client.post(
            "/v1/bridges/b1/events:bulk",
            json=[make_event(i) for i in sequences],
            headers=api.auth("ingest"),
        )
        assert r.status_code == 200 and r.json()["stored"] == len(sequences), r.text

    async def score(answer: dict[str, Any]) -> Any:
        return await api.client.post("/v1/bridges/b1/score", json=answer, headers=api.auth("read"))

    await post(range(1, 13))
    api.process()
    await post(range(13, 31))  # stored, not processed yet
    doc = (await score(ANSWER)).json()
    assert (doc["processed_through_sequence"], doc["complete"]) == (12, False), doc
    assert (doc["answer_events"], doc["events_analysed"]) == (30, 12)
    api.process()
    doc = (await score(ANSWER)).json()
    assert (doc["processed_through_sequence"], doc["complete"]) == (30, True), doc
    # a key of 24 events for a bridge that stored 30 is not its key
    short = _healthy()
    short["events"] = short["events"][:24]
    before = api.stored_state()
    r = await score(short)
    assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM), r.text
    assert [e["field"] for e in r.json()["errors"]] == ["events"], r.json()
    assert r.json()["errors"][0]["message"] == (
        "field 'events': the key describes events 1 to 24, but events are stored up to "
        "sequence 30: this is not their answer key"
    )
    assert api.stored_state() == before
    # a key of 30 events of other trains (another dataset's) is not its key either
    other = _healthy()
    other["events"][6]["speed_m_s"] = 29.1
    r = await score(other)
    assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM), r.text
    assert [e["field"] for e in r.json()["errors"]] == ["events[6].speed_m_s"], r.json()
    assert "event 7" in r.json()["errors"][0]["message"], r.json()
    assert api.stored_state() == before


async def test_a_key_short_of_the_stored_events_names_the_highest_stored_sequence(
    api: Api,
) -> None:
    """Sequences 1-10 and 12 stored, 11 missing (10 processed): a key of 10 events was refused
    as "12 events were analysed"; it is refused naming sequence 12, the highest stored."""
    from api_support import make_event

    events = [make_event(i) for i in (*range(1, 11), 12)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["stored"] == 11, r.text
    api.process()
    short = _healthy()
    short["events"] = short["events"][:10]
    before = api.stored_state()
    r = await api.client.post("/v1/bridges/b1/score", json=short, headers=api.auth("read"))
    assert r.status_code == 422, r.text
    assert r.json()["errors"] == [
        {
            "field": "events",
            "message": "field 'events': the key describes events 1 to 10, but events are "
            "stored up to sequence 12: this is not their answer key",
        }
    ]
    assert api.stored_state() == before
