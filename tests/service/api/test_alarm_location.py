"""An open alarm's location follows its episode's out-of-control batches; a resolved one keeps
the location the person resolved it on (the bug hunt's case: a resolved alarm was rewritten to
name another pier, as if that pier had been inspected)."""

from __future__ import annotations

import itertools
from typing import Any

import anyio.to_thread
import numpy as np
import pytest
from api_support import Api, make_event

pytestmark = pytest.mark.anyio


def _event(sequence: int, scour_at_m: tuple[float, float] | None) -> dict[str, Any]:
    """A synthetic event whose 6.5 Hz 'scour' component lies over ``scour_at_m`` metres from
    the recording start (the bridge starts about 60 m in)."""
    ev = make_event(sequence)
    if scour_at_m is not None:
        n = len(ev["accel_m_s2"])
        x_m = ev["speed_m_s"] * np.arange(n) / ev["sample_rate_hz"]
        t = np.arange(n) / ev["sample_rate_hz"]
        on = (x_m > scour_at_m[0]) & (x_m < scour_at_m[1])
        accel = np.asarray(ev["accel_m_s2"]) + 0.3 * np.sin(2 * np.pi * 6.5 * t) * on
        ev["accel_m_s2"] = [float(a) for a in accel]
    return ev


async def _post(api: Api, events: list[dict[str, Any]]) -> None:
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["rejected"] == 0, r.text


async def _alarm(api: Api, alarm_id: int) -> dict[str, Any]:
    r = await api.client.get(f"/v1/alarms/{alarm_id}", headers=api.auth("read"))
    assert r.status_code == 200, r.text
    doc: dict[str, Any] = r.json()
    return doc


def _where(alarm: dict[str, Any]) -> tuple[Any, ...]:
    notes = alarm["annotations"]
    return alarm["location_m"], alarm["nearest_pier_m"], notes["summary"], notes["inspect"]


async def test_a_resolved_alarm_keeps_its_location_while_an_open_one_follows(api: Api) -> None:
    """Scour over 70-90 m raises two alarms (batches of 5 and 10, EWMA) near the 60 m pier;
    one is resolved (inspected there). The change then moves to 20-40 m while both charts stay
    out of control: the open alarm follows it to the 40 m pier, the resolved one still says
    what the person resolved."""
    far = (130.0, 150.0)  # about 70-90 m along the bridge
    near = (80.0, 100.0)  # about 20-40 m
    await _post(api, [_event(i, far if i > 10 else None) for i in range(1, 41)])
    await anyio.to_thread.run_sync(api.process)
    r = await api.client.get("/v1/bridges/b1", headers=api.auth("read"))
    ids = sorted(a["id"] for a in r.json()["open_alarms"])
    assert len(ids) >= 2, r.json()["open_alarms"]
    resolved_id, open_id = ids[0], ids[1]
    r = await api.client.post(
        f"/v1/alarms/{resolved_id}/resolve", json={"by": "diver"}, headers=api.auth()
    )
    assert r.status_code == 200 and r.json()["status"] == "resolved", r.text
    at_resolve = _where(await _alarm(api, resolved_id))
    open_before = _where(await _alarm(api, open_id))
    assert at_resolve[1] == open_before[1] == 60.0

    await _post(api, [_event(i, near) for i in range(41, 121)])
    await anyio.to_thread.run_sync(api.process)
    resolved = await _alarm(api, resolved_id)
    still_open = await _alarm(api, open_id)
    assert still_open["engine_state"] == "active" and still_open["status"] == "firing"
    assert still_open["nearest_pier_m"] == 40.0  # the open alarm follows the change
    # and says so in the feed (a pager following it learns the pier to inspect now); the
    # resolved one does not
    r = await api.client.get("/v1/alarms?limit=1000", headers=api.auth("read"))
    moves = [c for c in r.json()["changes"] if c["change"] == "relocated"]
    assert {c["alarm"]["id"] for c in moves} == {open_id}, moves
    assert moves[-1]["alarm"]["nearest_pier_m"] == 40.0
    assert moves[-1]["alarm"]["annotations"]["inspect"].startswith("the pier at 40 m first")
    assert all(41 <= c["sequence"] <= 120 for c in moves)
    piers = [c["alarm"]["nearest_pier_m"] for c in moves]
    assert all(a != b for a, b in itertools.pairwise(piers)), piers  # only moves
    assert resolved["engine_state"] == "active"  # its chart is still out of control
    assert _where(resolved) == at_resolve  # but what was resolved stays as it was
    assert resolved["resolved_by"] == "diver"

    # back in control (the scour 'repaired'): clearing fixes the open alarm's location over
    # its whole episode, and leaves the resolved one as it was
    await _post(api, [_event(i, None) for i in range(121, 241)])
    await anyio.to_thread.run_sync(api.process)
    resolved = await _alarm(api, resolved_id)
    assert resolved["engine_state"] == "cleared" and _where(resolved) == at_resolve
    assert (await _alarm(api, open_id))["engine_state"] == "cleared"
