"""Simulator speed: CPU seconds per crossing, and the wall time of the §5.2 preset.

Measured in one run:
- the production path (active window + envelope factorisation, fixed per window, Schur
  complement on the contact DOFs) for both vehicle models, 400 Hz, 6 x 20 m bridge with track;
- baseline 1: the same crossing with the whole track integrated (one fixed factorisation of the
  full structure, no window);
- baseline 2: the plain reference that refactorises the structure with ``splu`` at every step
  (``simulate_crossing_reference``), on a shorter crossing, scaled per step;
- the full ``paper-blind-test`` preset (1755 carriage events) written with every core.
"""

from __future__ import annotations

import os
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from simulator.bridge import BridgeParams, foundation_stiffnesses
from simulator.dataset import write_dataset
from simulator.integrate import prepare, simulate_crossing, simulate_crossing_reference
from simulator.interaction import build_structure
from simulator.profile import generate_profile
from simulator.scenario import paper_blind_test
from simulator.track import TrackParams
from simulator.vehicle import CarriageParams, QuarterCarParams, carriage, quarter_car

APPROACH_M = 100.0
EXIT_M = 60.0
FS_HZ = 400.0
REPEATS = 7


def _cpu(fn, repeats: int = REPEATS) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(repeats):
        t = time.process_time()
        fn()
        out.append(time.process_time() - t)
    return out


def _interleaved(
    fns: dict[str, Callable[[], object]], rounds: int = REPEATS
) -> dict[str, list[float]]:
    """CPU seconds of each function, run in turn once per round: this machine's speed drifts by
    up to a factor of two within minutes, and a drift then moves every path alike, so the
    ratios to the production path (taken per round) stay true."""
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t = time.process_time()
            fn()
            out[name].append(time.process_time() - t)
    return out


def _ratio(times: dict[str, list[float]], name: str) -> float:
    """Median over rounds of ``name``'s time over the production path's in the same round."""
    return statistics.median(a / b for a, b in zip(times[name], times["prod"], strict=True))


def run() -> str:
    bp = BridgeParams(spans_m=(20.0,) * 6)
    st = build_structure(
        bridge=bp,
        foundation_stiffness_n_m=foundation_stiffnesses(bp),
        track=TrackParams(),
        x_start_m=-APPROACH_M - 21.0 - 15.0,
        x_end_m=bp.length_m + EXIT_M + 15.0,
    )
    profile = generate_profile(rng=np.random.default_rng(1))
    lines = [
        "## Simulator",
        "",
        f"Crossing: {APPROACH_M:g} m approach + 120 m bridge (6 x 20 m, track of Table 4) + "
        f"{EXIT_M:g} m exit, {FS_HZ:g} Hz output, dt = 1/{FS_HZ:g} s (HHT-alpha -0.05); "
        f"structure {st.n_dofs} DOFs. CPU seconds (process time), median of {REPEATS}.",
        "",
        "| model | speed | path | CPU s / event | vs production |",
        "| --- | --- | --- | --- | --- |",
    ]
    results: dict[str, float] = {}
    spreads: dict[str, tuple[float, float]] = {}
    for name, veh, speed in (
        ("carriage", carriage(CarriageParams()), 105 / 3.6),
        ("quarter car", quarter_car(QuarterCarParams()), 80 / 3.6),
    ):
        n = int((APPROACH_M + bp.length_m + EXIT_M) / speed * FS_HZ) + 1
        kw = {"x_lead_start_m": -APPROACH_M, "speed_m_s": speed, "n_samples": n}
        fast = prepare(st, dt_s=1 / FS_HZ)
        t0 = time.process_time()
        simulate_crossing(fast, veh, profile, **kw)  # fills the window cache (once per worker)
        cold = time.process_time() - t0
        cond = prepare(st, dt_s=1 / FS_HZ, condense_idle_track=True)
        a_cond = simulate_crossing(cond, veh, profile, **kw).sensor_accel_m_s2
        full = prepare(st, dt_s=1 / FS_HZ, windowed=False)
        a_full = simulate_crossing(full, veh, profile, **kw).sensor_accel_m_s2
        a_prod = simulate_crossing(fast, veh, profile, **kw).sensor_accel_m_s2
        rms = float(np.sqrt(np.mean(a_full**2)))
        err_prod = float(np.sqrt(np.mean((a_prod - a_full) ** 2))) / rms
        err_cond = float(np.sqrt(np.mean((a_cond - a_full) ** 2))) / rms
        times = _interleaved(
            {
                label: (lambda f=f, v=veh, k=kw: simulate_crossing(f, v, profile, **k))
                for label, f in (("prod", fast), ("cond", cond), ("full", full))
            }
        )
        prod = statistics.median(times["prod"])
        condensed = statistics.median(times["cond"])
        whole = statistics.median(times["full"])
        spreads[name] = (min(times["prod"]), max(times["prod"]))
        n_ref = 120
        ref_kw = {"x_lead_start_m": -APPROACH_M, "speed_m_s": speed, "n_samples": n_ref}
        ref = statistics.median(
            _cpu(
                lambda v=veh, k=ref_kw: simulate_crossing_reference(
                    st, v, profile, dt_s=1 / FS_HZ, alpha=-0.05, **k
                ),
                3,
            )
        )
        ref_event = ref / (n_ref - 1) * (n - 1)
        results[name] = prod
        speed_kmh = f"{speed * 3.6:.0f} km/h"
        lines += [
            f"| {name} | {speed_kmh} | **production** (window + envelope, fixed factorisations; "
            f"RMS deviation from baseline 1: {err_prod:.1e}) | **{prod:.3f}** | 1.0 |",
            f"| {name} | {speed_kmh} | option `condense_idle_track` (RMS deviation "
            f"{err_cond:.1e}) | {condensed:.3f} | {_ratio(times, 'cond'):.2f} |",
            f"| {name} | {speed_kmh} | first event of a worker (window factorisations) "
            f"| {cold:.3f} | {cold / prod:.1f} |",
            f"| {name} | {speed_kmh} | baseline 1: whole track, one fixed factorisation "
            f"| {whole:.3f} | {_ratio(times, 'full'):.1f} |",
            f"| {name} | {speed_kmh} | baseline 2: splu refactorised every step "
            f"({n_ref} steps, scaled to {n - 1}) | {ref_event:.1f} | {ref_event / prod:.0f} |",
        ]
    target = 0.15
    verdict = "met" if results["carriage"] <= target else "MISSED"
    lines += [
        "",
        f"Target <= {target} CPU s per carriage event: **{verdict}** "
        f"({results['carriage']:.3f} s; its {REPEATS} rounds ranged "
        f"{spreads['carriage'][0]:.3f}–{spreads['carriage'][1]:.3f} s).",
        "",
    ]
    sc = paper_blind_test()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        m0 = time.process_time()
        t0 = time.perf_counter()
        write_dataset(sc, Path(tmp) / "data", Path(tmp) / "answer", workers=None)
        wall = time.perf_counter() - t0
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime) + time.process_time() - m0
        size_mb = (Path(tmp) / "data" / "events.jsonl.gz").stat().st_size / 1e6
    load_after = os.getloadavg()[0]
    cores = os.cpu_count() or 1
    verdict = "met" if wall <= 180 else "MISSED"
    lines += [
        f"`paper-blind-test` preset ({sc.n_events} carriage events, seed {sc.seed}, "
        f"{cores} workers): wall time **{wall:.0f} s** (one run; target <= 180 s: "
        f"**{verdict}**), total CPU {cpu:.0f} s (= {cpu / sc.n_events:.3f} s per event, "
        f"{cpu / cores:.0f} s of wall on {cores} otherwise idle cores), "
        f"events.jsonl.gz {size_mb:.0f} MB. Load average {load_before:.1f} before, "
        f"{load_after:.1f} after (other jobs share the machine; wall time suffers first).",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # pragma: no cover
    print(run())
