"""Helpers of the dashboard tests: a small simulated dataset, a real uvicorn on 127.0.0.1
(random port) over SQLite filled by ``replay``, tokens per role.

Not a conftest: the service's API tests import their own ``conftest`` by name, so this module
has a unique name and the test modules build their fixtures from these functions."""

from __future__ import annotations

import gzip
import json
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import uvicorn

from service.app import create_app
from service.auth import new_token
from service.cli_server import replay
from service.config import Settings
from simulator.dataset import write_dataset
from simulator.scenario import Scenario
from storage import migrate, repository
from storage.db import open_database

#: 240 quarter-car crossings, 100 healthy baseline events, 60 % stiffness loss at the 40 m pier
#: from event 141: the S.I. crosses its limit within a few batches (an alarm near event 156)
SCENARIO = Scenario(
    model="quarter-car",
    n_events=240,
    seed=3,
    onset_sequence=141,
    scour_pier_m=40.0,
    severity=0.6,
    baseline_events=100,
    bridge_id="dash-test",
    bridge_name="Six-span test viaduct",
)
#: the events replayed before the page is first looked at: all healthy (the scour begins at
#: SCENARIO.onset_sequence), so no alarm yet; the rest then raise one live (engine 1.2 alarms
#: at event 148 on these data)
FIRST_PART = 140
BRIDGE_SETTINGS = {"batch_sizes": [25, 10], "target_arl_trains": 200.0}
ARTIFACTS = Path(__file__).resolve().parents[3] / "test-artifacts" / "dashboard"


def _write_part(src: Path, dst: Path, events: list[dict[str, Any]]) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "manifest.json").write_text((src / "manifest.json").read_text())
    with open(dst / "events.jsonl", "w", encoding="utf-8") as f:
        for e in events:
            f.write(json.dumps(e, separators=(",", ":")) + "\n")
    return dst


@dataclass(frozen=True)
class Dataset:
    """The simulated dataset: whole, the part replayed first, the part posted live."""

    full: Path
    answer: Path
    part1: Path
    part2: Path


def make_dataset(root: Path) -> Dataset:
    """The small scoured dataset (≈ 15 s on 2 cores)."""
    full, answer = root / "full", root / "answer"
    write_dataset(SCENARIO, full, answer, workers=2)
    with gzip.open(full / "events.jsonl.gz", "rt", encoding="utf-8") as f:
        events = [json.loads(line) for line in f if line.strip()]
    return Dataset(
        full=full,
        answer=answer,
        part1=_write_part(full, root / "part1", events[:FIRST_PART]),
        part2=_write_part(full, root / "part2", events[FIRST_PART:]),
    )


@dataclass
class LiveService:
    """A running service: its base URL, tokens per role and helpers."""

    url: str
    tokens: dict[str, str]
    bridge_id: str
    dataset: Dataset

    def client(self, role: str = "admin") -> httpx.Client:
        """An HTTP client with the role's bearer token."""
        return httpx.Client(
            base_url=self.url,
            headers={"Authorization": f"Bearer {self.tokens[role]}"},
            timeout=60.0,
        )

    def replay(self, part: Path) -> None:
        """Post a dataset (from sequence 1) with the service's own replay (bulk, ingest token)."""
        stats = replay(
            part, url=self.url, token=self.tokens["ingest"], register=False, batch_events=25
        )
        assert not stats.rejected, stats.rejected

    def post_live(self, part: Path, *, batch_events: int = 10) -> None:
        """Post the events of ``part`` as a live feed would, a few at a time (bulk)."""
        with open(part / "events.jsonl", encoding="utf-8") as f:
            events = [json.loads(line) for line in f if line.strip()]
        self.post_events(self.bridge_id, events, batch_events=batch_events)

    def post_events(
        self, bridge_id: str, events: list[dict[str, Any]], *, batch_events: int = 10
    ) -> None:
        """Post ``events`` to a bridge a few at a time (bulk), none refused."""
        with self.client("ingest") as c:
            for i in range(0, len(events), batch_events):
                r = c.post(
                    f"/v1/bridges/{bridge_id}/events:bulk", json=events[i : i + batch_events]
                )
                assert r.status_code == 200, r.text
                assert r.json()["rejected"] == 0, r.text

    def wait_processed(
        self, sequence: int, *, timeout_s: float = 120.0, bridge_id: str | None = None
    ) -> dict[str, Any]:
        """Wait until the bridge (this one by default) has processed through ``sequence``."""
        deadline = time.monotonic() + timeout_s
        with self.client("read") as c:
            while True:
                doc: dict[str, Any] = c.get(f"/v1/bridges/{bridge_id or self.bridge_id}").json()
                if doc["processed_through_sequence"] >= sequence:
                    return doc
                if time.monotonic() > deadline:
                    raise AssertionError(f"not processed through {sequence} in time: {doc}")
                time.sleep(0.2)


def registration(manifest: dict[str, Any], **settings: Any) -> dict[str, Any]:
    """The ``PUT /v1/bridges/{id}`` body of a dataset's bridge, with engine ``settings``."""
    bridge = manifest["bridge"]
    return {
        "name": bridge["name"],
        "length_m": bridge["length_m"],
        "spans_m": bridge["spans_m"],
        "pier_positions_m": bridge["pier_positions_m"],
        "baseline_events": manifest["baseline_events"],
        **settings,
    }


def _serve(app: Any) -> tuple[uvicorn.Server, threading.Thread, str]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(app, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.05)
    return server, thread, url


@contextmanager
def bare_service(
    dashboard_dataset: Dataset, db_dir: Path, *, gap_timeout_s: float = 600.0
) -> Iterator[LiveService]:
    """uvicorn on 127.0.0.1 over SQLite with a token per role and no bridge registered."""
    db_path = db_dir / "scourwatch.db"
    url = f"sqlite:///{db_path}"
    migrate.ensure_current(url, auto_upgrade=True)
    tokens = {role: new_token() for role in ("ingest", "read", "admin")}
    db = open_database(url)
    with db.write() as session:
        for role, token in tokens.items():
            repository.add_token(session=session, token=token, role=role, name=f"test-{role}")
    db.dispose()
    settings = Settings(database_url=url, sweep_interval_s=0.2, gap_timeout_s=gap_timeout_s)
    server, thread, base = _serve(create_app(settings))
    manifest = json.loads((dashboard_dataset.full / "manifest.json").read_text())
    service = LiveService(
        url=base, tokens=tokens, bridge_id=str(manifest["bridge"]["id"]), dataset=dashboard_dataset
    )
    try:
        yield service
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def dataset_events(part: Path, bridge_id: str) -> list[dict[str, Any]]:
    """The events of a dataset part with event ids of their own for another bridge."""
    with open(part / "events.jsonl", encoding="utf-8") as f:
        events = [json.loads(line) for line in f if line.strip()]
    for e in events:
        e["event_id"] = f"{bridge_id}-{e['sequence']:06d}"
    return events


@contextmanager
def live_service(dashboard_dataset: Dataset, db_dir: Path) -> Iterator[LiveService]:
    """uvicorn on 127.0.0.1 over SQLite with the bridge registered and the first part replayed."""
    manifest = json.loads((dashboard_dataset.full / "manifest.json").read_text())
    with bare_service(dashboard_dataset, db_dir) as service:
        with service.client("admin") as c:
            r = c.put(
                f"/v1/bridges/{service.bridge_id}", json=registration(manifest, **BRIDGE_SETTINGS)
            )
            assert r.status_code in (200, 201), r.text
        service.replay(dashboard_dataset.part1)
        service.wait_processed(FIRST_PART)
        yield service
