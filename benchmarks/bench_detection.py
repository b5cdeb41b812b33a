"""Detection engine: milliseconds per event for a 12 s record at 400 Hz (CWT, mapping, all four
moving-batch updates, both indicators, charts), beside ``pywt.cwt`` at the full rate."""

from __future__ import annotations

import statistics
import time

import numpy as np
import pywt

from service.detection.pipeline import BridgeGeometry, Engine, EngineConfig, EventInput
from service.detection.wavelet import (
    MorletFilterBank,
    cwt_moduli_exact,
    frequency_grid_hz,
    scales_for,
)

FS = 400.0
SPEED = 29.2


def _record(rng: np.random.Generator, n: int) -> np.ndarray:
    t = np.arange(n) / FS
    x = np.convolve(rng.standard_normal(n), np.hanning(30) / 15, mode="same")
    return x + 0.3 * np.sin(2 * np.pi * 4.0 * t) * ((t > 3) & (t < 7))


def _median_ms(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def run() -> str:
    rng = np.random.default_rng(0)
    n = int(12 * FS)
    freqs = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.1)
    scales = scales_for(freqs, sample_rate_hz=FS, center_frequency=1.5)
    x = _record(rng, n)
    pywt_ms = _median_ms(
        lambda: pywt.cwt(x, scales, "cmor1.0-1.5", sampling_period=1 / FS, method="fft"), 5
    )
    exact_ms = _median_ms(lambda: cwt_moduli_exact(x, sample_rate_hz=FS, frequencies_hz=freqs), 3)
    bank = MorletFilterBank(freqs)
    positions = 100.0 + np.arange(121.0)
    bank.moduli_at(x, sample_rate_hz=FS, times_s=positions / SPEED)
    fast_ms = _median_ms(
        lambda: bank.moduli_at(x, sample_rate_hz=FS, times_s=positions / SPEED), 30
    )

    geometry = BridgeGeometry(spans_m=(20.0,) * 6, pier_positions_m=(20.0, 40.0, 60.0, 80.0, 100.0))
    engine = Engine(geometry, EngineConfig())
    t_base = []
    t_cal = 0.0
    for k in range(1, 201):
        ev = EventInput(k, FS, float(rng.normal(SPEED, 1.0)), _record(rng, n))
        t0 = time.perf_counter()
        engine.process(ev)
        dt = (time.perf_counter() - t0) * 1e3
        if k < 200:
            t_base.append(dt)
        else:
            t_cal = dt
    per_event = []
    for k in range(201, 401):
        ev = EventInput(k, FS, float(rng.normal(SPEED, 1.0)), _record(rng, n))
        t0 = time.perf_counter()
        engine.process(ev)
        per_event.append((time.perf_counter() - t0) * 1e3)
    snap = engine.snapshot()
    ring_mb = 200 * freqs.size * 121 * 4 / 1e6
    lines = [
        "## Detection engine (service/detection)",
        "",
        "12 s record at 400 Hz (4800 samples), 146 frequencies 0.5–15 Hz, 1 m grid over a 120 m "
        "bridge (121 positions), batch sizes 20/50/100/200, both indicators, moving + EWMA charts.",
        "",
        "| step | median ms |",
        "| --- | ---: |",
        f"| baseline: `pywt.cwt(..., method='fft')` at the full rate, one record | {pywt_ms:.1f} |",
        f"| `cwt_moduli_exact` (pywt's filters, all scales in one FFT) | {exact_ms:.1f} |",
        f"| fast CWT (`MorletFilterBank.moduli_at`, decimated ×{bank.decimation(FS)}) "
        f"| {fast_ms:.2f} |",
        f"| **engine, per monitored event** (CWT + mapping + 4 batch updates + charts) | "
        f"**{statistics.median(per_event):.2f}** |",
        "| engine, per baseline event (CWT on the 0.25 m record grid) "
        f"| {statistics.median(t_base):.2f} |",
        "| engine, the event completing the baseline (bridge ends, 200 matrices, calibration) "
        f"| {t_cal:.0f} |",
        "",
        "Speed-up of the monitored event over `pywt.cwt` alone: "
        f"×{pywt_ms / statistics.median(per_event):.1f}. "
        f"Target ≤ 5 ms per event: {'met' if statistics.median(per_event) <= 5 else 'missed'}.",
        f"Memory per bridge: ring buffer {ring_mb:.1f} MB (200 × 146 × 121 float32) + running sums "
        f"{4 * 146 * 121 * 8 / 1e6:.2f} MB + speed model {4 * 146 * 121 * 8 / 1e6:.2f} MB "
        f"(3 coefficients and σ per cell) + M_healthy {146 * 121 * 8 / 1e6:.2f} MB; "
        f"snapshot {len(snap) / 1e6:.1f} MB.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
