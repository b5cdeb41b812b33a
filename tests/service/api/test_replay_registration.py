"""``scourwatch replay`` and a bridge's registration, against a real ``scourwatch serve`` on
SQLite: an unregistered bridge is registered from the manifest, a registered one is kept as the
operator left it (how it differs from the manifest is said on stderr, in one line), and
``--replace-registration`` overwrites it deliberately, the service's 409 once processing has
started reported in one line. A dataset the reader refuses touches nothing."""

from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_support import EXE, start_serve

N_EVENTS = 5
BASELINE_EVENTS = 12  # more than the dataset holds: the baseline stays collecting (cheap)
#: cheap calibration, for a bridge that could complete its baseline
CHEAP = {"calibration_stream_events": 100, "calibration_replicates": 1}


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [EXE, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


@dataclass
class Live:
    url: str
    admin: str
    ingest: str
    data: Path
    manifest: dict[str, Any]

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.admin}"}

    def put(self, bridge_id: str, **settings: Any) -> None:
        b = self.manifest["bridge"]
        body = {
            "name": "registered by the operator",
            "spans_m": b["spans_m"],
            "pier_positions_m": b["pier_positions_m"],
            "baseline_events": BASELINE_EVENTS,
            **settings,
        }
        r = httpx.put(f"{self.url}/v1/bridges/{bridge_id}", json=body, headers=self.auth())
        assert r.status_code == 201, r.text

    def get(self, bridge_id: str) -> httpx.Response:
        return httpx.get(f"{self.url}/v1/bridges/{bridge_id}", headers=self.auth())

    def replay(self, data: Path, bridge_id: str, *flags: str) -> subprocess.CompletedProcess[str]:
        return _run(
            "replay", str(data), "--url", self.url, "--bridge-id", bridge_id, "--quiet", *flags
        )


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    root = tmp_path_factory.mktemp("registration")
    sc = Scenario(
        model="quarter-car", n_events=BASELINE_EVENTS, seed=2, baseline_events=BASELINE_EVENTS
    )
    write_dataset(sc, root / "full", root / "answer", workers=1)
    # the first N_EVENTS events under the same manifest
    data = root / "data"
    data.mkdir()
    shutil.copy(root / "full" / "manifest.json", data / "manifest.json")
    with gzip.open(root / "full" / "events.jsonl.gz", "rt") as fh:
        lines = [fh.readline() for _ in range(N_EVENTS)]
    with gzip.open(data / "events.jsonl.gz", "wt") as out:
        out.writelines(lines)
    with _served(root / "scourwatch.db", {}) as (url, admin, ingest):
        manifest = json.loads((data / "manifest.json").read_text())
        assert "bridge_start_m" not in manifest["bridge"]
        assert manifest["baseline_events"] == BASELINE_EVENTS
        yield Live(url=url, admin=admin, ingest=ingest, data=data, manifest=manifest)


@contextmanager
def _served(path: Path, settings: dict[str, str]) -> Iterator[tuple[str, str, str]]:
    """``scourwatch serve`` on a new SQLite database at ``path`` with these SCOURWATCH_
    settings (and no others): its URL, an admin and an ingest token."""
    db = f"sqlite:///{path}"
    assert _run("db", "upgrade", "--db", db).returncode == 0
    admin = _run("token", "create", "--role", "admin", "--db", db).stdout.strip()
    ingest = _run("token", "create", "--role", "ingest", "--db", db).stdout.strip()
    proc, url = start_serve(db, settings=settings)
    try:
        yield url, admin, ingest
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=30)


def _one_line(text: str) -> str:
    assert "Traceback" not in text
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


def test_an_unregistered_bridge_is_registered_from_the_manifest(live: Live) -> None:
    r = live.replay(live.data, "fresh", "--token", live.admin)
    assert (r.returncode, r.stdout, r.stderr) == (0, "", "")
    doc = live.get("fresh").json()
    b = live.manifest["bridge"]
    assert (doc["name"], doc["spans_m"], doc["bridge_start_m"]) == (b["name"], b["spans_m"], None)
    assert doc["engine_config"] == {"baseline_events": BASELINE_EVENTS}
    assert doc["events_stored"] == N_EVENTS
    # --json says what became of the registration: now it is kept
    again = live.replay(live.data, "fresh", "--token", live.admin, "--json")
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["registration"] == "kept"


def test_a_registered_bridge_keeps_the_operators_settings(live: Live) -> None:
    """The reviewer's case: registered with batch sizes, the paper indicator and a known
    bridge start; the manifest gives no start. The replay used to PUT the manifest's
    registration, silently resetting the engine settings and the start."""
    live.put("kept", batch_sizes=[5, 10], indicator="paper", bridge_start_m=40.0)
    before = live.get("kept").json()
    r = live.replay(live.data, "kept", "--token", live.admin)
    assert r.returncode == 0 and r.stdout == ""
    warning = _one_line(r.stderr)
    assert warning.startswith("warning: bridge kept is already registered and is kept")
    assert "bridge_start_m 40.0 registered, null in the manifest" in warning
    assert "baseline_events" not in warning and "spans_m" not in warning  # only what differs
    assert "--replace-registration" in warning
    after = live.get("kept").json()
    operators = {"baseline_events": BASELINE_EVENTS, "batch_sizes": [5, 10], "indicator": "paper"}
    assert before["engine_config"] == operators and after["engine_config"] == operators
    assert (after["bridge_start_m"], after["name"]) == (40.0, "registered by the operator")
    assert after["events_stored"] == N_EVENTS
    # a registration equal to the manifest's in what it gives: nothing to say
    again = live.replay(live.data, "fresh", "--token", live.admin)
    assert (again.returncode, again.stderr) == (0, "")


def test_replace_registration_overwrites_it(live: Live) -> None:
    live.put("replaced", batch_sizes=[5, 10], bridge_start_m=40.0)
    r = live.replay(live.data, "replaced", "--token", live.admin, "--replace-registration")
    assert (r.returncode, r.stderr) == (0, "")
    doc = live.get("replaced").json()
    assert doc["engine_config"] == {"baseline_events": BASELINE_EVENTS}
    assert doc["bridge_start_m"] is None and doc["name"] == live.manifest["bridge"]["name"]


def test_replace_registration_after_processing_started_reports_the_409(live: Live) -> None:
    live.put("started", indicator="paper", engine_options=CHEAP)
    assert live.replay(live.data, "started", "--token", live.ingest).returncode == 0
    deadline = time.monotonic() + 60
    while live.get("started").json()["processed_through_sequence"] == 0:
        assert time.monotonic() < deadline, "not processed in time"
        time.sleep(0.2)
    r = live.replay(live.data, "started", "--token", live.admin, "--replace-registration")
    assert r.returncode == 2
    line = _one_line(r.stderr)
    assert line.startswith("error: PUT /v1/bridges/started: HTTP 409: ")
    assert "can no longer change" in line and "without --replace-registration" in line
    assert live.get("started").json()["engine_config"]["indicator"] == "paper"
    # without the option the registration is kept (and the events are already stored)
    kept = live.replay(live.data, "started", "--token", live.admin)
    assert kept.returncode == 0 and "warning:" not in kept.stderr


def test_an_ingest_token_neither_reads_nor_registers(live: Live) -> None:
    live.put("ingested", bridge_start_m=40.0)
    r = live.replay(live.data, "ingested", "--token", live.ingest)
    assert (r.returncode, r.stderr) == (0, "")  # no registration to compare, none touched
    assert live.get("ingested").json()["bridge_start_m"] == 40.0
    refused = live.replay(live.data, "ingested", "--token", live.ingest, "--replace-registration")
    assert refused.returncode == 2
    assert _one_line(refused.stderr).startswith("error: PUT /v1/bridges/ingested: HTTP 403: ")


def test_a_refused_dataset_touches_nothing(live: Live, tmp_path: Path) -> None:
    """A repeated event_id is refused before any request: the bridge is not registered."""
    bad = tmp_path / "dup"
    bad.mkdir()
    shutil.copy(live.data / "manifest.json", bad / "manifest.json")
    with gzip.open(live.data / "events.jsonl.gz", "rt") as fh:
        events = [json.loads(line) for line in fh]
    events[2]["event_id"] = events[1]["event_id"]
    with gzip.open(bad / "events.jsonl.gz", "wt") as out:
        out.writelines(json.dumps(e) + "\n" for e in events)
    r = live.replay(bad, "untouched", "--token", live.admin)
    assert r.returncode == 2
    line = _one_line(r.stderr)
    assert "events.jsonl.gz, line 3, field 'event_id'" in line
    assert live.get("untouched").status_code == 404


def _event_bytes(data: Path) -> list[int]:
    with gzip.open(data / "events.jsonl.gz", "rt") as fh:
        return [len(json.dumps(json.loads(line), separators=(",", ":"))) for line in fh]


def test_replay_keeps_each_request_under_the_bulk_byte_limit(
    live: Live, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Requests were cut by event count only, so 50 events of 3 MB made a 156 MB request, a
    413 while the next request was stored: the bridge then waited for sequences that were
    declared lost. A request now holds at most BULK_BYTES (here: the largest event's)."""
    from service import cli_server

    sizes = _event_bytes(live.data)
    assert 2 * min(sizes) + 1 > max(sizes)  # no two events fit in one event's bytes
    monkeypatch.setattr(cli_server, "BULK_BYTES", 2 + max(sizes))
    stats = cli_server.replay(live.data, url=live.url, token=live.admin, bridge_id="bytes")
    assert (stats.stored, stats.rejected, stats.requests) == (N_EVENTS, [], N_EVENTS)
    assert live.get("bytes").json()["events_stored"] == N_EVENTS


def test_a_request_over_the_services_own_limits_is_split(tmp_path: Path, live: Live) -> None:
    """A service configured with smaller bulk limits (2 events, 2.5 events' bytes) answers a
    request of 50 events 413: the replay posts the same events in smaller requests, in order,
    and every one is stored (it had stopped with exit 2, later requests already stored)."""
    sizes = _event_bytes(live.data)
    settings = {
        "SCOURWATCH_MAX_BULK_EVENTS": "2",
        "SCOURWATCH_MAX_BULK_BYTES": str(int(2.5 * max(sizes))),
    }
    with _served(tmp_path / "tight.db", settings) as (url, admin, _):
        r = _run("replay", str(live.data), "--url", url, "--token", admin, "--json")
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)
        assert (doc["stored"], doc["rejected"]) == (N_EVENTS, 0), doc
        status = httpx.get(
            f"{url}/v1/bridges/{live.manifest['bridge']['id']}",
            headers={"Authorization": f"Bearer {admin}"},
        ).json()
        assert status["events_stored"] == N_EVENTS and status["lost_sequences"] == []


def _registering_after_the_first_lookup(live: Live, bridge_id: str) -> httpx.Client:
    """A client whose first ``GET`` of the bridge is answered 404 and is followed, before the
    caller's ``PUT``, by an operator registering the bridge: the race of two replays (or a
    replay and an operator) starting on a new bridge at once."""
    seen: list[int] = []

    def hook(response: httpx.Response) -> None:
        if response.request.method == "GET" and not seen:
            seen.append(response.status_code)
            assert response.status_code == 404
            live.put(bridge_id, batch_sizes=[5, 10], baseline_events=BASELINE_EVENTS - 1)

    return httpx.Client(
        base_url=live.url, headers=live.auth(), event_hooks={"response": [hook]}, timeout=30
    )


def test_a_bridge_registered_during_the_replays_lookup_is_kept(live: Live) -> None:
    """A probe saw two replays start on a new bridge at once: both read 404, and the second's
    PUT overwrote the first's registration and reported 'replaced' without
    --replace-registration. The PUT is now create-only (If-None-Match: *): the registration
    made in between is kept, and said to be."""
    import threading

    from service.cli_server import ReplayStats, _register

    body = {**live.manifest["bridge"], "baseline_events": BASELINE_EVENTS}
    body.pop("id")
    stats = ReplayStats(bridge_id="raced")
    warnings: list[str] = []
    with _registering_after_the_first_lookup(live, "raced") as client:
        _register(
            client,
            f"{live.url}/v1/bridges/raced",
            "raced",
            body,
            replace=False,
            warn=warnings.append,
            retry_for_s=10.0,
            stats=stats,
            lock=threading.Lock(),
        )
    assert stats.registration == "kept"
    doc = live.get("raced").json()
    assert doc["name"] == "registered by the operator"
    assert doc["engine_config"]["batch_sizes"] == [5, 10]
    assert len(warnings) == 1 and "baseline_events 11 registered" in warnings[0], warnings


def test_the_player_keeps_a_bridge_registered_during_its_lookup(live: Live) -> None:
    """The simulator's ``play`` registers the same way (its own code: the two sides share
    only the wire format)."""
    from simulator.player import register_bridge
    from simulator.scenario import Scenario

    sc = Scenario(
        model="quarter-car",
        n_events=BASELINE_EVENTS,
        seed=2,
        baseline_events=BASELINE_EVENTS,
        bridge_id="raced-play",
    )
    warnings: list[str] = []
    with _registering_after_the_first_lookup(live, "raced-play") as client:
        status = register_bridge(client, sc, admin_token=live.admin, warn=warnings.append)
    assert status == 200  # found registered
    doc = live.get("raced-play").json()
    assert doc["name"] == "registered by the operator"
    assert doc["engine_config"]["batch_sizes"] == [5, 10]
    assert len(warnings) == 1 and "baseline_events 11 registered" in warnings[0], warnings


def test_a_create_only_put_of_a_registered_bridge_is_a_412_that_changes_nothing(
    live: Live,
) -> None:
    live.put("create-only", batch_sizes=[5, 10])
    before = live.get("create-only").json()
    body = {**live.manifest["bridge"], "baseline_events": BASELINE_EVENTS}
    body.pop("id")
    url = f"{live.url}/v1/bridges/create-only"
    r = httpx.put(url, json=body, headers={**live.auth(), "If-None-Match": "*"})
    assert r.status_code == 412, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["errors"][0]["field"] == "If-None-Match"
    assert live.get("create-only").json() == before
    r = httpx.put(f"{url}-new", json=body, headers={**live.auth(), "If-None-Match": "*"})
    assert r.status_code == 201, r.text  # a new one is created
