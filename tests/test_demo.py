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


def _fail_on(monkeypatch: pytest.MonkeyPatch, *names: str) -> None:
    """Make each of the demo's ``names`` (and starting any program) fail the test at once."""
    from scourwatch import demo

    def started(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"the demo went on to wipe or start something: {args!r}")

    for name in (*names, "_cli"):
        monkeypatch.setattr(demo, name, started)
    monkeypatch.setattr(demo.subprocess, "Popen", started)


def _no_wipe_no_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make wiping the data directory or starting any program fail the test at once."""
    _fail_on(monkeypatch, "_fresh_data_dir")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--events", "12", "--baseline", "9", "--onset", "10", "--pier-m", "30"),
         "--pier-m 30: 30 m is not an internal pier"),
        (("--events", "12", "--baseline", "9", "--onset", "10", "--pier-m", "nan"),
         "--pier-m nan: must be a finite number"),
        (("--events", "12", "--baseline", "9", "--onset", "1"), "--onset 1: must be >"),
        (("--events", "3", "--baseline", "2", "--onset", "3"), "--baseline 2: "),
        (("--events", "12", "--baseline", "5", "--onset", "10"), "--baseline 5: "),
        (("--events", "8001", "--baseline", "8000", "--onset", "8001"), "--baseline 8000: "),
    ],
)  # fmt: skip
def test_options_the_simulator_or_the_service_would_refuse_are_refused_before_the_wipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: tuple[str, ...], message: str
) -> None:
    """A pier that is not an internal one, NaN, an onset inside the baseline (the simulator's
    Scenario), or a baseline the service's registration refuses (fewer than 3 events, fewer
    than 8 for the improved indicator, more than its memory bound) had wiped --data-dir and
    started the service and the simulator, to fail with exit status 1 (the player's error)."""
    from typer.testing import CliRunner

    from scourwatch.cli import build_app

    _no_wipe_no_start(monkeypatch)
    keep = tmp_path / "demo1"
    keep.mkdir()
    (keep / "precious.txt").write_text("mine")
    result = CliRunner().invoke(build_app(), ["demo", *args, "--data-dir", str(keep)])
    assert result.exit_code == 2, result.output
    assert f"error: {message}" in result.output, result.output
    assert "Traceback" not in result.output
    assert sorted(p.name for p in keep.iterdir()) == ["precious.txt"]  # nothing wiped or made
    assert (keep / "precious.txt").read_text() == "mine"


def test_a_port_in_use_is_refused_before_the_wipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--port P with another service listening on P had wiped --data-dir, printed "service up"
    and talked to the other service (a 401 from it), exit status 1."""
    import socket

    from typer.testing import CliRunner

    from scourwatch.cli import build_app

    _no_wipe_no_start(monkeypatch)
    keep = tmp_path / "demo1"
    keep.mkdir()
    (keep / "precious.txt").write_text("mine")
    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        result = CliRunner().invoke(
            build_app(), ["demo", "--port", str(port), "--data-dir", str(keep)]
        )
    assert result.exit_code == 2, result.output
    assert f"error: --port {port}: 127.0.0.1:{port} is already in use" in result.output
    assert "service up" not in result.output and "Traceback" not in result.output
    assert sorted(p.name for p in keep.iterdir()) == ["precious.txt"]


def test_another_process_answering_is_not_taken_for_the_demos_service(tmp_path: Path) -> None:
    """Waiting for its service, the demo took any 200 from /readyz for it, also from another
    service on the port while its own exited with `already in use`: now it checks that its own
    token is accepted and its own service still runs, and stops with the service's error."""
    import http.server
    import threading

    import typer

    from scourwatch.demo import _wait_ready

    class Other(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200 if self.path == "/readyz" else 401)
            self.send_header("Content-Length", "0")
            self.end_headers()

        def log_message(self, *args: object) -> None:
            pass

    other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Other)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    log_path = tmp_path / "service.log"
    line = f"error: 127.0.0.1:{other.server_port} is already in use"
    try:
        with log_path.open("ab") as log:
            server = subprocess.Popen(
                [sys.executable, "-c",
                 f"import sys, time; time.sleep(1.5); print({line!r}); sys.exit(2)"],
                stdout=log,
                stderr=subprocess.STDOUT,
            )  # fmt: skip
            with pytest.raises(typer.Exit) as stopped:
                _wait_ready(f"http://127.0.0.1:{other.server_port}", server, "tok", log_path)
            server.wait(timeout=10)
    finally:
        other.shutdown()
        other.server_close()
    assert stopped.value.exit_code == 2


@pytest.mark.parametrize("given", [".", "", "mine"])
def test_a_data_dir_holding_files_no_demo_made_is_refused_and_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, given: str
) -> None:
    """``--data-dir .`` (or ``""``, which is the same path) had deleted the current directory
    with everything in it: a directory holding anything a demo did not make is refused."""
    from typer.testing import CliRunner

    from scourwatch.cli import build_app

    _fail_on(monkeypatch)  # the data directory check still runs
    mine = tmp_path / "mine"
    (mine / "answer").mkdir(parents=True)
    (mine / "answer" / "answer.json").write_text("{}")  # a blind test's sealed answer key
    (mine / "thesis.tex").write_text("mine")
    monkeypatch.chdir(mine if given != "mine" else tmp_path)
    result = CliRunner().invoke(build_app(), ["demo", "--data-dir", given])
    assert result.exit_code == 2, result.output
    assert "holds files no demo made (thesis.tex)" in result.output, result.output
    assert "give another --data-dir" in result.output
    assert sorted(p.name for p in mine.iterdir()) == ["answer", "thesis.tex"]
    assert (mine / "thesis.tex").read_text() == "mine"
    assert (mine / "answer" / "answer.json").read_text() == "{}"


def test_an_answer_directory_alone_is_not_taken_for_a_demo(tmp_path: Path) -> None:
    from scourwatch.demo import _made_by_a_demo

    (tmp_path / "answer").mkdir()
    assert not _made_by_a_demo(tmp_path)
    (tmp_path / "tokens.txt").write_text("")
    assert not _made_by_a_demo(tmp_path)  # no database: not a demo's either
    (tmp_path / "scourwatch.db").write_bytes(b"")
    assert _made_by_a_demo(tmp_path)  # what a demo from before the marker left


def test_the_data_dir_of_an_earlier_demo_is_emptied_and_marked(tmp_path: Path) -> None:
    from scourwatch.demo import DEMO_MARKER, _fresh_data_dir

    data = tmp_path / "demo"
    _fresh_data_dir(data)  # new
    assert sorted(p.name for p in data.iterdir()) == [DEMO_MARKER, "answer"]
    (data / "scourwatch.db").write_bytes(b"old")
    (data / "answer" / "answer.json").write_text("{}")
    (data / "external-party-copy").mkdir()
    (data / "external-party-copy" / "manifest.json").write_text("{}")
    (data / "left-by-hand.txt").write_text("")  # the marker makes it the demo's directory
    _fresh_data_dir(data)
    assert sorted(p.name for p in data.iterdir()) == [DEMO_MARKER, "answer"]
    assert list((data / "answer").iterdir()) == []
    old = tmp_path / "old"  # an earlier demo's, from before the marker
    (old / "answer").mkdir(parents=True)
    for name in ("scourwatch.db", "scourwatch.db-wal", "tokens.txt", "service.log"):
        (old / name).write_bytes(b"")
    _fresh_data_dir(old)
    assert sorted(p.name for p in old.iterdir()) == [DEMO_MARKER, "answer"]
    empty = tmp_path / "empty"
    empty.mkdir()
    _fresh_data_dir(empty)
    assert sorted(p.name for p in empty.iterdir()) == [DEMO_MARKER, "answer"]
