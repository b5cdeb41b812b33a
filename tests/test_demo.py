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
