"""Absurd numbers and mixed-up directories: refused with a message naming what to fix (exit code
2, no traceback), before any directory is created or any file of an earlier dataset changed."""

from __future__ import annotations

import dataclasses
import gzip
import re
from pathlib import Path

import pytest
from click.testing import Result
from typer.testing import CliRunner

from simulator.bridge import BridgeParams, natural_frequencies_hz
from simulator.cli import app
from simulator.errors import ScenarioError
from simulator.scenario import Scenario

runner = CliRunner()

#: a tiny, fast dataset: quarter car on two spans, three events
TINY = ["--model", "quarter-car", "--spans", "2", "--events", "3", "--baseline-events", "2"]
TINY += ["--workers", "1", "--quiet"]


def _simulate(out: Path, answer: Path, *extra: str) -> Result:
    return runner.invoke(app, ["simulate", str(out), "--answer-dir", str(answer), *TINY, *extra])


def _refused(result: Result) -> str:
    """The command stopped with a message and exit code 2, not an exception; the message."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    return " ".join(result.output.split())


def _files(*dirs: Path) -> dict[str, bytes]:
    """Every file under ``dirs``, by path, with its bytes."""
    return {str(p): p.read_bytes() for d in dirs for p in sorted(d.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- --overwrite and the directories


def test_overwrite_removes_the_plain_events_file_of_the_earlier_dataset(tmp_path: Path) -> None:
    """Into a directory holding a plain events.jsonl, --overwrite wrote events.jsonl.gz beside
    it; analyze then refused the directory (both exist) and the old events stayed."""
    data, key = tmp_path / "d", tmp_path / "k"
    assert _simulate(data, key, "--seed", "4").exit_code == 0
    gz = data / "events.jsonl.gz"
    (data / "events.jsonl").write_bytes(gzip.decompress(gz.read_bytes()))  # the other variant
    gz.unlink()
    forced = _simulate(data, key, "--seed", "5", "--overwrite")
    assert forced.exit_code == 0, forced.output
    assert sorted(p.name for p in data.iterdir()) == ["events.jsonl.gz", "manifest.json"]
    # the files are the seed-5 dataset's, as a fresh run writes them
    assert _simulate(tmp_path / "d5", tmp_path / "k5", "--seed", "5").exit_code == 0
    assert gz.read_bytes() == (tmp_path / "d5" / "events.jsonl.gz").read_bytes()
    assert (key / "answer.json").read_bytes() == (tmp_path / "k5" / "answer.json").read_bytes()


def test_write_dataset_removes_a_plain_events_file_too(tmp_path: Path) -> None:
    from simulator.dataset import write_dataset

    sc = Scenario(model="quarter-car", n_events=1, baseline_events=1, spans_m=(20.0, 20.0))
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "events.jsonl").write_text('{"old": true}\n')
    (tmp_path / "d" / "notes.txt").write_text("kept")
    write_dataset(sc, tmp_path / "d", tmp_path / "k", workers=1)
    names = sorted(p.name for p in (tmp_path / "d").iterdir())
    assert names == ["events.jsonl.gz", "manifest.json", "notes.txt"]


@pytest.mark.parametrize("overwrite", [False, True])
@pytest.mark.parametrize(
    ("case", "named"),
    [
        ("swapped", "OUT_DIR {answer} holds an answer key (answer.json)"),
        ("answer dir is the dataset", "--answer-dir {data} holds a dataset (manifest.json, "),
        ("dataset dir is the answer dir", "OUT_DIR {answer} holds an answer key (answer.json)"),
    ],
)
def test_a_dataset_and_an_answer_directory_mixed_up_are_refused(
    tmp_path: Path, case: str, named: str, overwrite: bool
) -> None:
    """``simulate ANS_DIR --answer-dir DS_DIR --overwrite`` left answer.json beside events in
    both: the old key next to the new data. Refused now, even with --overwrite, and nothing
    is touched."""
    data, answer, new = tmp_path / "data", tmp_path / "answer", tmp_path / "new"
    assert _simulate(data, answer, "--seed", "4").exit_code == 0
    before = _files(data, answer)
    out, key = {
        "swapped": (answer, data),
        "answer dir is the dataset": (new, data),
        "dataset dir is the answer dir": (answer, new),
    }[case]
    message = _refused(_simulate(out, key, "--seed", "5", *(["--overwrite"] * overwrite)))
    assert named.format(answer=answer, data=data) in message, message
    assert _files(data, answer) == before
    assert not new.exists()


@pytest.mark.parametrize(("out", "answer", "named"), [("data", "", "--answer-dir"),
                                                     ("", "answer", "OUT_DIR"),
                                                     ("data", "  ", "--answer-dir")])  # fmt: skip
def test_an_empty_directory_name_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, out: str, answer: str, named: str
) -> None:
    """``--answer-dir "$ANSWERS"`` with the variable unset is ``--answer-dir ""``, which Path
    takes for the current directory: the answer key had been written there, beside whatever
    the analyst works on. Refused, and nothing is made."""
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["simulate", out, "--answer-dir", answer, *TINY])
    message = _refused(result)
    assert f"Invalid value for '{named}': is empty: give a directory" in message, message
    assert list(tmp_path.iterdir()) == []


def test_write_dataset_refuses_mixed_up_directories(tmp_path: Path) -> None:
    from simulator.dataset import write_dataset

    sc = Scenario(model="quarter-car", n_events=1, baseline_events=1, spans_m=(20.0, 20.0))
    write_dataset(sc, tmp_path / "d", tmp_path / "k", workers=1)
    before = _files(tmp_path)
    with pytest.raises(ScenarioError) as err:
        write_dataset(sc, tmp_path / "k", tmp_path / "d", workers=1)
    assert err.value.field == "out_dir" and "holds an answer key" in str(err.value)
    with pytest.raises(ScenarioError) as err:
        write_dataset(sc, tmp_path / "d2", tmp_path / "d", workers=1)
    assert err.value.field == "answer_dir" and "holds a dataset" in str(err.value)
    assert _files(tmp_path) == before and not (tmp_path / "d2").exists()


# ---------------------------------------------------------------------------- --sample-rate-hz


def test_a_sample_rate_above_20_khz_is_refused_before_any_directory(tmp_path: Path) -> None:
    """``--sample-rate-hz 1e9`` raised MemoryError (74.5 GiB) and left the new directories."""
    with pytest.raises(ScenarioError) as err:
        Scenario(sample_rate_hz=1e9)
    assert err.value.field == "sample_rate_hz" and "20000 Hz" in str(err.value)
    Scenario(sample_rate_hz=20_000.0)  # the limit itself is fine
    with pytest.raises(ScenarioError) as err:  # so is the step rate with substeps
        Scenario(sample_rate_hz=10_000.0, substeps=3)
    assert err.value.field == "substeps"
    with pytest.raises(ScenarioError):
        Scenario(substeps=10**30)
    for rate in ("1e9", "20001"):
        message = _refused(_simulate(tmp_path / "d", tmp_path / "k", "--sample-rate-hz", rate))
        assert "error: sample_rate_hz (--sample-rate-hz): " in message
        assert "above the limit 20000 Hz" in message
        assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()


def test_running_out_of_memory_says_so_and_removes_the_new_directories(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from simulator import dataset

    def exhausted(self: object, sequence: int) -> object:
        raise MemoryError

    monkeypatch.setattr(dataset.EventSimulator, "simulate", exhausted)
    message = _refused(_simulate(tmp_path / "new" / "d", tmp_path / "new" / "k"))
    assert "error: out of memory while simulating" in message
    assert not (tmp_path / "new").exists()  # the parent it created too


# ---------------------------------------------------------------------------- spans and the piers


@pytest.mark.parametrize("length", ["1e-300", "1e-100", "1e-3", "0.5"])
def test_modes_refuses_a_span_shorter_than_1_m(length: str) -> None:
    """1e-300 divided by zero, 1e-100 raised on infs and NaNs, 1e-3 printed 121 Hz modes."""
    message = _refused(runner.invoke(app, ["modes", "--span-length-m", length]))
    assert (
        "error: spans_m (--spans/--span-length-m): every span must be at least 1 m long, "
        f"not {float(length):g} m"
    ) in message


def test_a_span_of_1_m_is_a_bridge_and_a_shorter_one_is_refused_before_any_directory(
    tmp_path: Path,
) -> None:
    result = runner.invoke(app, ["modes", "--span-length-m", "1", "--n-modes", "2", "--json"])
    assert result.exit_code == 0, result.output
    message = _refused(_simulate(tmp_path / "d", tmp_path / "k", "--span-length-m", "1e-300"))
    assert "spans_m (--spans/--span-length-m): every span must be at least 1 m long" in message
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()


def test_a_span_shorter_than_one_beam_element_is_refused() -> None:
    with pytest.raises(ScenarioError) as err:
        BridgeParams(spans_m=(20.0, 1.5), element_length_m=2.0)
    assert err.value.field == "spans_m" and "one beam element (2 m" in str(err.value)
    BridgeParams(spans_m=(20.0, 2.0), element_length_m=2.0)


@pytest.mark.parametrize(
    ("option", "value", "named"),
    [
        ("--pier-mass-kg", "1e-300", "pier_mass_kg (--pier-mass-kg): must be in [1000, 1e+07] kg"),
        ("--pier-mass-kg", "1e-12", "pier_mass_kg (--pier-mass-kg): must be in"),  # 0 Hz
        ("--pier-mass-kg", "1e300", "pier_mass_kg (--pier-mass-kg): must be in"),
        (
            "--pier-stiffness-n-m",
            "1e300",
            "pier_stiffness_n_m (--pier-stiffness-n-m): must be in [1e+07, 1e+13] N/m",
        ),
        (
            "--foundation-stiffness-n-m",
            "1e300",
            "foundation_stiffness_n_m (--foundation-stiffness-n-m): must be in [1e+06, 1e+12] N/m",
        ),
        ("--foundation-stiffness-n-m", "1e-300", "foundation_stiffness_n_m"),
        ("--spans", str(10**30), "spans_m (--spans/--span-length-m): 1" + "0" * 30 + " spans: at"),
    ],
)
def test_modes_refuses_numbers_outside_the_models_range(
    option: str, value: str, named: str
) -> None:
    """A pier mass of 1e-300 kg raised LinAlgError, 1e-12 kg and stiffnesses of 1e300 N/m
    printed 0 Hz modes, --spans 10**30 raised OverflowError."""
    message = _refused(runner.invoke(app, ["modes", option, value, "--n-modes", "2"]))
    assert f"error: {named}" in message, message


def test_at_the_corners_of_the_pier_ranges_both_eigensolvers_agree(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Within the ranges the modes are trustworthy: on a 30-span viaduct the sparse
    shift-invert solve and the dense one agree to 1e-6 Hz at every corner (outside, 1e15 N/m
    beside 1e3 N/m, they differed by orders of magnitude)."""
    from simulator import bridge

    for pier_mass_kg in (1e3, 1e7):
        for pier_stiffness_n_m in (1e7, 1e13):
            for foundation_stiffness_n_m in (1e6, 1e12):
                params = BridgeParams(
                    spans_m=(20.0,) * 30,
                    pier_mass_kg=pier_mass_kg,
                    pier_stiffness_n_m=pier_stiffness_n_m,
                    foundation_stiffness_n_m=foundation_stiffness_n_m,
                )
                sparse = natural_frequencies_hz(params, n_modes=10)
                with monkeypatch.context() as m:
                    m.setattr(bridge, "DENSE_EIGEN_MAX_DOFS", 10**6)
                    dense = natural_frequencies_hz(params, n_modes=10)
                assert sparse[0] > 0.04, params
                assert sparse == pytest.approx(dense, rel=0, abs=1e-6), params


def test_a_scenario_checks_the_bridge_model_too() -> None:
    """The pier parameters of a Scenario were checked only once the simulation built the bridge."""
    with pytest.raises(ScenarioError) as err:
        Scenario(pier_mass_kg=1e-300)
    assert err.value.field == "pier_mass_kg"
    with pytest.raises(ScenarioError) as err:
        Scenario(deck_mass_kg_m=-1.0)
    assert err.value.field == "deck_mass_kg_m"
    with pytest.raises(ScenarioError) as err:
        Scenario(spans_m=(20.0, 1e-300))
    assert err.value.field == "spans_m"


# ------------------------------------------------------------------- the other numeric options


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        # written as a JSON ValueError traceback after the directories were created
        (["--noise", "1e308"], "noise_level (--noise): must be at most 10"),
        (["--spans", str(10**30)], "spans_m (--spans/--span-length-m)"),  # OverflowError
        (["--jitter-s", "1e307"], "trigger_jitter_s (--jitter-s): the approach"),  # blamed approach
        (["--workers", "100000"], "workers (--workers): 100000 worker processes"),
    ],
)
def test_simulate_refuses_absurd_numbers_before_creating_a_directory(
    tmp_path: Path, extra: list[str], named: str
) -> None:
    message = _refused(_simulate(tmp_path / "d", tmp_path / "k", *extra))
    assert f"error: {named}" in message, message
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()


def test_more_events_than_dates_before_the_year_10000_are_refused(tmp_path: Path) -> None:
    """10**9 events would have overflowed ``recorded_at`` (one every 1800 s from 2026) mid-run."""
    with pytest.raises(ScenarioError) as err:
        dataclasses.replace(Scenario(), n_events=10**9)
    assert err.value.field == "n_events" and "after the year 9999" in str(err.value)
    most = int(re.search(r"at most (\d+)", str(err.value)).group(1))  # type: ignore[union-attr]
    Scenario(n_events=most)
    with pytest.raises(ScenarioError):
        Scenario(n_events=most + 1)
    with pytest.raises(ScenarioError) as err:
        Scenario(n_events=2, baseline_events=1, event_interval_s=1e300)
    assert err.value.field == "event_interval_s"
    message = _refused(_simulate(tmp_path / "d", tmp_path / "k", "--events", "1000000000"))
    assert "error: n_events (--events): 1000000000 events, one every 1800 s" in message
    assert not (tmp_path / "d").exists()


def test_an_absurd_approach_is_named_in_a_few_digits(tmp_path: Path) -> None:
    """The message printed the 301 digits of 1e300 m."""
    message = _refused(_simulate(tmp_path / "d", tmp_path / "k", "--approach-m", "1e300"))
    assert "approach_m (--approach-m)" in message and "starts 1e+300 m before" in message
    assert not re.search(r"\d{20}", message), message


def test_a_noise_level_up_to_10_is_accepted() -> None:
    Scenario(noise_level=10.0)
    with pytest.raises(ScenarioError) as err:
        Scenario(noise_level=10.5)
    assert err.value.field == "noise_level"


@pytest.mark.parametrize("alpha", [0.0, -0.001, -0.03])
def test_an_hht_alpha_too_close_to_0_is_refused(alpha: float) -> None:
    """0 (Newmark's average acceleration) and values near it were accepted and the coupled run
    diverged: 4.7e5 m/s² RMS for the quarter car at α = 0, 1.6e21 m/s² for the carriage at
    -0.03 and 2000 Hz, written into the dataset as if they were accelerations."""
    with pytest.raises(ScenarioError) as err:
        Scenario(hht_alpha=alpha)
    assert err.value.field == "hht_alpha" and "diverges" in str(err.value)


def test_prepare_refuses_an_hht_alpha_too_close_to_0() -> None:
    from simulator.bridge import foundation_stiffnesses
    from simulator.integrate import prepare
    from simulator.interaction import build_structure

    bridge = BridgeParams(spans_m=(20.0, 20.0))
    structure = build_structure(
        bridge=bridge, foundation_stiffness_n_m=foundation_stiffnesses(bridge)
    )
    assert prepare(structure, dt_s=1 / 400, alpha=-0.05) is not None
    with pytest.raises(ScenarioError) as err:
        prepare(structure, dt_s=1 / 400, alpha=0.0)
    assert err.value.field == "alpha"


@pytest.mark.parametrize("rate_hz", [2000.0, 2500.0])
@pytest.mark.parametrize("model", ["quarter-car", "carriage"])
def test_the_least_damping_allowed_stays_bounded(model: str, rate_hz: float) -> None:
    """At the limit (the default, -0.05) the crossings where -0.03 diverged (carriage on
    track, 2000 and 2500 Hz) stay bounded: the bogie RMS of twice the damping, within 0.5 %."""
    import numpy as np

    from simulator.dataset import EventSimulator
    from simulator.scenario import MAX_HHT_ALPHA

    def rms(alpha: float) -> float:
        sc = Scenario(
            model=model,
            n_events=1,
            baseline_events=1,
            spans_m=(20.0, 20.0),
            sample_rate_hz=rate_hz,
            hht_alpha=alpha,
            noise_level=0.0,
            approach_m=60.0,
            exit_m=40.0,
        )
        a = np.asarray(EventSimulator(sc).simulate(1)[0]["accel_m_s2"])
        return float(np.sqrt(np.mean(a**2)))

    assert rms(MAX_HHT_ALPHA) == pytest.approx(rms(2 * MAX_HHT_ALPHA), rel=5e-3)


@pytest.mark.parametrize("model", [["--no-track"], ["--model", "quarter-car"]])
def test_condensing_a_track_that_is_not_modelled_is_refused(
    tmp_path: Path, model: list[str]
) -> None:
    """``--no-track --condense-idle-track`` had run, the option silently doing nothing (and
    recorded in the manifest as if it had)."""
    args = ["simulate", str(tmp_path / "d"), "--answer-dir", str(tmp_path / "k"), "--events", "2"]
    result = runner.invoke(app, [*args, "--baseline-events", "1", *model, "--condense-idle-track"])
    message = _refused(result)
    assert "condense_idle_track (--condense-idle-track): condenses the modelled track" in message
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ScenarioError) as err:
        Scenario(model="carriage", with_track=False, condense_idle_track=True)
    assert err.value.field == "condense_idle_track"
    Scenario(model="quarter-car", with_track=True, condense_idle_track=True)  # a track: fine
