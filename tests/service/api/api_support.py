"""Helpers shared by the HTTP API tests: a bridge definition, synthetic but valid wire
events and a small client wrapper. A module of its own (not conftest) so that tests can import
it by a unique name."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np
from fastapi import FastAPI
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import text

from storage.db import Database

BRIDGE = {
    "name": "Six-span viaduct",
    "spans_m": [20.0] * 6,
    "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0],
    "baseline_events": 10,
    "batch_sizes": [5, 10],
    # a cheaper bootstrap calibration keeps the tests fast (the engine's defaults: 1000 × 3)
    "engine_options": {"calibration_stream_events": 200, "calibration_replicates": 1},
}

#: an answer key as the simulator writes it (docs/wire-format.md), with one event
ANSWER: dict[str, Any] = {
    "format": "scour-events-answer/1", "seed": 1, "model": "quarter-car", "with_track": True,
    "onset_sequence": 25, "pier_position_m": 40.0, "severity": 0.3, "bridge_start_m": 60.0,
    "bridge_length_m": 120.0, "approach_m": 60.0, "exit_m": 60.0, "noise_level": 0.02,
    "sample_rate_hz": 400.0, "scenario": {"n_events": 30},
    # the truth about each of the 30 events, scoured from the onset on (as the simulator writes it)
    "events": [{"sequence": i, "speed_m_s": 30.0, "body_mass_kg": 32100.0,
                "body_inertia_kg_m2": None, "trigger_offset_s": 0.0, "scoured": i >= 25}
               for i in range(1, 31)],
}  # fmt: skip


def make_event(
    sequence: int,
    *,
    seed: int = 0,
    scour: float = 0.0,
    speed_m_s: float = 30.0,
    sample_rate_hz: float = 400.0,
    bridge_id: str = "b1",
) -> dict[str, Any]:
    """A valid wire event: noise plus a 3.7 Hz bridge response over the bridge (60–180 m),
    and, for ``scour`` > 0, an extra 6.5 Hz component over 70–90 m. [m/s²]"""
    rng = np.random.default_rng([seed, sequence])
    n = int(240.0 / speed_m_s * sample_rate_hz)
    t = np.arange(n) / sample_rate_hz
    x_m = speed_m_s * t
    on = (x_m > 60.0) & (x_m < 180.0)
    accel = 0.05 * rng.standard_normal(n) + 0.2 * np.sin(2 * np.pi * 3.7 * t) * on
    if scour:
        accel += scour * np.sin(2 * np.pi * 6.5 * t) * ((x_m > 130.0) & (x_m < 150.0))
    return {
        "event_id": f"{bridge_id}-{sequence:06d}",
        "sequence": sequence,
        "recorded_at": f"2026-01-01T{6 + sequence // 3600:02d}:{sequence // 60 % 60:02d}:"
        f"{sequence % 60:02d}Z",
        "sample_rate_hz": sample_rate_hz,
        "speed_m_s": speed_m_s,
        "accel_m_s2": [float(a) for a in accel],
    }


@dataclass
class Api:
    """An app under test with a client and a token per role."""

    app: FastAPI
    client: httpx.AsyncClient
    tokens: dict[str, str]

    @property
    def db(self) -> Database:
        db: Database = self.app.state.db
        return db

    def auth(self, role: str = "admin") -> dict[str, str]:
        """The Authorization header of a role."""
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    async def post_events(self, bridge_id: str, sequences: range) -> None:
        """Post the synthetic events of ``sequences`` in one bulk request; all must be stored."""
        events = [make_event(i, bridge_id=bridge_id) for i in sequences]
        r = await self.client.post(
            f"/v1/bridges/{bridge_id}/events:bulk", json=events, headers=self.auth("ingest")
        )
        assert r.status_code == 200 and r.json()["stored"] == len(events), r.text

    async def status(self, bridge_id: str) -> dict[str, Any]:
        """The bridge's status document (``GET /v1/bridges/{id}``)."""
        r = await self.client.get(f"/v1/bridges/{bridge_id}", headers=self.auth("read"))
        assert r.status_code == 200, r.text
        doc: dict[str, Any] = r.json()
        return doc

    def process(self, bridge_id: str = "b1") -> Any:
        """Run the processor synchronously (background processing is off in these tests)."""
        return self.app.state.processor.process_bridge(bridge_id)

    def stored_state(self) -> list[Any]:
        """Everything stored that a bad request must not change."""
        tables = (
            "bridges",
            "bridge_processing",
            "events",
            "lost_sequences",
            "excluded_events",
            "indicator_points",
            "alarms",
            "alarm_changes",
            "baselines",
        )
        out: list[Any] = []
        with self.db.read() as session:
            for table in tables:
                rows = session.execute(text(f"SELECT * FROM {table} ORDER BY 1")).all()
                out.append([tuple(r) for r in rows])
        return out


def wait_ready(url: str, *, timeout_s: float = 30.0) -> None:
    """Wait until a ``scourwatch serve`` at ``url`` answers ``/readyz`` with 200 (an
    AssertionError when it has not within ``timeout_s``)."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, f"{url} was not ready within {timeout_s:g} s"
        time.sleep(0.1)


#: the ``scourwatch`` command of this interpreter's environment
EXE = str(Path(sys.executable).parent / "scourwatch")


def start_serve(
    db: str,
    *,
    settings: Mapping[str, str] | None = None,
    inherit_settings: bool = False,
    log: IO[bytes] | None = None,
) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``scourwatch serve --db DB`` on a free port of 127.0.0.1 in a session of its own
    (so that a test can signal its process group) and wait until it is ready; its process and
    base URL. The ``SCOURWATCH_*`` environment of the tests is dropped unless
    ``inherit_settings``; ``settings`` adds variables; ``log`` takes stdout and stderr (else
    discarded). The caller stops the process."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ)
    if not inherit_settings:
        env = {k: v for k, v in env.items() if not k.startswith("SCOURWATCH_")}
    proc = subprocess.Popen(
        [EXE, "serve", "--db", db, "--port", str(port)],
        stdout=subprocess.DEVNULL if log is None else log,
        stderr=subprocess.DEVNULL if log is None else subprocess.STDOUT,
        env={**env, **(settings or {})},
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url)
    except BaseException:
        proc.kill()
        proc.wait(timeout=30)
        raise
    return proc, url


#: ``/metrics`` samples: (name, sorted labels) -> value
Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


async def scrape(api: Api) -> Samples:
    """Every sample ``GET /metrics`` answers."""
    r = await api.client.get("/metrics", headers=api.auth("read"))
    assert r.status_code == 200, r.text
    out: Samples = {}
    for family in text_string_to_metric_families(r.text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def value(samples: Samples, name: str, **labels: str) -> float:
    """One sample; a missing counter child counts as 0."""
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def total(samples: Samples, name: str) -> float:
    """The sum of a metric's samples over its labels."""
    return sum(v for (n, _), v in samples.items() if n == name)
