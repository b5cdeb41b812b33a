"""Every duration and count setting has an upper bound (service/config.py); at the bounds the
service still stores and processes. ``SCOURWATCH_LEASE_S=1e12`` and
``SCOURWATCH_PROCESS_CHUNK_EVENTS=2**63`` had been accepted, and every processing pass then
failed with a bare OverflowError."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from api_support import BRIDGE, Api, make_event

from service.config import MAX_COUNT, MAX_DURATION_S

pytestmark = pytest.mark.anyio


async def test_a_service_at_every_upper_bound_processes_its_events(
    api_factory: Callable[..., Any],
) -> None:
    api: Api = await api_factory(
        lease_s=MAX_DURATION_S,
        gap_timeout_s=MAX_DURATION_S,
        sweep_interval_s=MAX_DURATION_S,
        long_poll_max_s=MAX_DURATION_S,
        process_chunk_events=MAX_COUNT,
        checkpoint_every_events=MAX_COUNT,
        max_sequence_gap=MAX_COUNT,
    )
    r = await api.client.put("/v1/bridges/b1", json=BRIDGE, headers=api.auth())
    assert r.status_code == 201, r.text
    r = await api.client.post(
        "/v1/bridges/b1/events:bulk",
        json=[make_event(i) for i in range(1, 13)],
        headers=api.auth("ingest"),
    )
    assert r.status_code == 200, r.text
    result = api.process()
    assert result.processed == 12, result
    status = (await api.client.get("/v1/bridges/b1", headers=api.auth("read"))).json()
    assert status["processed_through_sequence"] == 12, status
