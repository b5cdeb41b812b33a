"""`scourwatch demo` end to end, shortened: service, live player, poller, answer key, score."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXE = str(Path(sys.executable).parent / "scourwatch")


@pytest.mark.slow
def test_short_demo_runs_and_scores(tmp_path: Path) -> None:
    data = tmp_path / "demo"
    proc = subprocess.run(
        [EXE, "demo", "--events", "60", "--baseline", "24", "--onset", "40",
         "--data-dir", str(data)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )  # fmt: skip
    out = proc.stdout
    assert proc.returncode == 0, proc.stderr[-3000:] + out[-3000:]
    assert "service up at http://127.0.0.1:" in out
    assert "all 60 events stored and processed" in out
    assert "answer key revealed: scour from event 40 at the 40 m pier" in out
    assert "score: detected=" in out and "false alarms before onset=" in out
    assert (data / "scourwatch.db").is_file() and (data / "answer" / "answer.json").is_file()
    assert "Traceback" not in (data / "service.log").read_text()


def test_the_demo_reveals_a_healthy_answer_key_without_a_pier() -> None:
    """A demo whose onset lies after its last event (or with --severity 0) plays a healthy
    dataset: its answer key has no onset and no pier (the bug hunt's traceback)."""
    from scourwatch.demo import _answer_line

    healthy = {
        "onset_sequence": None,
        "pier_position_m": None,
        "severity": 0.0,
        "bridge_start_m": 88.49,
        "note": "the scenario's scour onset (event 100) lies after the last event (30)",
    }
    line = _answer_line(healthy)
    assert line.startswith("no crossing was over a scoured bridge (the scenario's scour onset")
    assert line.endswith("true bridge start 88.5 m")
    scoured = {**healthy, "onset_sequence": 40, "pier_position_m": 40.0, "severity": 0.3}
    assert _answer_line(scoured) == (
        "scour from event 40 at the 40 m pier, 30 % stiffness loss; true bridge start 88.5 m"
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--events", "0"), "--events"),
        (("--baseline", "700"), "--baseline 700 must be below --events 650"),
        (("--severity", "1.5"), "--severity"),
        (("--port", "70000"), "--port"),
        (("--data-dir", "/proc/scourwatch-demo"), "--data-dir /proc/scourwatch-demo: cannot"),
    ],
)
def test_bad_demo_options_are_refused_before_anything_starts(
    tmp_path: Path, args: tuple[str, ...], message: str
) -> None:
    """They were refused only after the data directory was wiped and the service started
    (30-40 s), or with a traceback (an unwritable --data-dir)."""
    from typer.testing import CliRunner

    from scourwatch.cli import build_app

    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "note.txt").write_text("mine")
    data_dir = () if "--data-dir" in args else ("--data-dir", str(keep))
    result = CliRunner().invoke(build_app(), ["demo", *args, *data_dir])
    assert result.exit_code == 2, result.output
    assert message in result.output, result.output
    assert "Traceback" not in result.output
    assert (keep / "note.txt").read_text() == "mine"  # nothing wiped
