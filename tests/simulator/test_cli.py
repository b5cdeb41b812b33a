"""The simulator's commands inside the ``scourwatch`` program."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import Result
from sim_support import TABLE_2_HZ
from typer.testing import CliRunner

from simulator.cli import app

runner = CliRunner()


def test_modes_json_reproduces_table_2() -> None:
    result = runner.invoke(app, ["modes", "--spans", "8", "--span-length-m", "20", "--json"])
    assert result.exit_code == 0, result.output
    freqs = json.loads(result.output)["frequencies_hz"]
    assert freqs == pytest.approx(TABLE_2_HZ, rel=0.02)


def test_modes_text_and_scour() -> None:
    result = runner.invoke(app, ["modes", "--pier-m", "60", "--severity", "0.3"])
    assert result.exit_code == 0, result.output
    assert "mode  1:    3.596 Hz" in result.output


def test_simulate_writes_a_dataset(tmp_path: Path) -> None:
    args = [
        "simulate",
        str(tmp_path / "d"),
        "--answer-dir",
        str(tmp_path / "k"),
        "--model",
        "quarter-car",
        "--spans",
        "2",
        "--events",
        "3",
        "--seed",
        "4",
        "--onset",
        "3",
        "--pier-m",
        "20",
        "--baseline-events",
        "2",
        "--workers",
        "1",
        "--quiet",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    answer = json.loads((tmp_path / "k" / "answer.json").read_text())
    assert answer["onset_sequence"] == 3 and answer["pier_position_m"] == 20.0
    assert (tmp_path / "d" / "events.jsonl.gz").is_file()


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--pier-m", "30", "--onset", "300"], "scour_pier_m"),
        (["--model", "tram"], "model"),
        (["--scenario", "nope"], "scenario"),
    ],
)
def test_bad_input_names_the_field(tmp_path: Path, extra: list[str], field: str) -> None:
    args = ["simulate", str(tmp_path / "d"), "--answer-dir", str(tmp_path / "k"), *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert field in result.output


def test_a_pier_that_is_not_one_is_refused_as_documented(tmp_path: Path) -> None:
    """docs/simulator.md quotes this message."""
    args = ["simulate", str(tmp_path / "d"), "--answer-dir", str(tmp_path / "k")]
    result = runner.invoke(app, [*args, "--pier-m", "30", "--onset", "300"])
    assert result.exit_code == 2
    expected = (
        "error: scour_pier_m (--pier-m): 30 m is not an internal pier; piers are at 20, 40, 60, "
        "80, 100 m"
    )
    assert expected in " ".join(result.output.split()), result.output


def test_simulate_and_play_take_every_scenario_option() -> None:
    """Both commands hand their scenario options to ``build_scenario`` by name."""
    import inspect

    from simulator import cli

    wanted = set(inspect.signature(cli.build_scenario).parameters)
    for command in (cli.simulate, cli.play):
        assert wanted <= set(inspect.signature(command).parameters), command.__name__


def _no_traceback(result: Result) -> None:
    """The command stopped with a message and exit code 2, not an exception."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception


@pytest.mark.parametrize("n_modes", ["0", "-3"])
def test_modes_refuses_a_mode_count_below_one(n_modes: str) -> None:
    result = runner.invoke(app, ["modes", "--n-modes", n_modes])
    _no_traceback(result)
    assert "--n-modes" in result.output


def test_modes_refuses_more_modes_than_the_model_has() -> None:
    result = runner.invoke(app, ["modes", "--spans", "1", "--n-modes", "1000"])
    _no_traceback(result)
    assert "--n-modes 1000" in result.output and "only" in result.output


def test_modes_names_the_piers_as_plain_numbers() -> None:
    result = runner.invoke(app, ["modes", "--pier-m", "30", "--severity", "0.3"])
    _no_traceback(result)
    assert "--pier-m" in result.output
    assert "piers are at 20, 40, 60, 80, 100, 120, 140 m" in result.output
    assert "np.float64" not in result.output
    # a position that is no pier is refused even without a stiffness loss
    _no_traceback(runner.invoke(app, ["modes", "--pier-m", "30"]))


#: a tiny, fast dataset: quarter car on two spans, three events
TINY = ["--model", "quarter-car", "--spans", "2", "--events", "3", "--baseline-events", "2"]
TINY += ["--workers", "1", "--quiet"]


def _simulate(out: Path, answer: Path, *extra: str) -> Result:
    return runner.invoke(app, ["simulate", str(out), "--answer-dir", str(answer), *TINY, *extra])


@pytest.mark.parametrize("which", ["out", "answer"])
def test_simulate_says_when_a_directory_cannot_be_created(tmp_path: Path, which: str) -> None:
    out = Path("/proc/scourwatch-test/d") if which == "out" else tmp_path / "d"
    answer = Path("/proc/scourwatch-test/k") if which == "answer" else tmp_path / "k"
    result = _simulate(out, answer)
    _no_traceback(result)
    label = "OUT_DIR" if which == "out" else "--answer-dir"
    assert f"cannot create {label} /proc/scourwatch-test" in result.output
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()  # nothing left


def test_simulate_refuses_an_output_path_that_is_a_file(tmp_path: Path) -> None:
    (tmp_path / "d").write_text("not a directory")
    result = _simulate(tmp_path / "d", tmp_path / "k")
    _no_traceback(result)
    assert "exists and is not a directory" in result.output


def test_simulate_replaces_a_dataset_only_with_overwrite(tmp_path: Path) -> None:
    first = _simulate(tmp_path / "d", tmp_path / "k", "--seed", "4")
    assert first.exit_code == 0, first.output
    manifest = (tmp_path / "d" / "manifest.json").read_bytes()
    answer = (tmp_path / "k" / "answer.json").read_bytes()
    # the same directories again, another seed: refused, nothing changed
    again = _simulate(tmp_path / "d", tmp_path / "k", "--seed", "5")
    _no_traceback(again)
    assert "OUT_DIR" in again.output and "--overwrite" in again.output
    assert json.loads((tmp_path / "k" / "answer.json").read_bytes())["seed"] == 4
    assert (tmp_path / "d" / "manifest.json").read_bytes() == manifest
    # a fresh dataset directory but the old answer directory: refused as well
    other = _simulate(tmp_path / "d2", tmp_path / "k", "--seed", "5")
    _no_traceback(other)
    assert "--answer-dir" in other.output and not (tmp_path / "d2").exists()
    assert (tmp_path / "k" / "answer.json").read_bytes() == answer
    # an existing but empty directory is fine
    (tmp_path / "empty").mkdir()
    assert _simulate(tmp_path / "empty", tmp_path / "k3").exit_code == 0
    # --overwrite replaces both
    forced = _simulate(tmp_path / "d", tmp_path / "k", "--seed", "5", "--overwrite")
    assert forced.exit_code == 0, forced.output
    assert json.loads((tmp_path / "k" / "answer.json").read_bytes())["seed"] == 5


def test_simulate_refuses_more_baseline_events_than_events(tmp_path: Path) -> None:
    result = runner.invoke(
        app,
        [
            *("simulate", str(tmp_path / "d"), "--answer-dir", str(tmp_path / "k")),
            *("--scenario", "paper-blind-test", "--events", "4", "--quiet"),
        ],
    )
    _no_traceback(result)
    assert "--baseline-events" in result.output and "200" in result.output
    assert not (tmp_path / "d").exists()


def test_simulate_says_when_the_presets_onset_is_cut_off(tmp_path: Path) -> None:
    """``paper-blind-test`` cut to 3 events: no scoured event; the answer key and a note say so."""
    args = ["simulate", str(tmp_path / "d"), "--answer-dir", str(tmp_path / "k")]
    args += ["--scenario", "paper-blind-test", "--pier-m", "20", "--no-track", *TINY[:-1]]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "note: the scenario's scour onset (event 906) lies after the last event (3)" in (
        result.stderr
    )
    answer = json.loads((tmp_path / "k" / "answer.json").read_text())
    assert answer["onset_sequence"] is None and "event 906" in answer["note"]


@pytest.mark.parametrize(
    ("option", "field"),
    [
        ("--noise", "noise_level"),  # was written to the dataset as Infinity
        ("--sample-rate-hz", "sample_rate_hz"),  # was a traceback
        ("--span-length-m", "spans_m"),  # was blamed on --approach-m
        ("--jitter-s", "trigger_jitter_s"),  # was blamed on --approach-m
        ("--severity", "severity"),
    ],
)
@pytest.mark.parametrize("value", ["inf", "nan"])
def test_simulate_refuses_a_number_that_is_not_finite(
    tmp_path: Path, option: str, field: str, value: str
) -> None:
    from simulator.cli import OPTION_OF_FIELD

    result = _simulate(tmp_path / "d", tmp_path / "k", option, value)
    _no_traceback(result)
    assert f"error: {field} ({OPTION_OF_FIELD[field]})" in result.output, result.output
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()


def test_modes_refuses_an_infinite_stiffness_naming_its_option() -> None:
    result = runner.invoke(app, ["modes", "--foundation-stiffness-n-m", "inf"])
    _no_traceback(result)
    assert "error: foundation_stiffness_n_m (--foundation-stiffness-n-m)" in result.output


def test_a_pier_that_is_not_one_is_refused_even_without_an_onset(tmp_path: Path) -> None:
    """docs: `--pier-m` must be an internal pier (the dataset was silently healthy before)."""
    result = _simulate(tmp_path / "d", tmp_path / "k", "--pier-m", "30", "--severity", "0.3")
    _no_traceback(result)
    assert "scour_pier_m (--pier-m): 30 m is not an internal pier; piers are at 20 m" in (
        result.output
    )
    assert not (tmp_path / "d").exists()


def test_a_single_span_says_it_has_no_pier() -> None:
    result = runner.invoke(app, ["modes", "--spans", "1", "--pier-m", "20", "--severity", "0.3"])
    _no_traceback(result)
    assert "a bridge of one span has none" in result.output, result.output


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--workers", "0"], "workers (--workers)"),
        (["--approach-m", "1e9"], "approach_m (--approach-m)"),
    ],
)
def test_simulate_checks_everything_before_creating_a_directory(
    tmp_path: Path, extra: list[str], field: str
) -> None:
    """A refused run leaves no directory and no events.jsonl.gz.partial behind, and an existing
    dataset is left as it was even with --overwrite."""
    result = _simulate(tmp_path / "d", tmp_path / "k", *extra)
    _no_traceback(result)
    assert f"error: {field}" in result.output, result.output
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()
    assert _simulate(tmp_path / "d", tmp_path / "k").exit_code == 0
    before = sorted(p.name for p in (tmp_path / "d").iterdir())
    events = (tmp_path / "d" / "events.jsonl.gz").read_bytes()
    again = _simulate(tmp_path / "d", tmp_path / "k", "--overwrite", "--seed", "9", *extra)
    _no_traceback(again)
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == before
    assert (tmp_path / "d" / "events.jsonl.gz").read_bytes() == events


def test_a_failed_simulation_leaves_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An error (or Ctrl-C) while simulating removes the half-written events file, so the
    directory is not 'not empty' the next time."""
    from simulator import dataset

    def broken(self: object, sequence: int) -> object:
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset.EventSimulator, "simulate", broken)
    sc = dataset.Scenario(model="quarter-car", n_events=2, baseline_events=1, spans_m=(20.0, 20.0))
    with pytest.raises(KeyboardInterrupt):
        dataset.write_dataset(sc, tmp_path / "d", tmp_path / "k", workers=1)
    assert list((tmp_path / "d").iterdir()) == []


def test_an_error_after_the_events_leaves_the_earlier_dataset_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With --overwrite the events were replaced first and the manifest and answer key after:
    an error in between left the new events beside the old answer key. Now the three files
    are all written aside first, and an error leaves the earlier dataset as it was."""
    from simulator import dataset

    sc = dataset.Scenario(model="quarter-car", n_events=2, baseline_events=1, spans_m=(20.0, 20.0))
    dataset.write_dataset(sc, tmp_path / "d", tmp_path / "k", workers=1)
    files = [tmp_path / "d" / "events.jsonl.gz", tmp_path / "d" / "manifest.json"]
    files.append(tmp_path / "k" / "answer.json")
    before = [p.read_bytes() for p in files]

    def broken(*args: object, **kwargs: object) -> object:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(dataset, "answer_key", broken)
    other = dataset.Scenario(
        model="quarter-car", n_events=3, baseline_events=1, spans_m=(20.0, 20.0), seed=9
    )
    with pytest.raises(OSError):
        dataset.write_dataset(other, tmp_path / "d", tmp_path / "k", workers=1)
    assert [p.read_bytes() for p in files] == before
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == [
        "events.jsonl.gz",
        "manifest.json",
    ]
    assert [p.name for p in (tmp_path / "k").iterdir()] == ["answer.json"]


def test_ctrl_c_while_simulating_says_nothing_was_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from simulator import dataset

    def interrupted(self: object, sequence: int) -> object:
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset.EventSimulator, "simulate", interrupted)
    result = _simulate(tmp_path / "d", tmp_path / "k")
    assert result.exit_code == 130
    assert "interrupted: no dataset written" in result.stderr, result.output
    # the directories the run created are removed again: they "hold what they held before"
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()


def test_a_bridge_id_with_a_trailing_newline_is_refused(tmp_path: Path) -> None:
    """The id check let 'b1\\n' through (``$`` matches before a final newline) into the manifest
    and every event_id."""
    result = _simulate(tmp_path / "d", tmp_path / "k", "--bridge-id", "b1\n")
    _no_traceback(result)
    assert "bridge_id (--bridge-id)" in result.output


def test_a_scour_without_an_onset_is_refused(tmp_path: Path) -> None:
    """--pier-m 20 --severity 0.3 without --onset gave a healthy dataset, without a word."""
    result = _simulate(tmp_path / "d", tmp_path / "k", "--pier-m", "20", "--severity", "0.3")
    _no_traceback(result)
    assert "error: onset_sequence (--onset): --pier-m and --severity describe a scour" in (
        " ".join(result.output.split())
    )
    assert not (tmp_path / "d").exists()
    # the preset has an onset: --pier-m alone moves its scour
    preset = _simulate(
        tmp_path / "d",
        tmp_path / "k",
        "--scenario",
        "paper-blind-test",
        "--pier-m",
        "20",
        "--no-track",
    )
    assert preset.exit_code == 0, preset.output


def test_modes_refuses_a_severity_without_a_pier() -> None:
    """modes --severity 0.3 printed the healthy frequencies (and "severity": 0.3 in --json)."""
    result = runner.invoke(app, ["modes", "--severity", "0.3", "--json"])
    _no_traceback(result)
    assert "error: severity (--severity): 0.3 needs --pier-m" in result.output


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--approach-m", "5000"], "approach_m (--approach-m): the approach (5000 m"),
        (["--exit-m", "5000"], "exit_m (--exit-m): the bridge (40 m) and the exit (5000 m)"),
        (["--spans", "200"], "spans_m (--spans/--span-length-m): the bridge (4000 m)"),
    ],
)
def test_a_line_longer_than_the_rail_profile_names_what_is_too_long(
    tmp_path: Path, extra: list[str], named: str
) -> None:
    """Every case used to be blamed on --approach-m."""
    result = _simulate(tmp_path / "d", tmp_path / "k", *extra)
    _no_traceback(result)
    assert named in result.output, result.output


def test_a_jitter_that_pushes_the_line_off_the_profile_is_named() -> None:
    result = _simulate(
        Path("/nonexistent-never-created/d"),
        Path("/nonexistent-never-created/k"),
        "--jitter-s",
        "100",
    )
    _no_traceback(result)
    assert "trigger_jitter_s (--jitter-s): the approach" in result.output, result.output


@pytest.mark.parametrize(
    "extra", [["--span-length-m", "1e200"], ["--spans", "100000"], ["--spans", "251"]]
)
def test_modes_refuses_a_bridge_too_big_to_solve(extra: list[str]) -> None:
    """These ran for minutes (or overflowed) before: the model is capped at 5000 elements."""
    result = runner.invoke(app, ["modes", *extra, "--n-modes", "2"])
    _no_traceback(result)
    assert result.exit_code == 2, result.output
    assert "spans_m (--spans/--span-length-m)" in result.output
    assert "at most 5000" in result.output


def test_a_jitter_that_starts_a_recording_on_the_bridge_is_refused(tmp_path: Path) -> None:
    """--jitter-s 10 with a 60 m approach had been simulated: recordings started up to 112 m
    onto the 120 m bridge (the answer key said its start was -111.8 m), or failed mid-run with
    'n_samples: must be >= 1', naming no option."""
    result = _simulate(
        Path("/nonexistent-never-created/d"),
        Path("/nonexistent-never-created/k"),
        "--jitter-s",
        "10",
        "--approach-m",
        "60",
    )
    _no_traceback(result)
    text = " ".join(result.output.split())
    assert "trigger_jitter_s (--jitter-s): a trigger jitter of ±10 s starts a recording" in text
    assert "give at most 1 s" in text, text
    assert (
        _simulate(
            Path("/nonexistent-never-created/d"),
            Path("/nonexistent-never-created/k"),
            "--jitter-s",
            "1.01",
            "--approach-m",
            "60",
        ).exit_code
        == 2
    )
    # up to the limit it is simulated, every recording starting at least 10 m before the bridge
    at_limit = _simulate(
        tmp_path / "d", tmp_path / "k", "--jitter-s", "1", "--approach-m", "60", "--seed", "12"
    )
    assert at_limit.exit_code == 0, at_limit.output
    key = json.loads((tmp_path / "k" / "answer.json").read_text())
    starts = [key["approach_m"] - e["speed_m_s"] * e["trigger_offset_s"] for e in key["events"]]
    assert min(starts) >= 10.0 and any(e["trigger_offset_s"] for e in key["events"]), starts


def test_the_simulators_errors_survive_a_worker_process() -> None:
    """A ScenarioError raised in a pool worker could not be unpickled in the parent (its
    __init__ takes two arguments): the pool's result thread died and simulate hung for ever."""
    import pickle

    from simulator.errors import DeliveryError, ScenarioError

    back = pickle.loads(pickle.dumps(ScenarioError("n_samples", "must be >= 1")))
    assert isinstance(back, ScenarioError)
    assert (back.field, str(back)) == ("n_samples", "n_samples: must be >= 1")
    sent = pickle.loads(pickle.dumps(DeliveryError("refused", status_code=409)))
    assert (str(sent), sent.status_code) == ("refused", 409)


def test_an_error_in_a_worker_process_stops_simulate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With two workers (the default on two cores) the same error hung the command."""
    from simulator import dataset
    from simulator.errors import ScenarioError

    def refused(self: object, sequence: int) -> object:
        raise ScenarioError("n_samples", "must be >= 1")

    monkeypatch.setattr(dataset.EventSimulator, "simulate", refused)
    result = _simulate(tmp_path / "d", tmp_path / "k", "--workers", "2")
    _no_traceback(result)
    assert "n_samples: must be >= 1" in result.output
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()


def test_sigterm_while_simulating_cleans_up_like_ctrl_c(tmp_path: Path) -> None:
    """SIGTERM had left events.jsonl.gz.partial and the new directories, so the same command
    was then refused (OUT_DIR not empty)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out, answer = tmp_path / "d", tmp_path / "k"
    cmd = [sys.executable, "-m", "scourwatch", "simulate", str(out), "--answer-dir", str(answer)]
    cmd += ["--events", "400", "--workers", "2", "--quiet"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "events.jsonl.gz.partial").exists():
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.5)
        # to the process group, as `timeout` or a service manager send it: the workers get it
        # too (each had printed a traceback of the parent's handler)
        os.killpg(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "terminated: no dataset written" in err and "Traceback" not in err, err
    assert not out.exists() and not answer.exists()


def test_modes_refuses_a_pier_without_a_severity() -> None:
    """modes --pier-m 60 printed the healthy 3.675 Hz, "severity": 0.0."""
    result = runner.invoke(app, ["modes", "--pier-m", "60", "--json"])
    _no_traceback(result)
    assert "scour_pier_m (--pier-m): 60 m needs --severity" in " ".join(result.output.split())
    healthy = runner.invoke(app, ["modes", "--pier-m", "60", "--severity", "0", "--json"])
    assert healthy.exit_code == 0 and json.loads(healthy.output)["severity"] == 0.0


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (
            ["--spans", "201", "--span-length-m", "1"],
            "spans_m (--spans/--span-length-m): 201 spans",
        ),
        (["--events", "5", "--baseline-events", "100001"], "baseline_events (--baseline-events)"),
    ],
)
def test_simulate_refuses_what_a_scour_events_manifest_cannot_hold(
    tmp_path: Path, extra: list[str], named: str
) -> None:
    """201 spans had been simulated into a dataset that the schema and the service's reader
    accepted and whose registration the service then refused (422 naming spans_m)."""
    result = _simulate(tmp_path / "d", tmp_path / "k", *extra)
    _no_traceback(result)
    assert named in result.output, result.output
    assert not (tmp_path / "d").exists()


def test_modes_still_takes_more_spans_than_a_dataset_holds() -> None:
    result = runner.invoke(
        app, ["modes", "--spans", "201", "--span-length-m", "1", "--n-modes", "1"]
    )
    assert result.exit_code == 0, result.output


def test_a_worker_killed_mid_event_stops_simulate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A worker ended by a signal (the kernel's OOM killer sends SIGKILL) had left its event
    pending for ever: multiprocessing.Pool starts a new worker but never the lost task, so the
    command hung. Now it stops with a message and leaves nothing behind."""
    import os
    import signal

    from simulator import dataset

    simulate = dataset.EventSimulator.simulate

    def killed_at_two(self: dataset.EventSimulator, sequence: int) -> object:
        if sequence == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        return simulate(self, sequence)

    monkeypatch.setattr(dataset.EventSimulator, "simulate", killed_at_two)
    result = _simulate(tmp_path / "d", tmp_path / "k", "--workers", "2", "--events", "6")
    _no_traceback(result)
    assert "a worker process simulating the events ended abruptly" in result.output
    assert "no dataset written" in result.output
    assert not (tmp_path / "d").exists() and not (tmp_path / "k").exists()


def test_many_worker_errors_in_a_row_never_hang(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Pool.terminate() after a worker's error deadlocked about once in 70 runs (its task
    handler waiting for the queue's lock for ever); 40 runs in a row must all end."""
    from simulator import dataset
    from simulator.errors import ScenarioError

    def refused(self: object, sequence: int) -> object:
        raise ScenarioError("n_samples", "must be >= 1")

    monkeypatch.setattr(dataset.EventSimulator, "simulate", refused)
    for i in range(40):
        result = _simulate(tmp_path / f"d{i}", tmp_path / f"k{i}", "--workers", "2")
        assert "n_samples: must be >= 1" in result.output, (i, result.output)
