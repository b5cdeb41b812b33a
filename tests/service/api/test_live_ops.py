"""The operator side against a real ``scourwatch serve --log-format json`` on SQLite:
``scourwatch replay --json/--quiet``, the JSON log lines, ``X-Request-ID`` and ``/metrics``."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_support import wait_ready

EXE = str(Path(sys.executable).parent / "scourwatch")
N_EVENTS = 24


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [EXE, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


@dataclass
class Live:
    url: str
    admin: str
    ingest: str
    log: Path
    data: Path

    def log_lines(self) -> list[dict[str, Any]]:
        """Every line the server wrote, each parsed as JSON (fails on a line that is not)."""
        lines = [ln for ln in self.log.read_text().splitlines() if ln.strip()]
        return [json.loads(ln) for ln in lines]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    root = tmp_path_factory.mktemp("live")
    sc = Scenario(model="quarter-car", n_events=N_EVENTS, seed=11, baseline_events=12)
    write_dataset(sc, root / "data", root / "answer", workers=1)
    db = f"sqlite:///{root / 'scourwatch.db'}"
    assert _run("db", "upgrade", "--db", db).returncode == 0
    admin = _run("token", "create", "--role", "admin", "--db", db).stdout.strip()
    ingest = _run("token", "create", "--role", "ingest", "--db", db).stdout.strip()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = root / "server.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SCOURWATCH_")}
    proc = subprocess.Popen(
        [EXE, "serve", "--db", db, "--port", str(port), "--log-level", "info"],
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        env={**env, "SCOURWATCH_LOG_FORMAT": "json", "SCOURWATCH_SWEEP_INTERVAL_S": "0.2"},
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url)
        manifest = json.loads((root / "data" / "manifest.json").read_text())
        b = manifest["bridge"]
        # registered with a cheap calibration; the replays use the ingest token (no PUT)
        r = httpx.put(
            f"{url}/v1/bridges/{b['id']}",
            json={
                "name": b["name"],
                "spans_m": b["spans_m"],
                "pier_positions_m": b["pier_positions_m"],
                "baseline_events": 12,
                "batch_sizes": [4, 8],
                "engine_options": {"calibration_stream_events": 100, "calibration_replicates": 1},
            },
            headers={"Authorization": f"Bearer {admin}"},
        )
        assert r.status_code == 201, r.text
        yield Live(url=url, admin=admin, ingest=ingest, log=log, data=root / "data")
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=30)


def _replay(live: Live, *flags: str) -> subprocess.CompletedProcess[str]:
    return _run("replay", str(live.data), "--url", live.url, "--token", live.ingest, *flags)


def test_replay_json_then_quiet(live: Live) -> None:
    first = _replay(live, "--json", "--batch", "10")
    assert first.returncode == 0, first.stderr
    [line] = first.stdout.splitlines()  # one object on stdout, the progress bar on stderr
    summary = json.loads(line)
    assert summary["events"] == N_EVENTS and summary["posted"] == N_EVENTS
    assert (summary["stored"], summary["duplicates"], summary["rejected"]) == (N_EVENTS, 0, 0)
    assert summary["accepted"] == N_EVENTS and summary["requests"] == 3
    manifest = json.loads((live.data / "manifest.json").read_text())
    assert summary["bridge_id"] == manifest["bridge"]["id"]
    assert summary["seconds"] > 0 and summary["rejected_events"] == []
    assert summary["registration"] == "not checked"  # an ingest token may not read the bridge

    again = _replay(live, "--json", "--quiet")
    assert again.returncode == 0 and again.stderr == ""
    summary = json.loads(again.stdout)
    assert (summary["stored"], summary["duplicates"]) == (0, N_EVENTS)

    quiet = _replay(live, "--quiet")
    assert (quiet.returncode, quiet.stdout, quiet.stderr) == (0, "", "")

    text = _replay(live)
    assert text.returncode == 0 and f"0 stored, {N_EVENTS} already stored" in text.stdout
    assert "replaying" in text.stderr  # the bar


def _wait(predicate: Any, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.2)


def test_json_logs_request_id_and_metrics(live: Live) -> None:
    r = _replay(live, "--quiet")
    assert r.returncode == 0, r.stderr
    bridge_id = json.loads((live.data / "manifest.json").read_text())["bridge"]["id"]
    read = {"Authorization": f"Bearer {live.admin}"}

    def processed() -> bool:
        status = httpx.get(f"{live.url}/v1/bridges/{bridge_id}", headers=read).json()
        return bool(status["processed_through_sequence"] == N_EVENTS)

    _wait(processed)
    r = httpx.get(f"{live.url}/v1/bridges", headers={**read, "X-Request-ID": "op-check.1"})
    assert r.headers["X-Request-ID"] == "op-check.1"
    made_up = httpx.get(f"{live.url}/healthz").headers["X-Request-ID"]
    assert len(made_up) == 32

    metrics = httpx.get(f"{live.url}/metrics", headers=read).text
    assert f'scourwatch_backlog_events{{bridge_id="{bridge_id}"}} 0.0' in metrics
    assert f'scourwatch_processing_lag_seconds{{bridge_id="{bridge_id}"}} 0.0' in metrics
    assert 'scourwatch_events_accepted_total{result="stored"} 24.0' in metrics
    assert "scourwatch_events_processed_total 24.0" in metrics
    assert "scourwatch_event_processing_delay_seconds_count 24.0" in metrics

    def logged() -> bool:
        return any(
            ln.get("request_id") == "op-check.1" for ln in live.log_lines() if "request_id" in ln
        )

    _wait(logged, 10)
    lines = live.log_lines()  # every line is JSON
    for ln in lines:
        assert {"timestamp", "level", "logger", "message"} <= set(ln), ln
        assert ln["timestamp"].endswith("Z") and ln["level"] in ("info", "warning", "error")
    [mine] = [ln for ln in lines if ln.get("request_id") == "op-check.1"]
    assert mine["logger"] == "scourwatch.access"
    assert (mine["method"], mine["path"], mine["status"]) == ("GET", "/v1/bridges", 200)
    assert mine["route"] == "/v1/bridges" and 0 < mine["duration_s"] < 60
    bulk = [
        ln
        for ln in lines
        if ln["logger"] == "scourwatch.access" and ln["path"].endswith("/events:bulk")
    ]
    assert bulk and all(ln["status"] == 200 and ln["method"] == "POST" for ln in bulk)
    ingested = [ln for ln in lines if ln["logger"] == "scourwatch.ingest"]
    assert ingested and all(ln["bridge_id"] == bridge_id for ln in ingested)
    assert {ln["first_sequence"] for ln in ingested} >= {1, 11, 21}
    chunks = [ln for ln in lines if ln["logger"] == "scourwatch.processing" and "events" in ln]
    assert sum(ln["events"] for ln in chunks) == N_EVENTS
    assert max(ln["sequence"] for ln in chunks) == N_EVENTS
    assert all(ln["bridge_id"] == bridge_id for ln in chunks)
    assert not any("Traceback" in ln["message"] for ln in lines)


def test_serve_refuses_an_unknown_log_format(tmp_path: Path) -> None:
    proc = _run("serve", "--db", f"sqlite:///{tmp_path / 'x.db'}", "--log-format", "xml")
    assert proc.returncode == 2 and "--log-format" in proc.stderr
