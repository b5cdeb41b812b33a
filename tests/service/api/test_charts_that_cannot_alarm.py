"""A control limit the alarm-driving indicator can never reach is stated in the bridge status
(`charts_that_cannot_alarm`), not left in the baseline's provenance for someone to find."""

from __future__ import annotations

import pytest
from api_support import BRIDGE, Api, make_event

from service.detection.indicator import Z2_CLIP

pytestmark = pytest.mark.anyio


async def _established(api: Api, bridge_id: str, **settings: object) -> dict[str, object]:
    r = await api.client.put(
        f"/v1/bridges/{bridge_id}", json={**BRIDGE, **settings}, headers=api.auth()
    )
    assert r.status_code == 201, r.text
    status = await api.status(bridge_id)
    assert status["charts_that_cannot_alarm"] == []  # collecting: nothing calibrated yet
    events = [make_event(i, bridge_id=bridge_id) for i in range(1, 11)]
    r = await api.client.post(
        f"/v1/bridges/{bridge_id}/events:bulk", json=events, headers=api.auth("ingest")
    )
    assert r.status_code == 200 and r.json()["stored"] == 10, r.text
    api.process(bridge_id)
    status = await api.status(bridge_id)
    assert status["baseline_state"] == "established", status
    return status


async def test_unreachable_limits_of_the_alarm_indicator_are_in_the_status(api: Api) -> None:
    status = await _established(api, "small")
    r = await api.client.get("/v1/bridges/small/baseline", headers=api.auth("read"))
    assert r.status_code == 200, r.text
    base = r.json()
    unreachable = sorted(
        f"improved/{lim['batch_size']}/{lim['chart']}"
        for lim in base["limits"]
        if lim["indicator"] == "improved" and lim["limit"] >= Z2_CLIP
    )
    # a 10-event baseline with batches of 5: the moving chart's limit is out of reach
    assert "improved/5/moving" in unreachable, base["limits"]
    assert sorted(status["charts_that_cannot_alarm"]) == unreachable
    assert sorted(base["provenance"]["calibration"]["limits_out_of_reach"]) == unreachable


async def test_a_paper_driven_bridge_lists_none(api: Api) -> None:
    """The paper's S.I. is not bounded: its limits are always within reach."""
    status = await _established(api, "paper", indicator="paper")
    assert status["charts_that_cannot_alarm"] == []
