"""The bridge of §2.2 against Table 2, §3.2 and beam theory."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from sim_support import TABLE_2_HZ

from simulator.bridge import (
    BridgeParams,
    beam_element_matrices,
    bridge_matrices,
    foundation_stiffnesses,
    natural_frequencies_hz,
    rayleigh_coefficients,
)
from simulator.errors import ScenarioError


def test_table_2_frequencies_within_2_percent(eight_span: BridgeParams) -> None:
    f = natural_frequencies_hz(eight_span, n_modes=10)
    assert_allclose(f, TABLE_2_HZ, rtol=0.02)


def test_scour_at_60m_lowers_mode_1_to_about_3_61_hz(eight_span: BridgeParams) -> None:
    f = natural_frequencies_hz(eight_span, n_modes=1, scour_pier_m=60.0, severity=0.30)
    assert f[0] == pytest.approx(3.61, rel=0.01)
    assert f[0] < natural_frequencies_hz(eight_span, n_modes=1)[0]


def test_single_span_first_frequency_is_euler_bernoulli() -> None:
    p = BridgeParams(spans_m=(20.0,))
    f1 = np.pi / (2 * 20.0**2) * np.sqrt(p.flexural_rigidity_n_m2 / p.mass_kg_m)
    f = natural_frequencies_hz(p, n_modes=2)
    assert f[0] == pytest.approx(f1, rel=1e-4)
    assert f[1] == pytest.approx(4 * f1, rel=1e-3)


def test_element_has_rigid_body_modes_and_exact_mass() -> None:
    k, m = beam_element_matrices(length_m=1.5, flexural_rigidity_n_m2=2.0, mass_kg_m=3.0)
    translation = np.array([1.0, 0.0, 1.0, 0.0])
    rotation = np.array([-0.75, 1.0, 0.75, 1.0])
    assert_allclose(k @ translation, 0.0, atol=1e-12)
    assert_allclose(k @ rotation, 0.0, atol=1e-12)
    assert translation @ m @ translation == pytest.approx(3.0 * 1.5)
    assert_allclose(k, k.T)
    assert_allclose(m, m.T)


def test_static_midspan_deflection_of_a_simple_span() -> None:
    p = BridgeParams(spans_m=(20.0,))
    k, _ = bridge_matrices(p)
    # DOFs sorted by position: at x = 10 m the rotation comes first, then the deflection
    from simulator.assembly import Assembler, finish
    from simulator.bridge import add_bridge

    asm = Assembler()
    add_bridge(asm, p, foundation_stiffness_n_m=np.zeros(0))
    mats = finish(asm)
    mid = next(
        i
        for i, (x, kind) in enumerate(zip(mats.positions_m, mats.kinds, strict=True))
        if kind == "deck_deflection" and abs(x - 10.0) < 1e-9
    )
    f = np.zeros(k.shape[0])
    f[mid] = -1e5
    u = np.linalg.solve(k, f)
    assert u[mid] == pytest.approx(-1e5 * 20.0**3 / (48 * p.flexural_rigidity_n_m2), rel=1e-9)


def test_rayleigh_matches_the_ratio_at_both_frequencies() -> None:
    a0, a1 = rayleigh_coefficients(frequencies_hz=(3.7, 8.6), damping_ratio=0.03)
    for f in (3.7, 8.6):
        w = 2 * np.pi * f
        assert a0 / (2 * w) + a1 * w / 2 == pytest.approx(0.03)


def test_scour_must_hit_a_pier(eight_span: BridgeParams) -> None:
    with pytest.raises(ScenarioError) as err:
        foundation_stiffnesses(eight_span, scour_pier_m=55.0, severity=0.3)
    assert err.value.field == "scour_pier_m"
    k = foundation_stiffnesses(eight_span, scour_pier_m=60.0, severity=0.3)
    assert k[2] == pytest.approx(0.7 * 344e6)
    assert np.count_nonzero(k != 344e6) == 1


def test_bad_parameters_name_the_field() -> None:
    with pytest.raises(ScenarioError) as err:
        BridgeParams(spans_m=(20.0, -1.0))
    assert err.value.field == "spans_m"
    with pytest.raises(ScenarioError) as err:
        BridgeParams(foundation_stiffness_n_m=0.0)
    assert err.value.field == "foundation_stiffness_n_m"


def test_a_long_viaducts_modes_come_from_the_sparse_solver_and_match_the_dense_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The dense eigensolve is O(n³) time and O(n²) memory (60 spans: 15 s and 0.34 GB; a
    200-span viaduct would take minutes and GBs): above DENSE_EIGEN_MAX_DOFS the banded
    matrices are solved sparse by shift-invert, to the dense answer within 1e-8."""
    from simulator import bridge

    p = BridgeParams(spans_m=(20.0,) * 30)  # 1258 DOFs
    for scour in ({}, {"scour_pier_m": 200.0, "severity": 0.3}):
        sparse = natural_frequencies_hz(p, n_modes=12, **scour)  # type: ignore[arg-type]
        monkeypatch.setattr(bridge, "DENSE_EIGEN_MAX_DOFS", 10**9)
        dense = natural_frequencies_hz(p, n_modes=12, **scour)  # type: ignore[arg-type]
        monkeypatch.setattr(bridge, "DENSE_EIGEN_MAX_DOFS", 1000)
        assert_allclose(sparse, dense, rtol=1e-8)


def test_a_200_span_viaduct_has_its_first_modes_just_below_the_8_span_bridges() -> None:
    """A known answer for a long chain of equal spans on the same piers: its lowest modes
    crowd at the bottom of the band whose first eight modes the 8-span bridge of Table 2
    spreads over 3.69–4.33 Hz (the 8-span bridge's lowest: 3.675 Hz)."""
    f = natural_frequencies_hz(BridgeParams(spans_m=(20.0,) * 200), n_modes=10)
    lowest_8_span = natural_frequencies_hz(BridgeParams(), n_modes=1)[0]
    assert np.all(np.diff(f) >= 0)
    assert 3.6 < f[0] < lowest_8_span
    assert f[-1] - f[0] < 0.01
