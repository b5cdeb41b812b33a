"""End to end with a known bridge start: a dataset whose manifest gives ``bridge.bridge_start_m``
replayed into ``scourwatch serve`` (real uvicorn, SQLite) gives exactly what ``scourwatch
analyze`` gives offline on the same dataset, and both use the given start.

A small synthetic dataset keeps it short (the simulated blind test without a given start is
``test_e2e.test_replay_over_http_equals_scourwatch_analyze``, whose helpers this reuses)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

import pytest
from test_e2e import (
    _run,
    _wait_processed,
    assert_service_equals_offline,
    server_factory,
)

from service.cli_server import replay
from tests.service.api.api_support import make_event

__all__ = ["server_factory"]  # the fixture, used below by name

N_EVENTS = 60
ONSET = 41  # the extra 6.5 Hz component over 130–150 m from the recording start from here
BRIDGE_START_M = 60.0  # where make_event puts the bridge response (60–180 m)


def _dataset(out: Path) -> Path:
    out.mkdir()
    manifest = {
        "format": "scour-events/1",
        "bridge": {
            "id": "gs",
            "name": "Six-span viaduct, trigger 60 m before it",
            "length_m": 120.0,
            "spans_m": [20.0] * 6,
            "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0],
            "bridge_start_m": BRIDGE_START_M,
        },
        "baseline_events": 20,
        "description": "synthetic: a 3.7 Hz bridge response, scour-like 6.5 Hz from event 41",
    }
    (out / "manifest.json").write_text(json.dumps(manifest))
    with gzip.open(out / "events.jsonl.gz", "wt", encoding="utf-8") as fh:
        for i in range(1, N_EVENTS + 1):
            ev = make_event(i, scour=0.3 if i >= ONSET else 0.0, bridge_id="gs")
            fh.write(json.dumps(ev) + "\n")
    return out


@pytest.mark.slow
def test_replay_with_a_given_bridge_start_equals_analyze(
    server_factory: Any, sqlite_url: str, tmp_path: Path
) -> None:
    data = _dataset(tmp_path / "data")
    server, token = server_factory(sqlite_url)
    stats = replay(data, url=server.url, token=token, concurrency=2, batch_events=20)
    assert stats.stored == N_EVENTS and not stats.rejected
    status = _wait_processed(server.url, token, "gs", N_EVENTS)
    assert status["lost_sequences"] == [] and status["last_error"] is None
    assert status["bridge_start_m"] == BRIDGE_START_M
    assert status["bridge_ends"] == {
        "bridge_start_m": BRIDGE_START_M,
        "bridge_end_m": BRIDGE_START_M + 120.0,
        "method": "given",
        "estimator": None,
        "fit_r2": None,
        "start_interval_m": None,
        "warning": None,
    }

    offline = json.loads(_run("analyze", str(data), "--json", "--quiet"))
    assert offline["bridge_ends_method"] == "given"
    assert offline["bridge_start_interval_m"] is None  # only an estimated start has one
    assert offline["bridge_start_m"] == status["bridge_ends"]["bridge_start_m"]
    assert offline["bridge_end_m"] == status["bridge_ends"]["bridge_end_m"]
    assert offline["alarms"]
    assert_service_equals_offline(server.url, token, "gs", offline)
    # located from the given start: the 6.5 Hz lies 70–90 m from it
    assert all(60.0 <= a["location_m"] <= 100.0 for a in offline["alarms"])
