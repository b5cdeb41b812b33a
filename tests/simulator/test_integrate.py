"""Coupled vehicle–bridge(–track) integration against known answers (§2, §3.2)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose
from sim_support import QC_FS_HZ, qc_integrator

from simulator.assembly import band_to_dense
from simulator.bridge import BridgeParams, foundation_stiffnesses
from simulator.integrate import (
    _env_pair,
    _env_solve,
    prepare,
    simulate_crossing,
    simulate_crossing_reference,
)
from simulator.interaction import build_structure
from simulator.profile import Profile, zero_profile
from simulator.track import TrackParams
from simulator.vehicle import CarriageParams, QuarterCarParams, carriage, quarter_car


def _dof(structure, kind: str, x_m: float) -> int:  # type: ignore[no-untyped-def]
    m = structure.matrices
    return next(
        i
        for i, (x, k) in enumerate(zip(m.positions_m, m.kinds, strict=True))
        if k == kind and abs(x - x_m) < 1e-9
    )


def test_envelope_solver_and_products_match_dense() -> None:
    rng = np.random.default_rng(0)
    p = BridgeParams(spans_m=(20.0, 20.0))
    st = build_structure(
        bridge=p,
        foundation_stiffness_n_m=foundation_stiffnesses(p),
        track=TrackParams(),
        x_start_m=-5.0,
        x_end_m=45.0,
    )
    integ = prepare(st, dt_s=1e-3, windowed=False)
    wf = integ.window(0, st.n_dofs, 0, st.contact_x_left_m.size)
    env = wf.envelope
    b = rng.standard_normal(st.n_dofs)
    x = b.copy()
    _env_solve(env.ptr, env.first, wf.l_values, wf.inv, x)
    assert_allclose(x, scipy.linalg.solve(band_to_dense(integ.s_band), b), rtol=1e-8, atol=1e-14)
    y = rng.standard_normal(st.n_dofs)
    out = np.zeros(st.n_dofs)
    _env_pair(env.ptr, env.first, wf.k_values, b, wf.c_values, y, out)
    mats = st.matrices
    expected = band_to_dense(mats.stiffness) @ b + band_to_dense(mats.damping) @ y
    assert_allclose(out, expected, rtol=1e-10, atol=1e-6)
    assert np.diff(env.ptr).mean() < mats.bandwidth + 1  # the envelope is narrower than the band


def test_crawling_vehicle_midspan_deflection_is_pl3_over_48ei() -> None:
    p = BridgeParams(spans_m=(20.0,))
    integ = qc_integrator(p, dt_s=1 / 100)
    veh = quarter_car(QuarterCarParams())
    mid = _dof(integ.structure, "deck_deflection", 10.0)
    speed = 0.5
    r = simulate_crossing(
        integ,
        veh,
        zero_profile(),
        x_lead_start_m=-2.0,
        speed_m_s=speed,
        n_samples=int(24 / speed * 100) + 1,
        record_dofs=np.array([mid]),
    )
    x = -2.0 + speed * r.time_s
    at_mid = r.recorded_displacement_m[np.argmin(np.abs(x - 10.0)), 0]
    expected = -veh.total_weight_n * 20.0**3 / (48 * p.flexural_rigidity_n_m2)
    assert at_mid == pytest.approx(expected, rel=0.02)
    # the wheel force is the vehicle's weight while crawling
    assert_allclose(r.contact_force_n[1:, 0], veh.total_weight_n, rtol=1e-3)


@pytest.mark.parametrize("with_track", [False, True])
def test_at_rest_on_a_smooth_rail_stays_at_rest(with_track: bool) -> None:
    p = BridgeParams(spans_m=(20.0, 20.0))
    st = build_structure(
        bridge=p,
        foundation_stiffness_n_m=foundation_stiffnesses(p),
        track=TrackParams() if with_track else None,
        x_start_m=-30.0,
        x_end_m=60.0,
    )
    integ = prepare(st, dt_s=1 / 400)
    veh = carriage(CarriageParams())
    r = simulate_crossing(
        integ, veh, zero_profile(), x_lead_start_m=30.0, speed_m_s=0.0, n_samples=400
    )
    assert np.max(np.abs(r.sensor_accel_m_s2)) < 1e-9
    assert r.static_displacement_m.min() < -1e-4  # the bridge does carry the carriage
    assert_allclose(r.contact_force_n[1:].sum(axis=1), veh.total_weight_n, rtol=1e-9)


def _qc_rms(integ, profile: Profile, *, fs: float, substeps: int, speed: float) -> float:  # type: ignore[no-untyped-def]
    veh = quarter_car(QuarterCarParams())
    n = int((50 + 160 + 50) / speed * fs) + 1
    r = simulate_crossing(
        integ, veh, profile, x_lead_start_m=-50.0, speed_m_s=speed, n_samples=n, substeps=substeps
    )
    return float(np.sqrt(np.mean(r.sensor_accel_m_s2**2)))


def test_halving_the_time_step_changes_bogie_rms_by_under_1_percent(
    eight_span: BridgeParams, fra_profile: Profile
) -> None:
    speed = 80 / 3.6
    coarse = _qc_rms(
        qc_integrator(eight_span, dt_s=1 / QC_FS_HZ),
        fra_profile,
        fs=QC_FS_HZ,
        substeps=1,
        speed=speed,
    )
    fine = _qc_rms(
        qc_integrator(eight_span, dt_s=1 / (2 * QC_FS_HZ)),
        fra_profile,
        fs=QC_FS_HZ,
        substeps=2,
        speed=speed,
    )
    assert coarse > 0.1
    assert abs(coarse - fine) / fine < 0.01


@pytest.mark.slow
def test_halving_the_time_step_with_track_and_carriage(fra_profile: Profile) -> None:
    p = BridgeParams(spans_m=(20.0,) * 2)
    st = build_structure(
        bridge=p,
        foundation_stiffness_n_m=foundation_stiffnesses(p),
        track=TrackParams(),
        x_start_m=-75.0,
        x_end_m=75.0,
    )
    veh = carriage(CarriageParams())
    speed = 105 / 3.6
    out = []
    for sub in (1, 2):
        integ = prepare(st, dt_s=1 / (400 * sub))
        n = int(100 / speed * 400) + 1
        r = simulate_crossing(
            integ,
            veh,
            fra_profile,
            x_lead_start_m=-40.0,
            speed_m_s=speed,
            n_samples=n,
            substeps=sub,
        )
        out.append(float(np.sqrt(np.mean(r.sensor_accel_m_s2**2))))
    assert abs(out[0] - out[1]) / out[1] < 0.01


def test_scour_at_60m_changes_the_bogie_response_most_around_60m(
    eight_span: BridgeParams, fra_profile: Profile
) -> None:
    """§3.2 / Fig. 5: quarter car at 80 km/h, same vehicle, healthy versus 30 % at 60 m."""
    speed = 80 / 3.6
    veh = quarter_car(QuarterCarParams())
    n = int((50 + 160 + 50) / speed * QC_FS_HZ) + 1
    acc = {}
    for scoured in (False, True):
        integ = qc_integrator(
            eight_span,
            scour_pier_m=60.0 if scoured else None,
            severity=0.3 if scoured else 0.0,
            dt_s=1 / QC_FS_HZ,
        )
        acc[scoured] = simulate_crossing(
            integ, veh, fra_profile, x_lead_start_m=-50.0, speed_m_s=speed, n_samples=n
        ).sensor_accel_m_s2
    x = -50.0 + speed * np.arange(n) / QC_FS_HZ
    diff = np.abs(acc[True] - acc[False])
    assert np.max(diff[x < 0]) == 0.0  # identical before the bridge

    def band_rms(lo: float, hi: float) -> float:
        sel = (x >= lo) & (x < hi)
        return float(np.sqrt(np.mean(diff[sel] ** 2)))

    centres = np.arange(5.0, 160.0, 5.0)
    rms = np.array([band_rms(c - 10.0, c + 10.0) for c in centres])
    assert 45.0 <= centres[np.argmax(rms)] <= 85.0
    assert band_rms(40.0, 90.0) > 3 * max(band_rms(0.0, 30.0), band_rms(120.0, 160.0))


def _short_track_structure():  # type: ignore[no-untyped-def]
    p = BridgeParams(spans_m=(20.0, 20.0))
    return build_structure(
        bridge=p,
        foundation_stiffness_n_m=foundation_stiffnesses(p),
        track=TrackParams(),
        x_start_m=-80.0,
        x_end_m=90.0,
    )


def test_fast_kernel_matches_the_plain_splu_reference(fra_profile: Profile) -> None:
    st = _short_track_structure()
    veh = carriage(CarriageParams())
    kw = {"x_lead_start_m": -8.0, "speed_m_s": 25.0, "n_samples": 240}
    fast = simulate_crossing(
        prepare(st, dt_s=1 / 400, windowed=False), veh, fra_profile, **kw
    ).sensor_accel_m_s2
    ref = simulate_crossing_reference(st, veh, fra_profile, dt_s=1 / 400, alpha=-0.05, **kw)
    assert np.sqrt(np.mean(ref**2)) > 0.1
    assert_allclose(fast, ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)))


def test_active_window_matches_the_whole_structure(fra_profile: Profile) -> None:
    st = _short_track_structure()
    veh = carriage(CarriageParams())
    speed = 29.0
    kw = {
        "x_lead_start_m": -40.0,
        "speed_m_s": speed,
        "n_samples": int(105 / speed * 400),
    }
    windowed = prepare(st, dt_s=1 / 400)
    full = simulate_crossing(prepare(st, dt_s=1 / 400, windowed=False), veh, fra_profile, **kw)
    win = simulate_crossing(windowed, veh, fra_profile, **kw)
    assert windowed.cached_windows > 5  # the window did move
    rms = np.sqrt(np.mean(full.sensor_accel_m_s2**2))
    assert np.max(np.abs(win.sensor_accel_m_s2 - full.sensor_accel_m_s2)) < 1e-4 * rms


def test_condensed_idle_track_stays_close_to_the_whole_structure(fra_profile: Profile) -> None:
    st = _short_track_structure()
    veh = carriage(CarriageParams())
    speed = 29.0
    kw = {"x_lead_start_m": -40.0, "speed_m_s": speed, "n_samples": int(105 / speed * 400)}
    full = simulate_crossing(prepare(st, dt_s=1 / 400, windowed=False), veh, fra_profile, **kw)
    cond_integ = prepare(st, dt_s=1 / 400, condense_idle_track=True)
    cond = simulate_crossing(cond_integ, veh, fra_profile, **kw)
    assert any(w.slaves.size for w in cond_integ._cache.values())  # track was condensed
    ref = full.sensor_accel_m_s2
    rms = np.sqrt(np.mean(ref**2))
    err = cond.sensor_accel_m_s2 - ref
    assert np.sqrt(np.mean(err**2)) < 0.01 * rms
    assert np.max(np.abs(err)) < 0.05 * rms


@pytest.mark.slow
def test_carriage_on_track_feels_scour_at_40m_most_around_40m(fra_profile: Profile) -> None:
    """The §5 model (carriage, track, 6 spans), same vehicle, healthy vs 30 % at 40 m."""
    p = BridgeParams(spans_m=(20.0,) * 6)
    veh = carriage(CarriageParams())
    speed = 105 / 3.6
    n = int((40.0 + 120.0 + 40.0) / speed * 400) + 1
    acc = {}
    for scoured in (False, True):
        kf = foundation_stiffnesses(
            p, scour_pier_m=40.0 if scoured else None, severity=0.3 if scoured else 0.0
        )
        st = build_structure(
            bridge=p,
            foundation_stiffness_n_m=kf,
            track=TrackParams(),
            x_start_m=-40.0 - 21.0 - 15.0,
            x_end_m=120.0 + 40.0 + 15.0,
        )
        acc[scoured] = simulate_crossing(
            prepare(st, dt_s=1 / 400),
            veh,
            fra_profile,
            x_lead_start_m=-40.0,
            speed_m_s=speed,
            n_samples=n,
        ).sensor_accel_m_s2
    x = -40.0 + speed * np.arange(n) / 400
    diff = np.abs(acc[True] - acc[False])
    assert np.max(diff[x < -15.0]) < 1e-9  # no difference before the bridge
    centres = np.arange(5.0, 120.0, 5.0)
    rms = [float(np.sqrt(np.mean(diff[(x >= c - 10) & (x < c + 10)] ** 2))) for c in centres]
    assert 25.0 <= centres[int(np.argmax(rms))] <= 65.0
