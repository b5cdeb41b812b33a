"""Estimated bridge ends say when they may be far off: the sleeper line fits poorly with too
few baseline events (docs/results.md §7c), or the start's 90 % interval is wider than ±3 m
(§7d), and the bridge status carries a warning then."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
from api_support import Api

from service.cli_server import bridge_body, iter_events, read_manifest
from service.detection.track_line import CONFIDENT_FIT_R2, UNCERTAIN_START_HALF_WIDTH_M
from simulator.dataset import write_dataset
from simulator.scenario import paper_blind_test

pytestmark = pytest.mark.anyio

N_EVENTS = 12


def _blind_head(root: Path, n: int) -> tuple[Path, float]:
    """The blind test's first ``n`` crossings, all of them the baseline."""
    sc = dataclasses.replace(paper_blind_test(), n_events=n, baseline_events=n)
    write_dataset(sc, root / "d", root / "a", workers=1)
    truth = float(json.loads((root / "a" / "answer.json").read_text())["bridge_start_m"])
    return root / "d", truth


@pytest.fixture(scope="module")
def twelve_events(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    return _blind_head(tmp_path_factory.mktemp("twelve"), N_EVENTS)


@pytest.fixture(scope="module")
def fifty_events(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    return _blind_head(tmp_path_factory.mktemp("fifty"), 50)


async def _status(api: Api, dataset: Path, **registration: Any) -> dict[str, Any]:
    body = {
        **bridge_body(read_manifest(dataset)),
        "batch_sizes": [5],
        "engine_options": {"calibration_stream_events": 200, "calibration_replicates": 1},
        **registration,
    }
    r = await api.client.put("/v1/bridges/t12", json=body, headers=api.auth())
    assert r.status_code == 201, r.text
    events = [
        {**ev, "bridge_id": "t12"} if "bridge_id" in ev else ev for ev in iter_events(dataset)
    ]
    r = await api.client.post(
        "/v1/bridges/t12/events:bulk", json=events, headers=api.auth("ingest")
    )
    assert r.status_code == 200 and r.json()["stored"] == len(events), r.text
    api.process("t12")
    status = await api.status("t12")
    assert status["baseline_state"] == "established", status
    return status


async def test_a_poor_sleeper_line_fit_is_flagged(
    api: Api, twelve_events: tuple[Path, float]
) -> None:
    dataset, truth = twelve_events
    ends = (await _status(api, dataset))["bridge_ends"]
    assert ends["method"] == "estimated" and ends["estimator"] == "track-line", ends
    # what the warning is for: 12 events put this line's start metres off (measured 7.1 m;
    # 48 m with the eigenvector's box before the maximum-likelihood start)
    assert abs(ends["bridge_start_m"] - truth) > 3.0, (ends, truth)
    assert ends["fit_r2"] < CONFIDENT_FIT_R2
    assert ends["warning"] is not None and f"R² {ends['fit_r2']:.2f}" in ends["warning"]
    assert "12 here" in ends["warning"] and "bridge_start_m" in ends["warning"]


async def test_a_wide_start_interval_is_flagged(api: Api, fifty_events: tuple[Path, float]) -> None:
    """50 events of the blind line: the fit is good enough (R² 0.61) and the start 0.4 m off,
    but the start's 90 % interval runs from 9.5 m before it to 32 m after it (measured), so the
    status warns that the ends may be that far off."""
    dataset, truth = fifty_events
    ends = (await _status(api, dataset))["bridge_ends"]
    assert ends["estimator"] == "track-line" and ends["fit_r2"] >= CONFIDENT_FIT_R2, ends
    lo, hi = ends["start_interval_m"]
    assert lo <= truth <= hi and lo <= ends["bridge_start_m"] <= hi, (ends, truth)
    assert (hi - lo) / 2 > UNCERTAIN_START_HALF_WIDTH_M
    assert ends["warning"] is not None and "90 % interval" in ends["warning"], ends
    assert f"{lo:.1f}" in ends["warning"] and "50 here" in ends["warning"]


async def test_given_ends_carry_no_warning(api: Api, twelve_events: tuple[Path, float]) -> None:
    dataset, truth = twelve_events
    ends = (await _status(api, dataset, bridge_start_m=truth))["bridge_ends"]
    assert ends["method"] == "given"
    assert ends["estimator"] is None and ends["fit_r2"] is None and ends["warning"] is None
    assert ends["start_interval_m"] is None
