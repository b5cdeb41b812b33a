"""Service throughput end to end (posted, committed, processed) over loopback, SQLite and
PostgreSQL, and ingest latency at a steady offered load; baselines in the same run: the raw
``Engine.process`` rate on the same events (no HTTP, no database) and a no-op request.

The ``paper-blind-test`` dataset is simulated once and cached under
``SCOURWATCH_BENCH_CACHE`` (default ``/tmp/scourwatch-bench``).
"""

from __future__ import annotations

import gzip
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np

BIN = Path(sys.executable).parent
EXE = str(BIN / "scourwatch")
CACHE = Path(os.environ.get("SCOURWATCH_BENCH_CACHE", "/tmp/scourwatch-bench"))
PG_URL = os.environ.get(
    "SCOURWATCH_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def _dataset() -> Path:
    data = CACHE / "paper-blind-test" / "data"
    if not (data / "events.jsonl.gz").is_file():
        subprocess.run(
            [EXE, "simulate", str(data), "--answer-dir", str(CACHE / "paper-blind-test" / "answer"),
             "--scenario", "paper-blind-test", "--overwrite", "--quiet"],
            check=True,
        )  # fmt: skip
    return data


def _events(data: Path) -> list[dict[str, Any]]:
    with gzip.open(data / "events.jsonl.gz", "rt", encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli(*args: str) -> str:
    return subprocess.run([EXE, *args], check=True, capture_output=True, text=True).stdout.strip()


class _Server:
    def __init__(self, db_url: str, log: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        _cli("db", "upgrade", "--db", db_url)
        self.token = _cli("token", "create", "--role", "admin", "--db", db_url)
        self.proc = subprocess.Popen(
            [EXE, "serve", "--db", db_url, "--port", str(self.port)],
            stdout=log.open("ab"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env={**os.environ, "SCOURWATCH_SWEEP_INTERVAL_S": "0.2"},
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError("server did not start")

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def stop(self) -> None:
        os.killpg(self.proc.pid, signal.SIGINT)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)


def _register(server: _Server, manifest: dict[str, Any], bridge_id: str) -> None:
    b = manifest["bridge"]
    body = {
        "name": b["name"],
        "spans_m": b["spans_m"],
        "pier_positions_m": b["pier_positions_m"],
        "baseline_events": manifest["baseline_events"],
    }
    if b.get("length_m") is not None:
        body["length_m"] = b["length_m"]
    r = httpx.put(f"{server.url}/v1/bridges/{bridge_id}", json=body, headers=server.headers)
    r.raise_for_status()


def _end_to_end(server: _Server, data: Path, n: int) -> float:
    """Seconds from the first POST to ``processed_through_sequence == n`` (bulk replay)."""
    from service.cli_server import replay

    manifest = json.loads((data / "manifest.json").read_text())
    bid = manifest["bridge"]["id"]
    start = time.perf_counter()
    replay(data, url=server.url, token=server.token, concurrency=2, batch_events=25)
    _wait_processed(server, bid, n)
    return time.perf_counter() - start


def _wait_processed(server: _Server, bid: str, n: int) -> None:
    while True:
        s = httpx.get(f"{server.url}/v1/bridges/{bid}", headers=server.headers).json()
        if s["processed_through_sequence"] >= n:
            return
        time.sleep(0.05)


def _steady_latency(
    server: _Server,
    events: list[dict[str, Any]],
    manifest: dict[str, Any],
    rate_per_s: float,
    *,
    before: int,
) -> list[float]:
    """Latency of single-event POSTs while the bridge is monitored: the first ``before``
    events (the baseline and past it) are posted in bulk and processed first, so the one-off
    calibration is over; then the rest offered at ``rate_per_s`` (open loop)."""
    bid = "steady-" + uuid.uuid4().hex[:6]
    _register(server, manifest, bid)
    with httpx.Client(timeout=120) as client:
        for i in range(0, before, 25):
            chunk = [{**ev, "event_id": f"{bid}-{ev['sequence']}"} for ev in events[i : i + 25]]
            r = client.post(
                f"{server.url}/v1/bridges/{bid}/events:bulk", json=chunk, headers=server.headers
            )
            r.raise_for_status()
    _wait_processed(server, bid, before)
    return _latency(server, events[before:], manifest, rate_per_s, bid=bid)


def _latency(
    server: _Server,
    events: list[dict[str, Any]],
    manifest: dict[str, Any],
    rate_per_s: float,
    *,
    bid: str | None = None,
) -> list[float]:
    """Per-request latency of single-event POSTs offered at ``rate_per_s`` (open loop), to a
    new bridge unless ``bid`` names a registered one."""
    if bid is None:
        bid = "latency-" + uuid.uuid4().hex[:6]
        _register(server, manifest, bid)
    lat: list[float] = []
    lock = threading.Lock()

    def post(client: httpx.Client, ev: dict[str, Any]) -> None:
        body = json.dumps({**ev, "event_id": f"{bid}-{ev['sequence']}"}).encode()
        t0 = time.perf_counter()
        r = client.post(
            f"{server.url}/v1/bridges/{bid}/events",
            content=body,
            headers={**server.headers, "Content-Type": "application/json"},
        )
        dt = time.perf_counter() - t0
        r.raise_for_status()
        with lock:
            lat.append(dt)

    with httpx.Client(timeout=60, limits=httpx.Limits(max_connections=16)) as client:
        threads = []
        t_start = time.perf_counter()
        for i, ev in enumerate(events):
            target = t_start + i / rate_per_s
            time.sleep(max(0.0, target - time.perf_counter()))
            t = threading.Thread(target=post, args=(client, ev))
            t.start()
            threads.append(t)
        for t in threads:
            t.join()
    return lat


def _noop(server: _Server, n: int = 200) -> list[float]:
    out = []
    with httpx.Client(timeout=10) as c:
        for _ in range(n):
            t0 = time.perf_counter()
            c.get(f"{server.url}/healthz")
            out.append(time.perf_counter() - t0)
    return out


def _engine_rate(events: list[dict[str, Any]], manifest: dict[str, Any]) -> float:
    """Raw Engine.process rate over the same events (float32-rounded, as stored). [1/s]"""
    from service.analysis import geometry_from_manifest
    from service.detection.pipeline import Engine, EngineConfig, EventInput

    inputs = [
        EventInput(
            sequence=e["sequence"],
            sample_rate_hz=e["sample_rate_hz"],
            speed_m_s=e["speed_m_s"],
            accel_m_s2=np.asarray(e["accel_m_s2"], dtype=np.float32).astype(np.float64),
        )
        for e in events
    ]
    engine = Engine(
        geometry_from_manifest(manifest),
        EngineConfig(baseline_events=int(manifest["baseline_events"])),
    )
    t0 = time.perf_counter()
    for i in inputs:
        engine.process(i)
    return len(inputs) / (time.perf_counter() - t0)


def _pg_database() -> tuple[str, str]:
    import psycopg

    name = f"sw_bench_{uuid.uuid4().hex[:8]}"
    dsn = "postgresql://" + PG_URL.split("://", 1)[1]
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return PG_URL.rsplit("/", 1)[0] + "/" + name, name


def _pg_drop(name: str) -> None:
    import psycopg

    dsn = "postgresql://" + PG_URL.split("://", 1)[1]
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _ms(values: list[float], q: float) -> float:
    return float(np.quantile(np.asarray(values), q) * 1000.0)


def run() -> str:
    """The Markdown section."""
    data = _dataset()
    events = _events(data)
    manifest = json.loads((data / "manifest.json").read_text())
    n = len(events)
    engine_rates = [_engine_rate(events, manifest) for _ in range(3)]
    rows = []
    lat_rows = []
    tmp = Path(tempfile.mkdtemp(prefix="sw-bench-"))
    rate = 50.0
    n_lat = 300
    steady_rate_per_s = 20.0
    steady_before = 250
    n_steady = 300
    for label in ("SQLite", "PostgreSQL"):
        pg_name = None
        if label == "SQLite":
            url = f"sqlite:///{tmp / 'bench.db'}"
        else:
            try:
                url, pg_name = _pg_database()
            except Exception as exc:
                rows.append(f"| {label} | not measured ({type(exc).__name__}) | | |")
                continue
        server = _Server(url, tmp / f"{label}.log")
        try:
            seconds = _end_to_end(server, data, n)
            lat = _latency(server, events[:n_lat], manifest, rate)
            steady = _steady_latency(
                server, events[: steady_before + n_steady], manifest, steady_rate_per_s,
                before=steady_before,
            )  # fmt: skip
            noop = _noop(server)
        finally:
            server.stop()
            if pg_name:
                _pg_drop(pg_name)
        rows.append(f"| {label} | {n / seconds:.0f} | {seconds:.1f} | {n} |")
        lat_rows.append(
            f"| {label} | {_ms(lat, 0.5):.1f} | {_ms(lat, 0.99):.1f} | {_ms(steady, 0.5):.1f} "
            f"| {_ms(steady, 0.99):.1f} | {_ms(noop, 0.5):.2f} |"
        )
    return "\n".join(
        [
            "## Service: end-to-end throughput and ingest latency",
            "",
            f"`paper-blind-test` ({n} events, baseline {manifest['baseline_events']}), replayed "
            "over loopback with `replay()` (bulk of 25, 2 requests in flight) into one "
            "`scourwatch serve` worker; timed from the first POST until the service reports "
            "`processed_through_sequence` = N (stored, committed and processed, including the "
            "one-off baseline calibration). One run per database.",
            "",
            "| database | events/s end to end | seconds | events |",
            "| --- | ---: | ---: | ---: |",
            *rows,
            "",
            f"Baseline, same run: raw `Engine.process` on the same events (no HTTP, no "
            f"database), median of 3: **{statistics.median(engine_rates):.0f} events/s** "
            f"(runs: {', '.join(f'{r:.0f}' for r in engine_rates)}).",
            "",
            f"Ingest latency of single-event POSTs (≈{len(json.dumps(events[0])) // 1024} KiB "
            "each), open loop, while the service processes them. *Across the calibration*: "
            f"events 1–{n_lat} of a new bridge offered at {rate:g} events/s, so the baseline "
            f"completes (the one-off calibration, seconds of CPU) while requests arrive. "
            f"*Monitoring*: events {steady_before + 1}–{steady_before + n_steady} of another "
            f"bridge at {steady_rate_per_s:g} events/s, after its first {steady_before} were "
            "posted in bulk and processed. Baseline: `GET /healthz` (no-op) median.",
            "",
            "| database | across the calibration: p50 [ms] | p99 [ms] | monitoring: p50 [ms] "
            "| p99 [ms] | no-op p50 [ms] |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
            *lat_rows,
            "",
        ]
    )


if __name__ == "__main__":  # pragma: no cover
    print(run())
