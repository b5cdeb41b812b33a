"""Coupled vehicle–structure time integration (HHT-alpha; alpha = 0: Newmark average acceleration).

Method
------
Both subsystems use the HHT-alpha scheme in acceleration form with the same step ``dt``:

    M a_{n+1} + (1 + alpha) (C v_{n+1} + K u_{n+1}) - alpha (C v_n + K u_n) = F_eff,
    u_{n+1} = u* + beta dt^2 a_{n+1},   v_{n+1} = v* + gamma dt a_{n+1},
    beta = (1 - alpha)^2 / 4,   gamma = 1/2 - alpha,

so that ``S a_{n+1} = R`` with the constant ``S = M + (1 + alpha)(gamma dt C + beta dt^2 K)``.
The structure's ``S`` (banded, DOFs ordered by position) is Cholesky-factorised **once**; its
inverse columns at the contact DOFs (rail, or deck without track) are precomputed. The wheels are
held on the rail at displacement level at every step, ``w_j = N_j^T u + r(x_j)`` (Eq. 1): with
``a = a0 - S^-1 L Lambda`` (structure) and ``a_v = a_v0 + S_v^-1 G Lambda`` (vehicle) the
constraint becomes a small ``n_w x n_w`` Schur-complement system for the effective contact forces
``Lambda`` (4 x 4 for the carriage), solved exactly at every step. So the moving contact is
coupled exactly without refactorising anything. Numerical damping (``alpha < 0``) removes the
period-2 oscillation that a displacement-level constraint excites in the undamped trapezoidal
rule; it vanishes as ``dt -> 0``.

Gravity acts on the vehicle masses only; the structure's own weight is in its reference state.
The integration starts from the coupled static equilibrium at the initial position, so a vehicle
at rest on a smooth rail stays at rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from simulator.errors import GeometryError, ScenarioError
from simulator.interaction import Structure
from simulator.profile import Profile
from simulator.vehicle import VehicleModel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


# --------------------------------------------------------------------------- numba kernels


@numba.njit(cache=True)
def _chol_solve(lb: FloatArray, rhs: FloatArray) -> None:  # pragma: no cover - jit
    """Solve ``L L^T x = rhs`` in place; ``lb`` lower banded Cholesky factor (b+1, n)."""
    b1, n = lb.shape
    b = b1 - 1
    for j in range(n):
        yj = rhs[j] / lb[0, j]
        rhs[j] = yj
        top = min(b, n - 1 - j)
        for k in range(1, top + 1):
            rhs[j + k] -= lb[k, j] * yj
    for j in range(n - 1, -1, -1):
        s = rhs[j]
        top = min(b, n - 1 - j)
        for k in range(1, top + 1):
            s -= lb[k, j] * rhs[j + k]
        rhs[j] = s / lb[0, j]


@numba.njit(cache=True)
def _pair_matvec(
    ab: FloatArray, x: FloatArray, bb: FloatArray, y: FloatArray, out: FloatArray
) -> None:  # pragma: no cover - jit
    """``out = A x + B y`` for symmetric lower-banded A, B of the same shape (b+1, n)."""
    b1, n = ab.shape
    for i in range(n):
        out[i] = ab[0, i] * x[i] + bb[0, i] * y[i]
    for k in range(1, b1):
        for j in range(n - k):
            a = ab[k, j]
            c = bb[k, j]
            out[j + k] += a * x[j] + c * y[j]
            out[j] += a * x[j + k] + c * y[j + k]


@numba.njit(cache=True)
def _matvec(ab: FloatArray, x: FloatArray, out: FloatArray) -> None:  # pragma: no cover - jit
    """``out = A x`` for a symmetric lower-banded A (b+1, n)."""
    b1, n = ab.shape
    for i in range(n):
        out[i] = ab[0, i] * x[i]
    for k in range(1, b1):
        for j in range(n - k):
            a = ab[k, j]
            out[j + k] += a * x[j]
            out[j] += a * x[j + k]


@numba.njit(cache=True)
def _inverse_columns(lb: FloatArray, dofs: IntArray) -> FloatArray:  # pragma: no cover - jit
    """Columns of ``S^-1`` for the given DOFs, shape (len(dofs), n)."""
    n = lb.shape[1]
    out = np.zeros((dofs.size, n))
    for i in range(dofs.size):
        col = np.zeros(n)
        col[dofs[i]] = 1.0
        _chol_solve(lb, col)
        out[i, :] = col
    return out


@numba.njit(cache=True)
def _locate(
    x: float, xl: FloatArray, le: FloatArray, edofs: IntArray, nvec: FloatArray, dvec: IntArray
) -> int:  # pragma: no cover - jit
    """Fill Hermite weights ``nvec`` and DOFs ``dvec`` (-1 = none) of the rail under ``x``.

    Returns 0 on a contact element, 1 on rigid ground before the first element, 2 after the last.
    """
    e = np.searchsorted(xl, x, side="right") - 1
    for i in range(4):
        nvec[i] = 0.0
        dvec[i] = -1
    if e < 0:
        return 1
    ln = le[e]
    if x > xl[e] + ln:
        return 2
    xi = (x - xl[e]) / ln
    nvec[0] = 1.0 - 3.0 * xi * xi + 2.0 * xi * xi * xi
    nvec[1] = ln * (xi - 2.0 * xi * xi + xi * xi * xi)
    nvec[2] = 3.0 * xi * xi - 2.0 * xi * xi * xi
    nvec[3] = ln * (-xi * xi + xi * xi * xi)
    for i in range(4):
        dvec[i] = edofs[e, i]
    return 0


@numba.njit(cache=True)
def _profile_at(x: float, x0: float, dx: float, z: FloatArray) -> float:  # pragma: no cover
    s = (x - x0) / dx
    i = int(np.floor(s))
    if i < 0:
        i = 0
    if i > z.size - 2:
        i = z.size - 2
    f = s - i
    return z[i] * (1.0 - f) + z[i + 1] * f


@numba.njit(cache=True)
def _crossing_loop(
    kb: FloatArray,
    cb: FloatArray,
    mb: FloatArray,
    sfac: FloatArray,
    cols: FloatArray,
    cmap: IntArray,
    xl: FloatArray,
    le: FloatArray,
    edofs: IntArray,
    with_track: bool,
    kv: FloatArray,
    cv: FloatArray,
    sv_inv: FloatArray,
    fg: FloatArray,
    wheel_dofs: IntArray,
    wheel_off: FloatArray,
    sensor: int,
    prof_x0: float,
    prof_dx: float,
    prof_z: FloatArray,
    x_lead0: float,
    speed: float,
    dt: float,
    n_out: int,
    sub: int,
    alpha: float,
    u: FloatArray,
    v: FloatArray,
    q: FloatArray,
    qd: FloatArray,
    rec_dofs: IntArray,
    out_acc: FloatArray,
    out_rec: FloatArray,
    out_force: FloatArray,
) -> int:  # pragma: no cover - jit
    """Integrate ``(n_out - 1) * sub`` steps; fill the outputs at every ``sub``-th step.

    Returns 0, or 1 + the output index at which a wheel left the modelled track.
    """
    n = kb.shape[1]
    nv = kv.shape[0]
    nw = wheel_dofs.size
    beta = (1.0 - alpha) ** 2 / 4.0
    gamma = 0.5 - alpha
    bdt2 = beta * dt * dt
    a = np.zeros(n)
    qdd = np.zeros(nv)
    # Q = C v + K u (structure, vehicle) for the alpha-terms
    qs_struct = np.zeros(n)
    _pair_matvec(cb, v, kb, u, qs_struct)
    qv = cv @ qd + kv @ q
    us = np.empty(n)
    vs = np.empty(n)
    p = np.empty(n)
    rs = np.empty(n)
    tmp = np.empty(n)
    nmat = np.zeros((nw, 4))
    dmat = np.zeros((nw, 4), dtype=np.int64)
    nvec = np.zeros(4)
    dvec = np.zeros(4, dtype=np.int64)
    h = np.zeros((nw, nw))
    rhs = np.zeros(nw)
    # initial outputs
    out_acc[0] = qdd[sensor]
    for r in range(rec_dofs.size):
        out_rec[0, r] = u[rec_dofs[r]]
    step = 0
    n_steps = (n_out - 1) * sub
    for step in range(1, n_steps + 1):
        t = step * dt
        # --- structure predictor and free acceleration
        for i in range(n):
            us[i] = u[i] + dt * v[i] + (0.5 - beta) * dt * dt * a[i]
            vs[i] = v[i] + (1.0 - gamma) * dt * a[i]
        _pair_matvec(cb, vs, kb, us, p)
        for i in range(n):
            rs[i] = -(1.0 + alpha) * p[i] + alpha * qs_struct[i]
            tmp[i] = rs[i]
        _chol_solve(sfac, tmp)  # tmp = a0
        # --- vehicle predictor and free acceleration
        qsv = q + dt * qd + (0.5 - beta) * dt * dt * qdd
        qdsv = qd + (1.0 - gamma) * dt * qdd
        pv = cv @ qdsv + kv @ qsv
        rv = fg - (1.0 + alpha) * pv + alpha * qv
        aq0 = sv_inv @ rv
        # --- contact geometry at t_{n+1}
        for j in range(nw):
            xj = x_lead0 + speed * t + wheel_off[j]
            where = _locate(xj, xl, le, edofs, nvec, dvec)
            if where != 0 and with_track:
                return 1 + step // sub
            for i in range(4):
                nmat[j, i] = nvec[i]
                dmat[j, i] = dvec[i]
        # --- Schur complement of the constraints
        for j in range(nw):
            wj = wheel_dofs[j]
            xj = x_lead0 + speed * t + wheel_off[j]
            s = _profile_at(xj, prof_x0, prof_dx, prof_z) - qsv[wj] - bdt2 * aq0[wj]
            for i in range(4):
                d = dmat[j, i]
                if d >= 0:
                    s += nmat[j, i] * (us[d] + bdt2 * tmp[d])
            rhs[j] = s
            for k in range(nw):
                wk = wheel_dofs[k]
                hv = sv_inv[wj, wk]
                for i in range(4):
                    d = dmat[j, i]
                    if d < 0:
                        continue
                    for m in range(4):
                        e = dmat[k, m]
                        if e < 0:
                            continue
                        hv += nmat[j, i] * nmat[k, m] * cols[cmap[e], d]
                h[j, k] = bdt2 * hv
        lam = np.linalg.solve(h, rhs)
        # --- accelerations
        for j in range(nw):
            for i in range(4):
                d = dmat[j, i]
                if d < 0:
                    continue
                c = lam[j] * nmat[j, i]
                row = cmap[d]
                for r in range(n):
                    tmp[r] -= c * cols[row, r]
                rs[d] -= c
        for i in range(n):
            a[i] = tmp[i]
            u[i] = us[i] + bdt2 * a[i]
            v[i] = vs[i] + gamma * dt * a[i]
        qdd = aq0.copy()
        for j in range(nw):
            for i in range(nv):
                qdd[i] += sv_inv[i, wheel_dofs[j]] * lam[j]
        q = qsv + bdt2 * qdd
        qd = qdsv + gamma * dt * qdd
        if alpha != 0.0:
            _matvec(mb, a, tmp)
            for i in range(n):
                qs_struct[i] = p[i] + (rs[i] - tmp[i]) / (1.0 + alpha)
            qv = cv @ qd + kv @ q
        if step % sub == 0:
            o = step // sub
            out_acc[o] = qdd[sensor]
            for r in range(rec_dofs.size):
                out_rec[o, r] = u[rec_dofs[r]]
            for j in range(nw):
                out_force[o, j] = lam[j]
    return 0


# --------------------------------------------------------------------------- Python layer


@dataclass(frozen=True)
class Integrator:
    """A structure prepared for a fixed time step: factorised ``S`` and its contact columns.

    Build with :func:`prepare`; reuse for every crossing with the same structure and ``dt``.
    """

    structure: Structure
    dt_s: float
    alpha: float
    s_factor: FloatArray
    k_factor: FloatArray
    contact_columns: FloatArray
    contact_map: IntArray


def prepare(structure: Structure, *, dt_s: float, alpha: float = -0.05) -> Integrator:
    """Factorise the effective stiffness for time step ``dt_s`` [s] and HHT ``alpha``."""
    if not dt_s > 0:
        raise ScenarioError("dt_s", "must be > 0")
    if not -1.0 / 3.0 <= alpha <= 0.0:
        raise ScenarioError("alpha", "HHT alpha must be in [-1/3, 0]")
    mats = structure.matrices
    beta = (1.0 - alpha) ** 2 / 4.0
    gamma = 0.5 - alpha
    s_band = mats.mass + (1.0 + alpha) * (
        gamma * dt_s * mats.damping + beta * dt_s**2 * mats.stiffness
    )
    s_fac = scipy.linalg.cholesky_banded(s_band, lower=True)
    k_fac = scipy.linalg.cholesky_banded(mats.stiffness, lower=True)
    cdofs = structure.contact_dof_set
    cmap = np.full(structure.n_dofs, -1, dtype=np.int64)
    cmap[cdofs] = np.arange(cdofs.size)
    cols = _inverse_columns(s_fac, cdofs.astype(np.int64))
    return Integrator(
        structure=structure,
        dt_s=float(dt_s),
        alpha=float(alpha),
        s_factor=s_fac,
        k_factor=k_fac,
        contact_columns=cols,
        contact_map=cmap,
    )


@dataclass(frozen=True)
class CrossingResult:
    """Output of one crossing sampled at ``1 / (sub * dt)``.

    Attributes
    ----------
    time_s : ndarray, shape (n_out,) [s]
    sensor_accel_m_s2 : ndarray, shape (n_out,)
        Vertical acceleration of the sensor DOF (leading bogie bounce). [m/s²]
    recorded_displacement_m : ndarray, shape (n_out, n_rec)
        Displacements of the requested structure DOFs. [m]
    contact_force_n : ndarray, shape (n_out, n_w)
        Effective wheel–rail contact forces (+ compression). [N]
    static_displacement_m : ndarray, shape (n,)
        Structure displacement of the initial static equilibrium. [m]
    """

    time_s: FloatArray
    sensor_accel_m_s2: FloatArray
    recorded_displacement_m: FloatArray
    contact_force_n: FloatArray
    static_displacement_m: FloatArray


def _wheel_vectors(
    integ: Integrator, x_m: FloatArray
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    st = integ.structure
    nw = x_m.size
    nmat = np.zeros((nw, 4))
    dmat = np.full((nw, 4), -1, dtype=np.int64)
    nvec = np.zeros(4)
    dvec = np.zeros(4, dtype=np.int64)
    for j in range(nw):
        where = _locate(
            float(x_m[j]), st.contact_x_left_m, st.contact_length_m, st.contact_dofs, nvec, dvec
        )
        if where != 0 and st.with_track:
            raise GeometryError(f"wheel at {x_m[j]:.3f} m is outside the modelled track")
        nmat[j] = nvec
        dmat[j] = dvec
    return nmat, dmat


def static_equilibrium(
    integ: Integrator, vehicle: VehicleModel, profile: Profile, *, x_lead_m: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Coupled static equilibrium with the sensor at ``x_lead_m`` [m].

    Returns
    -------
    u : ndarray, shape (n,)  structure displacement [m]
    q : ndarray, shape (n_v,)  vehicle displacement [m, rad]
    lam : ndarray, shape (n_w,)  contact forces [N]
    """
    x = x_lead_m + vehicle.wheel_offsets_m
    nmat, dmat = _wheel_vectors(integ, x)
    n = integ.structure.n_dofs
    nw = x.size
    lmat = np.zeros((n, nw))
    for j in range(nw):
        for i in range(4):
            if dmat[j, i] >= 0:
                lmat[dmat[j, i], j] += nmat[j, i]
    kinv_l = scipy.linalg.cho_solve_banded((integ.k_factor, True), lmat)
    hs = lmat.T @ kinv_l
    nv = vehicle.n_dofs
    g = np.zeros((nv, nw))
    g[vehicle.wheel_dofs, np.arange(nw)] = 1.0
    big = np.zeros((nv + nw, nv + nw))
    big[:nv, :nv] = vehicle.stiffness
    big[:nv, nv:] = -g
    big[nv:, :nv] = g.T
    big[nv:, nv:] = hs
    rhs = np.concatenate([vehicle.gravity_n, profile.at(x)])
    sol = np.linalg.solve(big, rhs)
    q, lam = sol[:nv], sol[nv:]
    u = -kinv_l @ lam
    return u, q, lam


def simulate_crossing(
    integ: Integrator,
    vehicle: VehicleModel,
    profile: Profile,
    *,
    x_lead_start_m: float,
    speed_m_s: float,
    n_samples: int,
    substeps: int = 1,
    record_dofs: IntArray | None = None,
) -> CrossingResult:
    """Integrate one crossing: the sensor starts at ``x_lead_start_m`` [m] (bridge start = 0).

    Samples are taken every ``substeps`` time steps, i.e. at ``1 / (substeps * dt)``. [Hz]
    """
    if speed_m_s < 0:
        raise ScenarioError("speed_m_s", "must be >= 0")
    if n_samples < 1:
        raise ScenarioError("n_samples", "must be >= 1")
    u, q, _ = static_equilibrium(integ, vehicle, profile, x_lead_m=x_lead_start_m)
    st = integ.structure
    mats = st.matrices
    v = np.zeros(st.n_dofs)
    qd = np.zeros(vehicle.n_dofs)
    # wheels already move along the profile slope
    x = x_lead_start_m + vehicle.wheel_offsets_m
    h = 1e-3
    qd[vehicle.wheel_dofs] = speed_m_s * (profile.at(x + h) - profile.at(x - h)) / (2 * h)
    beta = (1.0 - integ.alpha) ** 2 / 4.0
    gamma = 0.5 - integ.alpha
    dt = integ.dt_s
    sv = vehicle.mass + (1.0 + integ.alpha) * (
        gamma * dt * vehicle.damping + beta * dt**2 * vehicle.stiffness
    )
    sv_inv = np.asarray(np.linalg.inv(sv), dtype=np.float64)
    rec = np.zeros(0, dtype=np.int64) if record_dofs is None else np.asarray(record_dofs, np.int64)
    out_acc = np.zeros(n_samples)
    out_rec = np.zeros((n_samples, rec.size))
    out_force = np.zeros((n_samples, vehicle.wheel_dofs.size))
    code = _crossing_loop(
        mats.stiffness,
        mats.damping,
        mats.mass,
        integ.s_factor,
        integ.contact_columns,
        integ.contact_map,
        st.contact_x_left_m,
        st.contact_length_m,
        st.contact_dofs,
        st.with_track,
        vehicle.stiffness,
        vehicle.damping,
        sv_inv,
        vehicle.gravity_n,
        vehicle.wheel_dofs,
        vehicle.wheel_offsets_m,
        vehicle.sensor_dof,
        profile.x0_m,
        profile.dx_m,
        profile.elevation_m,
        float(x_lead_start_m),
        float(speed_m_s),
        dt,
        int(n_samples),
        int(substeps),
        integ.alpha,
        u.copy(),
        v,
        q.copy(),
        qd,
        rec,
        out_acc,
        out_rec,
        out_force,
    )
    if code != 0:
        raise GeometryError(
            f"a wheel left the modelled track at sample {code - 1}; extend the track"
        )
    time = np.asarray(np.arange(n_samples) * substeps * dt, dtype=np.float64)
    return CrossingResult(
        time_s=time,
        sensor_accel_m_s2=out_acc,
        recorded_displacement_m=out_rec,
        contact_force_n=out_force,
        static_displacement_m=u,
    )
