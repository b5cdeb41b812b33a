"""Cached simulated datasets for the tests and the experiments.

Simulating costs time (the carriage model 0.1–0.18 CPU s per event, BENCHMARKS.md; everything
`make experiments` needs, about 17,000 events, took about 20 min on 2 cores), so datasets are
written once into a cache directory (``SCOURWATCH_SIM_CACHE``, default
``/tmp/scourwatch-sim-cache``) keyed by the scenario, and scenarios that share a seed share
their healthy events: the simulator draws the line and each event's vehicle from the seed and
the sequence only, so event k of two scenarios with the same seed is identical as long as
neither bridge is scoured at k. ``reuse`` copies those events instead of simulating them again;
the first reused event is re-simulated and compared byte for byte, so a wrong reuse fails.

The cache is safe across processes (``pytest -n 2``, a test run beside ``make experiments``): a
dataset is simulated under an exclusive lock on ``<cache>/<label>-<key>.lock``, a process that
waited for the lock reuses what the first wrote, and every file is written under a unique
temporary name and moved into place with ``os.replace`` (``events.jsonl.gz`` last, so a
dataset is complete once that file exists).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import gzip
import hashlib
import io
import json
import multiprocessing
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from simulator.dataset import EventSimulator, answer_key, line_setup, manifest
from simulator.scenario import Scenario

_SIM: dict[str, EventSimulator] = {}


def cache_root() -> Path:
    return Path(os.environ.get("SCOURWATCH_SIM_CACHE", "/tmp/scourwatch-sim-cache"))


#: Scenario fields left out of the cache key: performance options of the simulator that were
#: added after these datasets were simulated (commit 5e4c905, "opt-in" condensation).
_KEY_EXCLUDED = ("condense_idle_track",)


def scenario_key(sc: Scenario) -> str:
    fields = {k: v for k, v in sc.to_dict().items() if k not in _KEY_EXCLUDED}
    text = json.dumps(fields, sort_keys=True, default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


@contextlib.contextmanager
def cache_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on the file ``path`` (created if need be) across processes.

    The lock file is never removed: removing it would let a late waiter lock a file that a new
    process no longer sees.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def temporary_name(path: Path) -> Path:
    """A name next to ``path`` that no other process or call uses (for ``os.replace``)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:12]}.partial")


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = temporary_name(path)
    tmp.write_text(text)
    os.replace(tmp, path)


def _complete(out: Path, ans: Path) -> bool:
    return (out / "events.jsonl.gz").is_file() and (ans / "answer.json").is_file()


def _init(sc: Scenario) -> None:
    _SIM["sim"] = EventSimulator(sc)


def _work(seq: int) -> tuple[str, dict[str, Any]]:
    event, truth = _SIM["sim"].simulate(seq)
    return json.dumps(event, separators=(",", ":")), truth


def _simulate(
    sc: Scenario, sequences: list[int], workers: int
) -> Iterator[tuple[str, dict[str, Any]]]:
    if not sequences:
        return
    if workers <= 1:
        _init(sc)
        for s in sequences:
            yield _work(s)
        return
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(workers, initializer=_init, initargs=(sc,)) as pool:
        yield from pool.imap(_work, sequences, chunksize=1)


def _read_lines(dataset_dir: Path) -> Iterator[str]:
    with gzip.open(dataset_dir / "events.jsonl.gz", "rt", encoding="utf-8") as fh:
        for line in fh:
            yield line.rstrip("\n")


def dataset(
    sc: Scenario,
    *,
    label: str,
    reuse: tuple[Path, int] | None = None,
    workers: int | None = None,
) -> tuple[Path, Path]:
    """``(dataset_dir, answer_dir)`` of ``sc``, simulated on first use.

    Parameters
    ----------
    reuse : (dataset_dir, last_sequence), optional
        Copy events 1 … last_sequence from that dataset (same seed, both healthy there).
    """
    root = cache_root() / f"{label}-{scenario_key(sc)}"
    out, ans = root / "data", root / "answer"
    if _complete(out, ans):
        return out, ans
    with cache_lock(root.with_name(root.name + ".lock")):
        if not _complete(out, ans):  # else another process simulated it while this one waited
            _simulate_into(sc, out, ans, label=label, reuse=reuse, workers=workers)
    return out, ans


def _simulate_into(
    sc: Scenario,
    out: Path,
    ans: Path,
    *,
    label: str,
    reuse: tuple[Path, int] | None,
    workers: int | None,
) -> None:
    """Simulate ``sc`` into ``out`` and ``ans`` (the caller holds the dataset's lock)."""
    out.mkdir(parents=True, exist_ok=True)
    ans.mkdir(parents=True, exist_ok=True)
    n_workers = (os.cpu_count() or 1) if workers is None else workers
    truths: list[dict[str, Any]] = []
    lines: list[str] = []
    start = 1
    if reuse is not None:
        src, last = reuse
        src_truths = json.loads((src.parent / "answer" / "answer.json").read_text())["events"]
        for i, line in enumerate(_read_lines(src), start=1):
            if i > last:
                break
            lines.append(line)
            truths.append(src_truths[i - 1])
        check, _ = next(_simulate(sc, [1], 1))
        if check != lines[0]:
            raise RuntimeError(f"cannot reuse {src}: event 1 differs for {label}")
        start = last + 1
    for line, truth in _simulate(sc, list(range(start, sc.n_events + 1)), n_workers):
        lines.append(line)
        truths.append(truth)
    tmp = temporary_name(out / "events.jsonl.gz")
    with open(tmp, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
        text = io.TextIOWrapper(gz, encoding="utf-8", newline="\n")
        for line in lines:
            text.write(line + "\n")
        text.flush()
        text.detach()
    _write_text_atomic(out / "manifest.json", json.dumps(manifest(sc), indent=2) + "\n")
    _write_text_atomic(
        ans / "answer.json", json.dumps(answer_key(sc, line_setup(sc), truths), indent=1) + "\n"
    )
    os.replace(tmp, out / "events.jsonl.gz")


# ---------------------------------------------------------------------------- the scenarios
def blind_test() -> Scenario:
    from simulator.scenario import paper_blind_test

    return paper_blind_test()


def blind_head() -> Scenario:
    """The blind test's first 1000 events (onset 906): identical events, 57 % of the cost."""
    return dataclasses.replace(blind_test(), n_events=1000)


def blind_variant() -> Scenario:
    """20 % at the 80 m pier from event 906, 1100 events (same seed as the blind test)."""
    return dataclasses.replace(blind_test(), n_events=1100, severity=0.20, scour_pier_m=80.0)


def healthy_run() -> Scenario:
    """The blind test's line and vehicles, never scoured: 1755 events (1555 after the baseline)."""
    return dataclasses.replace(blind_test(), onset_sequence=None, scour_pier_m=None, severity=0.0)


def grid_scenario(pier_m: float, severity: float) -> Scenario:
    """§5.3: 200 healthy events then 200 scoured (same seed as the blind test)."""
    return dataclasses.replace(
        blind_test(), n_events=400, onset_sequence=201, scour_pier_m=pier_m, severity=severity
    )


def is_cached(sc: Scenario, *, label: str) -> bool:
    """Whether the dataset of ``sc`` is already in the cache."""
    root = cache_root() / f"{label}-{scenario_key(sc)}"
    return _complete(root / "data", root / "answer")


def grid_cached(pier_m: float, severity: float) -> bool:
    return is_cached(grid_scenario(pier_m, severity), label=f"grid-{pier_m:g}-{severity:g}")


def blind_dataset() -> tuple[Path, Path]:
    return dataset(blind_test(), label="blind")


def blind_source() -> tuple[Path, Path]:
    """The full blind test when it is cached, else its first 1000 events (simulated if need be).

    Either holds events 1 … 1000 of the blind test, which the variant and the healthy run share
    up to event 905.
    """
    if is_cached(blind_test(), label="blind"):
        return blind_dataset()
    return dataset(blind_head(), label="blind-head")


def variant_dataset() -> tuple[Path, Path]:
    blind, _ = blind_source()
    return dataset(blind_variant(), label="variant20-80", reuse=(blind, 905))


def healthy_dataset() -> tuple[Path, Path]:
    blind, _ = blind_source()
    return dataset(healthy_run(), label="healthy", reuse=(blind, 905))


def grid_dataset(pier_m: float, severity: float) -> tuple[Path, Path]:
    blind, _ = blind_source()
    return dataset(
        grid_scenario(pier_m, severity), label=f"grid-{pier_m:g}-{severity:g}", reuse=(blind, 200)
    )


#: §5.3 grids on other healthy lines (experiments/lines.py): another rail profile and approach
#: each. Seed 2 (a development line) was the first, run after the location rule's variants had
#: been tried on the blind test's grid; seeds 25 and 26 (the first two of the second held-out
#: lines) were added once the rule was fixed, to measure it on cases nothing was chosen on.
SECOND_GRID_SEED = 2
HELD_OUT_GRID_SEEDS = (25, 26)
LINE_GRID_SEEDS = (SECOND_GRID_SEED, *HELD_OUT_GRID_SEEDS)


def line_grid_scenario(seed: int, pier_m: float, severity: float) -> Scenario:
    """§5.3 on the line of ``seed``: its 200 healthy events, then 200 scoured."""
    return dataclasses.replace(grid_scenario(pier_m, severity), seed=seed)


def _line_grid_label(seed: int, pier_m: float, severity: float) -> str:
    return f"grid{seed}-{pier_m:g}-{severity:g}"


def line_grid_cached(seed: int, pier_m: float, severity: float) -> bool:
    return is_cached(
        line_grid_scenario(seed, pier_m, severity), label=_line_grid_label(seed, pier_m, severity)
    )


def line_grid_dataset(seed: int, pier_m: float, severity: float) -> tuple[Path, Path]:
    from experiments.lines import line_dataset

    base, _ = line_dataset(seed)
    return dataset(
        line_grid_scenario(seed, pier_m, severity),
        label=_line_grid_label(seed, pier_m, severity),
        reuse=(base, 200),
    )


PIERS_M = (20.0, 40.0, 60.0, 80.0, 100.0)
SEVERITIES = (0.075, 0.15, 0.225, 0.30)


def main() -> None:
    """Simulate everything the experiments need (in order of importance)."""
    blind_dataset()
    print("blind done", flush=True)
    variant_dataset()
    print("variant done", flush=True)
    healthy_dataset()
    print("healthy done", flush=True)
    for sev in (0.30, 0.15, 0.075, 0.225):
        for p in PIERS_M:
            grid_dataset(p, sev)
            print("grid", p, sev, flush=True)
    for seed in LINE_GRID_SEEDS:
        for sev in SEVERITIES:
            for p in PIERS_M:
                line_grid_dataset(seed, p, sev)
                print("grid on line", seed, p, sev, flush=True)


if __name__ == "__main__":
    main()
