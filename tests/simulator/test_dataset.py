"""Datasets: the scour-events/1 contract, determinism, the answer key, populations and noise."""

from __future__ import annotations

import dataclasses
import filecmp
import gzip
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from simulator.dataset import simulate_events, write_dataset
from simulator.errors import ScenarioError
from simulator.noise import add_noise
from simulator.population import (
    CarriagePopulation,
    QuarterCarPopulation,
    draw_carriage,
    draw_quarter_car,
)
from simulator.scenario import Scenario, paper_blind_test

SCHEMAS = Path(__file__).resolve().parents[2] / "docs" / "schemas"


def _schema(name: str) -> dict:  # type: ignore[type-arg]
    return json.loads((SCHEMAS / f"scour-events-1.{name}.schema.json").read_text())


def _validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(
        _schema(name), format_checker=jsonschema.Draft202012Validator.FORMAT_CHECKER
    )


QC = Scenario(
    model="quarter-car",
    n_events=4,
    seed=7,
    spans_m=(20.0,) * 3,
    onset_sequence=4,
    scour_pier_m=20.0,
    baseline_events=2,
    trigger_jitter_s=0.05,
    bridge_id="qc-test",
)


def _events(path: Path) -> list[dict]:  # type: ignore[type-arg]
    with gzip.open(path / "events.jsonl.gz", "rt", encoding="utf-8") as f:
        return [json.loads(line) for line in f]


def test_dataset_validates_and_answer_stays_out(tmp_path: Path) -> None:
    write_dataset(QC, tmp_path / "data", tmp_path / "answer", workers=1)
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == [
        "events.jsonl.gz",
        "manifest.json",
    ]
    man = json.loads((tmp_path / "data" / "manifest.json").read_text())
    _validator("manifest").validate(man)
    assert man["bridge"]["pier_positions_m"] == [20.0, 40.0]
    events = _events(tmp_path / "data")
    ev_validator = _validator("event")
    for e in events:
        ev_validator.validate(e)
    assert [e["sequence"] for e in events] == [1, 2, 3, 4]
    assert len({e["event_id"] for e in events}) == 4
    answer = json.loads((tmp_path / "answer" / "answer.json").read_text())
    _validator("answer").validate(answer)
    assert [t["scoured"] for t in answer["events"]] == [False, False, False, True]
    assert answer["pier_position_m"] == 20.0
    assert 60.0 <= answer["approach_m"] <= 140.0
    # no hint of the answer in the analyst's files
    text = (tmp_path / "data" / "manifest.json").read_text()
    assert set(man) == {"format", "bridge", "baseline_events", "description"}
    for secret in ("approach", "onset", "severity", "exit", f"{answer['approach_m']:.1f}"):
        assert secret not in text.lower()
    # every event covers approach + bridge + exit at its speed
    for e, t in zip(events, answer["events"], strict=True):
        dist = (
            answer["approach_m"] - t["speed_m_s"] * t["trigger_offset_s"] + 60.0 + answer["exit_m"]
        )
        assert len(e["accel_m_s2"]) == pytest.approx(dist / e["speed_m_s"] * 400.0, abs=1.5)


def test_same_seed_gives_byte_identical_files_whatever_the_workers(tmp_path: Path) -> None:
    write_dataset(QC, tmp_path / "a", tmp_path / "ka", workers=1)
    write_dataset(QC, tmp_path / "b", tmp_path / "kb", workers=2)
    for name in ("events.jsonl.gz", "manifest.json"):
        assert filecmp.cmp(tmp_path / "a" / name, tmp_path / "b" / name, shallow=False)
    assert filecmp.cmp(
        tmp_path / "ka" / "answer.json", tmp_path / "kb" / "answer.json", shallow=False
    )
    other = dataclasses.replace(QC, seed=8)
    write_dataset(other, tmp_path / "c", tmp_path / "kc", workers=1)
    assert not filecmp.cmp(tmp_path / "a" / "events.jsonl.gz", tmp_path / "c" / "events.jsonl.gz")


def test_healthy_events_do_not_depend_on_the_scour_settings() -> None:
    a = list(simulate_events(QC, workers=1))
    b = list(simulate_events(dataclasses.replace(QC, scour_pier_m=40.0, severity=0.1), workers=1))
    assert a[0] == b[0] and a[2] == b[2]
    assert a[3][0]["accel_m_s2"] != b[3][0]["accel_m_s2"]


def test_answer_dir_inside_dataset_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as err:
        write_dataset(QC, tmp_path / "data", tmp_path / "data" / "key", workers=1)
    assert err.value.field == "answer_dir"
    with pytest.raises(ScenarioError):
        write_dataset(QC, tmp_path / "data", tmp_path / "data", workers=1)


def test_paper_preset_matches_section_5_2() -> None:
    sc = paper_blind_test()
    assert (sc.model, sc.n_events, sc.spans_m, sc.onset_sequence) == (
        "carriage",
        1755,
        (20.0,) * 6,
        906,
    )
    assert (sc.scour_pier_m, sc.severity, sc.baseline_events, sc.track) == (40.0, 0.3, 200, True)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"model": "tram"}, "model"),
        ({"onset_sequence": 100}, "onset_sequence"),
        ({"onset_sequence": 300, "scour_pier_m": 30.0}, "scour_pier_m"),
        ({"severity": 1.2}, "severity"),
        ({"sample_rate_hz": 0.0}, "sample_rate_hz"),
        ({"bridge_id": "a b"}, "bridge_id"),
        ({"approach_m": 2.0}, "approach_m"),
        ({"n_events": 4}, "baseline_events"),  # 200 healthy events declared of 4
    ],
)
def test_bad_scenarios_name_the_field(changes: dict, field: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ScenarioError) as err:
        dataclasses.replace(Scenario(), **changes)
    assert err.value.field == field


def test_an_integration_step_too_long_for_the_model_is_refused() -> None:
    """``--sample-rate-hz 0.001`` was accepted and wrote one-sample records: the fastest
    vehicle must advance at most half a sleeper (with the track) or half a beam element
    (without) per integration step, and more substeps buy a lower output rate."""
    with pytest.raises(ScenarioError) as err:
        Scenario(sample_rate_hz=0.001)
    assert err.value.field == "sample_rate_hz" and "at least 112 Hz" in str(err.value)
    with pytest.raises(ScenarioError, match="at least 112 Hz"):
        Scenario(sample_rate_hz=100.0)
    Scenario(sample_rate_hz=112.0)
    Scenario(sample_rate_hz=100.0, substeps=2)
    with pytest.raises(ScenarioError, match="half a beam element"):
        Scenario(model="quarter-car", sample_rate_hz=50.0)
    Scenario(model="quarter-car", sample_rate_hz=63.0)


def test_table_5_population_is_truncated_normal() -> None:
    rng = np.random.default_rng(0)
    pop = CarriagePopulation()
    draws = [draw_carriage(rng, pop) for _ in range(4000)]
    m = np.array([d.body_mass_kg for d in draws])
    j = np.array([d.body_inertia_kg_m2 for d in draws])
    v = np.array([d.speed_m_s for d in draws]) * 3.6
    assert m.mean() == pytest.approx(32e3, rel=0.01) and m.std() == pytest.approx(3.2e3, rel=0.05)
    assert j.min() >= 0.985e6 and j.max() <= 2.955e6
    assert v.mean() == pytest.approx(105.0, abs=0.3) and v.std() == pytest.approx(3.9, rel=0.06)
    # the inertia's truncation at +-1.67 sd narrows its spread (truncated-normal theory: 0.80 sd)
    assert j.std() == pytest.approx(0.80 * 0.591e6, rel=0.05)


def test_quarter_car_population_is_normal_with_10_percent() -> None:
    rng = np.random.default_rng(1)
    draws = [draw_quarter_car(rng, QuarterCarPopulation()) for _ in range(4000)]
    m = np.array([d.body_mass_kg for d in draws])
    v = np.array([d.speed_m_s for d in draws]) * 3.6
    assert m.mean() == pytest.approx(18.4e3, rel=0.01) and m.std() / m.mean() == pytest.approx(
        0.1, rel=0.05
    )
    assert v.mean() == pytest.approx(80.0, rel=0.01) and v.std() / v.mean() == pytest.approx(
        0.1, rel=0.05
    )


def test_noise_is_eq_7() -> None:
    t = np.linspace(0, 10, 100_001)
    clean = np.sin(2 * np.pi * 3 * t)
    noisy = add_noise(clean, level=0.05, rng=np.random.default_rng(2))
    assert np.std(noisy - clean) == pytest.approx(0.05 * np.std(clean), rel=0.02)
    assert np.array_equal(clean, np.sin(2 * np.pi * 3 * t))  # input untouched


def test_an_onset_after_the_last_event_gives_an_honest_answer_key(tmp_path: Path) -> None:
    """The scenario's onset lies beyond the dataset: the answer key must not promise scour."""
    sc = dataclasses.replace(QC, n_events=3, onset_sequence=9)
    write_dataset(sc, tmp_path / "data", tmp_path / "answer", workers=1)
    answer = json.loads((tmp_path / "answer" / "answer.json").read_text())
    _validator("answer").validate(answer)
    assert (answer["onset_sequence"], answer["pier_position_m"], answer["severity"]) == (
        None,
        None,
        0.0,
    )
    assert "event 9" in answer["note"] and "last event (3)" in answer["note"]
    assert answer["scenario"]["onset_sequence"] == 9
    assert not any(e["scoured"] for e in answer["events"])
    # an onset inside the dataset: no note
    write_dataset(QC, tmp_path / "d2", tmp_path / "a2", workers=1)
    assert "note" not in json.loads((tmp_path / "a2" / "answer.json").read_text())


def _marking_work(sequence: int) -> tuple[dict, dict]:  # type: ignore[type-arg]
    """A stand-in for a pool worker's event: leaves a mark, simulates nothing."""
    import os

    (Path(os.environ["SCOURWATCH_TEST_MARKS"]) / f"{sequence}.done").touch()
    return {"sequence": sequence}, {"sequence": sequence}


def test_workers_run_only_a_few_events_ahead_of_the_consumer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``play --rate 0.5`` used to simulate the whole scenario at once and hold every event in
    memory (the pool's imap runs ahead without bound), so 'live' events were hours old and a
    Ctrl-C threw the work away. The workers now stay at most 2 per worker ahead."""
    import time

    from simulator import dataset

    monkeypatch.setenv("SCOURWATCH_TEST_MARKS", str(tmp_path))  # the forked workers see it
    monkeypatch.setattr(dataset, "_work", _marking_work)
    sc = dataclasses.replace(QC, n_events=12)
    events = dataset.simulate_events(sc, workers=2)
    assert next(events)[0] == {"sequence": 1}
    time.sleep(1.0)  # room for workers that run ahead
    done = len(list(tmp_path.glob("*.done")))
    assert done <= 1 + 2 * 2, done
    assert [e["sequence"] for e, _ in events] == list(range(2, 13))  # in order, every one
