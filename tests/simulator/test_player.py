"""The live player against a real, flaky HTTP server on 127.0.0.1 (stdlib http.server)."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest

from simulator.errors import DeliveryError
from simulator.player import play, post_events
from simulator.scenario import Scenario

SC = Scenario(
    model="quarter-car",
    n_events=6,
    seed=3,
    spans_m=(20.0, 20.0),
    baseline_events=2,
    noise_level=0.05,
    approach_m=30.0,
    exit_m=20.0,
    bridge_id="flaky",
)


class FlakyStore:
    """Stores events by id; fails requests in a fixed pattern."""

    def __init__(self, *, conflict_on: str | None = None) -> None:
        self.lock = threading.Lock()
        self.requests = 0
        self.stored: dict[str, str] = {}
        self.created: list[str] = []
        self.auth: set[str] = set()
        self.conflict_on = conflict_on

    def handle(self, handler: BaseHTTPRequestHandler) -> None:
        length = int(handler.headers["Content-Length"])
        body = handler.rfile.read(length).decode()
        self.auth.add(handler.headers.get("Authorization", ""))
        with self.lock:
            self.requests += 1
            n = self.requests
        if n % 4 == 1:  # refuse before storing
            handler.send_response(503)
            handler.send_header("Content-Length", "0")
            handler.end_headers()
            return
        if n % 4 == 2:  # drop the connection before storing
            handler.close_connection = True
            handler.connection.shutdown(2)
            return
        event = json.loads(body)
        eid = event["event_id"]
        with self.lock:
            if eid == self.conflict_on:
                status = 409
            elif eid in self.stored:
                status = 200 if self.stored[eid] == body else 409
            else:
                self.stored[eid] = body
                self.created.append(eid)
                status = 201
        if n % 4 == 3 and status == 201:  # stored, but the answer is lost
            handler.close_connection = True
            handler.connection.shutdown(2)
            return
        payload = json.dumps({"event_id": eid}).encode()
        handler.send_response(status)
        handler.send_header("Content-Type", "application/json")
        handler.send_header("Content-Length", str(len(payload)))
        handler.end_headers()
        handler.wfile.write(payload)


def _serve(store: FlakyStore) -> Iterator[str]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def do_POST(self) -> None:
            store.handle(self)

        def log_message(self, format: str, *args: Any) -> None:
            return

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


@pytest.fixture
def flaky() -> Iterator[tuple[str, FlakyStore]]:
    store = FlakyStore()
    for url in _serve(store):
        yield url, store


def test_every_event_arrives_exactly_once_despite_503_and_drops(
    flaky: tuple[str, FlakyStore],
) -> None:
    url, store = flaky
    report = play(SC, url=url, token="tok", workers=1, backoff_s=0.005, timeout_s=5.0)
    ids = [f"flaky-{i:06d}" for i in range(1, 7)]
    assert store.created == ids  # in order, each exactly once
    assert report.sent == 6
    assert report.created + report.duplicates == 6
    assert report.duplicates >= 1  # a lost answer was retried and recognised
    assert report.retries >= 6
    assert store.auth == {"Bearer tok"}
    bodies = [json.loads(store.stored[i]) for i in ids]
    assert [b["sequence"] for b in bodies] == [1, 2, 3, 4, 5, 6]


def test_conflict_stops_the_player() -> None:
    store = FlakyStore(conflict_on="flaky-000002")
    for url in _serve(store):
        with pytest.raises(DeliveryError) as err:
            play(SC, url=url, token="t", workers=1, backoff_s=0.005, timeout_s=5.0)
        assert err.value.status_code == 409
        assert store.created == ["flaky-000001"]


def test_unreachable_service_gives_up_with_a_clear_error() -> None:
    with pytest.raises(DeliveryError, match="gave up after 3 tries"):
        play(
            SC,
            url="http://127.0.0.1:9",
            token="t",
            workers=1,
            backoff_s=0.001,
            max_attempts=3,
            timeout_s=1.0,
        )


def test_rate_limit_and_cli(flaky: tuple[str, FlakyStore]) -> None:
    import time

    from typer.testing import CliRunner

    from simulator.cli import app

    url, store = flaky
    args = [
        "play",
        "--url",
        url,
        "--token",
        "cli-token",
        "--rate",
        "20",
        "--model",
        "quarter-car",
        "--spans",
        "2",
        "--events",
        "4",
        "--baseline-events",
        "2",
        "--seed",
        "3",
        "--approach-m",
        "30",
        "--exit-m",
        "20",
        "--bridge-id",
        "flaky",
        "--workers",
        "1",
        "--quiet",
    ]
    t0 = time.monotonic()
    result = CliRunner().invoke(app, args)
    elapsed = time.monotonic() - t0
    assert result.exit_code == 0, result.output
    assert store.created == [f"flaky-{i:06d}" for i in range(1, 5)]
    assert elapsed >= 3 / 20  # at most 20 events per second
    assert store.auth == {"Bearer cli-token"}


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("notaurl", "http:// or https://"),
        ("ftp://127.0.0.1", "http:// or https://"),
        ("http://", "no host"),
        ("http://127.0.0.1:99999", "port 99999"),
    ],
)
def test_a_url_that_can_never_work_is_refused_at_once(url: str, reason: str) -> None:
    from typer.testing import CliRunner

    from simulator.cli import app

    with pytest.raises(DeliveryError, match=reason):
        play(SC, url=url, token="t", workers=1)
    result = CliRunner().invoke(
        app,
        [
            *("play", "--url", url, "--token", "t", "--model", "quarter-car", "--spans", "2"),
            *("--events", "2", "--baseline-events", "1", "--workers", "1", "--quiet"),
        ],
    )
    assert result.exit_code == 2 and reason in result.output


def test_an_unsupported_protocol_is_not_retried() -> None:
    import httpx

    sleeps: list[float] = []
    event = {"event_id": "flaky-000001", "sequence": 1}
    with httpx.Client(base_url="ftp://127.0.0.1") as client, pytest.raises(DeliveryError) as err:
        post_events([event], client=client, bridge_id="flaky", sleep=sleeps.append)
    assert "UnsupportedProtocol" in str(err.value) and "not retried" in str(err.value)
    assert sleeps == []
