"""Coupled vehicle–structure time integration (HHT-alpha; alpha = 0: Newmark average acceleration).

Method
------
Both subsystems use the HHT-alpha scheme in acceleration form with the same step ``dt``:

    M a_{n+1} + (1 + alpha) (C v_{n+1} + K u_{n+1}) - alpha (C v_n + K u_n) = F_eff,
    u_{n+1} = u* + beta dt^2 a_{n+1},   v_{n+1} = v* + gamma dt a_{n+1},
    beta = (1 - alpha)^2 / 4,   gamma = 1/2 - alpha,

so that ``S a_{n+1} = R`` with the constant ``S = M + (1 + alpha)(gamma dt C + beta dt^2 K)``.
The structure's ``S`` (banded, DOFs ordered by position) is Cholesky-factorised once; its
inverse columns at the contact DOFs are precomputed. The wheels are held on the rail at
displacement level at every step, ``w_j = N_j^T u + r(x_j)`` (Eq. 1): with
``a = a0 - S^-1 L Lambda`` (structure) and ``a_v = a_v0 + S_v^-1 G Lambda`` (vehicle) the
constraint is a small ``n_w x n_w`` Schur-complement system for the effective contact forces
``Lambda`` (4 x 4 for the carriage), solved exactly at every step: the moving contact is coupled
exactly without refactorising anything. Numerical damping (``alpha < 0``) removes the period-2
oscillation that a displacement-level constraint excites in the undamped trapezoidal rule.

Active window (track models)
----------------------------
Track on rigid subgrade far from the wheels is at rest (the rail's deflection decays like
``exp(-x / 1 m)``), and the bridge is at rest before the vehicle comes near it and no longer
influences the vehicle once it is far behind. So only a window of DOFs is integrated: the track
from ``window_margin_m`` behind the last wheel to ``window_margin_m`` ahead of the first, plus the
whole bridge with its track (and ``bridge_margin_m`` either side) whenever that window reaches
it. Since the DOFs are numbered by position the window is one contiguous index range, and its
matrices are slices of the global bands. The window advances in steps of ``window_step_m``; each
window's factorisation and contact columns are computed once and cached (they depend on position
only, not on speed or vehicle), so a dataset pays for them once per worker. DOFs that enter the
window are at rest; DOFs that leave never return. With ``windowed=False`` the whole structure is
integrated (the reference against which the window is tested).

Gravity acts on the vehicle masses only; the structure's own weight is in its reference state.
The integration starts from the coupled static equilibrium at the initial position, so a vehicle
at rest on a smooth rail stays at rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.linalg
import scipy.signal
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray

from simulator.errors import GeometryError, ScenarioError
from simulator.interaction import Structure
from simulator.profile import Profile
from simulator.scenario import MAX_HHT_ALPHA
from simulator.vehicle import VehicleModel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def hht_coefficients(alpha: float) -> tuple[float, float]:
    """``(beta, gamma)`` of the HHT-alpha scheme."""
    return (1.0 - alpha) ** 2 / 4.0, 0.5 - alpha


# --------------------------------------------------------------------------- numba kernels


@numba.njit(cache=True)
def _env_solve(
    ptr: IntArray, first: IntArray, lv: FloatArray, inv: FloatArray, rhs: FloatArray
) -> None:  # pragma: no cover - jit
    """Solve ``L L^T x = rhs`` in place, ``L`` in row-envelope storage.

    Row ``i`` of ``L`` holds columns ``first[i] .. i`` at ``lv[ptr[i] : ptr[i + 1]]``;
    ``inv = 1 / diag L``.
    """
    n = rhs.size
    for i in range(n):
        s = rhs[i]
        p0 = ptr[i] - first[i]
        for j in range(first[i], i):
            s -= lv[p0 + j] * rhs[j]
        rhs[i] = s * inv[i]
    for i in range(n - 1, -1, -1):
        xi = rhs[i] * inv[i]
        rhs[i] = xi
        p0 = ptr[i] - first[i]
        for j in range(first[i], i):
            rhs[j] -= lv[p0 + j] * xi


@numba.njit(cache=True)
def _env_pair(
    ptr: IntArray,
    first: IntArray,
    av: FloatArray,
    x: FloatArray,
    bv: FloatArray,
    y: FloatArray,
    out: FloatArray,
) -> None:  # pragma: no cover - jit
    """``out = A x + B y`` for symmetric A, B in row-envelope storage (lower triangle)."""
    n = x.size
    for i in range(n):
        out[i] = 0.0
    for i in range(n):
        p0 = ptr[i] - first[i]
        xi = x[i]
        yi = y[i]
        s = 0.0
        for j in range(first[i], i):
            a = av[p0 + j]
            c = bv[p0 + j]
            s += a * x[j] + c * y[j]
            out[j] += a * xi + c * yi
        out[i] += s + av[p0 + i] * xi + bv[p0 + i] * yi


@numba.njit(cache=True)
def _env_matvec(
    ptr: IntArray, first: IntArray, av: FloatArray, x: FloatArray, out: FloatArray
) -> None:  # pragma: no cover - jit
    """``out = A x`` for a symmetric A in row-envelope storage (lower triangle)."""
    n = x.size
    for i in range(n):
        out[i] = 0.0
    for i in range(n):
        p0 = ptr[i] - first[i]
        xi = x[i]
        s = 0.0
        for j in range(first[i], i):
            a = av[p0 + j]
            s += a * x[j]
            out[j] += a * xi
        out[i] += s + av[p0 + i] * xi


@numba.njit(cache=True)
def _env_inverse_columns(
    ptr: IntArray, first: IntArray, lv: FloatArray, inv: FloatArray, dofs: IntArray
) -> FloatArray:  # pragma: no cover - jit
    """Columns of ``S^-1`` for the given DOFs, shape (len(dofs), n)."""
    n = inv.size
    out = np.zeros((dofs.size, n))
    for i in range(dofs.size):
        col = np.zeros(n)
        col[dofs[i]] = 1.0
        _env_solve(ptr, first, lv, inv, col)
        out[i, :] = col
    return out


@numba.njit(cache=True)
def _locate(
    x: float, xl: FloatArray, le: FloatArray, edofs: IntArray, nvec: FloatArray, dvec: IntArray
) -> int:  # pragma: no cover - jit
    """Fill Hermite weights ``nvec`` and DOFs ``dvec`` (-1 = none) of the rail under ``x``.

    Returns 0 on a contact element, 1 before the first element, 2 after the last.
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
def _spd_solve_small(h: FloatArray, b: FloatArray, x: FloatArray) -> None:  # pragma: no cover
    """Solve the small SPD system ``h x = b`` by Cholesky (``h`` is overwritten)."""
    n = b.size
    for j in range(n):
        d = h[j, j]
        for k in range(j):
            d -= h[j, k] * h[j, k]
        d = np.sqrt(d)
        h[j, j] = d
        for i in range(j + 1, n):
            s = h[i, j]
            for k in range(j):
                s -= h[i, k] * h[j, k]
            h[i, j] = s / d
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= h[i, k] * x[k]
        x[i] = s / h[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= h[k, i] * x[k]
        x[i] = s / h[i, i]


@numba.njit(cache=True)
def _segment(
    ptr: IntArray,
    first: IntArray,
    kvals: FloatArray,
    cvals: FloatArray,
    mvals: FloatArray,
    lvals: FloatArray,
    inv: FloatArray,
    cols: FloatArray,
    cmap: IntArray,
    g2l: IntArray,
    xl: FloatArray,
    le: FloatArray,
    edofs: IntArray,
    rigid_ground: bool,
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
    sub: int,
    alpha: float,
    step0: int,
    step1: int,
    u: FloatArray,
    v: FloatArray,
    a: FloatArray,
    q: FloatArray,
    qd: FloatArray,
    qdd: FloatArray,
    rec_local: IntArray,
    out_acc: FloatArray,
    out_rec: FloatArray,
    out_force: FloatArray,
) -> int:  # pragma: no cover - jit
    """Integrate steps ``step0 + 1 .. step1`` on one window (state arrays updated in place).

    ``u, v, a`` are the window's state; contact DOFs are global indices, ``g2l`` maps them to
    the window (-1: not active). Outputs are written at every ``sub``-th step.
    Returns 0, or 1 + the step at which a wheel left the window's contact DOFs.
    """
    n = u.size
    nv = q.size
    nw = wheel_dofs.size
    beta = (1.0 - alpha) ** 2 / 4.0
    gamma = 0.5 - alpha
    bdt2 = beta * dt * dt
    qs_struct = np.zeros(n)
    _env_pair(ptr, first, cvals, v, kvals, u, qs_struct)
    qv = cv @ qd + kv @ q
    us = np.empty(n)
    vs = np.empty(n)
    p = np.empty(n)
    rs = np.empty(n)
    tmp = np.empty(n)
    qsv = np.empty(nv)
    qdsv = np.empty(nv)
    rv = np.empty(nv)
    aq0 = np.empty(nv)
    lam = np.zeros(nw)
    nmat = np.zeros((nw, 4))
    dmat = np.zeros((nw, 4), dtype=np.int64)
    nvec = np.zeros(4)
    dvec = np.zeros(4, dtype=np.int64)
    h = np.zeros((nw, nw))
    rhs = np.zeros(nw)
    c2 = (0.5 - beta) * dt * dt
    c1 = (1.0 - gamma) * dt
    for step in range(step0 + 1, step1 + 1):
        t = step * dt
        # --- structure predictor and free acceleration
        for i in range(n):
            us[i] = u[i] + dt * v[i] + c2 * a[i]
            vs[i] = v[i] + c1 * a[i]
        _env_pair(ptr, first, cvals, vs, kvals, us, p)
        for i in range(n):
            rs[i] = -(1.0 + alpha) * p[i] + alpha * qs_struct[i]
            tmp[i] = rs[i]
        _env_solve(ptr, first, lvals, inv, tmp)  # tmp = a0
        # --- vehicle predictor and free acceleration
        for i in range(nv):
            qsv[i] = q[i] + dt * qd[i] + c2 * qdd[i]
            qdsv[i] = qd[i] + c1 * qdd[i]
        for i in range(nv):
            s = fg[i] + alpha * qv[i]
            for k in range(nv):
                s -= (1.0 + alpha) * (cv[i, k] * qdsv[k] + kv[i, k] * qsv[k])
            rv[i] = s
        for i in range(nv):
            s = 0.0
            for k in range(nv):
                s += sv_inv[i, k] * rv[k]
            aq0[i] = s
        # --- contact geometry at t_{n+1}
        for j in range(nw):
            xj = x_lead0 + speed * t + wheel_off[j]
            where = _locate(xj, xl, le, edofs, nvec, dvec)
            if where != 0 and not rigid_ground:
                return 1 + step
            for i in range(4):
                nmat[j, i] = nvec[i]
                d = dvec[i]
                if d >= 0:
                    d = g2l[d]
                    if d < 0 or cmap[d] < 0:
                        return 1 + step
                dmat[j, i] = d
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
                hv = sv_inv[wj, wheel_dofs[k]]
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
        _spd_solve_small(h, rhs, lam)
        # --- accelerations and update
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
            u[i] = us[i] + bdt2 * tmp[i]
            v[i] = vs[i] + gamma * dt * tmp[i]
        for i in range(nv):
            s = aq0[i]
            for j in range(nw):
                s += sv_inv[i, wheel_dofs[j]] * lam[j]
            qdd[i] = s
            q[i] = qsv[i] + bdt2 * s
            qd[i] = qdsv[i] + gamma * dt * s
        if alpha != 0.0:
            _env_matvec(ptr, first, mvals, a, tmp)
            for i in range(n):
                qs_struct[i] = p[i] + (rs[i] - tmp[i]) / (1.0 + alpha)
            for i in range(nv):
                s = 0.0
                for k in range(nv):
                    s += cv[i, k] * qd[k] + kv[i, k] * q[k]
                qv[i] = s
        if step % sub == 0:
            o = step // sub
            out_acc[o] = qdd[sensor]
            for r in range(rec_local.size):
                out_rec[o, r] = u[rec_local[r]] if rec_local[r] >= 0 else 0.0
            for j in range(nw):
                out_force[o, j] = lam[j]
    return 0


# --------------------------------------------------------------------------- Python layer


@dataclass(frozen=True)
class Envelope:
    """Row-envelope (skyline) storage of a symmetric matrix's lower triangle.

    Row ``i`` holds columns ``first[i] .. i`` at ``values[ptr[i] : ptr[i + 1]]``. The Cholesky
    factor keeps the envelope, so the solve costs ``O(sum of row widths)`` instead of ``O(n b)``.
    """

    ptr: IntArray
    first: IntArray

    @staticmethod
    def of(pattern_band: FloatArray) -> Envelope:
        """Envelope of the non-zeros of a lower-banded matrix (b+1, n)."""
        b1, n = pattern_band.shape
        width = np.zeros(n, dtype=np.int64)
        for k in range(1, b1):
            rows = np.flatnonzero(pattern_band[k, : n - k] != 0.0) + k
            width[rows] = np.maximum(width[rows], k)
        first = np.arange(n, dtype=np.int64) - width
        ptr = np.zeros(n + 1, dtype=np.int64)
        ptr[1:] = np.cumsum(width + 1)
        return Envelope(ptr=ptr, first=first)

    def values(self, band: FloatArray) -> FloatArray:
        """Values of a lower-banded matrix (b+1, n) with this envelope."""
        n = self.first.size
        rows = np.repeat(np.arange(n), np.diff(self.ptr))
        cols = np.arange(self.ptr[-1]) - self.ptr[rows] + self.first[rows]
        return np.ascontiguousarray(band[rows - cols, cols])


@dataclass(frozen=True)
class WindowFactor:
    """Matrices, factorisation and contact columns of one window of the DOFs.

    ``active`` are the window's DOFs (global indices, sorted = by position), ``g2l`` maps a
    global DOF to its window index (-1: inactive). ``slaves`` are track DOFs on the bridge that
    follow the deck rigidly while the vehicle is elsewhere: ``u[slaves] = slave_map @ u_window``.
    """

    active: IntArray
    g2l: IntArray
    slaves: IntArray
    slave_map: scipy.sparse.csr_matrix
    envelope: Envelope
    k_values: FloatArray
    c_values: FloatArray
    m_values: FloatArray
    l_values: FloatArray
    inv: FloatArray
    cols: FloatArray
    cmap: IntArray
    k_factor: FloatArray


def _band_to_sparse(band: FloatArray) -> scipy.sparse.csr_matrix:
    b1, n = band.shape
    lower = scipy.sparse.diags(
        [band[k, : n - k] for k in range(b1)], [-k for k in range(b1)], shape=(n, n)
    )
    return scipy.sparse.csr_matrix(lower + lower.T - scipy.sparse.diags(band[0]))


def _sparse_to_band(a: scipy.sparse.csr_matrix) -> FloatArray:
    coo = a.tocoo()
    low = coo.row >= coo.col
    r, c, v = coo.row[low], coo.col[low], coo.data[low]
    b = int(np.max(r - c)) if r.size else 0
    band = np.zeros((b + 1, a.shape[0]))
    np.add.at(band, (r - c, c), v)
    return band


def _pad_band(band: FloatArray, width: int) -> FloatArray:
    if band.shape[0] == width:
        return np.ascontiguousarray(band)
    out = np.zeros((width, band.shape[1]))
    out[: band.shape[0]] = band
    return out


@dataclass(frozen=True)
class Integrator:
    """A structure prepared for a fixed time step (build with :func:`prepare`).

    Holds the effective matrix ``S`` and a cache of window factorisations, reused by every
    crossing with the same structure and ``dt``.
    """

    structure: Structure
    dt_s: float
    alpha: float
    s_band: FloatArray
    windowed: bool
    window_margin_m: float
    bridge_margin_m: float
    window_step_m: float
    condense_idle_track: bool = False
    _cache: dict[tuple[int, int, int, int], WindowFactor] = field(default_factory=dict)
    _extra: dict[object, scipy.sparse.csr_matrix] = field(default_factory=dict)

    def window(self, lo: int, hi: int, c_lo: int, c_hi: int) -> WindowFactor:
        """Factorised window ``[lo, hi)`` with contact elements ``[c_lo, c_hi)`` (cached)."""
        key = (lo, hi, c_lo, c_hi)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        st = self.structure
        n_all = st.n_dofs
        active, slaves, phi = self._window_sets(lo, hi, c_lo, c_hi)
        k_red, c_red, m_red = (self._reduced(i, active, slaves, phi) for i in range(3))
        beta, gamma = hht_coefficients(self.alpha)
        dt = self.dt_s
        width = max(k_red.shape[0], c_red.shape[0], m_red.shape[0])
        k_red, c_red, m_red = (_pad_band(b, width) for b in (k_red, c_red, m_red))
        s_red = m_red + (1.0 + self.alpha) * (gamma * dt * c_red + beta * dt**2 * k_red)
        fac = scipy.linalg.cholesky_banded(s_red, lower=True)
        env = Envelope.of(np.abs(k_red) + np.abs(c_red) + np.abs(m_red))
        inv = 1.0 / fac[0]
        l_values = env.values(fac)
        g2l = np.full(n_all, -1, dtype=np.int64)
        g2l[active] = np.arange(active.size)
        d = st.contact_dofs[c_lo:c_hi].ravel()
        cdofs = g2l[np.unique(d[d >= 0])]
        if cdofs.size and cdofs.min() < 0:
            raise GeometryError("contact elements outside the active window")
        cmap = np.full(active.size, -1, dtype=np.int64)
        cmap[cdofs] = np.arange(cdofs.size)
        cols = _env_inverse_columns(env.ptr, env.first, l_values, inv, cdofs.astype(np.int64))
        wf = WindowFactor(
            active=active,
            g2l=g2l,
            slaves=slaves,
            slave_map=phi,
            envelope=env,
            k_values=env.values(k_red),
            c_values=env.values(c_red),
            m_values=env.values(m_red),
            l_values=l_values,
            inv=inv,
            cols=cols,
            cmap=cmap,
            k_factor=scipy.linalg.cholesky_banded(k_red, lower=True),
        )
        self._cache[key] = wf
        return wf

    @property
    def cached_windows(self) -> int:
        return len(self._cache)

    def _sparse(self, which: int) -> scipy.sparse.csr_matrix:
        """Global K (0), C (1) or M (2) as a sparse matrix (built once)."""
        key = ("sparse", which)
        hit = self._extra.get(key)
        if hit is None:
            mats = self.structure.matrices
            hit = _band_to_sparse((mats.stiffness, mats.damping, mats.mass)[which])
            self._extra[key] = hit
        return hit

    def _window_sets(
        self, lo: int, hi: int, c_lo: int, c_hi: int
    ) -> tuple[IntArray, IntArray, scipy.sparse.csr_matrix]:
        """Active DOFs, slaved DOFs and the slave map of the window ``[lo, hi)``."""
        st = self.structure
        rng = np.arange(lo, hi, dtype=np.int64)
        if not self.condense_idle_track:
            return rng, np.zeros(0, dtype=np.int64), scipy.sparse.csr_matrix((0, rng.size))
        pos = st.matrices.positions_m
        is_track = np.isin(
            np.asarray(st.matrices.kinds, dtype=object)[rng],
            ("rail_deflection", "rail_rotation", "sleeper"),
        )
        xa = float(st.contact_x_left_m[c_lo]) - 1e-9
        xb = float(st.contact_x_left_m[c_hi - 1] + st.contact_length_m[c_hi - 1]) + 1e-9
        in_w = (pos[rng] >= xa) & (pos[rng] <= xb)
        on_bridge = (pos[rng] > 0.0) & (pos[rng] < st.bridge_length_m)
        active = rng[~is_track | in_w]
        slaves = rng[is_track & ~in_w & on_bridge]
        g2l = np.full(st.n_dofs, -1, dtype=np.int64)
        g2l[active] = np.arange(active.size)
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []
        kinds = st.matrices.kinds
        for r, dof in enumerate(slaves):
            x = float(pos[dof])
            e = int(np.searchsorted(st.deck_x_left_m, x, side="right")) - 1
            le = float(st.deck_length_m[e])
            xi = (x - float(st.deck_x_left_m[e])) / le
            if kinds[dof] == "rail_rotation":
                w = np.array(
                    [
                        (-6 * xi + 6 * xi**2) / le,
                        1 - 4 * xi + 3 * xi**2,
                        (6 * xi - 6 * xi**2) / le,
                        -2 * xi + 3 * xi**2,
                    ]
                )
            else:
                w = np.array(
                    [
                        1 - 3 * xi**2 + 2 * xi**3,
                        le * (xi - 2 * xi**2 + xi**3),
                        3 * xi**2 - 2 * xi**3,
                        le * (-(xi**2) + xi**3),
                    ]
                )
            for d, c in zip(st.deck_dofs[e], w, strict=True):
                if d >= 0:
                    if g2l[d] < 0:
                        raise GeometryError("a slaved track DOF needs an inactive deck DOF")
                    rows.append(r)
                    cols.append(int(g2l[d]))
                    vals.append(float(c))
        phi = scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(slaves.size, active.size))
        return active, slaves, phi

    def _reduced(
        self, which: int, active: IntArray, slaves: IntArray, phi: scipy.sparse.csr_matrix
    ) -> FloatArray:
        """Lower band of ``Phi^T A Phi`` over the window (``Phi`` = identity + slave map)."""
        a = self._sparse(which)
        red = a[active][:, active]
        if slaves.size:
            a_sa = a[slaves][:, active]
            a_ss = a[slaves][:, slaves]
            cross = phi.T @ a_sa
            red = red + cross + cross.T + phi.T @ a_ss @ phi
        return _sparse_to_band(scipy.sparse.csr_matrix(red))


def prepare(
    structure: Structure,
    *,
    dt_s: float,
    alpha: float = -0.05,
    windowed: bool = True,
    window_margin_m: float = 10.0,
    bridge_margin_m: float = 5.0,
    window_step_m: float = 3.0,
    condense_idle_track: bool = False,
) -> Integrator:
    """Prepare the structure for time step ``dt_s`` [s] and HHT ``alpha`` (see module notes).

    ``condense_idle_track``: outside the vehicle's window the track on the bridge follows the
    deck rigidly (its mass and stiffness condensed onto the deck) instead of being integrated.
    """
    if not dt_s > 0:
        raise ScenarioError("dt_s", "must be > 0")
    if not -1.0 / 3.0 <= alpha <= MAX_HHT_ALPHA:
        raise ScenarioError(
            "alpha",
            f"HHT alpha must be in [-1/3, {MAX_HHT_ALPHA:g}]: closer to 0 (0 is Newmark's average "
            "acceleration) the coupled vehicle-track-bridge run diverges",
        )
    for name, val in (
        ("window_margin_m", window_margin_m),
        ("bridge_margin_m", bridge_margin_m),
        ("window_step_m", window_step_m),
    ):
        if not val > 0:
            raise ScenarioError(name, "must be > 0 m")
    mats = structure.matrices
    beta, gamma = hht_coefficients(alpha)
    s_band = mats.mass + (1.0 + alpha) * (
        gamma * dt_s * mats.damping + beta * dt_s**2 * mats.stiffness
    )
    return Integrator(
        structure=structure,
        dt_s=float(dt_s),
        alpha=float(alpha),
        s_band=s_band,
        windowed=bool(windowed and structure.with_track),
        window_margin_m=float(window_margin_m),
        bridge_margin_m=float(bridge_margin_m),
        window_step_m=float(window_step_m),
        condense_idle_track=bool(condense_idle_track and windowed and structure.with_track),
    )


def window_plan(
    integ: Integrator, vehicle: VehicleModel, x_lead_m: FloatArray
) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Active window of every sensor position: DOF range ``[lo, hi)`` and contact elements.

    Returns four int arrays, shape like ``x_lead_m``: ``lo, hi, c_lo, c_hi``.
    """
    st = integ.structure
    x = np.asarray(x_lead_m, dtype=np.float64)
    n_el = st.contact_x_left_m.size
    if not integ.windowed:
        full = np.ones(x.shape, dtype=np.int64)
        return 0 * full, st.n_dofs * full, 0 * full, n_el * full
    pos = st.matrices.positions_m
    x_first = float(st.contact_x_left_m[0])
    x_last = st.contact_x_end_m()
    step = integ.window_step_m
    margin = integ.window_margin_m
    rear = x - vehicle.length_behind_m - margin
    xa = x_first + np.floor((rear - x_first) / step) * step
    xb = xa + vehicle.length_behind_m + vehicle.length_ahead_m + 2 * margin + step
    xa = np.maximum(xa, x_first)
    xb = np.minimum(xb, x_last)
    z0 = -integ.bridge_margin_m
    z1 = st.bridge_length_m + integ.bridge_margin_m
    touch = (xb >= z0) & (xa <= z1)
    ra = np.where(touch, np.minimum(xa, z0), xa)
    rb = np.where(touch, np.maximum(xb, z1), xb)
    lo = np.searchsorted(pos, ra, side="left").astype(np.int64)
    hi = np.searchsorted(pos, rb, side="right").astype(np.int64)
    xl = st.contact_x_left_m
    c_lo = np.searchsorted(xl, xa, side="left").astype(np.int64)
    c_hi = np.searchsorted(xl + st.contact_length_m, xb, side="right").astype(np.int64)
    return lo, hi, c_lo, c_hi


@dataclass(frozen=True)
class CrossingResult:
    """Output of one crossing sampled at ``1 / (sub * dt)``.

    Attributes
    ----------
    time_s : ndarray, shape (n_out,) [s]
    sensor_accel_m_s2 : ndarray, shape (n_out,)
        Vertical acceleration of the sensor DOF (leading bogie bounce). [m/s²]
    recorded_displacement_m : ndarray, shape (n_out, n_rec)
        Displacements of the requested structure DOFs (0 while outside the window). [m]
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
    structure: Structure, x_m: FloatArray
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    nw = x_m.size
    nmat = np.zeros((nw, 4))
    dmat = np.full((nw, 4), -1, dtype=np.int64)
    nvec = np.zeros(4)
    dvec = np.zeros(4, dtype=np.int64)
    for j in range(nw):
        where = _locate(
            float(x_m[j]),
            structure.contact_x_left_m,
            structure.contact_length_m,
            structure.contact_dofs,
            nvec,
            dvec,
        )
        if where != 0 and structure.with_track:
            raise GeometryError(f"wheel at {x_m[j]:.3f} m is outside the modelled track")
        nmat[j] = nvec
        dmat[j] = dvec
    return nmat, dmat


def static_equilibrium(
    structure: Structure,
    k_factor: FloatArray,
    g2l: IntArray,
    vehicle: VehicleModel,
    profile: Profile,
    *,
    x_lead_m: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Coupled static equilibrium with the sensor at ``x_lead_m`` [m] on a window.

    ``k_factor`` is the window's banded Cholesky factor of K, ``g2l`` maps global DOFs to it.

    Returns
    -------
    u : ndarray, shape (n_window,)  structure displacement [m]
    q : ndarray, shape (n_v,)  vehicle displacement [m, rad]
    lam : ndarray, shape (n_w,)  contact forces [N]
    """
    x = x_lead_m + vehicle.wheel_offsets_m
    nmat, dmat = _wheel_vectors(structure, x)
    n = k_factor.shape[1]
    nw = x.size
    lmat = np.zeros((n, nw))
    for j in range(nw):
        for i in range(4):
            if dmat[j, i] >= 0:
                local = g2l[dmat[j, i]]
                if local < 0:
                    raise GeometryError("a wheel stands on an inactive DOF")
                lmat[local, j] += nmat[j, i]
    kinv_l = scipy.linalg.cho_solve_banded((k_factor, True), lmat)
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


def _scatter(full: FloatArray, local: FloatArray, wf: WindowFactor) -> None:
    """Write a window's state back into the global vector (slaved DOFs follow the deck)."""
    full[wf.active] = local
    if wf.slaves.size:
        full[wf.slaves] = wf.slave_map @ local


def _vehicle_s_inverse(vehicle: VehicleModel, *, dt: float, alpha: float) -> FloatArray:
    beta, gamma = hht_coefficients(alpha)
    sv = vehicle.mass + (1.0 + alpha) * (
        gamma * dt * vehicle.damping + beta * dt**2 * vehicle.stiffness
    )
    return np.asarray(np.linalg.inv(sv), dtype=np.float64)


def _initial_wheel_velocity(
    vehicle: VehicleModel, profile: Profile, *, x_lead_m: float, speed_m_s: float
) -> FloatArray:
    qd = np.zeros(vehicle.n_dofs)
    x = x_lead_m + vehicle.wheel_offsets_m
    h = 1e-3
    qd[vehicle.wheel_dofs] = speed_m_s * (profile.at(x + h) - profile.at(x - h)) / (2 * h)
    return qd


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

    Output at ``1 / (substeps * dt)`` [Hz]: with ``substeps > 1`` the sensor acceleration is
    low-pass filtered (polyphase FIR, ``scipy.signal.resample_poly``) before decimation; the
    recorded displacements and contact forces are plain samples.
    """
    if speed_m_s < 0:
        raise ScenarioError("speed_m_s", "must be >= 0")
    if n_samples < 1:
        raise ScenarioError("n_samples", "must be >= 1")
    st = integ.structure
    dt = integ.dt_s
    n_steps = (n_samples - 1) * substeps
    x_steps = np.asarray(x_lead_start_m + speed_m_s * dt * np.arange(n_steps + 1), np.float64)
    lo, hi, c_lo, c_hi = window_plan(integ, vehicle, x_steps)
    wf0 = integ.window(int(lo[0]), int(hi[0]), int(c_lo[0]), int(c_hi[0]))
    u0, q0, lam0 = static_equilibrium(
        st, wf0.k_factor, wf0.g2l, vehicle, profile, x_lead_m=x_lead_start_m
    )
    u = np.zeros(st.n_dofs)
    _scatter(u, u0, wf0)
    u_static = u.copy()
    v = np.zeros(st.n_dofs)
    a = np.zeros(st.n_dofs)
    q = q0.copy()
    qd = _initial_wheel_velocity(vehicle, profile, x_lead_m=x_lead_start_m, speed_m_s=speed_m_s)
    qdd = np.zeros(vehicle.n_dofs)
    sv_inv = _vehicle_s_inverse(vehicle, dt=dt, alpha=integ.alpha)
    rec = np.zeros(0, dtype=np.int64) if record_dofs is None else np.asarray(record_dofs, np.int64)
    # every step is recorded; with substeps > 1 the output is decimated after an anti-alias filter
    out_acc = np.zeros(n_steps + 1)
    out_rec = np.zeros((n_steps + 1, rec.size))
    out_force = np.zeros((n_steps + 1, vehicle.wheel_dofs.size))
    out_rec[0] = u[rec]
    out_force[0] = lam0
    # segments of constant window over steps 1..n_steps
    key = np.stack([lo, hi, c_lo, c_hi])[:, 1:]
    if n_steps > 0:
        change = np.flatnonzero(np.any(key[:, 1:] != key[:, :-1], axis=0)) + 1
        starts = np.concatenate(([0], change))
        ends = np.concatenate((change, [n_steps]))
    else:
        starts = ends = np.zeros(0, dtype=np.int64)
    for s0, s1 in zip(starts, ends, strict=True):
        wlo, whi, wclo, wchi = (int(k) for k in key[:, s0])
        wf = integ.window(wlo, whi, wclo, wchi)
        # DOFs entering the window are at rest (or follow the deck); leaving ones never return
        ul, vl, al = u[wf.active], v[wf.active], a[wf.active]
        code = _segment(
            wf.envelope.ptr,
            wf.envelope.first,
            wf.k_values,
            wf.c_values,
            wf.m_values,
            wf.l_values,
            wf.inv,
            wf.cols,
            wf.cmap,
            wf.g2l,
            st.contact_x_left_m,
            st.contact_length_m,
            st.contact_dofs,
            not st.with_track,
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
            1,
            integ.alpha,
            int(s0),
            int(s1),
            ul,
            vl,
            al,
            q,
            qd,
            qdd,
            wf.g2l[rec] if rec.size else rec,
            out_acc,
            out_rec,
            out_force,
        )
        if code != 0:
            raise GeometryError(
                f"a wheel left the modelled track at step {code - 1}; extend the track"
            )
        _scatter(u, ul, wf)
        _scatter(v, vl, wf)
        _scatter(a, al, wf)
    time = np.asarray(np.arange(n_samples) * substeps * dt, dtype=np.float64)
    if substeps > 1:
        # polyphase FIR low-pass (Kaiser window) at the output Nyquist, then every substeps-th
        accel = scipy.signal.resample_poly(out_acc, 1, substeps)[:n_samples]
    else:
        accel = out_acc
    return CrossingResult(
        time_s=time,
        sensor_accel_m_s2=np.ascontiguousarray(accel, dtype=np.float64),
        recorded_displacement_m=out_rec[::substeps],
        contact_force_n=out_force[::substeps],
        static_displacement_m=u_static,
    )


# --------------------------------------------------------------------------- slow reference


def simulate_crossing_reference(
    structure: Structure,
    vehicle: VehicleModel,
    profile: Profile,
    *,
    dt_s: float,
    alpha: float,
    x_lead_start_m: float,
    speed_m_s: float,
    n_samples: int,
) -> FloatArray:
    """The same scheme, written plainly: sparse ``S`` refactorised by ``splu`` at every step.

    No numba, no window, no precomputed columns: the slow, obvious reference for tests and the
    benchmark baseline. Returns the sensor acceleration, shape (n_samples,). [m/s²]
    """
    from simulator.assembly import band_to_dense

    mats = structure.matrices
    k = scipy.sparse.csc_matrix(band_to_dense(mats.stiffness))
    c = scipy.sparse.csc_matrix(band_to_dense(mats.damping))
    m = scipy.sparse.csc_matrix(band_to_dense(mats.mass))
    beta, gamma = hht_coefficients(alpha)
    dt = dt_s
    s_mat = (m + (1 + alpha) * (gamma * dt * c + beta * dt**2 * k)).tocsc()
    k_fac = scipy.linalg.cholesky_banded(mats.stiffness, lower=True)
    u, q, _ = static_equilibrium(
        structure, k_fac, np.arange(structure.n_dofs), vehicle, profile, x_lead_m=x_lead_start_m
    )
    n = structure.n_dofs
    v = np.zeros(n)
    a = np.zeros(n)
    qd = _initial_wheel_velocity(vehicle, profile, x_lead_m=x_lead_start_m, speed_m_s=speed_m_s)
    qdd = np.zeros(vehicle.n_dofs)
    sv_inv = _vehicle_s_inverse(vehicle, dt=dt, alpha=alpha)
    nw = vehicle.wheel_dofs.size
    g = np.zeros((vehicle.n_dofs, nw))
    g[vehicle.wheel_dofs, np.arange(nw)] = 1.0
    out = np.zeros(n_samples)
    for step in range(1, n_samples):
        t = step * dt
        us = u + dt * v + (0.5 - beta) * dt**2 * a
        vs = v + (1 - gamma) * dt * a
        qs_ = q + dt * qd + (0.5 - beta) * dt**2 * qdd
        qds = qd + (1 - gamma) * dt * qdd
        rs = -(1 + alpha) * (c @ vs + k @ us) + alpha * (c @ v + k @ u)
        rv = (
            vehicle.gravity_n
            - (1 + alpha) * (vehicle.damping @ qds + vehicle.stiffness @ qs_)
            + alpha * (vehicle.damping @ qd + vehicle.stiffness @ q)
        )
        lu = scipy.sparse.linalg.splu(s_mat)  # the naive part: refactorise every step
        x = x_lead_start_m + speed_m_s * t + vehicle.wheel_offsets_m
        nmat, dmat = _wheel_vectors(structure, x)
        lmat = np.zeros((n, nw))
        for j in range(nw):
            for i in range(4):
                if dmat[j, i] >= 0:
                    lmat[dmat[j, i], j] += nmat[j, i]
        a0 = lu.solve(rs)
        phi = lu.solve(lmat)
        aq0 = sv_inv @ rv
        psi = sv_inv @ g
        bdt2 = beta * dt**2
        hmat = bdt2 * (g.T @ psi + lmat.T @ phi)
        rhs = lmat.T @ (us + bdt2 * a0) + profile.at(x) - g.T @ (qs_ + bdt2 * aq0)
        lam = np.linalg.solve(hmat, rhs)
        a = a0 - phi @ lam
        qdd = aq0 + psi @ lam
        u = us + bdt2 * a
        v = vs + gamma * dt * a
        q = qs_ + bdt2 * qdd
        qd = qds + gamma * dt * qdd
        out[step] = qdd[vehicle.sensor_dof]
    return out
