"""Vehicles (Tables 1 and 3) and the FRA class 4 profile."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.signal
from numpy.testing import assert_allclose

from simulator.profile import FRA_CLASS_4, fra_psd_m2_per_rad_m, generate_profile
from simulator.vehicle import (
    GRAVITY_M_S2,
    CarriageParams,
    QuarterCarParams,
    carriage,
    fixed_wheel_frequencies_hz,
    quarter_car,
)


def test_quarter_car_bogie_frequency_is_6_55_hz() -> None:
    f = fixed_wheel_frequencies_hz(quarter_car(QuarterCarParams()))
    assert f[-1] == pytest.approx(6.55, rel=0.01)
    p = QuarterCarParams()
    uncoupled = np.sqrt((p.primary_stiffness_n_m + p.secondary_stiffness_n_m) / p.bogie_mass_kg)
    assert uncoupled / (2 * np.pi) == pytest.approx(6.55, abs=0.01)


def test_carriage_matrices_are_consistent() -> None:
    v = carriage(CarriageParams())
    assert v.n_dofs == 10
    assert_allclose(v.stiffness, v.stiffness.T)
    assert_allclose(v.damping, v.damping.T)
    # rigid bounce of everything and rigid pitch of the whole vehicle cost no strain energy
    bounce = np.zeros(10)
    bounce[[0, 2, 4, 6, 7, 8, 9]] = 1.0
    assert_allclose(v.stiffness @ bounce, 0.0, atol=1e-6)
    lv, a = 9.5, 1.28
    pitch = np.array([0.0, 1.0, lv, 1.0, -lv, 1.0, lv + a, lv - a, -lv + a, -lv - a])
    assert_allclose(v.stiffness @ pitch, 0.0, atol=1e-6)
    mass = 32e3 + 2 * 2615 + 4 * 1813
    assert v.total_weight_n == pytest.approx(mass * GRAVITY_M_S2)
    assert_allclose(v.wheel_offsets_m, [1.28, -1.28, -17.72, -20.28])


def test_profile_psd_matches_the_fra_formula_in_rad_per_m() -> None:
    prof = generate_profile(rng=np.random.default_rng(11), n_points=2**17)
    fs_per_m = 1 / prof.dx_m
    f_cyc, p_cyc = scipy.signal.welch(prof.elevation_m, fs=fs_per_m, nperseg=2**13)
    omega = 2 * np.pi * f_cyc  # rad/m
    p_rad = p_cyc / (2 * np.pi)  # one-sided PSD per rad/m
    band = (omega > 0.08) & (omega < 3.5)
    ratio = p_rad[band] / fra_psd_m2_per_rad_m(omega[band])
    # averaged over log-spaced bands the estimate must match within 20 %
    edges = np.geomspace(0.08, 3.5, 8)
    for lo, hi in itertools.pairwise(edges):
        sel = (omega[band] >= lo) & (omega[band] < hi)
        assert np.mean(ratio[sel]) == pytest.approx(1.0, rel=0.2), (lo, hi)
    # the wrong unit (cycles/m) would be off by 2 pi
    assert not np.mean(ratio) == pytest.approx(2 * np.pi, rel=0.5)


def test_profile_variance_equals_the_psd_integral() -> None:
    prof = generate_profile(rng=np.random.default_rng(3))
    lo = 2 * np.pi / FRA_CLASS_4.max_wavelength_m
    hi = 2 * np.pi / FRA_CLASS_4.min_wavelength_m
    om = np.linspace(lo, hi, 200_000)
    expected = np.trapezoid(fra_psd_m2_per_rad_m(om), om)
    # long-wavelength content makes the sample variance scatter; a generous bound
    assert np.var(prof.elevation_m) == pytest.approx(expected, rel=0.35)


def test_profile_is_reproducible_from_the_seed() -> None:
    a = generate_profile(rng=np.random.default_rng(7)).elevation_m
    b = generate_profile(rng=np.random.default_rng(7)).elevation_m
    c = generate_profile(rng=np.random.default_rng(8)).elevation_m
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
