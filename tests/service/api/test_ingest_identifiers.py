"""A refused event keeps its identity: bulk results carry the event_id and sequence an invalid
item had (when they were valid themselves), and the ingest log line of a refused event names
its sequence, event_id and reason (docs/api.md, docs/operations.md)."""

from __future__ import annotations

import json
import logging
from typing import Any

import pytest
from api_support import Api, make_event

pytestmark = pytest.mark.anyio


def _bad(n: int, /, **changes: Any) -> dict[str, Any]:
    return {**make_event(n), **changes}


@pytest.mark.parametrize("ndjson", [False, True])
async def test_bulk_results_name_the_invalid_items(api: Api, ndjson: bool) -> None:
    items: list[Any] = [
        make_event(1),
        _bad(2, speed_m_s=-1.0),  # refused by the wire schema
        _bad(3, speed_m_s=3000.0),  # refused against the limits
        _bad(4, sequence="4"),  # the sequence itself is bad: not echoed
        _bad(5, event_id="../etc/passwd"),  # the event_id itself is bad: not echoed
        _bad(6, sequence=True),
        [make_event(7)],  # not an object: nothing to echo
    ]
    if ndjson:
        body = "\n".join(json.dumps(i) for i in items).encode()
        headers = {**api.auth("ingest"), "Content-Type": "application/x-ndjson"}
    else:
        body = json.dumps(items).encode()
        headers = {**api.auth("ingest"), "Content-Type": "application/json"}
    r = await api.client.post("/v1/bridges/b1/events:bulk", content=body, headers=headers)
    assert r.status_code == 200, r.text
    got = [(i["index"], i["event_id"], i["sequence"], i["status"]) for i in r.json()["results"]]
    assert got == [
        (0, "b1-000001", 1, 201),
        (1, "b1-000002", 2, 422),
        (2, "b1-000003", 3, 422),
        (3, "b1-000004", None, 422),
        (4, None, 5, 422),
        (5, "b1-000006", None, 422),
        (6, None, None, 422),
    ]
    assert r.json()["results"][1]["errors"][0]["field"] == "speed_m_s"


def _ingest_records(caplog: pytest.LogCaptureFixture) -> list[dict[str, Any]]:
    keys = ("message", "bridge_id", "sequence", "event_id", "status", "reason")
    return [
        {k: r.__dict__[k] for k in keys if k in r.__dict__ or k == "message"}
        for r in caplog.records
        if r.name == "scourwatch.ingest"
    ]


async def test_refused_events_are_logged_with_their_identity(
    api: Api, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="scourwatch.ingest")
    cases = [
        (json.dumps(_bad(3, speed_m_s=-1.0)), "b1"),  # refused at parse time
        (json.dumps(_bad(4, sequence="4")), "b1"),  # its sequence is the problem
        (json.dumps(make_event(5))[:-5], "b1"),  # not JSON: nothing known
        (json.dumps(make_event(6)), "nowhere"),  # unknown bridge (404)
    ]
    for body, bridge_id in cases:
        r = await api.client.post(
            f"/v1/bridges/{bridge_id}/events",
            content=body.encode(),
            headers={**api.auth("ingest"), "Content-Type": "application/json"},
        )
        assert r.status_code in (400, 404, 422), r.text
    assert _ingest_records(caplog) == [
        {"message": "event refused", "bridge_id": "b1", "sequence": 3, "event_id": "b1-000003",
         "status": 422, "reason": "invalid"},
        {"message": "event refused", "bridge_id": "b1", "event_id": "b1-000004", "status": 422,
         "reason": "invalid"},
        {"message": "event refused", "bridge_id": "b1", "status": 400, "reason": "malformed"},
        {"message": "event refused", "bridge_id": "nowhere", "sequence": 6,
         "event_id": "b1-000006", "status": 404, "reason": "unknown_bridge"},
    ]  # fmt: skip
