"""Regenerate docs/results.md and docs/figures/ from seeded simulations (``make experiments``).

Every number in the report is measured here, by the same engine the service runs. Datasets are
simulated once into the cache of :mod:`experiments.datasets`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pywt
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from experiments import datasets as ds
from service.analysis import (
    analyze_events,
    event_input,
    geometry_from_manifest,
    read_answer,
)
from service.dataset import iter_events, read_manifest
from service.detection.bridge_ends import estimate_bridge_ends
from service.detection.indicator import (
    fit_speed_model,
    improved_scores,
    location_from_scores,
    location_rows,
    paper_profile,
    profile_from_scores,
    speed_features,
)
from service.detection.pipeline import BridgeGeometry, Engine, EngineConfig
from service.detection.wavelet import (
    MorletFilterBank,
    cwt_moduli_exact,
    cwt_moduli_reference,
    frequency_grid_hz,
    scales_for,
)
from service.scoring import score

FIG_DIR_NAME = "figures"


def _events(d: Path, *, first: int = 1, last: int | None = None) -> Iterator[dict[str, Any]]:
    for ev in iter_events(d):
        s = ev["sequence"]
        if s < first:
            continue
        if last is not None and s > last:
            return
        yield ev


# ---------------------------------------------------------------------------- CWT validation
def cwt_section(fig_dir: Path) -> list[str]:
    blind, _ = ds.blind_dataset()
    ev = next(iter_events(blind))
    x = np.asarray(ev["accel_m_s2"])
    fs = float(ev["sample_rate_hz"])
    v = float(ev["speed_m_s"])
    freqs = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.1)
    ref = cwt_moduli_reference(x, sample_rate_hz=fs, frequencies_hz=freqs)
    exact = cwt_moduli_exact(x, sample_rate_hz=fs, frequencies_hz=freqs)
    scales = scales_for(freqs, sample_rate_hz=fs, center_frequency=1.5)
    fine, _ = pywt.cwt(x, scales, "cmor1.0-1.5", sampling_period=1 / fs, method="fft", precision=20)
    fine = np.abs(fine)
    answer = read_answer(blind.parent / "answer")
    start = float(answer["bridge_start_m"])
    win = slice(int(start / v * fs), int((start + 120.0) / v * fs))
    times = np.arange(x.size)[win] / fs
    bank = MorletFilterBank(freqs)
    fast = bank.moduli_at(x, sample_rate_hz=fs, times_s=times)

    def rel(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
        e = np.abs(a - b) / b.max(axis=1, keepdims=True)
        return float(np.median(e)), float(e.max())

    e_exact = float(np.max(np.abs(exact - ref)) / ref.max())
    m_fast, x_fast = rel(fast, fine[:, win])
    m_def, x_def = rel(ref[:, win], fine[:, win])
    return [
        "## 1. The CWT",
        "",
        "First event of the blind test (400 Hz, "
        f"{x.size} samples), 146 frequencies, errors over the bridge window, relative to each "
        "frequency row's maximum:",
        "",
        "| comparison | median | max |",
        "| --- | ---: | ---: |",
        f"| `cwt_moduli_exact` vs `pywt.cwt(method='fft')` (whole record) | – | {e_exact:.1e} |",
        f"| engine's fast CWT (decimated ×{bank.decimation(fs)}) vs pywt with precision=20 | "
        f"{m_fast:.1e} | {x_fast:.1e} |",
        f"| pywt default (precision=12) vs pywt precision=20 | {m_def:.1e} | {x_def:.1e} |",
        "",
        "PyWavelets' default integration grid resamples the integrated wavelet by nearest index, "
        "which at large scales (low frequencies) is a staircase whose images fold high-frequency "
        "content into the low rows; the fast path computes the analytic Morlet response, equal to "
        "pywt with a fine grid. Timing: see BENCHMARKS.md (`make bench`).",
        "",
    ]


# ---------------------------------------------------------------------------- §4.3 quarter car
def quarter_car_section(fig_dir: Path) -> list[str]:
    from simulator.scenario import Scenario

    base = Scenario(
        model="quarter-car",
        n_events=400,
        seed=43,
        spans_m=(20.0,) * 8,
        approach_m=50.0,
        exit_m=50.0,
        baseline_events=200,
    )
    healthy, _ = ds.dataset(base, label="qc-healthy")
    mats: dict[str, np.ndarray] = {}
    freqs = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.1)
    bank = MorletFilterBank(freqs)
    pos = np.arange(0.0, 160.0 + 1e-9, 1.0)

    speeds: dict[str, np.ndarray] = {}

    def matrices(d: Path, first: int, last: int, name: str) -> None:
        out, v = [], []
        for ev in _events(d, first=first, last=last):
            t = (50.0 + pos) / float(ev["speed_m_s"])
            out.append(
                bank.moduli_at(np.asarray(ev["accel_m_s2"]), sample_rate_hz=400.0, times_s=t)
            )
            v.append(float(ev["speed_m_s"]))
        mats[name], speeds[name] = np.array(out), np.array(v)

    matrices(healthy, 1, 200, "healthy A")
    matrices(healthy, 201, 400, "healthy B")
    for sev in (0.30, 0.20, 0.10):
        sc = dataclasses.replace(base, onset_sequence=201, scour_pier_m=60.0, severity=sev)
        d, _ = ds.dataset(sc, label=f"qc-60-{sev:g}", reuse=(healthy, 200))
        matrices(d, 201, 400, f"{sev:.0%} at 60 m")
    m_a = mats["healthy A"].mean(axis=0)
    m_b = mats["healthy B"].mean(axis=0)
    model = fit_speed_model(mats["healthy A"], speeds["healthy A"], degree=2)

    rows_short = location_rows(freqs, f_b=bank.f_b, f_c=bank.f_c, speed_m_s=model.center_m_s)

    def improved(name: str) -> tuple[np.ndarray, float]:
        """(T profile, the engine's location: the short-row median)."""
        feats = np.array(
            [
                speed_features(
                    float(x), center_m_s=model.center_m_s, scale_m_s=model.scale_m_s, degree=2
                )
                for x in speeds[name]
            ]
        )
        z = improved_scores(
            model,
            batch_sum=mats[name].sum(axis=0),
            feature_sum=feats.sum(axis=0),
            batch_size=len(speeds[name]),
        )
        return profile_from_scores(z), location_from_scores(z, pos, rows_short)

    rows = [
        "## 2. §4.3: quarter car, scour at the 60 m pier, batches of 200",
        "",
        "Eight 20 m spans, 50 m approach (known, as in §4.3), Table 1 vehicle, §4.1 fleet "
        "(body mass and speed ±10 %), 5 % noise. Healthy A = events 1–200, healthy B = events "
        "201–400; each scoured batch is events 201–400 again over the scoured bridge, i.e. *the "
        "same vehicles as healthy B* (the seed draws each event's vehicle from its sequence).",
        "",
        "| batch | paper S.I. vs B (same vehicles) | at [m] | paper S.I. vs A (other fleet) "
        "| at [m] | improved S.I. vs A | argmax of T [m] | located at [m] |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    fig, ax = plt.subplots(1, 2, figsize=(13, 4))
    for name in mats:
        if name == "healthy A":
            continue
        s_b = paper_profile(m_b, mats[name].mean(axis=0))
        s_a = paper_profile(m_a, mats[name].mean(axis=0))
        t_a, loc_a = improved(name)
        jb, ja, jt = int(np.argmax(s_b)), int(np.argmax(s_a)), int(np.argmax(t_a))
        same = "— | —" if name == "healthy B" else f"{s_b[jb]:.3g} | {pos[jb]:.0f}"
        rows.append(
            f"| {name} | {same} | {s_a[ja]:.3g} | {pos[ja]:.0f} | {t_a[jt]:.3g} | "
            f"{pos[jt]:.0f} | {loc_a:.0f} |"
        )
        if name == "healthy B":
            ax[1].plot(pos, s_a, "k--", label="healthy B vs healthy A")
        else:
            ax[1].plot(pos, s_b, label=f"{name} vs same vehicles")
    rows += [
        "",
        "Against the same vehicles the paper's S peaks at the scoured pier and grows with "
        "severity, as in the paper's Fig. 10. Against another fleet it does not: two healthy "
        "batches of different vehicles differ by more than 30 % scour changes S, so the paper's "
        '"two healthy batches give less than 10 %" does not reproduce with this fleet. The '
        "improved indicator (speed model from A) separates every scoured batch from healthy B; "
        "the argmax of its profile T is within 3 m for 30 % and 20 % only, the location the "
        "engine reports (the median over its short rows, §6c) for all three.",
    ]
    # the sampling floor of the paper's S.I. between two independent batches of 200
    a_m, b_m = mats["healthy A"], mats["healthy B"]
    sd = np.sqrt(a_m.var(axis=0, ddof=1) / len(a_m) + b_m.var(axis=0, ddof=1) / len(b_m))
    floor = (np.sqrt(2.0 / np.pi) * sd).sum(axis=0)
    s_ab = paper_profile(m_a, m_b)
    j_ab = int(np.argmax(s_ab))
    dv = float(speeds["healthy A"].mean() - speeds["healthy B"].mean())
    rows += [
        "",
        "Why: with this fleet the paper's S.I. between two independent healthy batches has a "
        "sampling floor. If each cell's batch means differ only by chance, E|M_A − M_B| = "
        "√(2/π)·√(σ_A²/200 + σ_B²/200), and the sum over the 146 frequencies at the healthy "
        f"peak ({pos[j_ab]:.0f} m) is {floor[j_ab]:.1f} (largest over the bridge "
        f"{floor.max():.1f}) against the measured {s_ab[j_ab]:.1f}: the moduli there follow "
        "the speed (speed ±10 %; the two batches' mean speeds differ by "
        f"{abs(dv):.2f} m/s), so chance alone puts two healthy batches of 200 above what 30 % "
        "scour does to the same vehicles. The paper's criterion can only hold for batches of "
        "(nearly) the same vehicles; the improved indicator meets the weaker reading — healthy "
        "below the 10 % case (table) — because its speed model removes most of that spread.",
    ]
    ax[1].set_xlabel("position on the bridge [m]")
    ax[1].set_ylabel("S (Eq. 11)")
    ax[1].axvline(60.0, color="k", ls=":")
    ax[1].legend()
    ax[1].set_title("Fig. 10 equivalent: vector S")
    c = np.abs(m_b - mats["30% at 60 m"].mean(axis=0))
    im = ax[0].pcolormesh(pos, freqs, c, shading="auto")
    fig.colorbar(im, ax=ax[0])
    ax[0].set_title("Fig. 9 equivalent: matrix C, 30 % at 60 m (same vehicles)")
    ax[0].set_xlabel("position on the bridge [m]")
    ax[0].set_ylabel("frequency [Hz]")
    fig.tight_layout()
    fig.savefig(fig_dir / "fig09_10_quarter_car.png", dpi=100)
    plt.close(fig)
    rows += ["", "![Figs. 9 and 10](figures/fig09_10_quarter_car.png)", ""]
    return rows


# ---------------------------------------------------------------------------- blind tests
def _run(
    d: Path, indicator: str, *, bridge_start_m: float | None = None
) -> tuple[dict[str, Any], Engine]:
    manifest = read_manifest(d)
    cfg = EngineConfig(baseline_events=int(manifest["baseline_events"]), indicator=indicator)
    geometry = geometry_from_manifest(manifest)
    if bridge_start_m is not None:
        geometry = dataclasses.replace(geometry, bridge_start_m=bridge_start_m)
    return analyze_events(iter_events(d), geometry=geometry, config=cfg)


def _first_alarms(result: dict[str, Any]) -> dict[tuple[int, str], dict[str, Any]]:
    first: dict[tuple[int, str], dict[str, Any]] = {}
    for a in result["alarms"]:
        key = (a["batch_size"], a["chart"])
        first.setdefault(key, a)
    return first


def _fig13(engine: Engine, answer: dict[str, Any], path: Path) -> None:
    rec = engine.baseline_record_mean
    if rec is None:
        return
    x, m = rec
    ends = engine.bridge_ends_m
    line = engine.track_line
    truth = (answer["bridge_start_m"], answer["bridge_start_m"] + answer["bridge_length_m"])
    fig, axes = plt.subplots(2 if line else 1, 1, figsize=(12, 7 if line else 4), squeeze=False)
    ax = axes[0][0]
    norm = m / m.max(axis=1, keepdims=True)
    ax.pcolormesh(x, engine.frequencies_hz, norm, shading="auto")
    for e in truth:
        ax.axvline(e, color="w", ls="--", lw=1.2)
    if ends:
        for e in ends:
            ax.axvline(e, color="r", lw=1.2)
    ax.set_ylabel("frequency [Hz]")
    ax.set_title(
        "Fig. 13 equivalent: baseline mean moduli (row-normalised); "
        "white dashed = true ends, red = estimate"
    )
    if line:
        ax = axes[1][0]
        ax.plot(line.positions_m, line.line_amplitude_m_s2, lw=0.8, color="C0")
        for e in truth:
            ax.axvline(e, color="k", ls="--", lw=1.2)
        for e in (line.start_m, line.end_m):
            ax.axvline(e, color="r", lw=1.2)
        ax.set_xlim(x[0], x[-1])
        ax.set_ylabel("line amplitude [m/s²]")
        ax.set_title(
            f"sleeper-passing line at {line.line_cycles_per_m:.4f} cycles/m along the track "
            f"(R² of the box {line.fit_r2:.2f}); black dashed = true ends, red = estimate"
        )
    axes[-1][0].set_xlabel("distance from the recording start [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fig14_15(
    results: dict[str, dict[str, Any]], onset: int | None, path: Path, title: str
) -> None:
    sizes = (200, 100, 50, 20)
    fig, axes = plt.subplots(len(sizes), 3, figsize=(16, 11), squeeze=False)
    for r, b in enumerate(sizes):
        for c, ind in enumerate(("paper", "improved")):
            ax = axes[r][c]
            res = results[ind]
            s = res["series"].get(f"{ind}/moving/{b}")
            if s is None:
                continue
            ax.plot(s["sequence"], s["si"], lw=0.7, label="moving S.I.")
            ax.axhline(s["limit"], color="C3", ls="--", lw=0.8, label="moving limit")
            e = res["series"].get(f"{ind}/ewma/{b}")
            if e:
                ax.plot(e["sequence"], e["si"], "o-", ms=2, lw=0.6, color="C2", label="EWMA")
                ax.axhline(e["limit"], color="C2", ls="--", lw=0.8)
            for a in res["alarms"]:
                if a["batch_size"] == b:
                    ax.axvline(a["raised_at_sequence"], color="r", lw=0.5)
            if onset:
                ax.axvline(onset, color="k", ls=":", lw=1)
            ax.set_yscale("log")
            ax.set_title(f"{ind} S.I., batches of {b}", fontsize=9)
            if r == 0:
                ax.legend(fontsize=7)
        ax = axes[r][2]
        for ind, col in (("paper", "C0"), ("improved", "C1")):
            s = results[ind]["series"].get(f"{ind}/moving/{b}")
            if s:
                ax.plot(s["sequence"], s["location_m"], ".", ms=1.2, color=col, label=ind)
        if onset:
            ax.axvline(onset, color="k", ls=":", lw=1)
        ax.set_title(f"Fig. 15: location of max, batches of {b} [m from bridge start]", fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("event number")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def blind_section(
    label: str, d: Path, a: Path, fig_dir: Path, heading: str
) -> tuple[list[str], dict[str, Any]]:
    answer = read_answer(a)
    results: dict[str, dict[str, Any]] = {}
    engines: dict[str, Engine] = {}
    t0 = time.perf_counter()
    for ind in ("improved", "paper"):
        results[ind], engines[ind] = _run(d, ind)
    wall = time.perf_counter() - t0
    onset = answer["onset_sequence"]
    r0 = results["improved"]
    rows = [
        heading,
        "",
        f"Truth: onset {onset}, pier {answer['pier_position_m']} m, severity "
        f"{answer['severity']:.0%}, bridge start {answer['bridge_start_m']:.2f} m from the "
        f"recording start. {r0['events']} events, analysed twice (alarms driven by each "
        f"indicator) in {wall:.0f} s.",
        "",
        f"Bridge ends: estimated {r0['bridge_start_m']:.2f} m – {r0['bridge_end_m']:.2f} m, error "
        f"{r0['bridge_start_m'] - answer['bridge_start_m']:+.2f} m (target ±1 m; estimator "
        f"{(r0.get('provenance') or {}).get('bridge_ends_estimator', '?')}).",
        "",
        "| indicator | chart | batch | first alarm (event) | delay | S.I. / limit "
        "| location [m] | nearest pier | false alarms before onset |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    summary: dict[str, Any] = {"answer": answer, "bridge_start_m": r0["bridge_start_m"]}
    for ind in ("improved", "paper"):
        res = results[ind]
        sc = score(res["alarms"], answer, bridge_start_m_estimate=res["bridge_start_m"])
        summary[ind] = sc
        for b in (20, 50, 100, 200):
            for chart in ("moving", "ewma"):
                alarms = [x for x in res["alarms"] if x["batch_size"] == b and x["chart"] == chart]
                before = [
                    x for x in alarms if onset is not None and x["raised_at_sequence"] < onset
                ]
                after = [x for x in alarms if onset is None or x["raised_at_sequence"] >= onset]
                if onset is None:
                    before, after = alarms, []
                if after:
                    f = after[0]
                    delay = f["raised_at_sequence"] - onset
                    rows.append(
                        f"| {ind} | {chart} | {b} | {f['raised_at_sequence']} | {delay} | "
                        f"{f['si']:.3g} / {f['limit']:.3g} | {f['location_m']:.1f} | "
                        f"{f['nearest_pier_m']} | {len(before)} |"
                    )
                else:
                    rows.append(f"| {ind} | {chart} | {b} | – | – | – | – | – | {len(before)} |")
    rows += [
        "",
        "Score (first alarm of any chart of the driving indicator): "
        f"improved {json.dumps(summary['improved'])}; "
        f"paper {json.dumps(summary['paper'])}.",
        "",
    ]
    if onset is not None:
        given, _ = _run(d, "improved", bridge_start_m=float(answer["bridge_start_m"]))
        sc = score(given["alarms"], answer, bridge_start_m_estimate=given["bridge_start_m"])
        piers = sorted({x["nearest_pier_m"] for x in given["alarms"]})
        rows += [
            "With the bridge start **given** (the true one, as a trigger position would give it), "
            f"improved indicator: {json.dumps(sc)}; nearest pier of its alarms: {piers}.",
            "",
        ]
    _fig13(engines["improved"], answer, fig_dir / f"fig13_{label}.png")
    _fig14_15(results, onset, fig_dir / f"fig14_15_{label}.png", heading.lstrip("# "))
    rows += [
        f"![Fig. 13 {label}](figures/fig13_{label}.png)",
        "",
        f"![Figs. 14 and 15 {label}](figures/fig14_15_{label}.png)",
        "",
    ]
    summary["results"] = results
    return rows, summary


# ---------------------------------------------------------------------------- other lines
def lines_section() -> list[str]:
    """Bridge-end estimates on 40 more lines (random approach lengths), both estimators."""
    from experiments.lines import HELD_OUT_SEEDS, JITTER_SEEDS_S, SECOND_HELD_OUT_SEEDS, SEEDS

    rows = [
        "## 7. Bridge ends on 40 more lines (random approach lengths)",
        "",
        "The blind test's bridge, vehicles and noise with other seeds: another rail profile, "
        "approach (60–140 m) and exit; 200 healthy events each. Error = estimate − truth of the "
        "bridge start [m]; the end is the start + 120 m. Seed 5 adds a trigger jitter of "
        "±0.02 s per record, seed 33 one of ±0.01 s. Seeds 1–8 are the lines the sleeper-line "
        "estimator was developed on; seeds 9–24 were simulated after it was fixed, so they "
        "measure it without that bias; seeds 25–40 were simulated and first looked at to judge "
        "a change to it (a phase-aligned mean instead of the eigenvector, chosen on seeds 1–24, "
        "which did worse on them and was not adopted: docs/algorithms.md §3a). The start's "
        "maximum-likelihood box (step 4 of §3a, 2026-12-20) was chosen on seeds 1–8 alone and "
        "then run once on seeds 9–40. The interval is the start's 90 % event-bootstrap "
        "interval (step 5, added later the same day; §7d), relative to the true start like "
        "the error.",
        "",
    ]
    for title, seeds in (
        ("Development lines (seeds 1–8)", SEEDS),
        ("Held-out lines (seeds 9–24)", HELD_OUT_SEEDS),
        ("Second held-out lines (seeds 25–40)", SECOND_HELD_OUT_SEEDS),
    ):
        rows += [
            f"### {title}",
            "",
            "| seed | true start [m] | sleeper line: error [m] | its 90 % interval [m] "
            "| line [cycles/m] | R² | moduli box: error [m] |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        errors: list[float] = []
        for seed in seeds:
            row, err = _line_row(seed, jitter=seed in JITTER_SEEDS_S)
            rows.append(row)
            if err is not None:
                errors.append(err)
        rows.append("")
        if errors:
            abs_err = np.abs(errors)
            line = (
                f"{title}: sleeper line {int(np.sum(abs_err <= 1.0))} of {len(seeds)} within "
                f"1 m, {int(np.sum(abs_err <= 3.0))} within 3 m, median |error| "
                f"{np.median(abs_err):.2f} m, largest {abs_err.max():.2f} m."
            )
            rows += [line, ""]
    return rows


def _line_row(seed: int, *, jitter: bool) -> tuple[str, float | None]:
    from experiments.lines import line_dataset

    d, a = line_dataset(seed)
    answer = read_answer(a)
    manifest = read_manifest(d)
    geometry = geometry_from_manifest(manifest)
    engine = Engine(geometry, EngineConfig(baseline_events=200))
    speeds_m_s = []
    for ev in iter_events(d):
        engine.process(event_input(ev))
        speeds_m_s.append(float(ev["speed_m_s"]))
    truth = float(answer["bridge_start_m"])
    rec = engine.baseline_record_mean
    ends = engine.bridge_ends_m
    line = engine.track_line
    assert rec is not None and ends is not None
    bank = MorletFilterBank(engine.frequencies_hz, engine.config.wavelet)
    box = estimate_bridge_ends(
        rec[1],
        positions_m=rec[0],
        frequencies_hz=engine.frequencies_hz,
        length_m=geometry.total_length_m,
        mean_speed_m_s=float(np.mean(speeds_m_s)),
        f_b=bank.f_b,
        f_c=bank.f_c,
    )
    name = f"{seed} (jitter)" if jitter else str(seed)
    if line is None:
        return (
            f"| {name} | {truth:.2f} | none found | – | – | – | {box.start_m - truth:+.2f} |",
            None,
        )
    err = line.start_m - truth
    lo, hi = line.start_interval_m
    return (
        f"| {name} | {truth:.2f} | {err:+.2f} | {lo - truth:+.2f} to {hi - truth:+.2f} | "
        f"{line.line_cycles_per_m:.4f} | {line.fit_r2:.2f} | {box.start_m - truth:+.2f} |",
        err,
    )


#: baseline sizes of §7c (the first N of each line's 200 events)
SMALL_BASELINE_SIZES = (10, 25, 50, 100, 200)


def small_baseline_section() -> list[str]:
    """§7c: the sleeper-line estimate of the bridge start from the first N baseline events of
    every line, and what its fit R² says about it (``track_line.CONFIDENT_FIT_R2``)."""
    from experiments.lines import HELD_OUT_SEEDS, SECOND_HELD_OUT_SEEDS, SEEDS, line_dataset
    from service.detection.pipeline import START_BOOTSTRAP_REPLICATES
    from service.detection.track_line import (
        CONFIDENT_FIT_R2,
        UNCERTAIN_START_HALF_WIDTH_M,
        estimate_bridge_ends_track_line,
    )

    groups = {
        "development (1–8)": SEEDS,
        "held out (9–40)": HELD_OUT_SEEDS + SECOND_HELD_OUT_SEEDS,
    }
    # (group, N) -> [(error [m] or None when no line is found, R²)]
    found: dict[tuple[str, int], list[tuple[float | None, float]]] = {}
    # (group, N) -> [(error, 90 % interval low − truth, high − truth, R²)] of the lines found
    intervals: dict[tuple[str, int], list[tuple[float, float, float, float]]] = {}
    for group, seeds in groups.items():
        for seed in seeds:
            d, a = line_dataset(seed)
            truth = float(read_answer(a)["bridge_start_m"])
            length = float(read_answer(a)["bridge_length_m"])
            records = []
            for ev in iter_events(d):
                e = event_input(ev)
                records.append(
                    (e.sample_rate_hz, e.speed_m_s, np.asarray(e.accel_m_s2, dtype=np.float64))
                )
            for n in SMALL_BASELINE_SIZES:
                line = estimate_bridge_ends_track_line(
                    records[:n], length_m=length, bootstrap_replicates=START_BOOTSTRAP_REPLICATES
                )
                found.setdefault((group, n), []).append(
                    (None, math.nan) if line is None else (line.start_m - truth, line.fit_r2)
                )
                if line is not None:
                    lo, hi = line.start_interval_m
                    intervals.setdefault((group, n), []).append(
                        (line.start_m - truth, lo - truth, hi - truth, line.fit_r2)
                    )
    rows = [
        "### 7c. Small baselines: how many events the blind bridge ends need",
        "",
        "The sleeper-line estimate (the engine's, §3a of docs/algorithms.md) from the first N "
        "of each line's 200 healthy events. Below about 50 events the line is too weak against "
        "the rail profile and the noise, and the fit can lock on a wrong place tens of metres "
        "off, mostly with a low R²; the service flags an estimate whose R² is below "
        f"{CONFIDENT_FIT_R2:g} (`bridge_ends.warning` in the bridge status; the threshold was "
        "set on the blind test's line before any of these lines were run, so both groups "
        "measure it):",
        "",
        "| lines | N | estimates | line found | within 1 m | within 3 m | median abs. error [m] "
        "| largest abs. error [m] | median R² |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (group, n), res in found.items():
        errs = np.array([abs(e) for e, _ in res if e is not None])
        r2 = np.array([r for e, r in res if e is not None])
        rows.append(
            f"| {group} | {n} | {len(res)} | {errs.size} | {int(np.sum(errs <= 1.0))} | "
            f"{int(np.sum(errs <= 3.0))} | "
            + (
                f"{np.median(errs):.2f} | {errs.max():.2f} | {np.median(r2):.2f} |"
                if errs.size
                else "– | – | – |"
            )
        )
    rows += [
        "",
        f"Split by the fit's R² (every N; estimates with R² ≥ {CONFIDENT_FIT_R2:g} are not "
        "flagged):",
        "",
        "| lines | R² | estimates | within 1 m | within 3 m | largest abs. error [m] |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for group in groups:
        pooled = [
            (abs(e), r) for n in SMALL_BASELINE_SIZES for e, r in found[(group, n)] if e is not None
        ]
        for label, keep in (
            (f"≥ {CONFIDENT_FIT_R2:g}", lambda r: r >= CONFIDENT_FIT_R2),
            (f"< {CONFIDENT_FIT_R2:g} (flagged)", lambda r: r < CONFIDENT_FIT_R2),
        ):
            errs = np.array([e for e, r in pooled if keep(r)])
            rows.append(
                f"| {group} | {label} | {errs.size} | {int(np.sum(errs <= 1.0))} | "
                f"{int(np.sum(errs <= 3.0))} | " + (f"{errs.max():.2f} |" if errs.size else "– |")
            )
    return [*rows, "", *_interval_rows(intervals, UNCERTAIN_START_HALF_WIDTH_M)]


def _interval_rows(
    intervals: dict[tuple[str, int], list[tuple[float, float, float, float]]], flag_m: float
) -> list[str]:
    """§7d: how often the start's 90 % bootstrap interval holds the true start, and what its
    width says about estimates that are far off."""
    from service.detection.track_line import CONFIDENT_FIT_R2

    rows = [
        "### 7d. How sure the start is: its 90 % interval",
        "",
        "The same estimates with the start's 90 % event-bootstrap interval (step 5 of §3a in "
        "docs/algorithms.md: 200 replicates, the 5th and 95th percentiles of their starts; in "
        "the bridge status as `bridge_ends.start_interval_m`). The service warns when the "
        f"interval is wider than ±{flag_m:g} m, the §5.3 location tolerance (a rule fixed "
        "before these lines were run with it). *Far off*: more than 3 m from the true start.",
        "",
        "| lines | N | lines found | interval holds the truth | median half-width [m] "
        f"| far off | far off, warned (±{flag_m:g} m) | far off, warned (R² < "
        f"{CONFIDENT_FIT_R2:g}) | within 3 m, warned (±{flag_m:g} m) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    groups = list(dict.fromkeys(group for group, _ in intervals))
    for group, n in sorted(intervals, key=lambda k: (groups.index(k[0]), k[1])):
        res = intervals[(group, n)]
        err = np.array([e for e, _, _, _ in res])
        lo = np.array([a for _, a, _, _ in res])
        hi = np.array([b for _, _, b, _ in res])
        r2 = np.array([r for _, _, _, r in res])
        held = int(np.sum((lo <= 0.0) & (hi >= 0.0)))
        wide = (hi - lo) / 2.0 > flag_m
        far = np.abs(err) > 3.0
        rows.append(
            f"| {group} | {n} | {len(res)} | {held} of {len(res)} | "
            f"{np.median((hi - lo) / 2.0):.2f} | {int(far.sum())} | {int((far & wide).sum())} | "
            f"{int((far & (r2 < CONFIDENT_FIT_R2)).sum())} | {int((~far & wide).sum())} |"
        )
    return [*rows, ""]


NOISE_LEVELS = (0.0, 0.01, 0.02, 0.05)
NOISE_DRAWS = 5
#: baseline sizes of §7b's second table (the paper's 5 % noise)
BASELINE_SIZES = (200, 400, 800)


def _rms_row(label: str, errs: list[float]) -> str:
    e = np.abs(errs)
    return (
        f"| {label} | {e.size} | {math.sqrt(float(np.mean(e**2))):.2f} | "
        f"{int(np.sum(e <= 1.0))} of {e.size} | {e.max():.2f} |"
    )


def noise_section() -> list[str]:
    """§7b: the bridge-start error against the measurement noise and the number of baseline
    events, on noise-free records with fresh noise added."""
    from experiments.lines import NOISE_FREE_SEEDS, noise_free_dataset
    from service.detection.track_line import estimate_bridge_ends_track_line

    rng = np.random.default_rng(2026)
    rng_events = np.random.default_rng(2027)
    errors: dict[float, list[float]] = {lvl: [] for lvl in NOISE_LEVELS}
    by_events: dict[int, list[float]] = {n: [] for n in BASELINE_SIZES}
    clean_rows = []

    def estimate(records: list[Any], level: float, gen: np.random.Generator) -> Any:
        # Eq. 7: white, E_p times each record's standard deviation
        noisy = [
            (fs, v, x + level * float(np.std(x)) * gen.standard_normal(x.size))
            for fs, v, x in records
        ]
        return estimate_bridge_ends_track_line(noisy, length_m=length)

    def start_error(records: list[Any], level: float, gen: np.random.Generator) -> float:
        ends = estimate(records, level, gen)
        return math.inf if ends is None else ends.start_m - truth

    for seed in NOISE_FREE_SEEDS:
        d, a = noise_free_dataset(seed, n_events=max(BASELINE_SIZES))
        answer = read_answer(a)
        truth = float(answer["bridge_start_m"])
        length = float(answer["bridge_length_m"])
        records = [
            (float(ev["sample_rate_hz"]), float(ev["speed_m_s"]), np.asarray(ev["accel_m_s2"]))
            for ev in iter_events(d)
        ]
        for lvl in NOISE_LEVELS:
            if lvl == 0:
                # the noise is drawn all the same (times zero), so every level's draws stay
                clean = estimate(records[:200], 0.0, rng)
                assert clean is not None
                errors[lvl].append(clean.start_m - truth)
                clean_rows.append(f"{seed}: {clean.start_m - truth:+.2f} m (R² {clean.fit_r2:.2f})")
                continue
            errors[lvl] += [start_error(records[:200], lvl, rng) for _ in range(NOISE_DRAWS)]
        for n in BASELINE_SIZES:
            by_events[n] += [start_error(records[:n], 0.05, rng_events) for _ in range(NOISE_DRAWS)]
    head = "| {} | estimates | RMS error [m] | within 1 m | largest [m] |"
    return [
        "### 7b. What the sensor's noise costs, and what more baseline events buy",
        "",
        f"Seeds {', '.join(map(str, NOISE_FREE_SEEDS))} simulated again without measurement "
        "noise (the same vehicles and speeds), then fresh white noise at `E_p` of Eq. 7 "
        f"added, {NOISE_DRAWS} draws per line and level; 200 events each, the sleeper-line "
        "estimate of the start. Without noise: " + "; ".join(clean_rows) + ".",
        "",
        head.format("noise `E_p`"),
        "| ---: | ---: | ---: | ---: | ---: |",
        *(_rms_row(f"{lvl:.0%}", errs) for lvl, errs in errors.items()),
        "",
        f"The same lines extended to {max(BASELINE_SIZES)} noise-free events, the paper's 5 % "
        f"noise added ({NOISE_DRAWS} fresh draws per line and size), the start estimated from "
        "the first N events:",
        "",
        head.format("baseline events N"),
        "| ---: | ---: | ---: | ---: | ---: |",
        *(_rms_row(str(n), errs) for n, errs in by_events.items()),
        "",
    ]


# ---------------------------------------------------------------------------- §5.3 grid
def _grid_runs(
    geometry: BridgeGeometry,
    severities: tuple[float, ...],
    z_maps: dict[tuple[float, float], np.ndarray] | None = None,
    *,
    baseline: Path | None = None,
    case_dataset: Callable[[float, float], tuple[Path, Path]] = ds.grid_dataset,
    healthy: bool = True,
) -> tuple[
    Engine, dict[tuple[float, float], dict[str, tuple[float, float]]], dict[str, list[float]]
]:
    """Baseline = events 1–200 of ``baseline`` (the blind test); then each §5.3 case and,
    with ``healthy``, three healthy batches (``z_maps``, when given, receives each case's
    improved z map of the batch of 200)."""
    if baseline is None:
        baseline, _ = ds.blind_dataset()
    engine = Engine(geometry, EngineConfig(baseline_events=200))
    for ev in _events(baseline, last=200):
        engine.process(event_input(ev))
    snap = engine.snapshot()
    out: dict[tuple[float, float], dict[str, tuple[float, float]]] = {}
    healthy_si: dict[str, list[float]] = {"paper": [], "improved": []}

    def last_points(
        events: Iterator[dict[str, Any]], case: tuple[float, float] | None = None
    ) -> dict[str, tuple[float, float]]:
        eng = Engine.restore(snap)
        res = None
        for ev in events:
            r = eng.process(event_input(ev))
            if r.points:  # an event left out of the batches (speed) gives none
                res = r
        assert res is not None
        got = {}
        for p in res.points:
            if p.batch_size == 200 and p.chart == "moving":
                got[p.indicator] = (p.si, p.location_m)
        if z_maps is not None and case is not None:
            z = eng.improved_scores(200)
            assert z is not None
            z_maps[case] = z.astype(np.float32)
        return got

    if healthy:
        healthy_d, _ = ds.healthy_dataset()
        for k in range(3):
            # three healthy cases: events 201–400, 401–600, 601–800 of the healthy run, each as
            # the only batch after the baseline (the batch holds exactly 200 healthy events)
            evs = list(_events(healthy_d, first=201 + 200 * k, last=400 + 200 * k))
            for i, ev in enumerate(evs):
                ev = dict(ev)
                ev["sequence"] = 201 + i
                evs[i] = ev
            got = last_points(iter(evs))
            for ind in ("paper", "improved"):
                healthy_si[ind].append(got[ind][0])
    for sev in severities:
        for pier in ds.PIERS_M:
            d, _ = case_dataset(pier, sev)
            out[(pier, sev)] = last_points(_events(d, first=201, last=400), (pier, sev))
    return engine, out, healthy_si


def _nearest_pier(location_m: float) -> float:
    return min(ds.PIERS_M, key=lambda q: (abs(q - location_m), q))


_LOCATION_RULE = {
    "paper": "location = argmax of S",
    "improved": "location = median of the short rows' peaks (§6c)",
}


def _grid_tables(
    out: dict[tuple[float, float], dict[str, tuple[float, float]]],
    healthy_si: dict[str, list[float]],
    severities: tuple[float, ...],
) -> list[str]:
    rows: list[str] = []
    for ind in ("paper", "improved"):
        rows += [
            f"#### {ind} indicator: {_LOCATION_RULE[ind]} (✓ within 3 m of the pier; "
            "in brackets the nearest pier when it is the wrong one)",
            "",
            "| severity | " + " | ".join(f"{p:g} m" for p in ds.PIERS_M) + " |",
            "| --- | " + " | ".join("---:" for _ in ds.PIERS_M) + " |",
        ]
        hits = piers_right = 0
        for sev in severities:
            cells = []
            for pier in ds.PIERS_M:
                _si, loc = out[(pier, sev)][ind]
                ok = abs(loc - pier) <= 3.0
                nearest = _nearest_pier(loc)
                hits += ok
                piers_right += nearest == pier
                note = "" if nearest == pier else f" (pier at {nearest:g} m)"
                cells.append(f"{loc:.1f} m {'✓' if ok else '✗'}{note}")
            rows.append(f"| {sev:.1%} | " + " | ".join(cells) + " |")
        n = len(severities) * len(ds.PIERS_M)
        rows += [
            "",
            f"{ind}: {hits} of {n} within 3 m, nearest pier right in {piers_right} of {n} "
            "(paper's Table 5: 17 of 20 located).",
            "",
        ]
    rows += [
        "| indicator | healthy S.I. (three batches) | smallest scoured S.I. |",
        "| --- | --- | ---: |",
    ]
    for ind in ("paper", "improved"):
        smallest = min(out[k][ind][0] for k in out)
        healthy = ", ".join(f"{h:.3g}" for h in healthy_si[ind]) or "–"
        rows.append(f"| {ind} | {healthy} | {smallest:.3g} |")
    rows.append("")
    return rows


def grid_section(fig_dir: Path, *, severities: tuple[float, ...]) -> list[str]:
    blind, blind_ans = ds.blind_dataset()
    geometry = geometry_from_manifest(read_manifest(blind))
    true_start = float(read_answer(blind_ans)["bridge_start_m"])
    engine, blind_out, blind_healthy = _grid_runs(geometry, severities)
    ends = engine.bridge_ends_m
    assert ends is not None
    given = dataclasses.replace(geometry, bridge_start_m=true_start)
    z_maps: dict[tuple[float, float], np.ndarray] = {}
    given_engine, given_out, given_healthy = _grid_runs(given, severities, z_maps)
    rows = [
        "## 6. §5.3: every pier × severity, 200 healthy versus 200 scoured (batches of 200)",
        "",
        "Baseline = blind-test events 1–200; scoured batch = 200 other vehicles (events 201–400 "
        "of the scenario); three healthy batches = events 201–400, 401–600, 601–800 of the "
        "healthy run. Location = argmax of the indicator profile, metres from the bridge start. "
        "The paper's §5.3 was not blind (location and severity were provided), so the grid is run "
        "twice: with the bridge start **given** (the true one, `bridge_start_m` in the geometry) "
        f"and **estimated** from the baseline ({ends[0]:.2f} m against the true "
        f"{true_start:.2f} m: every estimated-start location carries that "
        f"{ends[0] - true_start:+.2f} m offset, and the bridge grid then ends "
        f"{abs(ends[1] - true_start - 120.0):.2f} m "
        f"{'past' if ends[1] > true_start + 120.0 else 'short of'} the true bridge end).",
        "",
        "### 6a. Bridge start given",
        "",
    ]
    rows += _grid_tables(given_out, given_healthy, severities)
    rows += ["### 6b. Bridge start estimated (blind)", ""]
    rows += _grid_tables(blind_out, blind_healthy, severities)
    fig, axes = plt.subplots(1, 2, figsize=(13, 4))
    for ax, ind in zip(axes, ("paper", "improved"), strict=True):
        for i, pier in enumerate(ds.PIERS_M):
            vals = [given_out[(pier, s)][ind][0] for s in severities]
            ax.plot([i + 0.15 * j for j in range(len(severities))], vals, "o", label=None)
            for j, v in enumerate(vals):
                ax.annotate(f"{severities[j]:.1%}", (i + 0.15 * j, v), fontsize=6)
        for h in given_healthy[ind]:
            ax.axhline(h, color="k", ls=":", lw=0.8)
        ax.set_xticks(
            range(len(ds.PIERS_M)), [f"pier {k + 1}\n{p:g} m" for k, p in enumerate(ds.PIERS_M)]
        )
        ax.set_yscale("log")
        ax.set_title(f"Fig. 16 equivalent: {ind} S.I., bridge start given (dotted: healthy)")
    fig.tight_layout()
    fig.savefig(fig_dir / "fig16_grid.png", dpi=100)
    plt.close(fig)
    rows += ["![Fig. 16](figures/fig16_grid.png)", ""]
    reported_m = {case: pts["improved"][1] for case, pts in given_out.items()}
    rows += _grid_signature(fig_dir, given_engine, z_maps, reported_m, severities)
    rows += _line_grids(severities)
    return rows


def _line_grids(severities: tuple[float, ...]) -> list[str]:
    """§6d–6e: the same grid on other lines, each with its own baseline, the bridge start given."""
    rows: list[str] = []
    summary: list[str] = []
    for seed in ds.LINE_GRID_SEEDS:
        out = _line_grid(seed, severities)
        if seed == ds.SECOND_GRID_SEED:
            rows += [
                f"### 6d. The same grid on another line (seed {seed}), bridge start given",
                "",
                f"The line of seed {seed} (§7): another rail profile and approach; baseline = its "
                "200 healthy events, each case 200 scoured events after them. Nothing in the "
                "engine was tuned on this line before the five location variants of §6c were "
                "run on it.",
                "",
            ]
        else:
            if seed == ds.HELD_OUT_GRID_SEEDS[0]:
                rows += [
                    "### 6e. Held-out grids (seeds "
                    + ", ".join(str(k) for k in ds.HELD_OUT_GRID_SEEDS)
                    + "), bridge start given",
                    "",
                    "Two more lines (the first two of §7's second held-out set), simulated after "
                    "the location rule was fixed and run through it unchanged: the figures to "
                    "judge it by.",
                    "",
                ]
            rows += [f"#### Line of seed {seed}", ""]
        rows += _grid_tables(out, {"paper": [], "improved": []}, severities)
        n = len(out)
        for ind in ("paper", "improved"):
            locs = [(case[0], pts[ind][1]) for case, pts in out.items()]
            within = sum(abs(loc - pier) <= 3.0 for pier, loc in locs)
            right = sum(_nearest_pier(loc) == pier for pier, loc in locs)
            summary.append(f"| {seed} | {ind} | {within} of {n} | {right} of {n} |")
    rows += [
        "#### Location on the other lines at a glance",
        "",
        "| line seed | indicator | within 3 m | nearest pier right |",
        "| ---: | --- | ---: | ---: |",
        *summary,
        "",
    ]
    return rows


def _line_grid(
    seed: int, severities: tuple[float, ...]
) -> dict[tuple[float, float], dict[str, tuple[float, float]]]:
    from experiments.lines import line_dataset

    base, base_ans = line_dataset(seed)
    geometry = dataclasses.replace(
        geometry_from_manifest(read_manifest(base)),
        bridge_start_m=float(read_answer(base_ans)["bridge_start_m"]),
    )
    _, out, _ = _grid_runs(
        geometry,
        severities,
        baseline=base,
        case_dataset=lambda p, s: ds.line_grid_dataset(seed, p, s),
        healthy=False,
    )
    return out


def _grid_signature(
    fig_dir: Path,
    engine: Engine,
    z_maps: dict[tuple[float, float], np.ndarray],
    reported_m: dict[tuple[float, float], float],
    severities: tuple[float, ...],
) -> list[str]:
    """Where the scour changes the bogie's response: the improved z maps of every case."""
    pos = engine.positions_m
    freqs = engine.frequencies_hz
    fig, axes = plt.subplots(
        len(ds.PIERS_M),
        len(severities),
        figsize=(3.4 * len(severities), 2.3 * len(ds.PIERS_M)),
        squeeze=False,
        sharex=True,
        sharey=True,
    )
    offsets: dict[float, list[float]] = {p: [] for p in ds.PIERS_M}
    reported: dict[float, list[float]] = {p: [] for p in ds.PIERS_M}
    for j, sev in enumerate(severities):
        for i, pier in enumerate(ds.PIERS_M):
            z2 = np.minimum(z_maps[(pier, sev)].astype(np.float64) ** 2, 100.0)
            ax = axes[i, j]
            ax.pcolormesh(pos, freqs, z2, shading="auto", vmin=0.0, vmax=100.0, cmap="viridis")
            for q in ds.PIERS_M:
                ax.axvline(q, color="w", lw=0.5, ls=":")
            ax.axvline(pier, color="r", lw=1.0)
            t = z2.mean(axis=0)
            loc = reported_m[(pier, sev)]
            ax.axvline(loc, color="w", lw=1.0)
            ax.set_title(f"{sev:.1%} at {pier:g} m", fontsize=8)
            offsets[pier].append(float(pos[int(np.argmax(t))]) - pier)
            reported[pier].append(loc - pier)
    for ax in axes[-1]:
        ax.set_xlabel("position on the bridge [m]")
    for ax in axes[:, 0]:
        ax.set_ylabel("frequency [Hz]")
    fig.suptitle(
        "Improved indicator, bridge start given: min(z², 100) per cell for 200 scoured events "
        "(red: the scoured pier, white: the reported location, dotted: the other piers)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(fig_dir / "fig16b_grid_z_maps.png", dpi=80)
    plt.close(fig)
    rows = [
        "### 6c. Where scour changes the response, and how the location is read",
        "",
        "Each case's standardised residuals z (frequency × position) for the batch of 200 "
        "scoured events, the map whose mean over frequencies is the improved S.I. profile T. "
        "The change is not a peak at the pier: it covers the spans on either side and beyond, "
        "mostly at 5–15 Hz (the bogie's bounce and pitch and the bridge's higher modes), and "
        "the rows below about 5 Hz, whose wavelets are 6–20 m long along the track, smear it "
        "further. Offset from the pier of the argmax of T (the location up to engine 1.0) "
        "against the location the engine now reports — the median over the rows whose "
        "wavelet envelope is at most 5 m long (standard deviation at the baseline's mean "
        "speed; from 6.2 Hz at 29 m/s) of the position where each row's z² peaks "
        "(docs/algorithms.md §6) — by severity " + ", ".join(f"{s:.1%}" for s in severities) + ":",
        "",
        "| pier | argmax of T [m] | short-row median [m] |",
        "| --- | --- | --- |",
    ]
    for pier in ds.PIERS_M:
        rows.append(
            f"| {pier:g} m | {', '.join(f'{o:+.0f}' for o in offsets[pier])} | "
            f"{', '.join(f'{o:+.0f}' for o in reported[pier])} |"
        )
    rows += [
        "",
        "How the rule was chosen, so its numbers can be weighed: about fifty variants "
        "(frequency bands, no clip, per-row maxima, signed or unstandardised residuals, "
        "combinations of the profile at x and x + 19 m for the trailing bogie) were tried on "
        "this grid; five were then run unchanged on a second grid on another line (§6d), where "
        "the two-bogie combination fell to 5 of 20 and the row median from 5 Hz reached 14; "
        "stating the row limit as a wavelet length (5 m) instead of a frequency was settled "
        "with §6d and the §4.3 quarter car in view (4–6 m give 13–14 of 20 here, 15–19 there, "
        "59 m for all three §4.3 severities). The 80 m cases stay wrong here: there the "
        "strongest change sits where the *trailing* bogie, 19 m behind the instrumented one, "
        "crosses the pier.",
        "",
        "![z maps](figures/fig16b_grid_z_maps.png)",
        "",
    ]
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--output", default="docs/results.md")
    parser.add_argument("--skip-grid", action="store_true")
    parser.add_argument(
        "--cached-grid-only",
        action="store_true",
        help="only the §5.3 severities whose five datasets are already simulated",
    )
    parser.add_argument("--skip-lines", action="store_true", help="no §7 (the other lines)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    args = parser.parse_args(argv)
    out = Path(args.output)
    fig_dir = out.parent / FIG_DIR_NAME
    fig_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    lines = [
        "# Results (generated by `make experiments`)",
        "",
        "Every number below is measured by `experiments/run.py` on seeded simulations of the "
        "project's simulator, through the same `service.detection.pipeline.Engine` the service "
        "runs (defaults: 146 frequencies, 1 m grid, batches 20/50/100/200, target in-control ARL "
        "10,000 trains for the whole alarm system). Failures are reported as measured.",
        "",
    ]

    def blind() -> list[str]:
        d, a = ds.blind_dataset()
        head = "## 3. The blind test (§5.2): 30 % at the 40 m pier from event 906"
        return blind_section("blind", d, a, fig_dir, head)[0]

    def variant() -> list[str]:
        d, a = ds.variant_dataset()
        head = "## 4. Blind-test variant: 20 % at the 80 m pier from event 906"
        return blind_section("variant", d, a, fig_dir, head)[0]

    have_healthy = ds.is_cached(ds.healthy_run(), label="healthy") or not args.cached_grid_only

    def healthy() -> list[str]:
        if not have_healthy:
            return ["## 5. A healthy run", "", "> Not simulated in time for this run.", ""]
        d, a = ds.healthy_dataset()
        head = "## 5. A healthy run: 1555 events after the baseline"
        return blind_section("healthy", d, a, fig_dir, head)[0]

    def grid() -> list[str]:
        if args.skip_grid or not have_healthy:
            return []
        sev = tuple(
            s
            for s in ds.SEVERITIES
            if not args.cached_grid_only or all(ds.grid_cached(p, s) for p in ds.PIERS_M)
        )
        rows: list[str] = []
        if sev != ds.SEVERITIES:
            rows += [
                "> §5.3 grid: only severities "
                + ", ".join(f"{s:.1%}" for s in sev)
                + " were simulated in time for this run.",
                "",
            ]
        return rows + (grid_section(fig_dir, severities=sev) if sev else [])

    steps = [
        ("CWT check", lambda: cwt_section(fig_dir)),
        ("§4.3 quarter car", lambda: quarter_car_section(fig_dir)),
        ("blind test", blind),
        ("20 % variant", variant),
        ("healthy run", healthy),
        ("§5.3 grid", grid),
        ("other lines", lambda: [] if args.skip_lines else lines_section()),
        ("noise", lambda: [] if args.skip_lines else noise_section()),
        ("small baselines", lambda: [] if args.skip_lines else small_baseline_section()),
    ]
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=args.quiet,
    ) as progress:
        task = progress.add_task("experiments", total=len(steps))
        for name, step in steps:
            progress.update(task, description=f"experiments: {name}")
            lines += step()
            progress.advance(task)
    lines += [f"_Generated in {time.perf_counter() - t0:.0f} s._", ""]
    out.write_text("\n".join(lines), encoding="utf-8")


if __name__ == "__main__":
    main()
