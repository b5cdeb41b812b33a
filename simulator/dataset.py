"""The imperative shell of the simulator: simulate every event of a scenario and write the dataset.

Seeding: ``SeedSequence(seed).spawn(2)`` gives a *line* seed (approach and exit lengths, then the
rail profile, shared by every crossing) and an *events* seed whose ``spawn(n_events)`` children
seed event 1, 2, ... (vehicle draw, trigger jitter, noise, in that order). Results therefore do not
depend on the number of workers, and the healthy events do not depend on the scour settings.

Output (``scour-events/1``, see ``docs/wire-format.md``): ``OUT_DIR/manifest.json`` and
``OUT_DIR/events.jsonl.gz``; the answer key ``ANSWER_DIR/answer.json`` (contract 2) is written
only to the answer directory, which may not be the dataset directory or inside it.
"""

from __future__ import annotations

import datetime as dt
import gzip
import io
import itertools
import json
import multiprocessing
import os
import signal
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simulator.bridge import foundation_stiffnesses
from simulator.errors import ScenarioError, WorkerDiedError
from simulator.integrate import Integrator, prepare, simulate_crossing
from simulator.interaction import build_structure
from simulator.noise import add_noise
from simulator.population import (
    CarriagePopulation,
    QuarterCarPopulation,
    VehicleDraw,
    draw_carriage,
    draw_quarter_car,
)
from simulator.profile import Profile, generate_profile
from simulator.scenario import Scenario
from simulator.track import TrackParams
from simulator.vehicle import CarriageParams, QuarterCarParams, VehicleModel, carriage, quarter_car

FORMAT = "scour-events/1"
ANSWER_FORMAT = "scour-events-answer/1"
TRACK_MARGIN_M = 15.0
MAX_SPEED_M_S = 50.0
#: the least recorded approach before the bridge, a late trigger included: room for the vehicle
#: to settle on the track (as ``Scenario`` asks of ``approach_m``) [m]
MIN_SETTLE_M = 10.0
#: events a pool worker may simulate ahead of the consumer (memory stays bounded)
LOOKAHEAD_PER_WORKER = 2
#: most worker processes per core: each holds its own prepared structures, so more than one per
#: core only costs memory (``--workers 1000`` would fork a thousand simulators)
MAX_WORKERS_PER_CORE = 4
#: the files of a dataset directory (``events.jsonl`` is the uncompressed variant the readers
#: also accept) and of an answer directory
DATASET_FILES = ("manifest.json", "events.jsonl.gz", "events.jsonl")
ANSWER_FILES = ("answer.json",)


@dataclass(frozen=True)
class LineSetup:
    """Dataset-level quantities derived from the seed (the analyst knows none of them).

    Attributes
    ----------
    approach_m, exit_m : recorded lengths before / after the bridge [m]
    profile : the rail profile of the line
    track_start_m, track_end_m : extent of the modelled track (bridge start at 0) [m]
    """

    approach_m: float
    exit_m: float
    profile: Profile
    track_start_m: float
    track_end_m: float


def _seed_sequences(sc: Scenario) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    line, events = np.random.SeedSequence(sc.seed).spawn(2)
    return line, events


def _vehicle_extent(sc: Scenario) -> tuple[float, float]:
    veh = _vehicle(sc, VehicleDraw(speed_m_s=1.0, body_mass_kg=1.0, body_inertia_kg_m2=1.0))
    return veh.length_behind_m, veh.length_ahead_m


def line_setup(sc: Scenario) -> LineSetup:
    """Approach and exit lengths and the rail profile of the dataset (seeded)."""
    line_ss, _ = _seed_sequences(sc)
    rng = np.random.default_rng(line_ss)
    approach = float(rng.uniform(*sc.approach_range_m))
    exit_ = float(rng.uniform(*sc.exit_range_m))
    profile = generate_profile(rng=rng)
    if sc.approach_m is not None:
        approach = float(sc.approach_m)
    if sc.exit_m is not None:
        exit_ = float(sc.exit_m)
    behind, ahead = _vehicle_extent(sc)
    jitter_m = MAX_SPEED_M_S * sc.trigger_jitter_s
    start_unjittered = -approach - behind - TRACK_MARGIN_M
    start = start_unjittered - jitter_m
    end = sc.bridge_length_m + exit_ + ahead + TRACK_MARGIN_M
    if start < profile.x0_m:
        raise ScenarioError(
            # not start + jitter_m: a jitter of 1e307 s is an infinite jitter_m, and inf - inf
            # blamed the approach
            "trigger_jitter_s" if start_unjittered >= profile.x0_m else "approach_m",
            f"the approach ({approach:g} m, plus {jitter_m:g} m of trigger jitter, the vehicle "
            f"and a {TRACK_MARGIN_M:g} m margin) starts {_metres(-start)} m before the bridge, "
            f"beyond the rail profile ({-profile.x0_m:g} m before it)",
        )
    settle_m = approach - jitter_m  # a recording triggered late by the jitter, at full speed
    if not settle_m >= MIN_SETTLE_M:
        raise ScenarioError(
            "trigger_jitter_s",
            f"a trigger jitter of ±{sc.trigger_jitter_s:g} s starts a recording up to "
            f"{_metres(jitter_m)} m late (at up to {MAX_SPEED_M_S:g} m/s), which leaves less "
            f"than the {MIN_SETTLE_M:g} m the vehicle needs to settle of the {approach:g} m "
            f"approach: give at most {max(approach - MIN_SETTLE_M, 0.0) / MAX_SPEED_M_S:.4g} s, "
            "or a longer approach",
        )
    if end > profile.x_end_m:
        too_long_bridge = sc.bridge_length_m + ahead + TRACK_MARGIN_M + 10.0 > profile.x_end_m
        raise ScenarioError(
            "spans_m" if too_long_bridge else "exit_m",
            f"the bridge ({sc.bridge_length_m:g} m) and the exit ({exit_:g} m), plus the vehicle "
            f"and a {TRACK_MARGIN_M:g} m margin, end {_metres(end)} m after the bridge start, "
            f"beyond the rail profile ({profile.x_end_m:g} m after it)",
        )
    return LineSetup(
        approach_m=approach,
        exit_m=exit_,
        profile=profile,
        track_start_m=start,
        track_end_m=end,
    )


def _metres(x: float) -> str:
    """A length for a message: whole metres, or 3 digits when absurd (1e300 m had 301)."""
    return f"{x:.0f}" if abs(x) < 1e9 else f"{x:.3g}"


def _vehicle(sc: Scenario, draw: VehicleDraw) -> VehicleModel:
    if sc.model == "carriage":
        return carriage(
            CarriageParams(),
            body_mass_kg=draw.body_mass_kg,
            body_inertia_kg_m2=draw.body_inertia_kg_m2,
        )
    return quarter_car(QuarterCarParams(), body_mass_kg=draw.body_mass_kg)


def draw_vehicle(sc: Scenario, rng: np.random.Generator) -> VehicleDraw:
    """One event's vehicle from the scenario's population (Table 5 or §4.1)."""
    if sc.model == "carriage":
        return draw_carriage(rng, CarriagePopulation())
    return draw_quarter_car(rng, QuarterCarPopulation())


class EventSimulator:
    """Holds the prepared structures (healthy and scoured) of one scenario; simulates events.

    A thin holder: it caches the factorised integrators and calls the pure functions.
    """

    def __init__(self, sc: Scenario, line: LineSetup | None = None) -> None:
        self.scenario = sc
        self.line = line_setup(sc) if line is None else line
        self._integrators: dict[bool, Integrator] = {}
        self._event_ss = _seed_sequences(sc)[1]

    def integrator(self, scoured: bool) -> Integrator:
        """The prepared structure, built on first use."""
        if scoured not in self._integrators:
            sc = self.scenario
            bp = sc.bridge_params()
            kf = foundation_stiffnesses(
                bp,
                scour_pier_m=sc.scour_pier_m if scoured else None,
                severity=sc.severity if scoured else 0.0,
            )
            structure = build_structure(
                bridge=bp,
                foundation_stiffness_n_m=kf,
                track=TrackParams() if sc.track else None,
                x_start_m=self.line.track_start_m,
                x_end_m=self.line.track_end_m,
            )
            self._integrators[scoured] = prepare(
                structure,
                dt_s=1.0 / (sc.sample_rate_hz * sc.substeps),
                alpha=sc.hht_alpha,
                condense_idle_track=sc.condense_idle_track,
            )
        return self._integrators[scoured]

    def simulate(self, sequence: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """Simulate event ``sequence`` (1-based): ``(wire event, truth)``."""
        sc = self.scenario
        rng = np.random.default_rng(
            np.random.SeedSequence(
                entropy=self._event_ss.entropy,
                spawn_key=(*self._event_ss.spawn_key, sequence - 1),
                pool_size=self._event_ss.pool_size,
            )
        )
        draw = draw_vehicle(sc, rng)
        jitter = (
            float(rng.uniform(-sc.trigger_jitter_s, sc.trigger_jitter_s))
            if sc.trigger_jitter_s > 0
            else 0.0
        )
        scoured = sc.is_scoured(sequence)
        vehicle = _vehicle(sc, draw)
        v = draw.speed_m_s
        x0 = -self.line.approach_m + v * jitter
        x_end = sc.bridge_length_m + self.line.exit_m
        n_samples = int(np.floor((x_end - x0) / v * sc.sample_rate_hz)) + 1
        result = simulate_crossing(
            self.integrator(scoured),
            vehicle,
            self.line.profile,
            x_lead_start_m=x0,
            speed_m_s=v,
            n_samples=n_samples,
            substeps=sc.substeps,
        )
        accel = add_noise(result.sensor_accel_m_s2, level=sc.noise_level, rng=rng)
        start = dt.datetime.fromisoformat(sc.start_time.replace("Z", "+00:00"))
        when = start + dt.timedelta(seconds=sc.event_interval_s * (sequence - 1))
        event = {
            "event_id": f"{sc.bridge_id}-{sequence:06d}",
            "sequence": sequence,
            "recorded_at": when.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "sample_rate_hz": float(sc.sample_rate_hz),
            "speed_m_s": round(v, 6),
            "accel_m_s2": np.round(accel, 7).tolist(),
        }
        truth = {
            "sequence": sequence,
            "speed_m_s": round(v, 6),
            "body_mass_kg": round(draw.body_mass_kg, 3),
            "body_inertia_kg_m2": (
                None if draw.body_inertia_kg_m2 is None else round(draw.body_inertia_kg_m2, 1)
            ),
            "trigger_offset_s": round(jitter, 6),
            "scoured": scoured,
        }
        return event, truth


_WORKER: dict[str, EventSimulator] = {}


def _init_worker(sc: Scenario, line: LineSetup) -> None:
    # the parent alone handles Ctrl-C and SIGTERM (a signal to the process group reaches the
    # workers too): Ctrl-C is ignored here (the parent stops the pool), SIGTERM ends a worker
    # with its default action; a forked copy of the parent's handlers had printed a traceback
    # per worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _WORKER["sim"] = EventSimulator(sc, line)


def _work(sequence: int) -> tuple[dict[str, Any], dict[str, Any]]:
    return _WORKER["sim"].simulate(sequence)


def _worker_count(workers: int | None) -> int:
    cores = os.cpu_count() or 1
    n_workers = cores if workers is None else int(workers)
    if n_workers < 1:
        raise ScenarioError("workers", "must be >= 1")
    if n_workers > MAX_WORKERS_PER_CORE * cores:
        raise ScenarioError(
            "workers",
            f"{n_workers} worker processes on {cores} cores: at most "
            f"{MAX_WORKERS_PER_CORE * cores} ({MAX_WORKERS_PER_CORE} per core; each holds its own "
            "prepared structures, so more than one per core only costs memory)",
        )
    return n_workers


def check_setup(sc: Scenario, *, workers: int | None = None) -> LineSetup:
    """What only the simulation would find wrong (a worker count below 1, a line longer than
    the rail profile), found before anything is created or posted; returns the line."""
    _worker_count(workers)
    return line_setup(sc)


def simulate_events(
    sc: Scenario, *, workers: int | None = None
) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    """Simulate every event of ``sc``; yields ``(wire event, truth)`` in sequence order.

    ``workers=None`` uses every core; ``workers=1`` runs in this process. The results are the
    same whatever the number of workers. The scenario and ``workers`` are checked on the call
    (:class:`ScenarioError`), the events simulated as they are iterated.
    """
    n_workers = _worker_count(workers)
    return _simulate_events(sc, line_setup(sc), n_workers)


def _simulate_events(
    sc: Scenario, line: LineSetup, n_workers: int
) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    n_workers = min(n_workers, sc.n_events)
    if multiprocessing.current_process().daemon:
        n_workers = 1  # a pool worker may not start its own pool
    sequences = range(1, sc.n_events + 1)
    if n_workers == 1:
        sim = EventSimulator(sc, line)
        for s in sequences:
            yield sim.simulate(s)
        return
    # concurrent.futures, not multiprocessing.Pool: Pool.terminate() after a worker's error
    # could deadlock (1 in 67 runs of the error test hung for ever, its task handler waiting
    # on the queue's lock), and a worker killed mid-event (the kernel's OOM killer) left its
    # result pending for ever; here that is a BrokenProcessPool, said as WorkerDiedError
    pool = ProcessPoolExecutor(
        n_workers,
        mp_context=multiprocessing.get_context("fork"),
        initializer=_init_worker,
        initargs=(sc, line),
    )
    try:
        # at most LOOKAHEAD_PER_WORKER events per worker ahead of the consumer (map runs
        # ahead without bound: a slow consumer, like play --rate, would hold every event)
        todo = iter(sequences)
        pending: deque[Future[tuple[dict[str, Any], dict[str, Any]]]] = deque(
            pool.submit(_work, s) for s in itertools.islice(todo, LOOKAHEAD_PER_WORKER * n_workers)
        )
        while pending:
            try:
                result = pending.popleft().result()
            except BrokenProcessPool:
                raise WorkerDiedError(
                    f"a worker process simulating the events ended abruptly (killed by a "
                    f"signal, e.g. when memory ran out) with {n_workers} workers"
                ) from None
            for s in itertools.islice(todo, 1):
                pending.append(pool.submit(_work, s))
            yield result
    finally:
        # an error, Ctrl-C, SIGTERM or a consumer that stopped: drop what has not started,
        # wait for what runs (at most one event per worker); workers a signal to the process
        # group ended are noticed by the executor, which then stops waiting for them
        pool.shutdown(wait=True, cancel_futures=True)


def manifest(sc: Scenario) -> dict[str, Any]:
    """The dataset's manifest.json: the bridge as the analyst knows it, nothing more."""
    bp = sc.bridge_params()
    return {
        "format": FORMAT,
        "bridge": {
            "id": sc.bridge_id,
            "name": sc.bridge_name,
            "length_m": bp.length_m,
            "spans_m": list(bp.spans_m),
            "pier_positions_m": list(bp.pier_positions_m),
        },
        "baseline_events": sc.baseline_events,
        "description": (
            f"{sc.n_events} simulated crossings of the leading-bogie accelerometer "
            f"({'10-DOF carriage' if sc.model == 'carriage' else 'quarter car'}), "
            f"{sc.sample_rate_hz:g} Hz; the first {sc.baseline_events} over the healthy bridge."
        ),
    }


def answer_key(sc: Scenario, line: LineSetup, truths: list[dict[str, Any]]) -> dict[str, Any]:
    """answer.json (contract 2): what the analyst must find, plus the per-event truth.

    A scenario whose scour onset lies after the last event (say the ``paper-blind-test`` preset,
    onset 906, cut to a few events) produces a healthy dataset: its answer key says no scour
    (``onset_sequence``, ``pier_position_m`` null, ``severity`` 0) and a ``note`` says why; the
    scenario's own onset stays in ``scenario``.
    """
    scour = sc.scour_in_dataset
    extra: dict[str, Any] = {}
    if sc.onset_sequence is not None and sc.severity > 0 and not scour:
        extra["note"] = onset_beyond_note(sc)
    return {
        "format": ANSWER_FORMAT,
        "seed": sc.seed,
        "model": sc.model,
        "with_track": sc.track,
        "onset_sequence": sc.onset_sequence if scour else None,
        "pier_position_m": sc.scour_pier_m if scour else None,
        "severity": sc.severity if scour else 0.0,
        "bridge_start_m": round(line.approach_m, 6),
        "bridge_length_m": sc.bridge_length_m,
        "approach_m": round(line.approach_m, 6),
        "exit_m": round(line.exit_m, 6),
        "noise_level": sc.noise_level,
        "sample_rate_hz": sc.sample_rate_hz,
        "scenario": sc.to_dict(),
        **extra,
        "events": truths,
    }


def onset_beyond_note(sc: Scenario) -> str:
    """Why a scenario with a scour onset still gives a healthy dataset."""
    return (
        f"the scenario's scour onset (event {sc.onset_sequence}) lies after the last event "
        f"({sc.n_events}): no crossing of this dataset is over the scoured bridge"
    )


def _is_within(path: Path, parent: Path) -> bool:
    try:
        path.relative_to(parent)
    except ValueError:
        return False
    return True


def misplaced_files(out_dir: Path | str, answer_dir: Path | str) -> tuple[str, str] | None:
    """Whether the two directories look swapped or mixed: ``(which, why)`` or None.

    A dataset directory that holds an answer key, or an answer directory that holds a dataset
    (``manifest.json``, ``events.jsonl[.gz]``), would after writing hold the other's files too:
    the answer key beside the data the analyst receives, or an old key beside new events.
    ``which`` is ``"out_dir"`` or ``"answer_dir"``; ``why`` follows the directory's name.
    """
    out, ans = Path(out_dir), Path(answer_dir)
    if out.is_dir():
        found = [name for name in ANSWER_FILES if (out / name).exists()]
        if found:
            return "out_dir", (
                f"holds an answer key ({', '.join(found)}): is it the answer directory? The "
                "dataset and its answer key are written apart; move that file away or choose "
                "another directory"
            )
    if ans.is_dir():
        found = [name for name in DATASET_FILES if (ans / name).exists()]
        if found:
            return "answer_dir", (
                f"holds a dataset ({', '.join(found)}): is it the dataset directory? The answer "
                "key is written apart from the dataset; move those files away or choose another "
                "directory"
            )
    return None


def write_dataset(
    sc: Scenario,
    out_dir: Path | str,
    answer_dir: Path | str,
    *,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> None:
    """Write ``out_dir/manifest.json``, ``out_dir/events.jsonl.gz`` and ``answer_dir/answer.json``.

    Byte-identical for the same scenario. ``progress(done, total)`` is called after each event.
    An ``events.jsonl`` of an earlier dataset is removed once the new files are in place (the
    readers refuse a directory holding both variants). Refused (:class:`ScenarioError`, nothing
    written) when ``out_dir`` holds an answer key or ``answer_dir`` a dataset
    (:func:`misplaced_files`).
    """
    out = Path(out_dir).resolve()
    ans = Path(answer_dir).resolve()
    if _is_within(ans, out):
        raise ScenarioError("answer_dir", "must not be the dataset directory or inside it")
    mixed = misplaced_files(out, ans)
    if mixed is not None:
        which, why = mixed
        raise ScenarioError(which, f"{out if which == 'out_dir' else ans} {why}")
    line = line_setup(sc)
    events = simulate_events(sc, workers=workers)  # checked before anything is written
    out.mkdir(parents=True, exist_ok=True)
    ans.mkdir(parents=True, exist_ok=True)
    truths: list[dict[str, Any]] = []
    tmp = out / "events.jsonl.gz.partial"
    try:
        with (
            open(tmp, "wb") as raw,
            gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=6) as gz,
        ):
            text = io.TextIOWrapper(gz, encoding="utf-8", newline="\n")
            for i, (event, truth) in enumerate(events, start=1):
                text.write(json.dumps(event, separators=(",", ":"), allow_nan=False) + "\n")
                truths.append(truth)
                if progress is not None:
                    progress(i, sc.n_events)
            text.flush()
            text.detach()
        # the manifest and the answer key too, before any file of an earlier dataset is
        # replaced: an error leaves that dataset whole, never new events beside an old key
        texts = {
            out / "manifest.json": json.dumps(manifest(sc), indent=2) + "\n",
            ans / "answer.json": json.dumps(answer_key(sc, line, truths), indent=1) + "\n",
        }
        for path, content in texts.items():
            path.with_name(path.name + ".partial").write_text(content)
    except BaseException:  # an error or Ctrl-C: no half-written file is left behind
        for path in (tmp, out / "manifest.json.partial", ans / "answer.json.partial"):
            path.unlink(missing_ok=True)
        raise
    tmp.replace(out / "events.jsonl.gz")
    for path in texts:
        path.with_name(path.name + ".partial").replace(path)
    # last: until here the earlier dataset's plain events file stands beside the new one, which
    # the readers refuse (never new events read with an old manifest)
    (out / "events.jsonl").unlink(missing_ok=True)
