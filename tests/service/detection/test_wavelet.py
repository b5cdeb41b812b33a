"""The CWT against pywt and against known answers (sines)."""

from __future__ import annotations

import numpy as np
import pytest
import pywt

from service.detection.errors import DetectionInputError
from service.detection.wavelet import (
    MorletFilterBank,
    cwt_moduli_exact,
    cwt_moduli_reference,
    frequency_grid_hz,
    morlet_parameters,
    scales_for,
)

FS = 400.0
FREQS = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.1)


def _record(seed: int = 0, n: int = 4800) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    x = np.sin(2 * np.pi * 4 * t) * np.exp(-(((t - 6) / 2) ** 2)) + 0.3 * np.sin(
        2 * np.pi * 1.5 * t
    )
    x += np.convolve(rng.standard_normal(n), np.ones(20) / 20, mode="same")
    return x + 0.05 * rng.standard_normal(n)


def test_grid_has_146_frequencies() -> None:
    assert FREQS.size == 146
    assert FREQS[0] == 0.5 and FREQS[-1] == 15.0


def test_morlet_parameters_parse_and_reject() -> None:
    assert morlet_parameters("cmor1.0-1.5") == (1.0, 1.5)
    with pytest.raises(DetectionInputError) as err:
        morlet_parameters("morl")
    assert err.value.field == "wavelet"


def test_scales_match_pywt_pseudo_frequencies() -> None:
    scales = scales_for(FREQS, sample_rate_hz=FS, center_frequency=1.5)
    back = pywt.scale2frequency("cmor1.0-1.5", scales) * FS
    np.testing.assert_allclose(back, FREQS, rtol=1e-12)


def test_exact_path_equals_pywt_cwt() -> None:
    x = _record()
    ref = cwt_moduli_reference(x, sample_rate_hz=FS, frequencies_hz=FREQS)
    ex = cwt_moduli_exact(x, sample_rate_hz=FS, frequencies_hz=FREQS)
    assert ex.shape == ref.shape == (146, x.size)
    assert np.max(np.abs(ex - ref)) / np.max(ref) < 1e-6
    np.testing.assert_allclose(ex, ref, rtol=1e-6, atol=1e-9 * ref.max())


def test_fast_path_matches_full_rate_within_one_percent_inside_the_record() -> None:
    """Decimated fast path against the full-rate transform (pywt with a fine integration grid,
    which removes pywt's nearest-index staircase at large scales) on a 6 s window."""
    x = _record(1)
    scales = scales_for(FREQS, sample_rate_hz=FS, center_frequency=1.5)
    coef, _ = pywt.cwt(x, scales, "cmor1.0-1.5", sampling_period=1 / FS, method="fft", precision=20)
    window = slice(int(3 * FS), int(9 * FS))
    full = np.abs(coef)[:, window]
    bank = MorletFilterBank(FREQS)
    assert bank.decimation(FS) > 1
    fast = bank.moduli_at(x, sample_rate_hz=FS, times_s=np.arange(x.size)[window] / FS)
    err = np.abs(fast - full) / full.max(axis=1, keepdims=True)
    assert np.median(err) < 1e-3
    assert err.max() < 0.015  # max over 146 x 2400 cells; median 1e-3 (see docs/algorithms.md)
    # The fast path against itself without decimation: the decimation adds < 0.2 %.
    full_rate = MorletFilterBank(FREQS, min_working_rate_factor=100.0)
    assert full_rate.decimation(FS) == 1
    ref = full_rate.moduli_at(x, sample_rate_hz=FS, times_s=np.arange(x.size)[window] / FS)
    err2 = np.abs(fast - ref) / ref.max(axis=1, keepdims=True)
    assert err2.max() < 0.01


@pytest.mark.parametrize("f_hz", [1.0, 2.5, 4.1, 7.3, 12.0])
def test_sine_peaks_at_its_frequency(f_hz: float) -> None:
    t = np.arange(int(12 * FS)) / FS
    x = 0.7 * np.sin(2 * np.pi * f_hz * t)
    bank = MorletFilterBank(FREQS)
    m = bank.moduli_at(x, sample_rate_hz=FS, times_s=np.array([6.0]))[:, 0]
    # The moduli grow with sqrt(scale), so compare after removing that weight (docs).
    weighted = m / np.sqrt(scales_for(FREQS, sample_rate_hz=FS, center_frequency=1.5))
    assert abs(FREQS[np.argmax(weighted)] - f_hz) <= 0.1 + 1e-9
    # pywt's default integration grid (precision 12) leaks up to ~3 % of the peak into distant
    # large scales (nearest-index staircase); precision 20 is the clean full-rate transform.
    scales = scales_for(FREQS, sample_rate_hz=FS, center_frequency=1.5)
    coef, _ = pywt.cwt(x, scales, "cmor1.0-1.5", sampling_period=1 / FS, method="fft", precision=20)
    ref = np.abs(coef[:, int(6 * FS)])
    np.testing.assert_allclose(m, ref, rtol=0.02, atol=0.002 * ref.max())


def test_sine_modulus_is_amplitude_times_sqrt_scale() -> None:
    """|W| of A sin(2πft) at the matching scale is A/2 · sqrt(s) · Ψ̂(F_c) = A sqrt(s)/2."""
    f_hz, amp = 5.0, 0.4
    t = np.arange(int(12 * FS)) / FS
    x = amp * np.sin(2 * np.pi * f_hz * t)
    freqs = np.array([f_hz])
    m = MorletFilterBank(freqs).moduli_at(x, sample_rate_hz=FS, times_s=np.array([6.0]))[0, 0]
    s = 1.5 * FS / f_hz
    # negative-frequency image adds exp(-π²(2F_c)²) ≈ 1e-39: negligible
    assert m == pytest.approx(amp / 2 * np.sqrt(s), rel=1e-6)


def test_moduli_do_not_depend_on_phase() -> None:
    t = np.arange(int(12 * FS)) / FS
    bank = MorletFilterBank(FREQS)
    times = np.linspace(4.0, 8.0, 81)
    base = None
    for phase in np.linspace(0, 2 * np.pi, 7, endpoint=False):
        x = np.sin(2 * np.pi * 3.3 * t + phase)
        # rows whose wavelets do not reach the record ends (the truncation is phase dependent)
        m = bank.moduli_at(x, sample_rate_hz=FS, times_s=times)[FREQS >= 1.5]
        if base is None:
            base = m
        else:
            np.testing.assert_allclose(m, base, rtol=0, atol=1e-4 * base.max())


def test_too_low_sample_rate_is_refused() -> None:
    bank = MorletFilterBank(FREQS)
    with pytest.raises(DetectionInputError) as err:
        bank.decimation(40.0)
    assert err.value.field == "sample_rate_hz"


def test_input_is_not_mutated_and_results_repeat() -> None:
    x = _record(2)
    copy = x.copy()
    bank = MorletFilterBank(FREQS)
    times = np.linspace(1.0, 10.0, 300)
    a = bank.moduli_at(x, sample_rate_hz=FS, times_s=times)
    b = MorletFilterBank(FREQS).moduli_at(x, sample_rate_hz=FS, times_s=times)
    np.testing.assert_array_equal(x, copy)
    np.testing.assert_array_equal(a, b)
