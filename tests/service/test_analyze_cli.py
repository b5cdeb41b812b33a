"""``scourwatch analyze``: the offline command on a small simulated dataset and on bad ones."""

from __future__ import annotations

import gzip
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from scourwatch.cli import build_app
from service.cli_analyze import _summary


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    root = tmp_path_factory.mktemp("qc")
    sc = Scenario(model="quarter-car", n_events=45, seed=5, baseline_events=30)
    write_dataset(sc, root / "data", root / "answer")
    return root / "data", root / "answer"


def test_analyze_json_with_answer_and_plot(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    data, answer = small_dataset
    png = tmp_path / "si.png"
    result = CliRunner().invoke(
        build_app(),
        ["analyze", str(data), "--json", "--answer-dir", str(answer), "--plot", str(png)],
    )
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["events"] == 45
    assert out["indicator"] == "improved"
    truth = json.loads((answer / "answer.json").read_text())
    assert out["bridge_end_m"] - out["bridge_start_m"] == pytest.approx(truth["bridge_length_m"])
    if out["provenance"]["bridge_ends_estimator"] == "track-line":
        lo, hi = out["bridge_start_interval_m"]
        assert lo <= out["bridge_start_m"] <= hi
    else:
        assert out["bridge_start_interval_m"] is None
    assert set(out["score"]) >= {
        "detected",
        "delay_events",
        "location_error_m",
        "false_alarms_before_onset",
    }
    assert out["score"]["detected"] is False  # never scoured
    for alarm in out["alarms"]:
        assert {
            "batch_size",
            "chart",
            "raised_at_sequence",
            "location_m",
            "nearest_pier_m",
            "si",
            "limit",
        } <= set(alarm)
    assert "improved/moving/20" in out["series"] and "paper/moving/20" in out["series"]
    assert png.stat().st_size > 1000


def test_analyze_human_summary(small_dataset: tuple[Path, Path]) -> None:
    data, _ = small_dataset
    result = CliRunner().invoke(
        build_app(), ["analyze", str(data), "--quiet", "--indicator", "paper"]
    )
    assert result.exit_code == 0, result.output
    assert "bridge:" in result.stdout
    # the sleeper line gives a start with its 90 % interval; the moduli box has none
    assert re.search(
        r"\(estimated: track-line; start's 90 % interval -?[0-9.]+ to -?[0-9.]+ m\)"
        r"|\(estimated: moduli-box\)",
        result.stdout,
    ), result.stdout
    assert "indicator driving the alarms: paper" in result.stdout


def test_missing_manifest_exits_2(tmp_path: Path) -> None:
    result = CliRunner().invoke(build_app(), ["analyze", str(tmp_path), "--json"])
    assert result.exit_code == 2
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert "manifest.json" in result.output


def test_bad_event_names_file_line_and_field(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    data, _ = small_dataset
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(data / "manifest.json", bad / "manifest.json")
    with gzip.open(data / "events.jsonl.gz", "rt") as fh:
        lines = [fh.readline(), fh.readline()]
    second = json.loads(lines[1])
    second["speed_m_s"] = -3.0
    (bad / "events.jsonl").write_text(lines[0] + json.dumps(second) + "\n")
    result = CliRunner().invoke(build_app(), ["analyze", str(bad), "--json"])
    assert result.exit_code == 2
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert "events.jsonl, line 2, field 'speed_m_s'" in result.output


def test_a_repeated_event_id_is_refused(small_dataset: tuple[Path, Path], tmp_path: Path) -> None:
    """A dataset whose event 3 repeats event 2's id: analyze would use it, replay would have
    it refused (409) and the sequence declared lost; both now refuse the dataset up front."""
    data, _ = small_dataset
    bad = tmp_path / "dup"
    bad.mkdir()
    shutil.copy(data / "manifest.json", bad / "manifest.json")
    with gzip.open(data / "events.jsonl.gz", "rt") as fh:
        events = [json.loads(fh.readline()) for _ in range(5)]
    events[2]["event_id"] = events[1]["event_id"]
    with gzip.open(bad / "events.jsonl.gz", "wt") as fh:
        fh.writelines(json.dumps(e) + "\n" for e in events)
    result = CliRunner().invoke(build_app(), ["analyze", str(bad), "--json"])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert "events.jsonl.gz, line 3, field 'event_id'" in result.output
    assert repr(events[1]["event_id"]) in result.output
    assert "Traceback" not in result.output


def test_bad_manifest_field(small_dataset: tuple[Path, Path], tmp_path: Path) -> None:
    data, _ = small_dataset
    bad = tmp_path / "badm"
    bad.mkdir()
    m = json.loads((data / "manifest.json").read_text())
    m["baseline_events"] = 0
    (bad / "manifest.json").write_text(json.dumps(m))
    result = CliRunner().invoke(build_app(), ["analyze", str(bad)])
    assert result.exit_code == 2
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert "baseline_events" in result.output


def test_a_baseline_the_engine_cannot_use_is_named_as_the_manifest_s(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    """baseline_events 2 is a valid manifest (the first two events are healthy) but too few
    for the engine: it was reported as an "unusable event"."""
    data, _ = small_dataset
    bad = tmp_path / "two"
    bad.mkdir()
    m = json.loads((data / "manifest.json").read_text())
    m["baseline_events"] = 2
    (bad / "manifest.json").write_text(json.dumps(m))
    shutil.copy(data / "events.jsonl.gz", bad / "events.jsonl.gz")
    result = CliRunner().invoke(build_app(), ["analyze", str(bad), "--quiet"])
    assert result.exit_code == 2, result.output
    assert f"error: bad dataset: {bad / 'manifest.json'}, field 'baseline_events'" in result.stderr
    assert "unusable event" not in result.stderr


def test_an_event_the_engine_refuses_is_named_by_its_sequence(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    """A record sampled below the engine's least rate passes the dataset reader (any positive
    rate is valid there) and is refused by the engine: the message names that event."""
    data, _ = small_dataset
    bad = tmp_path / "slow"
    bad.mkdir()
    shutil.copy(data / "manifest.json", bad / "manifest.json")
    with gzip.open(data / "events.jsonl.gz", "rt") as fh:
        events = [json.loads(fh.readline()) for _ in range(3)]
    events[1]["sample_rate_hz"] = 50.0
    with gzip.open(bad / "events.jsonl.gz", "wt") as fh:
        fh.writelines(json.dumps(e) + "\n" for e in events)
    result = CliRunner().invoke(build_app(), ["analyze", str(bad), "--quiet"])
    assert result.exit_code == 2, result.output
    assert "error: unusable event (field 'sample_rate_hz'): event sequence 2" in result.stderr
    assert repr(events[1]["event_id"]) in result.stderr


def _with_bridge_start(data: Path, out: Path, start_text: str) -> Path:
    """A copy of the dataset whose manifest says ``"bridge_start_m": <start_text>`` (raw JSON
    text, so that NaN and strings can be written)."""
    out.mkdir()
    m = json.loads((data / "manifest.json").read_text())
    m["bridge"]["bridge_start_m"] = "@START@"
    (out / "manifest.json").write_text(json.dumps(m).replace('"@START@"', start_text))
    shutil.copy(data / "events.jsonl.gz", out / "events.jsonl.gz")
    return out


@pytest.mark.parametrize("start_text", ["-1.0", '"61.5"', "NaN", "Infinity", "true", "[61.5]"])
def test_bad_bridge_start_names_the_field(
    small_dataset: tuple[Path, Path], tmp_path: Path, start_text: str
) -> None:
    bad = _with_bridge_start(small_dataset[0], tmp_path / "bad", start_text)
    result = CliRunner().invoke(build_app(), ["analyze", str(bad), "--json"])
    assert result.exit_code == 2
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert "field 'bridge.bridge_start_m'" in result.output
    assert "Traceback" not in result.output


def test_given_bridge_start_replaces_the_estimate(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    data, answer = small_dataset
    truth = json.loads((answer / "answer.json").read_text())
    given = _with_bridge_start(data, tmp_path / "given", repr(float(truth["bridge_start_m"])))
    result = CliRunner().invoke(build_app(), ["analyze", str(given), "--json", "--quiet"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["bridge_ends_method"] == "given"
    assert out["provenance"]["bridge_ends_method"] == "given"
    assert out["bridge_start_m"] == truth["bridge_start_m"]
    assert out["bridge_end_m"] == pytest.approx(truth["bridge_start_m"] + truth["bridge_length_m"])
    summary = _summary(out)  # what the command prints without --json
    assert f"bridge: {truth['bridge_start_m']:.2f} m to" in summary and "(given)" in summary


def test_bridge_start_beyond_the_records_names_the_field(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    far = _with_bridge_start(small_dataset[0], tmp_path / "far", "5000.0")
    result = CliRunner().invoke(build_app(), ["analyze", str(far), "--json", "--quiet"])
    assert result.exit_code == 2
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert "field 'bridge.bridge_start_m'" in result.output
    assert "baseline records cover" in result.output
    assert "Traceback" not in result.output


def test_offline_reads_samples_at_the_precision_the_service_stores() -> None:
    """``analyze`` gives the service's result on the same dataset: it reads every sample as the
    service stores it (float32, widened to float64), not at the dataset's printed precision."""
    from service.analysis import event_input

    x = [0.1234567891, -1.0 / 3.0, 2.5e-8]
    got = event_input({"sequence": 1, "sample_rate_hz": 400.0, "speed_m_s": 29.0, "accel_m_s2": x})
    assert got.accel_m_s2.dtype == np.float64
    assert got.accel_m_s2.tolist() == [float(np.float32(v)) for v in x]
    assert got.accel_m_s2.tolist() != x


@pytest.mark.parametrize(
    ("plot", "message"),
    [
        ("/nonexistent/dir/x.png", "the directory /nonexistent/dir does not exist"),
        ("{tmp}", "is a directory"),
        ("{tmp}/x.txt", "must end in .png"),
    ],
)
def test_an_unwritable_plot_path_is_refused_before_the_analysis(
    small_dataset: tuple[Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    plot: str,
    message: str,
) -> None:
    import service.analysis

    def must_not_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("the analysis ran before --plot was checked")

    monkeypatch.setattr(service.analysis, "analyze_dataset", must_not_run)
    data, _ = small_dataset
    args = ["analyze", str(data), "--quiet", "--plot", plot.format(tmp=tmp_path)]
    result = CliRunner().invoke(build_app(), args)
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert isinstance(result.exception, SystemExit)
    assert "--plot" in result.stderr and message in result.stderr


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"onset_sequence": "abc"}, "field 'onset_sequence'"),
        ({"onset_sequence": "25"}, "field 'onset_sequence'"),
        ({"bridge_start_m": {}}, "field 'bridge_start_m'"),
        ({"pier_position_m": "x"}, "field 'pier_position_m'"),
        (None, "not valid JSON"),
        # another bridge's key (the dataset's is 120 m long and stays healthy)
        ({"bridge_length_m": 160.0}, "field 'bridge_length_m': 160 m, but the bridge analysed"),
        # a key that contradicts itself: a healthy key has severity 0
        ({"severity": 0.3}, "field 'severity'"),
    ],
)
def test_a_bad_answer_key_is_named_before_the_analysis(
    small_dataset: tuple[Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    change: dict[str, object] | None,
    message: str,
) -> None:
    """A bad answer.json is a clear error and exit status 2 (it was a traceback from the
    scorer, after the analysis), the same check as ``POST …/score``."""
    import service.analysis

    def must_not_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("the analysis ran before the answer key was checked")

    monkeypatch.setattr(service.analysis, "analyze_dataset", must_not_run)
    data, answer = small_dataset
    bad = tmp_path / "answer"
    bad.mkdir()
    text = (answer / "answer.json").read_text()
    if change is None:
        text = text[:-20]
    else:
        text = json.dumps({**json.loads(text), **change})
    (bad / "answer.json").write_text(text)
    result = CliRunner().invoke(build_app(), ["analyze", str(data), "--answer-dir", str(bad)])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().startswith("error: "), result.stderr
    assert isinstance(result.exception, SystemExit)
    assert "bad answer key: " in result.stderr and message in result.stderr
    assert str(bad / "answer.json") in result.stderr


def _cut(data: Path, out: Path, n_events: int) -> Path:
    """A copy of the dataset with its first ``n_events`` events."""
    out.mkdir()
    shutil.copy(data / "manifest.json", out / "manifest.json")
    with gzip.open(data / "events.jsonl.gz", "rt") as fh:
        lines = fh.readlines()[:n_events]
    with gzip.open(out / "events.jsonl.gz", "wt") as fh:
        fh.writelines(lines)
    return out


def test_a_dataset_cut_short_is_scored_as_provisional(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    """Fewer events than the answer key describes: the score says it is not complete (it read
    like a final one); a key that describes fewer events than the dataset holds is refused."""
    data, answer = small_dataset
    cut = _cut(data, tmp_path / "cut", 40)
    result = CliRunner().invoke(
        build_app(), ["analyze", str(cut), "--json", "--answer-dir", str(answer)]
    )
    assert result.exit_code == 0, result.output
    score = json.loads(result.stdout)["score"]
    assert (score["answer_events"], score["events_analysed"], score["complete"]) == (
        40 + 5,
        40,
        False,
    )
    full = CliRunner().invoke(
        build_app(), ["analyze", str(data), "--json", "--answer-dir", str(answer)]
    )
    assert json.loads(full.stdout)["score"]["complete"] is True
    short = tmp_path / "short"
    short.mkdir()
    key = json.loads((answer / "answer.json").read_text())
    key["events"] = key["events"][:40]
    (short / "answer.json").write_text(json.dumps(key))
    result = CliRunner().invoke(build_app(), ["analyze", str(data), "--answer-dir", str(short)])
    assert result.exit_code == 2, result.output
    assert "field 'events': the key describes events 1 to 40, but 45 events were analysed" in (
        result.stderr
    )


def test_an_answer_key_with_a_byte_order_mark_is_read(
    small_dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    """UTF-8 with a BOM, as some editors save it: POST …/score takes it, and so does analyze."""
    data, answer = small_dataset
    bom = tmp_path / "bom"
    bom.mkdir()
    (bom / "answer.json").write_bytes(b"\xef\xbb\xbf" + (answer / "answer.json").read_bytes())
    result = CliRunner().invoke(
        build_app(), ["analyze", str(data), "--json", "--answer-dir", str(bom)]
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["score"]["complete"] is True
