"""The simulation cache (:mod:`experiments.datasets`) is safe across processes: several processes
asking for the same dataset at the same moment (two xdist workers, a test run beside
``make experiments``) get one valid dataset, simulated once."""

from __future__ import annotations

import gzip
import hashlib
import json
import multiprocessing
import multiprocessing.synchronize
from pathlib import Path
from typing import Any

import pytest

from experiments import datasets as ds
from simulator.scenario import Scenario

#: a few quarter-car crossings of a short bridge: about a second to simulate
SMALL = Scenario(
    model="quarter-car",
    n_events=6,
    seed=7,
    spans_m=(20.0, 20.0),
    approach_m=30.0,
    exit_m=30.0,
    baseline_events=2,
    bridge_id="race",
)
N_PROCESSES = 3


def _request(
    barrier: multiprocessing.synchronize.Barrier, calls: Any, results: Any, k: int
) -> None:
    """One process: count its own simulations (the real simulator, called through), then ask."""
    real = ds._simulate

    def counted(*args: Any, **kwargs: Any) -> Any:
        with calls.get_lock():
            calls.value += 1
        return real(*args, **kwargs)

    ds._simulate = counted  # in this child process only
    barrier.wait(timeout=60)  # every process finds the cache empty at the same moment
    data, answer = ds.dataset(SMALL, label="race", workers=1)
    digest = hashlib.sha256((data / "events.jsonl.gz").read_bytes()).hexdigest()
    results.put((k, str(data), str(answer), digest))


def test_concurrent_requests_give_one_dataset_simulated_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCOURWATCH_SIM_CACHE", str(tmp_path / "cache"))
    ctx = multiprocessing.get_context("fork")
    barrier = ctx.Barrier(N_PROCESSES)
    calls = ctx.Value("i", 0)
    results = ctx.Queue()
    procs = [
        ctx.Process(target=_request, args=(barrier, calls, results, k)) for k in range(N_PROCESSES)
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0] * N_PROCESSES
    got = [results.get(timeout=10) for _ in procs]

    assert calls.value == 1  # the waiters reused the first process's dataset
    assert len({(d, a, digest) for _k, d, a, digest in got}) == 1
    data, answer = Path(got[0][1]), Path(got[0][2])
    with gzip.open(data / "events.jsonl.gz", "rt", encoding="utf-8") as fh:
        events = [json.loads(line) for line in fh]
    assert [ev["sequence"] for ev in events] == list(range(1, SMALL.n_events + 1))
    assert json.loads((data / "manifest.json").read_text())["bridge"]["id"] == "race"
    assert len(json.loads((answer / "answer.json").read_text())["events"]) == SMALL.n_events
    leftovers = [p.name for p in (tmp_path / "cache").rglob("*") if p.name.endswith(".partial")]
    assert leftovers == []
    # and the same bytes as a single process simulating it alone
    monkeypatch.setenv("SCOURWATCH_SIM_CACHE", str(tmp_path / "alone"))
    alone, _ = ds.dataset(SMALL, label="race", workers=1)
    assert (alone / "events.jsonl.gz").read_bytes() == (data / "events.jsonl.gz").read_bytes()
