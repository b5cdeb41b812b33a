"""Paging ``GET …/indicator`` by ``after_sequence``/``limit`` returns every point exactly once:
a page never splits a sequence (it once ended inside one, and the next page, starting after
that sequence, skipped the rest of it)."""

from __future__ import annotations

from typing import Any

import pytest
from api_support import Api

from storage import repository

pytestmark = pytest.mark.anyio

_COMBOS = [(i, c) for i in ("improved", "paper") for c in ("ewma", "moving")]


def _store_points(api: Api) -> None:
    """Batch sizes 5 and 10, sequences 1–12, with one to four points per sequence."""
    with api.db.write() as session:
        prov = repository.provenance_id(session=session, data={"engine_version": "test"})
        rows = []
        for b in (5, 10):
            for s in range(1, 13):
                for k, (indicator, chart) in enumerate(_COMBOS):
                    if s % 4 == 0 or (s + k) % 3 != 0:
                        rows.append(
                            {
                                "bridge_id": "b1",
                                "sequence": s,
                                "batch_size": b,
                                "indicator": indicator,
                                "chart": chart,
                                "si": s + k / 10 + b,
                                "location_m": 40.0,
                                "limit": None,
                                "provenance_id": prov,
                            }
                        )
        repository.add_points(session=session, rows=rows)


async def _page(api: Api, query: str, after: int, limit: int) -> dict[str, Any]:
    r = await api.client.get(
        f"/v1/bridges/b1/indicator?batch_size=5{query}&after_sequence={after}&limit={limit}",
        headers=api.auth("read"),
    )
    assert r.status_code == 200, r.text
    doc: dict[str, Any] = r.json()
    return doc


@pytest.mark.parametrize("indicator", [None, "improved", "paper"])
@pytest.mark.parametrize("chart", [None, "moving", "ewma"])
async def test_walking_small_pages_gives_every_point_once(
    api: Api, indicator: str | None, chart: str | None
) -> None:
    _store_points(api)
    query = (f"&indicator={indicator}" if indicator else "") + (f"&chart={chart}" if chart else "")
    everything = (await _page(api, query, 0, 100_000))["points"]
    assert everything and everything == sorted(
        everything, key=lambda p: (p["sequence"], p["indicator"], p["chart"])
    )
    per_sequence = max(sum(p["sequence"] == s for p in everything) for s in range(1, 13))
    for limit in (1, 2, 3):
        walked: list[dict[str, Any]] = []
        after = 0
        while True:
            doc = await _page(api, query, after, limit)
            points = doc["points"]
            if not points:
                assert doc["next_after_sequence"] == after
                break
            sequences = {p["sequence"] for p in points}
            # whole sequences only; more than the limit only for one sequence that alone has more
            assert len(points) <= max(limit, per_sequence)
            assert len(points) <= limit or len(sequences) == 1
            assert min(sequences) > after
            assert doc["next_after_sequence"] == points[-1]["sequence"]
            walked += points
            after = doc["next_after_sequence"]
        assert walked == everything, (indicator, chart, limit)
