"""A real ``scourwatch serve`` and clients that go away. SIGTERM while a client waits on the
alarm feed: the long-poll is answered at once and the stream ends cleanly (both had held the
server for its whole graceful timeout, 10 s, and the client was then cut off without an
answer: the durability probe of 2026-12-21). A client that hangs up mid-body is no server
failure (the review of the same day: it had been counted as a 500 and an ingest rejection)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_support import EXE, start_serve


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, str]]:
    db = f"sqlite:///{tmp_path / 'scourwatch.db'}"
    assert _run("db", "upgrade", "--db", db).returncode == 0
    read = _run("token", "create", "--role", "read", "--db", db).stdout.strip()
    ingest = _run("token", "create", "--role", "ingest", "--db", db).stdout.strip()
    (tmp_path / "ingest").write_text(ingest)
    proc, url = start_serve(db)
    try:
        yield proc, url, read
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def _in_thread(call: Any) -> tuple[threading.Thread, dict[str, Any]]:
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["response"] = call()
        except Exception as exc:  # what the client saw
            out["error"] = exc
        out["at"] = time.monotonic()

    thread = threading.Thread(target=run)
    thread.start()
    return thread, out


@pytest.mark.parametrize("route", ["long-poll", "stream"])
def test_sigterm_answers_a_waiting_client_at_once(
    server: tuple[subprocess.Popen[bytes], str, str], route: str
) -> None:
    proc, url, read = server
    headers = {"Authorization": f"Bearer {read}"}
    if route == "long-poll":
        thread, out = _in_thread(
            lambda: httpx.get(f"{url}/v1/alarms?wait_s=60", headers=headers, timeout=60)
        )
    else:
        thread, out = _in_thread(
            lambda: httpx.get(f"{url}/v1/alarms/stream", headers=headers, timeout=60)
        )
    time.sleep(1.0)
    assert thread.is_alive()  # it waits
    sent = time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)
    thread.join(timeout=30)
    proc.wait(timeout=30)
    exited = time.monotonic()
    assert "error" not in out, out
    r = out["response"]
    assert r.status_code == 200
    if route == "long-poll":
        assert r.json() == {"changes": [], "next_cursor": 0}
    else:
        assert r.text.endswith(": the server is shutting down; resume with Last-Event-ID\n\n")
    # answered and gone well before the 10 s graceful timeout
    assert out["at"] - sent < 5.0 and exited - sent < 8.0, (out["at"] - sent, exited - sent)
    # uvicorn raises the signal again once it has shut down, so the status is SIGTERM's
    assert proc.returncode in (0, -signal.SIGTERM)


def test_a_client_that_hangs_up_mid_body_is_no_server_failure(
    server: tuple[subprocess.Popen[bytes], str, str], tmp_path: Path
) -> None:
    _, url, read = server
    ingest = (tmp_path / "ingest").read_text()
    port = int(url.rsplit(":", 1)[1])
    for request in (
        b"PUT /v1/bridges/x1 HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        b'Content-Length: 1000\r\n\r\n{"name": ',
        b"POST /v1/bridges/x1/events HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer "
        + ingest.encode()
        + b"\r\n"
        b'Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"event_id": ',
    ):
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.sendall(request)
            time.sleep(0.3)
        time.sleep(0.3)
    metrics = httpx.get(f"{url}/metrics", headers={"Authorization": f"Bearer {read}"}).text
    assert 'status="500"' not in metrics, [ln for ln in metrics.splitlines() if "500" in ln]
    assert 'reason="other"' not in metrics, [ln for ln in metrics.splitlines() if "other" in ln]
    # a HEAD is counted under the route it matched
    assert httpx.head(f"{url}/healthz").status_code == 200
    metrics = httpx.get(f"{url}/metrics", headers={"Authorization": f"Bearer {read}"}).text
    assert 'scourwatch_http_requests_total{method="HEAD",route="/healthz",status="200"} 1.0' in (
        metrics
    )
