"""Output discipline of the long commands: results (and ``--json``) on stdout, the progress bar
on stderr, nothing at all on stderr with ``--quiet``; and the server's log formatters.

``FORCE_COLOR=1`` makes rich treat the captured stderr as a terminal, so the bar is really
drawn when it is not quiet (otherwise rich stays silent off a terminal and the ``--quiet``
checks would prove nothing).
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from scourwatch.cli import build_app
from service.logs import JsonFormatter, TextFormatter


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    root = tmp_path_factory.mktemp("out")
    sc = Scenario(model="quarter-car", n_events=24, seed=3, baseline_events=12)
    write_dataset(sc, root / "data", root / "answer", workers=1)
    return root / "data"


@pytest.fixture
def runner(monkeypatch: pytest.MonkeyPatch) -> CliRunner:
    monkeypatch.setenv("FORCE_COLOR", "1")
    monkeypatch.delenv("NO_COLOR", raising=False)
    return CliRunner()


def test_analyze_json_with_the_bar_on_stderr(runner: CliRunner, dataset: Path) -> None:
    result = runner.invoke(build_app(), ["analyze", str(dataset), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["events"] == 24
    assert "events" in result.stderr  # the bar was drawn there


def test_analyze_quiet_json_writes_nothing_on_stderr(runner: CliRunner, dataset: Path) -> None:
    result = runner.invoke(build_app(), ["analyze", str(dataset), "--json", "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    assert json.loads(result.stdout)["events"] == 24


def test_report_quiet_json(runner: CliRunner, dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.html"
    result = runner.invoke(
        build_app(), ["report", str(dataset), str(out), "--json", "--quiet", "--batch-sizes", "4"]
    )
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    assert json.loads(result.stdout)["format"] == "html" and out.stat().st_size > 1000


SIMULATE = ["--model", "quarter-car", "--spans", "2", "--events", "2", "--baseline-events", "1"]
SIMULATE += ["--seed", "1"]


def test_simulate_bar_on_stderr_and_quiet(runner: CliRunner, tmp_path: Path) -> None:
    app = build_app()
    loud = runner.invoke(
        app,
        ["simulate", str(tmp_path / "a"), "--answer-dir", str(tmp_path / "ak"), *SIMULATE],
    )
    assert loud.exit_code == 0, loud.output
    assert loud.stdout.startswith("wrote 2 events") and "simulating" in loud.stderr
    quiet = runner.invoke(
        app,
        [
            "simulate",
            str(tmp_path / "b"),
            "--answer-dir",
            str(tmp_path / "bk"),
            *SIMULATE,
            "--quiet",
        ],
    )
    assert quiet.exit_code == 0, quiet.output
    assert (quiet.stdout, quiet.stderr) == ("", "")
    assert (tmp_path / "b" / "manifest.json").is_file()


def _record(**extra: object) -> logging.LogRecord:
    logger = logging.getLogger("scourwatch.test")
    return logger.makeRecord(
        "scourwatch.test", logging.WARNING, __file__, 1, "sequence %d skipped", (7,), None,
        extra=extra,
    )  # fmt: skip


def test_json_log_line_has_the_fields() -> None:
    line = JsonFormatter().format(_record(bridge_id="b1", sequence=7, duration_s=0.25))
    assert "\n" not in line
    doc = json.loads(line)
    assert doc["level"] == "warning" and doc["logger"] == "scourwatch.test"
    assert doc["message"] == "sequence 7 skipped"
    assert (doc["bridge_id"], doc["sequence"], doc["duration_s"]) == ("b1", 7, 0.25)
    assert doc["timestamp"].endswith("Z") and "T" in doc["timestamp"]


def test_log_lines_carry_no_stack_trace() -> None:
    try:
        raise ValueError("secret sw_token")
    except ValueError:
        exc_info = sys.exc_info()
    record = _record(bridge_id="b1")
    record.exc_info = exc_info
    doc = json.loads(JsonFormatter().format(record))
    assert doc["exc_type"] == "ValueError" and "secret" not in json.dumps(doc)
    text = TextFormatter().format(record)
    assert "Traceback" not in text and "secret" not in text
    assert (
        text.endswith("bridge_id=b1 exc_type=ValueError") and " WARNING scourwatch.test: " in text
    )
