"""End to end over real HTTP: a simulated dataset replayed into ``scourwatch serve`` gives
exactly what ``scourwatch analyze`` gives offline on the stored (float32) samples; kill -9 at
random moments loses or duplicates nothing; 8 clients against 2 workers on PostgreSQL.

The server is a real uvicorn (``scourwatch serve``) on 127.0.0.1 and a free port.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.cli_server import replay

BIN = Path(sys.executable).parent
SCOURWATCH = str(BIN / "scourwatch")
CACHE = Path(os.environ.get("SCOURWATCH_TEST_CACHE", "/tmp/scourwatch-test-cache"))

#: engine settings of the crash and concurrency runs (a cheaper calibration; same code path)
SMALL_ENGINE = {
    "baseline_events": 40,
    "batch_sizes": [10, 20],
    "engine_options": {"calibration_stream_events": 200, "calibration_replicates": 1},
}


# --- datasets -----------------------------------------------------------------------------


@pytest.fixture(scope="session")
def dataset() -> tuple[Path, Path]:
    """A small simulated blind test (quarter car, 240 events, baseline 80, scour from 161),
    cached between runs (the simulator is byte-identical for the same scenario)."""
    from experiments.datasets import cache_lock
    from simulator.dataset import write_dataset
    from simulator.scenario import Scenario

    sc = Scenario(
        model="quarter-car",
        n_events=240,
        seed=3,
        onset_sequence=161,
        scour_pier_m=40.0,
        severity=0.3,
        baseline_events=80,
        bridge_id="qc",
    )
    out = CACHE / "e2e-qc-240"
    data, answer = out / "data", out / "answer"

    def complete() -> bool:
        return (data / "events.jsonl.gz").is_file() and (answer / "answer.json").is_file()

    if not complete():
        # two xdist workers may both need it: one simulates, the other waits and reuses it
        with cache_lock(CACHE / "e2e-qc-240.lock"):
            if not complete():
                tmp = Path(tempfile.mkdtemp(prefix=".e2e-qc-240-", dir=CACHE))
                tmp.chmod(0o755)  # as a plain mkdir would (mkdtemp gives 0700)
                write_dataset(sc, tmp / "data", tmp / "answer", workers=2)
                shutil.rmtree(out, ignore_errors=True)  # what a killed run left
                os.replace(tmp, out)
    return data, answer


def _events(data: Path) -> list[dict[str, Any]]:
    with gzip.open(data / "events.jsonl.gz", "rt", encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


# --- a real server ------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(*args: str) -> str:
    proc = subprocess.run(
        [SCOURWATCH, *args], capture_output=True, text=True, timeout=300, check=False
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    return proc.stdout


class Server:
    """``scourwatch serve`` in a subprocess."""

    def __init__(self, db_url: str, log: Path, *, workers: int = 1, lease_s: float = 5) -> None:
        self.db_url = db_url
        self.lease_s = lease_s
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.workers = workers
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        env = {
            **os.environ,
            "SCOURWATCH_SWEEP_INTERVAL_S": "0.2",
            "SCOURWATCH_CHECKPOINT_EVENTS": "40",
            "SCOURWATCH_CHECKPOINT_EVERY_EVENTS": "40",
            "SCOURWATCH_LEASE_S": str(self.lease_s),
        }
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [
                    SCOURWATCH,
                    "serve",
                    "--db",
                    self.db_url,
                    "--port",
                    str(self.port),
                    "--workers",
                    str(self.workers),
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.log.read_text()[-2000:]
            try:
                if httpx.get(self.url + "/readyz", timeout=1.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise AssertionError("server did not become ready: " + self.log.read_text()[-2000:])

    def kill9(self) -> None:
        assert self.proc is not None
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[Any]:
    servers: list[Server] = []

    def make(db_url: str, *, workers: int = 1, lease_s: float = 5) -> tuple[Server, str]:
        _run("db", "upgrade", "--db", db_url)
        token = _run("token", "create", "--role", "admin", "--db", db_url).strip()
        log = tmp_path / f"server-{len(servers)}.log"
        server = Server(db_url, log, workers=workers, lease_s=lease_s)
        servers.append(server)
        server.start()
        return server, token

    yield make
    for s in servers:
        s.stop()


def _wait_processed(url: str, token: str, bridge_id: str, n: int, timeout_s: float = 240) -> dict:
    deadline = time.monotonic() + timeout_s
    status: dict[str, Any] = {}
    while time.monotonic() < deadline:
        try:
            r = httpx.get(
                f"{url}/v1/bridges/{bridge_id}",
                headers={"Authorization": f"Bearer {token}"},
                timeout=10,
            )
            status = r.json()
            if status.get("processed_through_sequence") == n:
                return status
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    raise AssertionError(f"not processed in time: {status}")


def _series(url: str, token: str, bridge_id: str, batch_sizes: list[int]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    h = {"Authorization": f"Bearer {token}"}
    for b in batch_sizes:
        pts = httpx.get(
            f"{url}/v1/bridges/{bridge_id}/indicator?batch_size={b}&limit=100000",
            headers=h,
            timeout=30,
        ).json()["points"]
        for p in pts:
            key = f"{p['indicator']}/{p['chart']}/{b}"
            s = out.setdefault(key, {"sequence": [], "si": [], "location_m": []})
            s["sequence"].append(p["sequence"])
            s["si"].append(p["si"])
            s["location_m"].append(p["location_m"])
    return out


def _alarms(url: str, token: str, bridge_id: str) -> list[tuple[Any, ...]]:
    """Alarm episodes from the feed: (batch, chart, indicator, raised, cleared, si, limit,
    location, nearest pier), the location as the alarm holds it now (an open alarm's follows
    its out-of-control batches)."""
    h = {"Authorization": f"Bearer {token}"}
    feed = httpx.get(
        f"{url}/v1/alarms?bridge_id={bridge_id}&limit=1000", headers=h, timeout=30
    ).json()
    episodes: dict[int, dict[str, Any]] = {}
    for c in feed["changes"]:
        a = c["alarm"]
        now = httpx.get(f"{url}/v1/alarms/{a['id']}", headers=h, timeout=30).json()
        episodes[a["id"]] = {
            **a,
            "location_m": now["location_m"],
            "nearest_pier_m": now["nearest_pier_m"],
        }
    return sorted(
        (
            int(a["labels"]["batch_size"]),
            a["labels"]["chart"],
            a["labels"]["indicator"],
            a["raised_at_sequence"],
            a["cleared_at_sequence"],
            a["si"],
            a["limit"],
            a["location_m"],
            a["nearest_pier_m"],
        )
        for a in episodes.values()
    )


# --- the tests ----------------------------------------------------------------------------


def assert_service_equals_offline(
    url: str, token: str, bridge_id: str, offline: dict[str, Any]
) -> None:
    """The service's S.I. series and alarms equal ``analyze --json``'s, bit for bit."""
    batch_sizes = sorted({s["batch_size"] for s in offline["series"].values()})
    online = _series(url, token, bridge_id, batch_sizes)
    assert set(online) == set(offline["series"])
    for key, s in offline["series"].items():
        assert online[key]["sequence"] == s["sequence"], key
        assert online[key]["si"] == s["si"], key  # bit-identical
        assert online[key]["location_m"] == s["location_m"], key
    expected = sorted(
        (
            a["batch_size"],
            a["chart"],
            a["indicator"],
            a["raised_at_sequence"],
            a["cleared_at_sequence"],
            a["si"],
            a["limit"],
            a["location_m"],
            a["nearest_pier_m"],
        )
        for a in offline["alarms"]
    )
    assert _alarms(url, token, bridge_id) == expected


@pytest.mark.slow
def test_replay_over_http_equals_scourwatch_analyze(
    dataset: tuple[Path, Path], server_factory: Any, tmp_path: Path, database_url: str
) -> None:
    data, _answer = dataset
    server, token = server_factory(database_url)
    stats = replay(data, url=server.url, token=token, concurrency=2, batch_events=20)
    assert stats.stored == 240 and not stats.rejected
    status = _wait_processed(server.url, token, "qc", 240)
    assert status["lost_sequences"] == [] and status["baseline_state"] == "established"

    offline = json.loads(_run("analyze", str(data), "--json", "--quiet"))
    assert_service_equals_offline(server.url, token, "qc", offline)
    assert status["bridge_ends"]["bridge_start_m"] == offline["bridge_start_m"]
    # resumable: a second replay stores nothing new
    again = replay(data, url=server.url, token=token, concurrency=2, batch_events=50)
    assert again.stored == 0 and again.duplicates == 240


def _reference(events: list[dict[str, Any]], manifest: dict[str, Any]) -> dict[str, Any]:
    """An uninterrupted in-process run of the same engine (offline, as ``analyze`` reads)."""
    from service.analysis import analyze_events, geometry_from_manifest
    from service.detection.pipeline import EngineConfig

    config = EngineConfig(
        baseline_events=SMALL_ENGINE["baseline_events"],
        batch_sizes=tuple(SMALL_ENGINE["batch_sizes"]),
        **SMALL_ENGINE["engine_options"],
    )
    result, _ = analyze_events(events, geometry=geometry_from_manifest(manifest), config=config)
    return result


def _register_small(url: str, token: str, manifest: dict[str, Any], bridge_id: str) -> None:
    b = manifest["bridge"]
    r = httpx.put(
        f"{url}/v1/bridges/{bridge_id}",
        json={
            "name": b["name"],
            "length_m": b["length_m"],
            "spans_m": b["spans_m"],
            "pier_positions_m": b["pier_positions_m"],
            **SMALL_ENGINE,
        },
        headers={"Authorization": f"Bearer {token}"},
        timeout=30,
    )
    assert r.status_code in (200, 201), r.text


def _compare(url: str, token: str, bridge_id: str, reference: dict[str, Any]) -> None:
    online = _series(url, token, bridge_id, SMALL_ENGINE["batch_sizes"])
    assert set(online) == set(reference["series"])
    for key, s in reference["series"].items():
        assert online[key]["sequence"] == s["sequence"], key
        assert online[key]["si"] == s["si"], key
    expected = sorted(
        (
            a["batch_size"],
            a["chart"],
            a["indicator"],
            a["raised_at_sequence"],
            a["cleared_at_sequence"],
            a["si"],
            a["limit"],
            a["location_m"],
            a["nearest_pier_m"],
        )
        for a in reference["alarms"]
    )
    assert _alarms(url, token, bridge_id) == expected


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 22, 33])
def test_kill_9_during_replay_loses_and_duplicates_nothing(
    seed: int, dataset: tuple[Path, Path], server_factory: Any, tmp_path: Path
) -> None:
    data, _ = dataset
    manifest = json.loads((data / "manifest.json").read_text())
    events = _events(data)[:100]
    reference = _reference(events, manifest)
    small = tmp_path / "small"
    small.mkdir()
    (small / "manifest.json").write_text(json.dumps(manifest))
    with gzip.open(small / "events.jsonl.gz", "wt") as fh:
        for ev in events:
            fh.write(json.dumps(ev) + "\n")
    db_path = tmp_path / "crash.db"
    db_url = f"sqlite:///{db_path}"
    # a lease far longer than the test: a kill that leaves it held (a pass was running) is
    # survived only because the restarted server sees its holder is gone and takes it
    server, token = server_factory(db_url, lease_s=3600)
    _register_small(server.url, token, manifest, "qc")

    rng = np.random.default_rng(seed)
    done = threading.Event()
    errors: list[BaseException] = []

    def run_replay() -> None:
        try:
            replay(
                small,
                url=server.url,
                token=token,
                concurrency=2,
                batch_events=10,
                retry_for_s=120,
                register=False,
            )
        except BaseException as exc:
            errors.append(exc)
        finally:
            done.set()

    thread = threading.Thread(target=run_replay, daemon=True)
    thread.start()
    kills = held = 0
    deadline = time.monotonic() + 180
    while kills < 3 and time.monotonic() < deadline:
        time.sleep(float(rng.uniform(0.3, 1.5)))
        server.kill9()
        kills += 1
        with sqlite3.connect(db_path) as conn:
            held += conn.execute(
                "SELECT count(*) FROM bridge_processing WHERE lease_owner IS NOT NULL"
            ).fetchone()[0]
        server.start()
    print(f"seed {seed}: {held} of {kills} kills left the processing lease held")
    thread.join(timeout=240)
    assert done.is_set() and not errors, errors
    status = _wait_processed(server.url, token, "qc", len(events))
    assert status["events_stored"] == len(events) and status["lost_sequences"] == []
    _compare(server.url, token, "qc", reference)
    server.kill9()  # and once more at rest, then check the file
    with sqlite3.connect(db_path) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        n_points = conn.execute("SELECT count(*) FROM indicator_points").fetchone()[0]
        dup = conn.execute(
            "SELECT count(*) FROM (SELECT sequence FROM events GROUP BY sequence "
            "HAVING count(*) > 1)"
        ).fetchone()[0]
    assert dup == 0
    assert n_points == sum(len(s["sequence"]) for s in reference["series"].values())


@pytest.mark.slow
@pytest.mark.postgres
def test_eight_clients_two_workers_postgres(
    dataset: tuple[Path, Path], server_factory: Any, postgres_url: str
) -> None:
    data, _ = dataset
    manifest = json.loads((data / "manifest.json").read_text())
    events = _events(data)[:80]
    reference = _reference(events, manifest)
    server, token = server_factory(postgres_url, workers=2)
    _register_small(server.url, token, manifest, "qc")
    results: list[list[int]] = [[] for _ in range(8)]

    def client(k: int) -> None:
        mine = events[k::8] + events[(k + 1) % 8 :: 8][:5]  # plus some of a neighbour's
        with httpx.Client(headers={"Authorization": f"Bearer {token}"}, timeout=60) as c:
            for ev in mine:
                for _attempt in range(20):
                    try:
                        r = c.post(f"{server.url}/v1/bridges/qc/events", json=ev)
                    except httpx.TransportError:
                        time.sleep(0.2)
                        continue
                    if r.status_code < 500:
                        break
                results[k].append(r.status_code)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    codes = [c for r in results for c in r]
    assert set(codes) <= {200, 201}
    assert codes.count(201) == len(events)
    status = _wait_processed(server.url, token, "qc", len(events))
    assert status["events_stored"] == len(events)
    _compare(server.url, token, "qc", reference)
