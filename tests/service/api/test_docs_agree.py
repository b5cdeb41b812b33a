"""What docs/api.md and docs/schemas say agrees with what the service does: an unknown
``bridge_id`` filter is the documented 404 (it was an empty list), every alarm field is
documented, and the event schema states the service's limits."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jsonschema
import pytest
from api_support import Api, make_event

from service.schemas import MAX_SEQUENCE, AlarmOut, WireEvent

pytestmark = pytest.mark.anyio

DOCS = Path(__file__).resolve().parents[3] / "docs"


@pytest.mark.parametrize(
    "path", ["/v1/alarms", "/v1/alarms/stream?close_after_s=0.1", "/v1/dashboard/alarms"]
)
async def test_an_unknown_bridge_filter_is_404(api: Api, path: str) -> None:
    sep = "&" if "?" in path else "?"
    before = api.stored_state()
    r = await api.client.get(f"{path}{sep}bridge_id=nope", headers=api.auth("read"))
    assert r.status_code == 404, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "unknown bridge 'nope'" in r.json()["detail"]
    assert api.stored_state() == before
    r = await api.client.get(f"{path}{sep}bridge_id=b1", headers=api.auth("read"))
    assert r.status_code == 200, r.text


def test_every_alarm_field_is_documented() -> None:
    text = (DOCS / "api.md").read_text()
    section = text[text.index("An alarm (Alertmanager-style)") :]
    section = section[: section.index("\n### ")]
    documented = set(re.findall(r"`([a-z_]+)`", section))
    assert set(AlarmOut.model_fields) <= documented, set(AlarmOut.model_fields) - documented
    assert {"acknowledged_comment", "resolved_comment"} <= documented


def test_the_event_schema_states_the_service_limits() -> None:
    schema = json.loads((DOCS / "schemas" / "scour-events-1.event.schema.json").read_text())
    props = schema["properties"]
    assert props["sequence"]["maximum"] == MAX_SEQUENCE
    [recorded_at_max] = [
        m.max_length
        for m in WireEvent.model_fields["recorded_at"].metadata
        if hasattr(m, "max_length")
    ]
    assert props["recorded_at"]["maxLength"] == recorded_at_max == 40
    validator = jsonschema.Draft202012Validator(schema)
    event = make_event(1)
    validator.validate({**event, "sequence": MAX_SEQUENCE})
    assert not validator.is_valid({**event, "sequence": MAX_SEQUENCE + 1})
    assert not validator.is_valid({**event, "recorded_at": "2026-01-01T06:00:00." + "0" * 20 + "Z"})


async def test_the_service_refuses_what_the_schema_refuses(api: Api) -> None:
    for change in ({"sequence": MAX_SEQUENCE + 1},
                   {"recorded_at": "2026-01-01T06:00:00." + "0" * 20 + "Z"}):  # fmt: skip
        r = await api.client.post(
            "/v1/bridges/b1/events", json={**make_event(1), **change}, headers=api.auth("ingest")
        )
        assert r.status_code == 422, r.text
        assert [e["field"] for e in r.json()["errors"]] == list(change)
