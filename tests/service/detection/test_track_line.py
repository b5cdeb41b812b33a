"""Bridge ends from the sleeper-passing line (service/detection/track_line.py), known answers.

Synthetic records: a fixed "rail profile" response at long wavelengths (> 1.6 m, as the FRA
profile), a line at 1/0.6 cycles/m whose amplitude and phase change on a 120 m bridge, random
speeds, a random trigger shift per record (so a plain mean over the records would cancel the
line) and white noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

from service.detection.errors import DetectionInputError
from service.detection.pipeline import BridgeGeometry, Engine, EngineConfig, EventInput
from service.detection.track_line import (
    UNCERTAIN_START_HALF_WIDTH_M,
    _refine_peak,
    box_rank_one_energy,
    box_start_bootstrap,
    estimate_bridge_ends_track_line,
    fit_three_levels,
    largest_eigenvalue_3x3,
    leading_component,
)
from tests.service.detection.conftest import synthetic_event

_X = np.arange(0.0, 600.0, 0.02)
_PROFILE = np.convolve(
    np.random.default_rng(11).standard_normal(_X.size), np.hanning(160) / 80, mode="same"
)
SPACING_M = 0.6


def _record(
    rng: np.random.Generator,
    *,
    approach_m: float,
    length_m: float = 120.0,
    exit_m: float = 60.0,
    line: bool = True,
    jitter_m: float = 0.5,
) -> tuple[float, float, np.ndarray]:
    fs = 400.0
    v = float(rng.normal(29.2, 1.1))
    shift = float(rng.uniform(-jitter_m, jitter_m))  # trigger error: the record starts here
    t = np.arange(int((approach_m + length_m + exit_m) / v * fs)) / fs
    x = v * t + shift
    a = 3.0 * np.interp(x, _X, _PROFILE) / np.std(_PROFILE)
    if line:
        on = (x >= approach_m) & (x < approach_m + length_m)
        amp = np.where(on, 0.10 * np.exp(1.0j), 0.05)
        a = a + np.real(amp * np.exp(2j * np.pi * x / SPACING_M))
    a = a + 0.05 * np.std(a) * rng.standard_normal(t.size)
    return fs, v, a


@pytest.mark.parametrize("approach_m", [73.4, 118.9])
def test_the_bridge_ends_come_from_the_line_within_half_a_metre(approach_m: float) -> None:
    rng = np.random.default_rng(int(approach_m))
    records = [_record(rng, approach_m=approach_m) for _ in range(120)]
    ends = estimate_bridge_ends_track_line(records, length_m=120.0)
    assert ends is not None
    # the reported frequency is the one the fit used, to within one δ step (a tenth of a bin):
    # measured 0.7e-4 and 1.2e-4 cycles/m (the conjugate eigenvector's gave 7-8e-4)
    assert abs(ends.line_cycles_per_m - 1 / SPACING_M) < 3e-4
    assert abs(ends.start_m - approach_m) < 0.5
    assert abs(ends.end_m - (approach_m + 120.0)) < 0.5
    assert ends.fit_r2 > 0.5
    # the amplitude along the track shows the step (0.05 outside, 0.10 inside, halved by rfft)
    inside = ends.line_amplitude_m_s2[
        (ends.positions_m > approach_m + 10) & (ends.positions_m < approach_m + 110)
    ]
    outside = ends.line_amplitude_m_s2[
        (ends.positions_m > 15) & (ends.positions_m < approach_m - 10)
    ]
    assert np.median(inside) > 1.6 * np.median(outside)


def _box_events(
    rng: np.random.Generator, xs: np.ndarray, x0: float, *, noise: float, n: int = 200
) -> np.ndarray:
    """Demodulated line of ``n`` events: a box (0.05 off the bridge, 0.10 e^i on it) times a
    random complex gain per event, plus complex noise smoothed over 2 m (as the estimator's)."""
    s = np.where((xs >= x0) & (xs < x0 + 120.0), 0.10 * np.exp(1j), 0.05)
    gain = rng.normal(1.0, 0.2, n) * np.exp(1j * rng.uniform(-np.pi, np.pi, n))
    w = rng.standard_normal((n, xs.size)) + 1j * rng.standard_normal((n, xs.size))
    w = gaussian_filter1d(w.real, 4.0, axis=1) + 1j * gaussian_filter1d(w.imag, 4.0, axis=1)
    return np.asarray(gain[:, None] * s[None, :] + noise * w)


def test_the_box_start_from_the_events_beats_the_box_fitted_to_the_eigenvector() -> None:
    """Known answer, and why the estimator fits the box to the events (maximum likelihood for
    a box-shaped line under noise) rather than to their leading eigenvector: at the noise where
    the eigenvector's box R² is about 0.65, as on the simulated lines, 20 seeded draws of 200
    events put the maximum-likelihood start within 0.6 m every time (measured: largest 0.49 m,
    RMS 0.32 m; the grid is 0.5 m), the eigenvector's box up to 1.10 m off (RMS 0.41 m; R² 0.66)."""
    xs = np.arange(0.0, 300.0, 0.5)
    ml, eig, r2s = [], [], []
    for k in range(20):
        rng = np.random.default_rng(k)
        x0 = float(rng.uniform(70.0, 130.0))
        z = _box_events(rng, xs, x0, noise=1.0)
        starts, energy = box_rank_one_energy(xs, z, length_m=120.0)
        ml.append(starts[int(np.argmax(energy))] - x0)
        start, r2, _, _ = fit_three_levels(xs, leading_component(z)[0], length_m=120.0, margin_m=0)
        eig.append(start - x0)
        r2s.append(r2)
    assert 0.55 < np.median(r2s) < 0.8, np.median(r2s)
    assert np.max(np.abs(ml)) < 0.6, ml
    assert np.max(np.abs(eig)) > 1.0, eig
    assert np.sqrt(np.mean(np.square(ml))) < np.sqrt(np.mean(np.square(eig)))


def test_a_wide_start_interval_warns_of_a_far_off_start() -> None:
    """Known answer for step 5 (the start's 90 % bootstrap interval): at a noise where the box
    start is sometimes metres off (a box line as above, noise 1.5), 40 seeded draws of 200
    events. Measured: 4 starts more than 3 m off, every one with an interval wider than ±3 m
    (the service's warning), and the interval held the true start 35 times. A bootstrap of a
    change point's location is not guaranteed to cover (wider than needed here, too narrow
    where the 0.5 m grid dominates), so the test holds what the warning relies on."""
    xs = np.arange(0.0, 300.0, 0.5)
    far = warned_far = held = 0
    for k in range(40):
        rng = np.random.default_rng(k)
        x0 = float(rng.uniform(70.0, 130.0))
        z = _box_events(rng, xs, x0, noise=1.5)
        starts, energy = box_rank_one_energy(xs, z, length_m=120.0)
        start, _ = _refine_peak(starts, energy)
        boot = box_start_bootstrap(
            xs, z, length_m=120.0, deltas_cycles_per_m=np.zeros(1), replicates=200, seed=k
        )
        lo, hi = np.quantile(boot, [0.05, 0.95])
        held += int(lo <= x0 <= hi)
        if abs(start - x0) > 3.0:
            far += 1
            warned_far += int((hi - lo) / 2 > UNCERTAIN_START_HALF_WIDTH_M)
    assert far >= 3 and warned_far == far, (far, warned_far)
    assert held >= 32, held


def test_the_bootstrap_is_seeded_and_centred_on_the_estimate() -> None:
    rng = np.random.default_rng(1)
    xs = np.arange(0.0, 300.0, 0.5)
    z = _box_events(rng, xs, 101.3, noise=1.0, n=100)
    a = box_start_bootstrap(xs, z, length_m=120.0, deltas_cycles_per_m=np.zeros(1), seed=3)
    b = box_start_bootstrap(xs, z, length_m=120.0, deltas_cycles_per_m=np.zeros(1), seed=3)
    assert a.shape == (200,) and np.array_equal(a, b)
    start = _refine_peak(*box_rank_one_energy(xs, z, length_m=120.0))[0]
    assert abs(float(np.median(a)) - start) < 0.5, (np.median(a), start)


def test_the_closed_form_eigenvalue_equals_eigvalsh() -> None:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((5000, 3, 3)) + 1j * rng.standard_normal((5000, 3, 3))
    m = a @ a.conj().transpose(0, 2, 1)
    m[:3] = np.eye(3)  # a triple eigenvalue
    m[3:6] = 0.0
    m[6:9] = np.diag([3.0, 1.0, 1.0])  # a double one below the largest
    m[9:12] = np.diag([1.0, 3.0, 3.0])  # a double largest
    ref = np.linalg.eigvalsh(m)[:, -1]
    np.testing.assert_allclose(largest_eigenvalue_3x3(m), ref, rtol=1e-12, atol=1e-12)


def test_no_line_means_no_estimate() -> None:
    rng = np.random.default_rng(3)
    records = [_record(rng, approach_m=90.0, line=False) for _ in range(120)]
    assert estimate_bridge_ends_track_line(records, length_m=120.0) is None


def test_records_shorter_than_the_bridge_give_no_estimate() -> None:
    rng = np.random.default_rng(4)
    records = [_record(rng, approach_m=10.0, length_m=50.0, exit_m=5.0) for _ in range(20)]
    assert estimate_bridge_ends_track_line(records, length_m=120.0) is None


def test_bad_inputs_name_the_field() -> None:
    with pytest.raises(DetectionInputError) as e:
        estimate_bridge_ends_track_line([], length_m=120.0)
    assert e.value.field == "baseline_events"
    rng = np.random.default_rng(5)
    with pytest.raises(DetectionInputError) as e:
        estimate_bridge_ends_track_line([_record(rng, approach_m=90.0)], length_m=-1.0)
    assert e.value.field == "length_m"


def _geometry() -> BridgeGeometry:
    return BridgeGeometry(spans_m=(20.0,) * 6, pier_positions_m=(20.0, 40.0, 60.0, 80.0, 100.0))


def test_the_engine_uses_the_line_and_says_so() -> None:
    rng = np.random.default_rng(8)
    engine = Engine(_geometry(), EngineConfig(baseline_events=60))
    result = None
    for seq in range(1, 61):
        fs, v, a = _record(rng, approach_m=95.0)
        result = engine.process(EventInput(seq, fs, v, a))
    assert result is not None and result.baseline is not None
    start, end = engine.bridge_ends_m or (np.nan, np.nan)
    assert abs(start - 95.0) < 0.5 and abs(end - 215.0) < 0.5
    prov = result.baseline.provenance
    assert prov["bridge_ends_method"] == "estimated"
    assert prov["bridge_ends_estimator"] == "track-line"
    assert abs(float(prov["track_line_cycles_per_m"]) - 1 / SPACING_M) < 0.005
    lo, hi = prov["track_line_start_interval_m"]
    assert lo <= start <= hi and hi - lo < 2.0, (lo, start, hi)


def test_without_a_line_the_engine_falls_back_to_the_moduli_box() -> None:
    rng = np.random.default_rng(9)
    engine = Engine(_geometry(), EngineConfig(baseline_events=60))
    result = None
    for seq in range(1, 61):
        result = engine.process(synthetic_event(seq, rng, profile_gain=0.3))
    assert result is not None and result.baseline is not None
    assert result.baseline.provenance["bridge_ends_estimator"] == "moduli-box"
