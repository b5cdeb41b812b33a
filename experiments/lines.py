"""Healthy baselines on other lines: the bridge-end estimate against random approach lengths.

Each "line" is the blind test's bridge, vehicles and noise with another seed, so another rail
profile and another approach length (drawn in 60-140 m) and exit length; 200 healthy events,
the size of a baseline. Seed 5 adds a trigger jitter of ±0.02 s (±0.6 m at 29 m/s, one
sleeper spacing) per record, seed 33 one of ±0.01 s.

Seeds 1-8 are the lines the sleeper-line estimator was developed on; seeds 9-24
(``HELD_OUT_SEEDS``) were simulated only after it was fixed (commit of 2026-12-15) and measure
it without that bias. Seeds 25-40 (``SECOND_HELD_OUT_SEEDS``) were simulated before anyone
looked at them, to judge a change chosen on seeds 1-24 (a phase-aligned mean in place of the
eigenvector; it did worse on them and was not adopted), so they measure the estimator afresh.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from experiments import datasets as ds
from simulator.scenario import Scenario

SEEDS = (1, 2, 3, 4, 5, 6, 7, 8)
HELD_OUT_SEEDS = tuple(range(9, 25))
SECOND_HELD_OUT_SEEDS = tuple(range(25, 41))
JITTER_SEEDS_S = {5: 0.02, 33: 0.01}


def line_scenario(seed: int) -> Scenario:
    return dataclasses.replace(
        ds.blind_test(),
        seed=seed,
        n_events=200,
        onset_sequence=None,
        scour_pier_m=None,
        severity=0.0,
        trigger_jitter_s=JITTER_SEEDS_S.get(seed, 0.0),
    )


#: Lines simulated again without measurement noise (``noise_free_dataset``): what the noise
#: costs the bridge-start estimate (docs/results.md §7b).
NOISE_FREE_SEEDS = (6, 13, 20, 22)


def noise_free_dataset(seed: int, *, n_events: int = 200) -> tuple[Path, Path]:
    """The same line, vehicles and events without the paper's measurement noise (E_p = 0);
    ``n_events`` beyond 200 extend it (events 1-200 are those of the 200-event dataset)."""
    sc = dataclasses.replace(line_scenario(seed), noise_level=0.0, n_events=n_events)
    if n_events == 200:
        return ds.dataset(sc, label=f"{line_label(seed)}-noise-free")
    base, _ = noise_free_dataset(seed)
    return ds.dataset(sc, label=f"{line_label(seed)}-noise-free-{n_events}", reuse=(base, 200))


def line_label(seed: int) -> str:
    return f"seed{seed}-jitter" if seed in JITTER_SEEDS_S else f"seed{seed}"


def line_cached(seed: int) -> bool:
    return ds.is_cached(line_scenario(seed), label=line_label(seed))


def line_dataset(seed: int) -> tuple[Path, Path]:
    return ds.dataset(line_scenario(seed), label=line_label(seed))
