"""Ingest refuses what the engine would refuse: the sampling rate and the record length are
checked with the engine's own requirements (service.detection), so an event accepted with 201 is
never lost to the engine later for its rate or its length."""

from __future__ import annotations

from typing import Any

import pytest
from api_support import BRIDGE, Api, make_event

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"


async def _status(api: Api, bridge_id: str) -> dict[str, Any]:
    r = await api.client.get(f"/v1/bridges/{bridge_id}", headers=api.auth("read"))
    assert r.status_code == 200, r.text
    doc: dict[str, Any] = r.json()
    return doc


async def _refused(api: Api, bridge_id: str, event: dict[str, Any], field: str) -> str:
    before = api.stored_state()
    r = await api.client.post(
        f"/v1/bridges/{bridge_id}/events", json=event, headers=api.auth("ingest")
    )
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    errors = r.json()["errors"]
    assert [e["field"] for e in errors] == [field], errors
    assert api.stored_state() == before
    message: str = errors[0]["message"]
    return message


@pytest.mark.parametrize(
    ("engine_settings", "minimum_hz"),
    [({}, "63.5"), ({"f_max_hz": 10.0}, "42.4"), ({"wavelet": "cmor2-1"}, "65.5")],
)
async def test_sample_rates_below_the_engines_minimum_are_refused(
    api: Api, engine_settings: dict[str, Any], minimum_hz: str
) -> None:
    r = await api.client.put(
        "/v1/bridges/r", json={**BRIDGE, **engine_settings}, headers=api.auth()
    )
    assert r.status_code == 201, r.text
    # above 2 x f_max_hz, which is all the ingest checked, but below what the engine needs
    for rate in (31.0, 2.0 * 15.0 + 1.0, float(minimum_hz) - 0.2):
        message = await _refused(
            api, "r", make_event(1, sample_rate_hz=rate, bridge_id="r"), "sample_rate_hz"
        )
        assert f"at least {minimum_hz} Hz" in message, message
    # the minimum as stated is accepted, and the engine takes it
    ok = make_event(1, sample_rate_hz=float(minimum_hz), bridge_id="r")
    r = await api.client.post("/v1/bridges/r/events", json=ok, headers=api.auth("ingest"))
    assert r.status_code == 201, r.text
    api.process("r")
    status = await _status(api, "r")
    assert status["processed_through_sequence"] == 1 and status["lost_sequences"] == []
