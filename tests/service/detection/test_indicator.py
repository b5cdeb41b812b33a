"""The improved indicator's location: wavelet footprint and the short-row median (known answers)."""

from __future__ import annotations

import numpy as np
import pytest
import pywt

from service.detection.indicator import (
    LOCATION_FOOTPRINT_M,
    location_from_scores,
    location_rows,
    profile_from_scores,
    wavelet_footprint_m,
)
from service.detection.wavelet import frequency_grid_hz

FREQS = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.1)
POS = np.arange(0.0, 121.0)


def test_footprint_is_the_standard_deviation_of_the_morlet_envelope() -> None:
    """PyWavelets' cmor1.0-1.5 at unit scale: the envelope |ψ(t)|, read as a density, has
    variance F_b/2; at f Hz the scale is F_c/f seconds, so 10 Hz at 29 m/s is 3.08 m."""
    psi, t = pywt.ContinuousWavelet("cmor1.0-1.5").wavefun(level=14)
    env = np.abs(psi)
    var = float(np.sum(t * t * env) / np.sum(env))
    assert var == pytest.approx(0.5, rel=1e-3)
    fp = wavelet_footprint_m(np.array([10.0, 3.0]), f_b=1.0, f_c=1.5, speed_m_s=29.0)
    assert fp[0] == pytest.approx(29.0 * 0.15 * np.sqrt(var), rel=1e-3)
    assert fp[0] == pytest.approx(3.076, abs=1e-3) and fp[1] == pytest.approx(10.25, abs=1e-2)


def test_location_rows_are_those_shorter_than_the_footprint() -> None:
    rows = location_rows(FREQS, f_b=1.0, f_c=1.5, speed_m_s=29.17)
    f_min = 29.17 * 1.5 * np.sqrt(0.5) / LOCATION_FOOTPRINT_M  # 6.19 Hz
    assert np.array_equal(rows, FREQS >= f_min - 1e-9)
    # a speed so high that no row qualifies: every row is used
    assert location_rows(FREQS, f_b=1.0, f_c=1.5, speed_m_s=1e4).all()


def _noise() -> np.ndarray:
    return np.random.default_rng(3).standard_normal((FREQS.size, POS.size))


def test_the_short_rows_place_the_change_where_they_peak() -> None:
    """A 7 σ change at 40 m in the rows from 9 Hz and a broad, larger one at 90 m in the rows
    below 6 Hz (long ones at 29 m/s): T peaks at 90 m, the short-row median says 40 m."""
    z = _noise()
    high, low = FREQS >= 9.0, FREQS < 6.0
    z[high] += 7.0 * np.exp(-(((POS - 40.0) / 2.0) ** 2))
    z[low] += 12.0 * np.exp(-(((POS - 90.0) / 15.0) ** 2))
    rows = location_rows(FREQS, f_b=1.0, f_c=1.5, speed_m_s=29.17)
    assert abs(POS[np.argmax(profile_from_scores(z))] - 90.0) <= 3.0
    assert location_from_scores(z, POS, rows) == 40.0


def test_without_a_5_sigma_cell_in_the_short_rows_the_location_is_the_argmax_of_t() -> None:
    z = _noise() * 0.5
    z[FREQS < 3.0] += 9.0 * np.exp(-(((POS - 90.0) / 15.0) ** 2))
    rows = location_rows(FREQS, f_b=1.0, f_c=1.5, speed_m_s=29.17)
    assert float(np.max(z[rows] ** 2)) < 25.0
    assert location_from_scores(z, POS, rows) == 90.0
