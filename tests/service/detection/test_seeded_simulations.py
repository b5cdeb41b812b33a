"""The Done-when claims on seeded simulations of the project's simulator (slow).

Datasets come from :mod:`experiments.datasets` (simulated once into a cache keyed by the
scenario, shared with ``make experiments``); each engine run is done once per session and
shared by several assertions.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from experiments import datasets as ds
from service.analysis import analyze_events, event_input, geometry_from_manifest, read_answer
from service.dataset import iter_events, read_manifest
from service.detection.indicator import paper_profile
from service.detection.pipeline import Engine, EngineConfig
from service.detection.wavelet import MorletFilterBank, frequency_grid_hz
from service.scoring import score

pytestmark = pytest.mark.slow

#: Simulating a cold cache takes about an hour here (the carriage model runs at ≈0.6 s per
#: event on 2 cores, six times the simulator's target), far beyond the test budget; unless
#: SCOURWATCH_SIMULATE=1, a test whose dataset is not cached yet is skipped loudly.
_SIMULATE = os.environ.get("SCOURWATCH_SIMULATE") == "1"


def _need(cached: bool, what: str) -> None:
    if not cached and not _SIMULATE:
        pytest.skip(
            f"{what} is not in the simulation cache {ds.cache_root()}; run `make experiments` "
            "or set SCOURWATCH_SIMULATE=1 to simulate it here"
        )


def _analyze(d: Path, indicator: str) -> dict[str, Any]:
    manifest = read_manifest(d)
    cfg = EngineConfig(baseline_events=int(manifest["baseline_events"]), indicator=indicator)
    result, _ = analyze_events(
        iter_events(d), geometry=geometry_from_manifest(manifest), config=cfg
    )
    return result


_BRIDGE_ENDS_GAP = (
    "known gap: the box-fit bridge-end estimate is 27.5 m early on the blind test "
    "(61.0 m vs 88.5 m; docs/results.md §3), and every location is measured from it"
)


@pytest.fixture(scope="session")
def blind() -> dict[str, Any]:
    _need(ds.is_cached(ds.blind_test(), label="blind"), "the blind test")
    d, a = ds.blind_dataset()
    return {
        "answer": read_answer(a),
        "improved": _analyze(d, "improved"),
        "paper": _analyze(d, "paper"),
    }


@pytest.fixture(scope="session")
def variant() -> dict[str, Any]:
    _need(ds.is_cached(ds.blind_test(), label="blind"), "the blind test")
    _need(ds.is_cached(ds.blind_variant(), label="variant20-80"), "the 20 % variant")
    d, a = ds.variant_dataset()
    return {
        "answer": read_answer(a),
        "improved": _analyze(d, "improved"),
        "paper": _analyze(d, "paper"),
    }


@pytest.fixture(scope="session")
def healthy() -> dict[str, Any]:
    _need(ds.is_cached(ds.blind_test(), label="blind"), "the blind test")
    _need(ds.is_cached(ds.healthy_run(), label="healthy"), "the healthy run")
    d, a = ds.healthy_dataset()
    return {"answer": read_answer(a), "improved": _analyze(d, "improved")}


@pytest.mark.xfail(strict=True, reason=_BRIDGE_ENDS_GAP)
def test_blind_bridge_ends_within_1_m(blind: dict[str, Any]) -> None:
    ans = blind["answer"]
    r = blind["improved"]
    assert abs(r["bridge_start_m"] - ans["bridge_start_m"]) <= 1.0
    assert abs(r["bridge_end_m"] - (ans["bridge_start_m"] + ans["bridge_length_m"])) <= 1.0


def test_blind_no_alarm_before_onset_and_detected_by_966(blind: dict[str, Any]) -> None:
    r = blind["improved"]
    sc = score(r["alarms"], blind["answer"], bridge_start_m_estimate=r["bridge_start_m"])
    assert sc["false_alarms_before_onset"] == 0
    assert sc["detected"] and sc["delay_events"] <= 966 - 906


@pytest.mark.xfail(strict=True, reason=_BRIDGE_ENDS_GAP)
def test_blind_location_within_3_m(blind: dict[str, Any]) -> None:
    r = blind["improved"]
    sc = score(r["alarms"], blind["answer"], bridge_start_m_estimate=r["bridge_start_m"])
    assert sc["location_error_m"] is not None and sc["location_error_m"] <= 3.0


def test_variant_detected_within_100_events_without_false_alarm(variant: dict[str, Any]) -> None:
    r = variant["improved"]
    sc = score(r["alarms"], variant["answer"], bridge_start_m_estimate=r["bridge_start_m"])
    assert sc["false_alarms_before_onset"] == 0
    assert sc["detected"] and sc["delay_events"] <= 100


def test_healthy_run_raises_no_alarm(healthy: dict[str, Any]) -> None:
    r = healthy["improved"]
    assert r["events"] - 200 >= 1500
    assert r["alarms"] == []


@pytest.fixture(scope="session")
def grid_engine_snapshot() -> bytes:
    _need(ds.is_cached(ds.blind_test(), label="blind"), "the blind test")
    blind_d, _ = ds.blind_dataset()
    engine = Engine(geometry_from_manifest(read_manifest(blind_d)), EngineConfig())
    for ev in iter_events(blind_d):
        engine.process(event_input(ev))
        if ev["sequence"] == 200:
            break
    return engine.snapshot()


def test_grid_detects_every_case(grid_engine_snapshot: bytes) -> None:
    """§5.3 at 15 % and 30 %, every pier: the improved S.I. of 200 scoured events exceeds that
    of three healthy batches of 200 (results: healthy 2.8–3.0, smallest scoured 11.6)."""
    cases = [(p, s) for s in (0.15, 0.30) for p in ds.PIERS_M]
    for p, s in cases:
        _need(ds.grid_cached(p, s), f"the §5.3 case {s:.0%} at {p:g} m")
    healthy_d, _ = ds.healthy_dataset()
    healthy_si = []
    for k in range(3):
        engine = Engine.restore(grid_engine_snapshot)
        res = None
        for i, ev in enumerate(_events_between(healthy_d, 201 + 200 * k, 400 + 200 * k)):
            res = engine.process(event_input({**ev, "sequence": 201 + i}))
        assert res is not None
        healthy_si.append(_improved_200(res).si)
    for p, s in cases:
        pt = _grid_point(grid_engine_snapshot, p, s)
        assert pt.si > max(healthy_si), (p, s, pt, healthy_si)


@pytest.mark.xfail(
    strict=True,
    reason="known gap: even with the bridge-start error removed, only 3 of 10 cases are "
    "located within 3 m (errors 0.5–21.6 m, the maximum mostly beyond the pier in the "
    "direction of travel; docs/results.md §6)",
)
def test_grid_location_within_3_m_given_the_bridge_start_error(grid_engine_snapshot: bytes) -> None:
    """§5.3 location claim for the improved indicator, in true bridge coordinates."""
    cases = [(p, s) for s in (0.15, 0.30) for p in ds.PIERS_M]
    for p, s in cases:
        _need(ds.grid_cached(p, s), f"the §5.3 case {s:.0%} at {p:g} m")
    _, blind_a = ds.blind_dataset()
    engine = Engine.restore(grid_engine_snapshot)
    ends = engine.bridge_ends_m
    assert ends is not None
    offset = ends[0] - read_answer(blind_a)["bridge_start_m"]
    errors = [
        abs(_grid_point(grid_engine_snapshot, p, s).location_m + offset - p) for p, s in cases
    ]
    assert all(e <= 3.0 for e in errors), errors


def _events_between(d: Path, first: int, last: int) -> list[dict[str, Any]]:
    return [ev for ev in iter_events(d) if first <= ev["sequence"] <= last]


def _improved_200(res: Any) -> Any:
    return next(
        p
        for p in res.points
        if p.batch_size == 200 and p.indicator == "improved" and p.chart == "moving"
    )


def _grid_point(snapshot: bytes, pier_m: float, severity: float) -> Any:
    d, _ = ds.grid_dataset(pier_m, severity)
    engine = Engine.restore(snapshot)
    res = None
    for ev in iter_events(d):
        if ev["sequence"] > 200:
            res = engine.process(event_input(ev))
    assert res is not None
    return _improved_200(res)


@pytest.fixture(scope="session")
def quarter_car() -> dict[str, np.ndarray]:
    from simulator.scenario import Scenario

    base = Scenario(
        model="quarter-car",
        n_events=400,
        seed=43,
        spans_m=(20.0,) * 8,
        approach_m=50.0,
        exit_m=50.0,
    )
    healthy_d, _ = ds.dataset(base, label="qc-healthy")
    freqs = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.1)
    bank = MorletFilterBank(freqs)
    pos = np.arange(0.0, 160.0 + 1e-9, 1.0)

    def mean_matrix(d: Path, first: int, last: int) -> np.ndarray:
        acc = []
        for ev in iter_events(d):
            if first <= ev["sequence"] <= last:
                t = (50.0 + pos) / float(ev["speed_m_s"])
                acc.append(
                    bank.moduli_at(np.asarray(ev["accel_m_s2"]), sample_rate_hz=400.0, times_s=t)
                )
        return np.mean(acc, axis=0)

    out = {"pos": pos, "A": mean_matrix(healthy_d, 1, 200), "B": mean_matrix(healthy_d, 201, 400)}
    for sev in (0.30, 0.20, 0.10):
        sc = dataclasses.replace(base, onset_sequence=201, scour_pier_m=60.0, severity=sev)
        d, _ = ds.dataset(sc, label=f"qc-60-{sev:g}", reuse=(healthy_d, 200))
        out[f"{sev:g}"] = mean_matrix(d, 201, 400)
    return out


@pytest.mark.xfail(
    strict=True,
    reason="known gap: on our quarter-car simulation the paper's S peaks at ~85 m for every "
    "batch, healthy or scoured (fleet variation between batches exceeds the scour signal; "
    "docs/results.md §2, Fig. 10 equivalent)",
)
def test_quarter_car_s_peaks_at_the_pier_and_grows_with_severity(
    quarter_car: dict[str, np.ndarray],
) -> None:
    pos, m_h = quarter_car["pos"], quarter_car["A"]
    si = {}
    for sev in ("0.3", "0.2", "0.1"):
        s = paper_profile(m_h, quarter_car[sev])
        si[sev] = s.max()
        if sev == "0.3":
            assert abs(pos[np.argmax(s)] - 60.0) <= 3.0
    assert si["0.3"] > si["0.2"] > si["0.1"]
    healthy_si = paper_profile(m_h, quarter_car["B"]).max()
    assert healthy_si < 0.10 * si["0.3"]
