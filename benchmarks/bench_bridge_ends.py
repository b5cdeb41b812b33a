"""Bridge ends from the baseline: what the sleeper-line estimate and its 90 % interval (the
event bootstrap of step 5, docs/algorithms.md §3a) cost on a simulated line, beside the same
estimate without the bootstrap, measured in the same run."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from experiments.lines import line_dataset
from service.analysis import event_input, read_answer
from service.dataset import iter_events
from service.detection.pipeline import START_BOOTSTRAP_REPLICATES
from service.detection.track_line import estimate_bridge_ends_track_line

SEED = 1
REPEATS = 5


def _median_s(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run() -> str:
    d, a = line_dataset(SEED)  # simulated once, then cached (experiments/datasets.py)
    answer = read_answer(a)
    length = float(answer["bridge_length_m"])
    records = []
    for ev in iter_events(d):
        e = event_input(ev)
        records.append((e.sample_rate_hz, e.speed_m_s, np.asarray(e.accel_m_s2, dtype=np.float64)))
    plain = estimate_bridge_ends_track_line(records, length_m=length)
    boot = estimate_bridge_ends_track_line(
        records, length_m=length, bootstrap_replicates=START_BOOTSTRAP_REPLICATES
    )
    if plain is None or boot is None:
        raise RuntimeError(f"line seed {SEED}: no sleeper line found")
    t_plain = _median_s(lambda: estimate_bridge_ends_track_line(records, length_m=length), REPEATS)
    t_boot = _median_s(
        lambda: estimate_bridge_ends_track_line(
            records, length_m=length, bootstrap_replicates=START_BOOTSTRAP_REPLICATES
        ),
        REPEATS,
    )
    truth = float(answer["bridge_start_m"])
    lo, hi = boot.start_interval_m
    samples = sum(x.size for _, _, x in records)
    return "\n".join(
        [
            "## Bridge ends from the baseline (service/detection/track_line.py)",
            "",
            f"Line seed {SEED} of `experiments/lines.py` (the blind test's bridge and vehicles, "
            f"another rail profile and approach): {len(records)} healthy events, "
            f"{samples / len(records) / records[0][0]:.1f} s mean record at "
            f"{records[0][0]:g} Hz, bridge length {length:g} m. Wall seconds, median of "
            f"{REPEATS}.",
            "",
            "| estimate | median s | vs baseline |",
            "| --- | ---: | ---: |",
            f"| baseline: sleeper-line start and end, no interval | {t_plain:.2f} | 1.0 |",
            f"| with the 90 % interval ({START_BOOTSTRAP_REPLICATES} event-bootstrap replicates, "
            f"as the engine runs it) | {t_boot:.2f} | {t_boot / t_plain:.2f} |",
            "",
            f"Start {plain.start_m:.2f} m (truth {truth:.2f} m, error "
            f"{plain.start_m - truth:+.2f} m), 90 % interval {lo:.2f}–{hi:.2f} m, "
            f"fit R² {plain.fit_r2:.2f}. The bootstrap adds {t_boot - t_plain:.2f} s once per "
            "bridge, when the baseline completes.",
            "",
        ]
    )


if __name__ == "__main__":
    print(run())
