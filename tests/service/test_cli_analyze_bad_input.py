"""``scourwatch analyze`` and ``report`` on input they cannot use: a message that says what to
fix (file, line, field), exit status 2, no traceback; and ``--plot`` before any batch.

One small simulated dataset (8 quarter-car crossings); its manifest asks for a baseline of 10
where the engine must not calibrate (a calibration costs tens of seconds), so every analysis
here stops at the baseline or earlier.
"""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path
from typing import Any

import matplotlib
import pytest
from typer.testing import CliRunner

from scourwatch.cli import build_app
from service.scoring import AnswerError, check_answer_speed

# the module fixture simulates: keep this file's tests on one xdist worker
pytestmark = pytest.mark.xdist_group("tests/service/test_cli_analyze_bad_input.py")

N_EVENTS = 8
HUGE_INT = "1" + "0" * 400


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """8 events, the manifest's baseline 8 (the simulator's), and the answer directory."""
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    root = tmp_path_factory.mktemp("short")
    sc = Scenario(model="quarter-car", n_events=N_EVENTS, seed=11, baseline_events=N_EVENTS)
    write_dataset(sc, root / "data", root / "answer")
    return root / "data", root / "answer"


def _events(data: Path) -> list[dict[str, Any]]:
    with gzip.open(data / "events.jsonl.gz", "rt") as fh:
        return [json.loads(line) for line in fh]


def _copy(data: Path, out: Path, *, baseline: int = 10, lines: list[str] | None = None) -> Path:
    """The dataset with ``baseline_events`` set (10: more than it holds) and, when given, these
    lines as its (plain) events file."""
    out.mkdir()
    m = json.loads((data / "manifest.json").read_text())
    m["baseline_events"] = baseline
    (out / "manifest.json").write_text(json.dumps(m))
    if lines is None:
        shutil.copy(data / "events.jsonl.gz", out / "events.jsonl.gz")
    else:
        (out / "events.jsonl").write_text("".join(line + "\n" for line in lines))
    return out


def _invoke(*args: str) -> Any:
    return CliRunner().invoke(build_app(), list(args))


def _refused(result: Any) -> str:
    """stderr of a run that must have stopped with status 2 and a message, no traceback."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    assert result.stdout == ""
    return str(result.stderr)


# -- 5. fewer events than the baseline needs ---------------------------------------------------


@pytest.mark.parametrize("json_out", [False, True])
def test_too_few_events_for_the_baseline_exits_2(
    simulated: tuple[Path, Path], tmp_path: Path, json_out: bool
) -> None:
    """8 events, baseline_events 10: it printed "bridge: not estimated (baseline incomplete)"
    and exited 0, as if the bridge had been monitored."""
    short = _copy(simulated[0], tmp_path / "short")
    args = ["analyze", str(short), "--quiet"] + (["--json"] if json_out else [])
    err = _refused(_invoke(*args))
    assert f"{short / 'manifest.json'}, field 'baseline_events'" in err
    assert "the baseline needs 10 events, but the dataset holds only 8" in err
    assert "nothing was monitored" in err
    assert "add events" in err and "smaller baseline_events" in err


# -- 6. another dataset's answer key ----------------------------------------------------------


def _key(answer: Path, out: Path, speeds: dict[int, float]) -> Path:
    """A copy of the answer key with these sequences' speeds changed [m/s]."""
    out.mkdir()
    key = json.loads((answer / "answer.json").read_text())
    for sequence, speed in speeds.items():
        key["events"][sequence - 1]["speed_m_s"] = speed
    (out / "answer.json").write_text(json.dumps(key))
    return out


def test_another_datasets_answer_key_is_refused(
    simulated: tuple[Path, Path], tmp_path: Path
) -> None:
    """Same bridge, same number of events, other trains: it was scored as this dataset's."""
    data, answer = simulated
    short = _copy(data, tmp_path / "short")
    speeds = [ev["speed_m_s"] for ev in _events(data)]
    # every speed different (a key of another seed), and only the fifth one
    other = _key(answer, tmp_path / "other", {i + 1: v + 1.5 for i, v in enumerate(speeds)})
    err = _refused(_invoke("analyze", str(short), "--quiet", "--answer-dir", str(other)))
    assert f"bad answer key: {other / 'answer.json'}, field 'events[0].speed_m_s'" in err
    assert "event 1" in err and f"ran at {speeds[0]!r} m/s" in err
    fifth = _key(answer, tmp_path / "fifth", {5: speeds[4] * (1 + 1e-6)})
    err = _refused(_invoke("analyze", str(short), "--json", "--answer-dir", str(fifth)))
    assert "field 'events[4].speed_m_s'" in err and "event 5" in err


def test_the_dataset_s_own_key_gets_past_the_speed_check(
    simulated: tuple[Path, Path], tmp_path: Path
) -> None:
    """Its own key passes (here the short baseline then stops the analysis), also with the
    speeds a rounding apart (1e-12 relative)."""
    data, answer = simulated
    short = _copy(data, tmp_path / "short")
    speeds = [ev["speed_m_s"] for ev in _events(data)]
    near = _key(answer, tmp_path / "near", {i + 1: v * (1 + 1e-12) for i, v in enumerate(speeds)})
    for key in (answer, near):
        err = _refused(_invoke("analyze", str(short), "--quiet", "--answer-dir", str(key)))
        assert "field 'baseline_events'" in err and "answer key" not in err


def test_check_answer_speed_tolerance() -> None:
    answer = {"events": [{"sequence": 1, "speed_m_s": 30.0}, {"sequence": 2, "speed_m_s": 25.0}]}
    check_answer_speed(answer, sequence=1, speed_m_s=30.0 * (1 + 5e-10))
    check_answer_speed(answer, sequence=3, speed_m_s=99.0)  # beyond the key: coverage's
    with pytest.raises(AnswerError) as info:
        check_answer_speed(answer, sequence=2, speed_m_s=25.0 * (1 + 2e-9))
    assert info.value.field == "events[1].speed_m_s"


# -- 2 and 3. numbers the service would refuse ------------------------------------------------


@pytest.mark.parametrize(
    ("field", "text", "where", "message"),
    [
        ("speed_m_s", "1e-300", "speed_m_s", "1e-300 m/s is implausible (lowest accepted 1 m/s)"),
        ("speed_m_s", "1e300", "speed_m_s", "1e+300 m/s is implausible (limit 150 m/s)"),
        ("sample_rate_hz", "1e12", "sample_rate_hz", "1e+12 Hz is above the limit 100000 Hz"),
        ("accel_m_s2", "1e39", "accel_m_s2[3]", "sample of 1e+39 m/s² beyond ±100000 m/s²"),
        ("accel_m_s2", "1e30", "accel_m_s2[3]", "sample of 1e+30 m/s² beyond ±100000 m/s²"),
        ("accel_m_s2", HUGE_INT, "accel_m_s2[3]", "finite numbers"),
        ("speed_m_s", HUGE_INT, "speed_m_s", "finite positive number"),
    ],
)
def test_an_event_the_service_would_refuse_is_named(
    simulated: tuple[Path, Path], tmp_path: Path, field: str, text: str, where: str, message: str
) -> None:
    """Tracebacks before (IndexError, ValueError, MemoryError, OverflowError), or a sample of
    1e39 called non-finite; the second event is the bad one."""
    events = _events(simulated[0])[:3]
    marker = -123456.5
    if field == "accel_m_s2":
        events[1]["accel_m_s2"][3] = marker
    else:
        events[1][field] = marker
    lines = [json.dumps(ev) for ev in events]
    lines[1] = lines[1].replace(repr(marker), text)
    bad = _copy(simulated[0], tmp_path / "bad", lines=lines)
    err = _refused(_invoke("analyze", str(bad), "--quiet"))
    assert f"error: bad dataset: {bad / 'events.jsonl'}, line 2, field '{where}': " in err
    assert message in err
    assert "RuntimeWarning" not in err


@pytest.mark.parametrize("text", [HUGE_INT, "1e999"])
def test_a_huge_span_is_named(simulated: tuple[Path, Path], tmp_path: Path, text: str) -> None:
    bad = _copy(simulated[0], tmp_path / "bad")
    m = json.loads((bad / "manifest.json").read_text())
    m["bridge"]["spans_m"][0] = -123456.5
    m["bridge"].pop("length_m")
    (bad / "manifest.json").write_text(json.dumps(m).replace("-123456.5", text))
    err = _refused(_invoke("analyze", str(bad), "--quiet"))
    assert f"{bad / 'manifest.json'}, field 'bridge.spans_m'" in err


# -- 4. files that cannot be read --------------------------------------------------------------


def _proc_mem() -> Path:
    path = Path("/proc/self/mem")
    if not path.exists():
        pytest.skip("no /proc/self/mem on this system")
    return path


@pytest.mark.parametrize("name", ["manifest.json", "events.jsonl.gz"])
def test_an_unreadable_file_says_cannot_read(
    simulated: tuple[Path, Path], tmp_path: Path, name: str
) -> None:
    """EIO (a symlink to /proc/self/mem): a traceback in analyze; report called it "cannot
    write OUT"."""
    bad = _copy(simulated[0], tmp_path / "bad")
    (bad / name).unlink()
    (bad / name).symlink_to(_proc_mem())
    target = bad / name
    err = _refused(_invoke("analyze", str(bad), "--quiet"))
    assert err.startswith(f"error: cannot read {target}"), err
    assert err.strip().endswith(": Input/output error"), err
    out = tmp_path / "report.html"
    err = _refused(_invoke("report", str(bad), str(out), "--quiet"))
    assert err.startswith(f"error: cannot read {target}"), err
    assert "cannot write" not in err
    assert not out.exists()


def test_a_manifest_without_permission_says_cannot_read(
    simulated: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bad = _copy(simulated[0], tmp_path / "bad")
    real = Path.read_bytes

    def denied(self: Path) -> bytes:
        if self.name == "manifest.json":
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", denied)
    for args in (["analyze", str(bad)], ["report", str(bad), str(tmp_path / "r.pdf")]):
        err = _refused(_invoke(*args, "--quiet"))
        assert err.strip() == f"error: cannot read {bad / 'manifest.json'}: Permission denied"


def test_a_file_is_not_a_dataset_directory(tmp_path: Path) -> None:
    f = tmp_path / "a_file"
    f.write_text("x")
    err = _refused(_invoke("analyze", str(f), "--quiet"))
    assert f"{f}: is not a directory" in err and "does not exist" not in err


# -- 1. --plot before any moving batch is complete ---------------------------------------------


def _no_batch_result() -> dict[str, Any]:
    """What analyze gives for 15 events with a baseline of 10: bridge ends, limits, no S.I."""
    return {
        "bridge_start_m": 49.1,
        "bridge_end_m": 169.1,
        "bridge_ends_method": "estimated",
        "bridge_start_interval_m": None,
        "events": 15,
        "events_excluded": 0,
        "excluded": [],
        "baseline_speed_range_m_s": [26.8, 31.7],
        "indicator": "improved",
        "alarms": [],
        "limits": [{"batch_size": 20, "indicator": "improved", "chart": "moving", "limit": 3.0}],
        "series": {},
        "provenance": {"baseline_events": 10, "batch_sizes": [20, 50, 100, 200]},
    }


def test_plot_without_any_batch_says_so(tmp_path: Path) -> None:
    """plt.subplots(0, 3) raised ValueError ("Number of rows must be a positive integer")."""
    from service.analysis import plot_analysis

    svg = tmp_path / "si.svg"
    with matplotlib.rc_context({"svg.fonttype": "none"}):  # the text as text
        plot_analysis(_no_batch_result(), svg)
    text = svg.read_text()
    assert "No moving batch is complete yet" in text
    assert "batches of 20" in text and "event 20 at the earliest on the moving chart" in text
    assert "30 on the EWMA chart" in text
    assert "49.10 m to 169.10 m" in text
    png = tmp_path / "si.png"
    plot_analysis(_no_batch_result(), png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_analyze_plot_without_any_batch_writes_the_figure(
    simulated: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Through the command (the analysis replaced by its result: a real one calibrates for
    tens of seconds): exit 0, the figure written, the summary says there is no S.I. yet."""
    import service.analysis

    monkeypatch.setattr(service.analysis, "analyze_dataset", lambda *a, **k: _no_batch_result())
    png = tmp_path / "si.png"
    result = _invoke("analyze", str(simulated[0]), "--quiet", "--plot", str(png))
    assert result.exit_code == 0, result.output
    assert png.stat().st_size > 1000
    assert "S.I.: none yet" in result.stdout


def test_an_answer_key_with_its_onset_inside_the_baseline_is_refused(
    simulated: tuple[Path, Path], tmp_path: Path
) -> None:
    """The key of a scour from inside the healthy baseline had been scored (detected, a delay
    of 77 events); the simulator itself refuses to write such a key."""
    from service.analysis import read_answer
    from service.dataset import read_manifest
    from service.scoring import AnswerError

    data, answer = simulated
    manifest = read_manifest(data)
    key = json.loads((answer / "answer.json").read_text())
    baseline = manifest["baseline_events"] = len(key["events"]) // 2
    key["onset_sequence"] = baseline
    key["pier_position_m"] = key["pier_position_m"] or float(
        manifest["bridge"]["pier_positions_m"][0]
    )
    key["severity"] = key["severity"] or 0.3
    for ev in key["events"]:
        ev["scoured"] = ev["sequence"] >= baseline
    out = tmp_path / "inside"
    out.mkdir()
    (out / "answer.json").write_text(json.dumps(key))
    with pytest.raises(AnswerError) as err:
        read_answer(out, manifest=manifest)
    assert err.value.field == "onset_sequence" and "healthy baseline" in str(err.value)
    key["onset_sequence"] = baseline + 1
    for ev in key["events"]:
        ev["scoured"] = ev["sequence"] >= baseline + 1
    (out / "answer.json").write_text(json.dumps(key))
    assert read_answer(out, manifest=manifest)["onset_sequence"] == baseline + 1


def test_the_no_batch_plot_names_where_each_chart_starts() -> None:
    """It said the first S.I. of batches of 20 after a baseline of 15 comes at event 35 'at the
    earliest'; the moving chart's first point is at max(baseline, batch) = 20."""
    from service.analysis import _no_batch_text

    text = _no_batch_text(
        {"events": 15, "provenance": {"baseline_events": 15, "batch_sizes": [50, 20]}}
    )
    assert "comes at event 20 at the earliest on the moving chart and 35 on the EWMA" in text
