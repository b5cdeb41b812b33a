"""The live player against a real, flaky HTTP server on 127.0.0.1 (stdlib http.server)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler
from typing import Any

import pytest
from http_support import serve_handler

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

    with serve_handler(Handler) as url:
        yield url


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
        ("http://127.0.0.1:8000/x", "the service's root"),  # it posted to /x/v1/… (a 404)
        ("http://127.0.0.1:8000/?q=1", "the service's root"),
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


@pytest.mark.parametrize(
    ("flag", "value"), [("--token", ""), ("--token", " t "), ("--admin-token", "")]
)
def test_an_empty_token_is_refused_before_anything_is_simulated(flag: str, value: str) -> None:
    """``--token ""`` had simulated, then failed on the first post as "LocalProtocolError:
    Illegal header value b'Bearer '"."""
    from typer.testing import CliRunner

    from simulator.cli import app

    tokens = {"--token": "t", flag: value}
    result = CliRunner().invoke(
        app,
        [
            *("play", "--url", "http://127.0.0.1:9", "--model", "quarter-car", "--spans", "2"),
            *[part for pair in tokens.items() for part in pair],
            *("--events", "2", "--baseline-events", "1", "--workers", "1", "--quiet"),
        ],
    )
    assert result.exit_code == 2, result.output
    assert f"{flag} is empty or has blanks around it" in result.output
    assert "LocalProtocolError" not in result.output


def test_an_unsupported_protocol_is_not_retried() -> None:
    import httpx

    sleeps: list[float] = []
    event = {"event_id": "flaky-000001", "sequence": 1}
    with httpx.Client(base_url="ftp://127.0.0.1") as client, pytest.raises(DeliveryError) as err:
        post_events([event], client=client, bridge_id="flaky", sleep=sleeps.append)
    assert "UnsupportedProtocol" in str(err.value) and "not retried" in str(err.value)
    assert sleeps == []


class Registry:
    """A bridge registry (``GET``/``PUT /v1/bridges/{id}``) that stores every event (201)."""

    def __init__(self, registered: dict[str, Any] | None = None, *, put_status: int = 0) -> None:
        self.registered = registered
        self.put_status = put_status  # 0: store the registration (201 new, 200 replaced)
        self.puts: list[dict[str, Any]] = []
        self.events: list[str] = []

    def handle(self, handler: BaseHTTPRequestHandler) -> None:
        status, payload = 201, {}
        if handler.path.endswith("/events"):
            length = int(handler.headers["Content-Length"])
            self.events.append(json.loads(handler.rfile.read(length))["event_id"])
        elif handler.command == "GET":
            status, payload = (404, {}) if self.registered is None else (200, self.registered)
            if payload == "null-body":
                payload = None
        else:  # PUT
            length = int(handler.headers["Content-Length"])
            body = json.loads(handler.rfile.read(length))
            self.puts.append(body)
            if self.put_status:
                status, payload = self.put_status, {"detail": "settings can no longer change"}
            else:
                status = 201 if self.registered is None else 200
                self.registered = payload = body
        data = json.dumps(payload).encode()
        handler.send_response(status)
        handler.send_header("Content-Type", "application/json")
        handler.send_header("Content-Length", str(len(data)))
        handler.end_headers()
        handler.wfile.write(data)


def _serve_registry(registry: Registry) -> Iterator[str]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def do_GET(self) -> None:
            registry.handle(self)

        def do_PUT(self) -> None:
            registry.handle(self)

        def do_POST(self) -> None:
            registry.handle(self)

        def log_message(self, format: str, *args: Any) -> None:
            return

    with serve_handler(Handler) as url:
        yield url


def _play_cli(url: str, *flags: str) -> Any:
    from typer.testing import CliRunner

    from simulator.cli import app

    return CliRunner().invoke(
        app,
        [
            *("play", "--url", url, "--token", "ingest", "--model", "quarter-car", "--spans", "2"),
            *("--span-length-m", "20", "--events", "2", "--baseline-events", "1"),
            *("--approach-m", "30", "--exit-m", "20", "--bridge-id", "flaky", "--workers", "1"),
            *("--quiet", *flags),
        ],
    )


#: how an operator registered bridge "flaky": the scenario's geometry, their own settings
OPERATORS = {
    "id": "flaky",
    "name": "registered by the operator",
    "length_m": 40.0,
    "spans_m": [20.0, 20.0],
    "pier_positions_m": [20.0],
    "baseline_events": 1,
    "bridge_start_m": 40.0,
    "engine_config": {"baseline_events": 1, "batch_sizes": [5, 10], "indicator": "paper"},
}


def test_play_registers_an_unregistered_bridge() -> None:
    registry = Registry()
    for url in _serve_registry(registry):
        result = _play_cli(url, "--admin-token", "admin")
    assert (result.exit_code, result.stderr) == (0, ""), result.output
    [put] = registry.puts
    assert (put["spans_m"], put["pier_positions_m"], put["baseline_events"]) == ([20, 20], [20], 1)
    assert registry.events == ["flaky-000001", "flaky-000002"]


def test_play_keeps_a_registered_bridge_and_says_what_differs() -> None:
    """It used to PUT the scenario's registration, silently resetting the operator's engine
    settings and bridge start."""
    registry = Registry(dict(OPERATORS))
    for url in _serve_registry(registry):
        result = _play_cli(url, "--admin-token", "admin")
    assert result.exit_code == 0, result.output
    assert registry.puts == [] and registry.registered == OPERATORS
    [warning] = result.stderr.strip().splitlines()
    assert warning.startswith("warning: bridge flaky is already registered and is kept")
    assert "bridge_start_m 40.0 registered, null in the scenario" in warning
    assert "spans_m" not in warning and "baseline_events" not in warning
    assert registry.events == ["flaky-000001", "flaky-000002"]


def test_play_replace_registration_overwrites_and_reports_a_409() -> None:
    registry = Registry(dict(OPERATORS))
    for url in _serve_registry(registry):
        result = _play_cli(url, "--admin-token", "admin", "--replace-registration")
    assert (result.exit_code, result.stderr) == (0, ""), result.output
    [put] = registry.puts
    assert "bridge_start_m" not in put and "batch_sizes" not in put

    refusing = Registry(dict(OPERATORS), put_status=409)
    for url in _serve_registry(refusing):
        result = _play_cli(url, "--admin-token", "admin", "--replace-registration")
    assert result.exit_code == 2
    [line] = result.stderr.strip().splitlines()
    assert line.startswith("error: registering bridge flaky: HTTP 409: ")
    assert "without --replace-registration" in line
    assert refusing.events == []  # nothing posted

    alone = _play_cli("http://127.0.0.1:9", "--replace-registration")
    assert alone.exit_code == 2 and "needs --admin-token" in alone.stderr


def test_play_checks_the_scenario_before_registering_the_bridge() -> None:
    """--workers 0 used to be refused only after the bridge had been registered."""
    registry = Registry()
    for url in _serve_registry(registry):
        result = _play_cli(url, "--admin-token", "admin", "--workers", "0")
    assert result.exit_code == 2, result.output
    assert "error: workers (--workers): must be >= 1" in result.stderr
    assert registry.puts == [] and registry.events == []


def test_a_retry_after_header_is_honoured() -> None:
    """429 and 503 with Retry-After were retried after 0.2 s, 0.4 s, ... whatever the service
    asked, and a service that asked for a minute was given up on after about 60 s of tries."""
    import email.utils

    import httpx

    answers = [
        httpx.Response(429, headers={"Retry-After": "3"}),
        httpx.Response(
            503, headers={"Retry-After": email.utils.formatdate(time.time() + 30, usegmt=True)}
        ),
        httpx.Response(503, headers={"Retry-After": "soon"}),  # unreadable: the back-off
        httpx.Response(429, headers={"Retry-After": "100000"}),  # capped
        httpx.Response(201, json={}),
    ]
    transport = httpx.MockTransport(lambda request: answers.pop(0))
    sleeps: list[float] = []
    event = {"event_id": "flaky-000001", "sequence": 1}
    with httpx.Client(base_url="http://svc", transport=transport) as client:
        report = post_events(
            [event], client=client, bridge_id="flaky", backoff_s=0.01, sleep=sleeps.append
        )
    assert report.created == 1 and report.retries == 4
    assert sleeps[0] == 3.0
    assert 25.0 < sleeps[1] <= 30.0
    assert sleeps[2] == pytest.approx(0.04)
    assert sleeps[3] == 120.0


def test_ctrl_c_says_how_far_play_got_and_how_to_resume(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C used to end play with status 130 and not a word (nothing at all with --quiet)."""
    from simulator import player

    real = player._post_with_retry
    calls: list[str] = []

    def interrupted_at_the_third(*args: Any, **kwargs: Any) -> int:
        calls.append(args[2]["event_id"])
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(player, "_post_with_retry", interrupted_at_the_third)
    registry = Registry()
    for url in _serve_registry(registry):
        result = _play_cli(url, "--events", "4")
    assert result.exit_code == 130, result.output
    assert registry.events == ["flaky-000001", "flaky-000002"]
    assert "interrupted: 2 of 4 events posted (through flaky-000002)" in result.stderr
    assert "the same command again resumes" in result.stderr


def test_sigterm_says_how_far_play_got_like_ctrl_c(monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGTERM (``docker stop`` of the simulator's container) ended play without a word; it
    now says how far it got and how to resume, with status 143, and the handler it replaced
    is back afterwards."""
    import os
    import signal

    from simulator import player

    real = player._post_with_retry
    calls: list[str] = []

    def terminated_at_the_third(*args: Any, **kwargs: Any) -> int:
        calls.append(args[2]["event_id"])
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*args, **kwargs)

    def fallback(signum: int, frame: object) -> None:
        raise SystemExit(99)  # what the test would see were SIGTERM not handled by play

    monkeypatch.setattr(player, "_post_with_retry", terminated_at_the_third)
    previous = signal.signal(signal.SIGTERM, fallback)
    try:
        registry = Registry()
        for url in _serve_registry(registry):
            result = _play_cli(url, "--events", "4")
        assert signal.getsignal(signal.SIGTERM) is fallback
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert result.exit_code == 143, result.output
    assert registry.events == ["flaky-000001", "flaky-000002"]
    assert "terminated: 2 of 4 events posted (through flaky-000002)" in result.stderr
    assert "the same command again resumes" in result.stderr


def test_a_refused_event_says_how_many_were_posted_before() -> None:
    store = FlakyStore(conflict_on="flaky-000002")
    for url in _serve(store):
        result = _play_cli(url, "--events", "3")
    assert result.exit_code == 2
    [line] = result.stderr.strip().splitlines()
    assert line.startswith("error: event flaky-000002: HTTP 409")
    assert line.endswith("(1 of 3 events posted (through flaky-000001))")


@pytest.mark.parametrize("rate", ["0", "-5", "nan", "inf"])
def test_a_rate_that_is_no_rate_is_refused_before_anything_is_posted(rate: str) -> None:
    """--rate 0, -5 or nan used to post as fast as it could, without a word."""
    registry = Registry()
    for url in _serve_registry(registry):
        result = _play_cli(url, "--admin-token", "admin", "--rate", rate)
    assert result.exit_code == 2, result.output
    assert "error: rate_events_per_s (--rate): must be > 0 events per second" in result.stderr
    assert registry.puts == [] and registry.events == []


def test_a_rate_slower_than_one_event_a_day_is_refused_before_anything_is_posted() -> None:
    """--rate 1e-300 posted one event, then raised OverflowError (a sleep of 1e300 s); 1e-9
    would have waited 32 years between events."""
    from simulator.errors import ScenarioError
    from simulator.player import check_rate

    for rate in (1e-9, 1.0 / 86400.0 * 0.99):
        with pytest.raises(ScenarioError, match="at least one event a day"):
            check_rate(rate)
    check_rate(1.0 / 86400.0)
    registry = Registry()
    for url in _serve_registry(registry):
        result = _play_cli(url, "--admin-token", "admin", "--rate", "1e-300")
    assert result.exit_code == 2, result.output
    assert "error: rate_events_per_s (--rate): must be at least one event a day" in result.stderr
    assert registry.puts == [] and registry.events == []


def test_registration_is_retried_like_the_events() -> None:
    """With --admin-token, a service that was down or answered 503 at the start stopped play at
    once ('registering bridge ...: ConnectError'), while the events are retried for a minute."""

    class Starting(Registry):
        def __init__(self) -> None:
            super().__init__()
            self.refused = {"GET": 1, "PUT": 1}

        def handle(self, handler: BaseHTTPRequestHandler) -> None:
            if self.refused.get(handler.command, 0) > 0:
                self.refused[handler.command] -= 1
                length = int(handler.headers.get("Content-Length") or 0)
                handler.rfile.read(length)
                handler.send_response(503)
                handler.send_header("Content-Length", "0")
                handler.end_headers()
                return
            super().handle(handler)

    registry = Starting()
    for url in _serve_registry(registry):
        report = play(
            SC, url=url, token="t", admin_token="admin", workers=1, backoff_s=0.001, timeout_s=5.0
        )
    assert len(registry.puts) == 1 and registry.refused == {"GET": 0, "PUT": 0}
    assert report.created == 6 and registry.events == [f"flaky-{i:06d}" for i in range(1, 7)]
    with pytest.raises(DeliveryError, match=r"looking up bridge flaky .*gave up after 2 tries"):
        play(
            SC,
            url="http://127.0.0.1:9",
            token="t",
            admin_token="a",
            backoff_s=0.001,
            max_attempts=2,
            workers=1,
        )


def test_play_says_when_the_presets_onset_is_cut_off() -> None:
    """simulate says so (docs/simulator.md); play posted a healthy blind test without a word."""
    from typer.testing import CliRunner

    from simulator.cli import app

    registry = Registry()
    for url in _serve_registry(registry):
        result = CliRunner().invoke(
            app,
            [
                *("play", "--url", url, "--token", "t", "--scenario", "paper-blind-test"),
                *("--model", "quarter-car", "--no-track", "--spans", "2", "--pier-m", "20"),
                *("--events", "2", "--baseline-events", "1", "--bridge-id", "flaky"),
                *("--workers", "1", "--approach-m", "30", "--exit-m", "20"),
            ],
        )
    assert result.exit_code == 0, result.output
    assert "note: the scenario's scour onset (event 906) lies after the last event (2)" in (
        result.stderr
    )
    assert registry.events == ["flaky-000001", "flaky-000002"]


def test_retry_after_in_digits_that_are_not_ascii_falls_back_to_the_back_off() -> None:
    """'²'.isdigit() is True: float('²') had ended play with a traceback."""
    import httpx

    from simulator.player import retry_after_s

    for value in ("²".encode("latin-1"), "٣".encode(), "１２".encode()):
        assert retry_after_s(httpx.Response(429, headers={"Retry-After": value})) is None
    assert retry_after_s(httpx.Response(429, headers={"Retry-After": "12"})) == 12.0


@pytest.mark.parametrize("document", [[], "a string", 3, None])
def test_a_registration_lookup_that_is_not_an_object_is_refused(document: Any) -> None:
    """A 200 with a JSON list had ended play in an AttributeError traceback."""
    registry = Registry(registered={"placeholder": True})
    registry.registered = document  # type: ignore[assignment]
    if document is None:  # Registry answers 404 for None: use a JSON null body instead
        registry.registered = "null-body"  # type: ignore[assignment]
    for url in _serve_registry(registry):
        result = _play_cli(url, "--admin-token", "admin")
    assert result.exit_code == 2, result.output
    assert "not an object" in result.stderr and "Traceback" not in result.output
    assert registry.events == []


def test_https_to_a_plain_http_service_is_not_retried() -> None:
    """It had been tried 12 times over about 70 s: no retry mends a TLS handshake."""
    import httpx

    sleeps: list[float] = []
    event = {"event_id": "flaky-000001", "sequence": 1}
    for url in _serve_registry(Registry()):  # any plain-HTTP server
        with (
            httpx.Client(base_url=url.replace("http://", "https://")) as client,
            pytest.raises(DeliveryError) as err,
        ):
            post_events([event], client=client, bridge_id="flaky", sleep=sleeps.append)
    assert "TLS failed" in str(err.value) and "not retried" in str(err.value), err.value
    assert sleeps == []


def test_duplicates_take_no_slot_of_the_rate() -> None:
    """A resumed run paced the events the service already had: at one event a minute, resuming
    after 900 had re-sent them for 15 hours before anything new."""
    import httpx

    answers = [200, 200, 200, 201, 201]
    transport = httpx.MockTransport(lambda request: httpx.Response(answers.pop(0), json={}))
    sleeps: list[float] = []
    events = [{"event_id": f"flaky-{i:06d}", "sequence": i} for i in range(1, 6)]
    with httpx.Client(base_url="http://svc", transport=transport) as client:
        report = post_events(
            events, client=client, bridge_id="flaky", rate_events_per_s=1 / 60, sleep=sleeps.append
        )
    assert (report.duplicates, report.created) == (3, 2)
    # only the second new event waits, for (about) a minute after the first new one
    assert len(sleeps) == 1 and 59.0 < sleeps[0] <= 60.0, sleeps
