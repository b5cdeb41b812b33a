"""The Done-when claims on seeded simulations of the project's simulator (slow).

Datasets come from :mod:`experiments.datasets` (simulated once into a cache keyed by the
scenario, shared with ``make experiments``); each engine run is done once per session and
shared by several assertions.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from experiments import datasets as ds
from service.analysis import analyze_events, event_input, geometry_from_manifest, read_answer
from service.dataset import iter_events, read_manifest
from service.detection.indicator import (
    fit_speed_model,
    improved_scores,
    location_from_scores,
    location_rows,
    paper_profile,
    profile_from_scores,
    speed_features,
)
from service.detection.pipeline import Engine, EngineConfig
from service.detection.wavelet import MorletFilterBank, frequency_grid_hz
from service.scoring import score

pytestmark = pytest.mark.slow

#: The blind test's first 1000 events, its 20 % variant (195 more) and the healthy run (850 more)
#: are simulated here when not cached (≈3 min on 2 cores): they carry the headline claims. The
#: §5.3 grid (4000 more events) only runs when cached (`make experiments`) or with
#: SCOURWATCH_SIMULATE=1; otherwise those tests are skipped loudly.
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


@pytest.fixture(scope="session")
def blind() -> dict[str, Any]:
    d, a = ds.blind_source()
    return {"answer": read_answer(a), "improved": _analyze(d, "improved")}


@pytest.fixture(scope="session")
def variant() -> dict[str, Any]:
    d, a = ds.variant_dataset()
    return {"answer": read_answer(a), "improved": _analyze(d, "improved")}


@pytest.fixture(scope="session")
def healthy() -> dict[str, Any]:
    d, a = ds.healthy_dataset()
    return {"answer": read_answer(a), "improved": _analyze(d, "improved")}


def test_blind_bridge_ends_within_1_m(blind: dict[str, Any]) -> None:
    """Estimated from the track's sleeper-passing line (measured: 0.05 m late)."""
    ans = blind["answer"]
    r = blind["improved"]
    assert r["provenance"]["bridge_ends_estimator"] == "track-line"
    assert abs(r["bridge_start_m"] - ans["bridge_start_m"]) <= 1.0
    assert abs(r["bridge_end_m"] - (ans["bridge_start_m"] + ans["bridge_length_m"])) <= 1.0


def test_blind_no_alarm_before_onset_and_detected_by_966(blind: dict[str, Any]) -> None:
    r = blind["improved"]
    sc = score(r["alarms"], blind["answer"], bridge_start_m_estimate=r["bridge_start_m"])
    assert sc["false_alarms_before_onset"] == 0
    assert sc["detected"] and sc["delay_events"] <= 966 - 906


def test_blind_location_within_3_m(blind: dict[str, Any]) -> None:
    """Measured: 2.0 m (38 m), every alarm names the 40 m pier."""
    r = blind["improved"]
    sc = score(r["alarms"], blind["answer"], bridge_start_m_estimate=r["bridge_start_m"])
    assert sc["location_error_m"] is not None and sc["location_error_m"] <= 3.0
    assert r["alarms"] and all(al["nearest_pier_m"] == 40.0 for al in r["alarms"])


def test_blind_location_within_3_m_with_the_bridge_start_given() -> None:
    """The same blind test with the true bridge start given (as a trigger position would)."""
    d, a = ds.blind_source()
    answer = read_answer(a)
    manifest = read_manifest(d)
    geometry = dataclasses.replace(
        geometry_from_manifest(manifest), bridge_start_m=float(answer["bridge_start_m"])
    )
    result, _ = analyze_events(
        (ev for ev in iter_events(d) if ev["sequence"] <= 1000),
        geometry=geometry,
        config=EngineConfig(baseline_events=int(manifest["baseline_events"])),
    )
    sc = score(result["alarms"], answer, bridge_start_m_estimate=result["bridge_start_m"])
    assert sc["false_alarms_before_onset"] == 0
    assert sc["detected"] and sc["delay_events"] <= 966 - 906
    assert sc["location_error_m"] is not None and sc["location_error_m"] <= 3.0
    assert all(al["nearest_pier_m"] == 40.0 for al in result["alarms"])


def _line_start_errors(seeds: tuple[int, ...]) -> dict[int, float]:
    """Bridge-start error [m] of the track-line estimate on other lines (200 events each;
    simulated into the cache when missing)."""
    from experiments.lines import line_dataset
    from service.detection.track_line import estimate_bridge_ends_track_line

    errors: dict[int, float] = {}
    for seed in seeds:
        d, a = line_dataset(seed)
        records = [
            (float(ev["sample_rate_hz"]), float(ev["speed_m_s"]), np.asarray(ev["accel_m_s2"]))
            for ev in iter_events(d)
        ]
        answer = read_answer(a)
        ends = estimate_bridge_ends_track_line(records, length_m=answer["bridge_length_m"])
        assert ends is not None, seed
        errors[seed] = ends.start_m - float(answer["bridge_start_m"])
    return errors


@pytest.fixture(scope="session")
def line_start_errors() -> dict[str, dict[int, float] | None]:
    """``development``: the eight lines the estimator was developed on (seeds 1–8; 1600 events,
    simulated here when not cached, about 1.5 min on 2 cores); ``held_out``: sixteen lines
    simulated after it was fixed (seeds 9–24) and ``second_held_out`` (seeds 25–40), each only
    when cached (``make experiments``) or with ``SCOURWATCH_SIMULATE=1``, else None."""
    from experiments.lines import HELD_OUT_SEEDS, SECOND_HELD_OUT_SEEDS, SEEDS, line_cached

    def cached(seeds: tuple[int, ...]) -> dict[int, float] | None:
        return _line_start_errors(seeds) if all(map(line_cached, seeds)) or _SIMULATE else None

    return {
        "development": _line_start_errors(SEEDS),
        "held_out": cached(HELD_OUT_SEEDS),
        "second_held_out": cached(SECOND_HELD_OUT_SEEDS),
    }


def test_bridge_ends_on_eight_more_lines(
    line_start_errors: dict[str, dict[int, float] | None],
) -> None:
    """Measured: 8 of 8 within 1 m (−0.03, −0.36, −0.45, +0.48, −0.53 with trigger jitter,
    +0.09, −0.40, +0.19 m; median |error| 0.38 m; the box fitted to the eigenvector, before
    2026-12-20, had 7 of 8 and +2.58 m on seed 6). Held at median ≤ 1 m and every line within
    3 m so a regression fails (the moduli box was off by 8–66 m on such lines)."""
    dev = line_start_errors["development"]
    assert dev is not None
    errs = np.abs(list(dev.values()))
    assert np.median(errs) <= 1.0 and errs.max() <= 3.0, dev


def test_bridge_ends_on_sixteen_held_out_lines(
    line_start_errors: dict[str, dict[int, float] | None],
) -> None:
    """Measured on lines the estimator was not developed on: 10 of 16 within 1 m, 15 within
    3 m, median |error| 0.72 m, largest 5.47 m (seed 13; before 2026-12-20 7, 14, 1.03 m and
    6.77 m). Held at median ≤ 1.5 m and 13 of 16 within 3 m so a regression fails."""
    held_out = line_start_errors["held_out"]
    _need(held_out is not None, "the set of held-out lines (seeds 9–24)")
    assert held_out is not None
    errs = np.abs(list(held_out.values()))
    assert np.median(errs) <= 1.5, held_out
    assert np.sum(errs <= 3.0) >= 13, held_out


def test_bridge_ends_on_sixteen_more_held_out_lines(
    line_start_errors: dict[str, dict[int, float] | None],
) -> None:
    """Measured on a second set of unseen lines (seeds 25–40, seed 33 with ±0.01 s trigger
    jitter): 11 of 16 within 1 m, all 16 within 3 m, median |error| 0.41 m, largest 2.64 m
    (seed 37; before 2026-12-20 12, 16, 0.44 m and 2.32 m). Held at median ≤ 0.75 m and every
    line within 3 m so a regression fails."""
    second = line_start_errors["second_held_out"]
    _need(second is not None, "the second set of held-out lines (seeds 25–40)")
    assert second is not None
    errs = np.abs(list(second.values()))
    assert np.median(errs) <= 0.75, second
    assert errs.max() <= 3.0, second


def test_without_measurement_noise_the_line_gives_the_start_within_half_a_metre() -> None:
    """Why the estimate misses by metres on some lines: the paper's measurement noise (Eq. 7,
    5 % of each record's standard deviation, white), not the track. The first 30 crossings of
    seed 13's line (the held-out line 5.5 m off) simulated without noise: the sleeper line is a
    clean box, the start within 0.5 m (measured +0.28 m, R² 0.97); the same records with the
    paper's noise added: R² 0.46 and the start 1.4 m off."""
    from experiments.lines import line_scenario
    from service.detection.track_line import estimate_bridge_ends_track_line
    from simulator.dataset import EventSimulator

    sc = dataclasses.replace(line_scenario(13), noise_level=0.0)
    sim = EventSimulator(sc)
    records = []
    for seq in range(1, 31):
        ev, _ = sim.simulate(seq)
        records.append((ev["sample_rate_hz"], ev["speed_m_s"], np.asarray(ev["accel_m_s2"])))
    truth = sim.line.approach_m
    clean = estimate_bridge_ends_track_line(records, length_m=sc.bridge_length_m)
    assert clean is not None
    assert abs(clean.start_m - truth) <= 0.5 and clean.fit_r2 >= 0.9, (clean.start_m, truth)
    rng = np.random.default_rng(0)
    noisy = [(fs, v, x + 0.05 * x.std() * rng.standard_normal(x.size)) for fs, v, x in records]
    with_noise = estimate_bridge_ends_track_line(noisy, length_m=sc.bridge_length_m)
    assert with_noise is None or with_noise.fit_r2 < clean.fit_r2 - 0.3


@pytest.mark.xfail(
    strict=True,
    reason="known gap: 8 of 8 development lines and 21 of 32 held-out lines are within 1 m "
    "(worst 0.5 m and 5.5 m): with 200 baseline events and the paper's 5 % noise the estimate "
    "is noise-limited (noise-free records of the same lines give 0.26-0.40 m; "
    "docs/algorithms.md §3a)",
)
def test_bridge_ends_within_1_m_on_every_line(
    line_start_errors: dict[str, dict[int, float] | None],
) -> None:
    if line_start_errors["held_out"] is None or line_start_errors["second_held_out"] is None:
        # the development lines alone are all within 1 m: judged on them, the gap would pass
        pytest.skip(
            "the 32 held-out lines are not cached (make experiments, SCOURWATCH_SIMULATE=1)"
        )
    errors = {
        **(line_start_errors["development"] or {}),
        **line_start_errors["held_out"],
        **line_start_errors["second_held_out"],
    }
    assert all(abs(e) <= 1.0 for e in errors.values()), errors


def test_variant_detected_within_100_events_without_false_alarm(variant: dict[str, Any]) -> None:
    r = variant["improved"]
    sc = score(r["alarms"], variant["answer"], bridge_start_m_estimate=r["bridge_start_m"])
    assert sc["false_alarms_before_onset"] == 0
    assert sc["detected"] and sc["delay_events"] <= 100


def test_healthy_run_raises_no_alarm(healthy: dict[str, Any]) -> None:
    r = healthy["improved"]
    assert r["events"] - 200 >= 1500
    assert r["alarms"] == []


def _grid_snapshot(*, given_start: bool) -> bytes:
    blind_d, blind_a = ds.blind_source()
    geometry = geometry_from_manifest(read_manifest(blind_d))
    if given_start:
        start = float(read_answer(blind_a)["bridge_start_m"])
        geometry = dataclasses.replace(geometry, bridge_start_m=start)
    engine = Engine(geometry, EngineConfig())
    for ev in iter_events(blind_d):
        engine.process(event_input(ev))
        if ev["sequence"] == 200:
            break
    return engine.snapshot()


_GRID = [(p, s) for s in ds.SEVERITIES for p in ds.PIERS_M]


@pytest.fixture(scope="session")
def grid_points() -> dict[str, Any]:
    """Batch-of-200 points of every §5.3 case and three healthy batches, start given/estimated."""
    for p, s in _GRID:
        _need(ds.grid_cached(p, s), f"the §5.3 case {s:.1%} at {p:g} m")
    healthy_d, _ = ds.healthy_dataset()
    out: dict[str, Any] = {}
    for label, given in (("given", True), ("estimated", False)):
        snap = _grid_snapshot(given_start=given)
        healthy_pts = []
        for k in range(3):
            batch = _events_between(healthy_d, 201 + 200 * k, 400 + 200 * k)
            healthy_pts.append(
                _newest_point_200(
                    Engine.restore(snap),
                    ({**ev, "sequence": 201 + i} for i, ev in enumerate(batch)),
                )
            )
        out[label] = {
            "healthy": healthy_pts,
            "cases": {(p, s): _grid_point(snap, ds.grid_dataset(p, s)[0]) for p, s in _GRID},
        }
    return out


@pytest.mark.parametrize("start", ["given", "estimated"])
def test_grid_detects_every_case(grid_points: dict[str, Any], start: str) -> None:
    """§5.3, 5 piers × 7.5/15/22.5/30 %: the improved S.I. of 200 scoured events exceeds that of
    three healthy batches of 200 (measured, start given: healthy 2.7–3.1, smallest scoured 10.3;
    estimated from the sleeper line, 0.05 m late: healthy 2.7–3.1, smallest 10.1)."""
    pts = grid_points[start]
    healthy_max = max(p.si for p in pts["healthy"])
    for case, pt in pts["cases"].items():
        assert pt.si > healthy_max, (case, pt, healthy_max)


def test_grid_nearest_pier_with_the_bridge_start_given(grid_points: dict[str, Any]) -> None:
    """Measured: the nearest pier is right in 18 of 20 cases (the 80 m pier at 22.5 and 30 %
    points at 99–101 m). Held here at no fewer than 18, so a regression fails."""
    cases = grid_points["given"]["cases"]
    right = [
        min(ds.PIERS_M, key=lambda q, pt=pt: (abs(q - pt.location_m), q)) == p
        for (p, _s), pt in cases.items()
    ]
    assert sum(right) >= 18, right


def test_grid_location_with_the_bridge_start_given(grid_points: dict[str, Any]) -> None:
    """Measured: 13 of 20 within 3 m (the argmax of T gave 9); the misses are the 20 m pier
    at +5…+6 m and the 80 m pier at 15–30 % (+8, +19, +21 m). Held at 13."""
    errors = [abs(pt.location_m - p) for (p, _s), pt in grid_points["given"]["cases"].items()]
    assert sum(e <= 3.0 for e in errors) >= 13, errors


@pytest.mark.xfail(
    strict=True,
    reason="known gap: with the bridge start given, 13 of 20 cases are located within 3 m on "
    "the blind test's line (17, 10 and 12 of 20 on three other lines): at the 20 m pier the "
    "change peaks 5–6 m past it, at the 80 m pier up to 21 m past it, where the trailing bogie "
    "19 m behind the instrumented one crosses the pier (docs/results.md §6c–e)",
)
def test_grid_location_within_3_m_with_the_bridge_start_given(grid_points: dict[str, Any]) -> None:
    """§5.3 location claim for the improved indicator (target 20 of 20 within 3 m)."""
    errors = [abs(pt.location_m - p) for (p, _s), pt in grid_points["given"]["cases"].items()]
    assert all(e <= 3.0 for e in errors), errors


def _line_grid_points(seed: int) -> dict[tuple[float, float], Any]:
    """The §5.3 grid on the line of ``seed``: its 200 healthy events as the baseline, the
    bridge start given; the improved batch-of-200 point of each case."""
    from experiments.lines import line_dataset

    for p, s in _GRID:
        _need(ds.line_grid_cached(seed, p, s), f"the grid of line {seed}'s case {s:.1%} at {p:g} m")
    base, base_ans = line_dataset(seed)
    geometry = dataclasses.replace(
        geometry_from_manifest(read_manifest(base)),
        bridge_start_m=float(read_answer(base_ans)["bridge_start_m"]),
    )
    engine = Engine(geometry, EngineConfig())
    for ev in iter_events(base):
        engine.process(event_input(ev))
    snap = engine.snapshot()
    return {(p, s): _grid_point(snap, ds.line_grid_dataset(seed, p, s)[0]) for p, s in _GRID}


@pytest.fixture(scope="session")
def second_grid_points() -> dict[tuple[float, float], Any]:
    return _line_grid_points(ds.SECOND_GRID_SEED)


@pytest.fixture(scope="session")
def held_out_grid_points() -> dict[int, dict[tuple[float, float], Any]]:
    return {seed: _line_grid_points(seed) for seed in ds.HELD_OUT_GRID_SEEDS}


def test_second_grid_locates_the_scour(second_grid_points: dict[tuple[float, float], Any]) -> None:
    """Cases nothing was tuned on before the location rule's variants were run on them
    (docs/results.md §6d). Measured with engine 1.2: 17 of 20 within 3 m (30 % at 20 m: +6 m;
    7.5 % at 80 m: +8 m; 15 % at 60 m: -21 m, read at the 40 m pier), nearest pier right in 19
    of 20. Engine 1.1, which took in the two trains of events 201-400 slower than every
    baseline train (26.59 and 26.26 m/s), gave 19 and 20. Held at 17 and 19."""
    errors = {case: pt.location_m - case[0] for case, pt in second_grid_points.items()}
    assert sum(abs(e) <= 3.0 for e in errors.values()) >= 17, errors
    nearest = {
        case: min(ds.PIERS_M, key=lambda q, pt=pt: (abs(q - pt.location_m), q))
        for case, pt in second_grid_points.items()
    }
    assert sum(nearest[case] == case[0] for case in nearest) >= 19, nearest


def test_held_out_grids_locate_as_measured(
    held_out_grid_points: dict[int, dict[tuple[float, float], Any]],
) -> None:
    """Two lines simulated after the location rule was fixed (docs/results.md §6e), the bridge
    start given: the rule does worse there than on the lines it was chosen or checked on.
    Measured: seed 25, 10 of 20 within 3 m and the nearest pier right in 11 (the 80 m pier
    read at 95-97 m, the 60 m pier at 37-39 m from 15 %, the 40 m pier at 30 m from 22.5 %);
    seed 26, 12 and 16 (the 60 m pier at 49-50 m). Held there, so that a regression fails."""
    floors = {25: (10, 11), 26: (12, 16)}
    for seed, points in held_out_grid_points.items():
        within = sum(abs(pt.location_m - p) <= 3.0 for (p, _s), pt in points.items())
        nearest = sum(
            min(ds.PIERS_M, key=lambda q, pt=pt: (abs(q - pt.location_m), q)) == p
            for (p, _s), pt in points.items()
        )
        assert within >= floors[seed][0] and nearest >= floors[seed][1], (seed, within, nearest)


def _events_between(d: Path, first: int, last: int) -> list[dict[str, Any]]:
    return [ev for ev in iter_events(d) if first <= ev["sequence"] <= last]


def _improved_200(res: Any) -> Any:
    return next(
        p
        for p in res.points
        if p.batch_size == 200 and p.indicator == "improved" and p.chart == "moving"
    )


def _newest_point_200(engine: Engine, events: Iterable[dict[str, Any]]) -> Any:
    """The improved batch-of-200 point of the last of ``events`` (wire dicts, processed in
    order) taken into the batches: a train left out of them (speed) gives no point."""
    res = None
    for ev in events:
        r = engine.process(event_input(ev))
        res = r if r.points else res
    assert res is not None
    return _improved_200(res)


def _grid_point(snapshot: bytes, d: Path) -> Any:
    """The improved batch-of-200 point after events 201… of the case dataset ``d``."""
    return _newest_point_200(
        Engine.restore(snapshot), (ev for ev in iter_events(d) if ev["sequence"] > 200)
    )


@pytest.fixture(scope="session")
def quarter_car() -> dict[str, Any]:
    """§4.1–4.3: quarter car (Table 1, §4.1 fleet: mass and speed ±10 %) on eight spans; events
    1–400 healthy, and events 201–400 again with 30/20/10 % scour at the 60 m pier (the same
    vehicles as healthy events 201–400: the seed draws each event's vehicle from its sequence)."""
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

    def matrices(d: Path, first: int, last: int) -> tuple[np.ndarray, np.ndarray]:
        acc, speeds = [], []
        for ev in iter_events(d):
            if first <= ev["sequence"] <= last:
                t = (50.0 + pos) / float(ev["speed_m_s"])
                acc.append(
                    bank.moduli_at(np.asarray(ev["accel_m_s2"]), sample_rate_hz=400.0, times_s=t)
                )
                speeds.append(float(ev["speed_m_s"]))
        return np.array(acc), np.array(speeds)

    out: dict[str, Any] = {"pos": pos, "healthy": matrices(healthy_d, 1, 400)}
    for sev in (0.30, 0.20, 0.10):
        sc = dataclasses.replace(base, onset_sequence=201, scour_pier_m=60.0, severity=sev)
        d, _ = ds.dataset(sc, label=f"qc-60-{sev:g}", reuse=(healthy_d, 200))
        out[f"{sev:g}"] = matrices(d, 201, 400)
    return out


def test_quarter_car_paper_s_locates_the_scour_and_grows_with_severity(
    quarter_car: dict[str, Any],
) -> None:
    """Paper's S (Eq. 11), scoured batch against the healthy batch of the same 200 vehicles
    (measured: peaks at 61 m; S.I. 6.99 > 4.39 > 2.03 for 30/20/10 %)."""
    pos = quarter_car["pos"]
    healthy, _ = quarter_car["healthy"]
    same_vehicles = healthy[200:].mean(axis=0)
    si = {}
    for sev in ("0.3", "0.2", "0.1"):
        s = paper_profile(same_vehicles, quarter_car[sev][0].mean(axis=0))
        si[sev] = s.max()
        assert abs(pos[np.argmax(s)] - 60.0) <= 3.0, sev
    assert si["0.3"] > si["0.2"] > si["0.1"]


def test_quarter_car_improved_indicator_against_another_fleet(
    quarter_car: dict[str, Any],
) -> None:
    """Improved indicator, baseline = healthy events 1–200, batches = 200 other vehicles
    (measured: healthy 2.55; 30 % 17.3, 20 % 9.2, 10 % 3.9; located from the short rows at
    59 m all three — the argmax of T said 63, 63 and 44 m)."""
    pos = quarter_car["pos"]
    healthy, speeds = quarter_car["healthy"]
    model = fit_speed_model(healthy[:200], speeds[:200], degree=2)
    freqs = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.1)
    rows = location_rows(freqs, f_b=1.0, f_c=1.5, speed_m_s=model.center_m_s)

    def z_map(mats: np.ndarray, v: np.ndarray) -> np.ndarray:
        feats = np.array(
            [
                speed_features(
                    float(x), center_m_s=model.center_m_s, scale_m_s=model.scale_m_s, degree=2
                )
                for x in v
            ]
        )
        return improved_scores(
            model, batch_sum=mats.sum(axis=0), feature_sum=feats.sum(axis=0), batch_size=len(v)
        )

    healthy_si = profile_from_scores(z_map(healthy[200:], speeds[200:])).max()
    si = {}
    for sev in ("0.3", "0.2", "0.1"):
        z = z_map(*quarter_car[sev])
        si[sev] = profile_from_scores(z).max()
        assert si[sev] > healthy_si, sev
        assert abs(location_from_scores(z, pos, rows) - 60.0) <= 3.0, sev
    assert si["0.3"] > si["0.2"] > si["0.1"]


@pytest.mark.xfail(
    strict=True,
    reason="known gap: with a §4.1 fleet (speed ±10 %) two healthy batches of different "
    "vehicles differ far more than scour changes the paper's S: healthy-vs-healthy S.I. 28.1 "
    "(peak at 85 m) against 7.0 for 30 % scour with the same vehicles; chance alone (the "
    "sampling floor of two batches of 200) is 18.5 there (docs/results.md §2)",
)
def test_quarter_car_two_healthy_batches_differ_by_less_than_10_percent(
    quarter_car: dict[str, Any],
) -> None:
    healthy, _ = quarter_car["healthy"]
    s_healthy = paper_profile(healthy[:200].mean(axis=0), healthy[200:].mean(axis=0)).max()
    s_30 = paper_profile(healthy[200:].mean(axis=0), quarter_car["0.3"][0].mean(axis=0)).max()
    assert s_healthy < 0.10 * s_30


def test_quarter_car_healthy_batches_differ_by_their_sampling_floor(
    quarter_car: dict[str, Any],
) -> None:
    """Why the paper's healthy-vs-healthy S.I. is large: at its peak it is of the order of
    what chance gives two independent batches of 200, Σ_f √(2/π)·√(σ_A²/200 + σ_B²/200)
    (measured 28.1 against a floor of 18.5 at 85 m), and that floor alone exceeds the 30 %
    scour's S.I. against the same vehicles (7.0)."""
    healthy, _ = quarter_car["healthy"]
    a, b = healthy[:200], healthy[200:]
    s_ab = paper_profile(a.mean(axis=0), b.mean(axis=0))
    j = int(np.argmax(s_ab))
    sd = np.sqrt(a[:, :, j].var(axis=0, ddof=1) / 200 + b[:, :, j].var(axis=0, ddof=1) / 200)
    floor = float((np.sqrt(2.0 / np.pi) * sd).sum())
    assert floor < s_ab[j] < 2.0 * floor, (s_ab[j], floor)
    s_30 = paper_profile(b.mean(axis=0), quarter_car["0.3"][0].mean(axis=0)).max()
    assert floor > s_30, (floor, s_30)
