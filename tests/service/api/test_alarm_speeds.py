"""A raised alarm says when its batch held trains outside the baseline's speeds: on a long
healthy run every false alarm was raised while its batch held one (docs/algorithms.md §7)."""

from __future__ import annotations

from typing import Any

import anyio.to_thread
import pytest
from api_support import Api, make_event

pytestmark = pytest.mark.anyio


def _speed(sequence: int) -> float:
    """29-31 m/s (every value in the 10-event baseline); event 21 at 27 m/s, slower than all."""
    return 27.0 if sequence == 21 else 29.0 + 0.5 * (sequence % 5)


async def test_the_speeds_annotation_names_the_trains_outside_the_baselines_range(
    api: Api,
) -> None:
    events = [
        make_event(i, scour=0.3 if i > 20 else 0.0, speed_m_s=_speed(i)) for i in range(1, 31)
    ]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["rejected"] == 0, r.text
    await anyio.to_thread.run_sync(api.process)
    r = await api.client.get("/v1/alarms?limit=1000", headers=api.auth("read"))
    raised: list[dict[str, Any]] = [
        c["alarm"] for c in r.json()["changes"] if c["change"] == "raised"
    ]
    assert raised, "the synthetic scour raises alarms"
    with_21 = 0
    for alarm in raised:
        b, at = int(alarm["labels"]["batch_size"]), alarm["raised_at_sequence"]
        notes = alarm["annotations"]
        if at - b + 1 <= 21 <= at:  # the raising batch holds the slow train
            with_21 += 1
            assert notes["speeds"].startswith(
                f"1 of the {b} trains of the batch that raised this alarm ran outside the "
                "baseline's speeds (29.00 to 31.00 m/s): event 21 at 27.00 m/s."
            ), notes
        else:
            assert "speeds" not in notes, notes
    assert with_21 >= 1, [(a["labels"], a["raised_at_sequence"]) for a in raised]
