"""The bridge of §2.2: simply supported Euler–Bernoulli spans, hinged over piers on foundations.

Each span is a chain of 2-D Euler–Bernoulli beam elements (vertical deflection and rotation at
each node, consistent mass). Adjacent spans share the vertical DOF over a pier but keep their own
end rotations (an internal hinge). Each internal pier is one vertical DOF with mass
``pier_mass_kg``, joined to the deck by the pier's axial stiffness ``pier_stiffness_n_m`` and to
the ground by the foundation spring ``foundation_stiffness_n_m`` (the scour variable). The
abutments are rigid: pinned at the start, roller at the end (zero vertical deflection).

References
----------
Paper §2.2 (Eq. 5) and §2.3; Table 2 lists the first ten natural frequencies of the default bridge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray

from simulator.assembly import Assembler, band_to_dense, finish
from simulator.errors import ScenarioError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: most beam elements of one bridge model (a 5 km viaduct at the 1 m element)
MAX_BRIDGE_ELEMENTS = 5000
#: shortest span [m]: ``--span-length-m 1e-3`` printed modes of 121 Hz, 1e-100 raised on infs
#: and NaNs, 1e-300 divided by zero (the element matrices scale with 1 / L³)
MIN_SPAN_M = 1.0
#: the physically sensible ranges of the pier parameters: a 1 t steel trestle to a 10 000 t
#: masonry pier, its axial stiffness and the vertical foundation spring under it. Within them the
#: lowest modes of the dense and the sparse eigensolver agree (within 3e-6 Hz at the corners,
#: 30 spans); outside, a pier of 1e-12 kg gave 0 Hz modes, 1e-300 kg a LinAlgError and a
#: stiffness of 1e300 N/m 0 Hz modes
PIER_MASS_RANGE_KG = (1e3, 1e7)
PIER_STIFFNESS_RANGE_N_M = (1e7, 1e13)
FOUNDATION_STIFFNESS_RANGE_N_M = (1e6, 1e12)


@dataclass(frozen=True)
class BridgeParams:
    """Parameters of the multi-span bridge (defaults: paper §2.2).

    Attributes
    ----------
    spans_m : span lengths in the direction of travel, each at least ``MIN_SPAN_M`` and one
        element long. [m]
    flexural_rigidity_n_m2 : E I of the deck, 35e9 Pa x 0.33 m^4. [N m^2]
    mass_kg_m : deck mass per unit length. [kg/m]
    element_length_m : target beam element length (each span gets ``round(L / this)``). [m]
    pier_mass_kg : mass of each internal pier, within ``PIER_MASS_RANGE_KG``. [kg]
    pier_stiffness_n_m : axial stiffness of each pier, within ``PIER_STIFFNESS_RANGE_N_M``. [N/m]
    foundation_stiffness_n_m : vertical foundation spring under each pier, within
        ``FOUNDATION_STIFFNESS_RANGE_N_M`` (a scour lowers it further). [N/m]
    damping_ratio : Rayleigh damping ratio at the two reference modes. [-]
    rayleigh_modes : 1-based mode numbers at which the damping ratio is matched.
    """

    spans_m: tuple[float, ...] = (20.0,) * 8
    flexural_rigidity_n_m2: float = 35e9 * 0.33
    mass_kg_m: float = 9600.0
    element_length_m: float = 1.0
    pier_mass_kg: float = 42e3
    pier_stiffness_n_m: float = 12.5e9
    foundation_stiffness_n_m: float = 344e6
    damping_ratio: float = 0.03
    rayleigh_modes: tuple[int, int] = (1, 8)

    def __post_init__(self) -> None:
        if len(self.spans_m) < 1:
            raise ScenarioError("spans_m", "at least one span is needed")
        if not all(math.isfinite(s) for s in self.spans_m):
            raise ScenarioError("spans_m", "every span length must be a finite number of metres")
        for name in (
            "flexural_rigidity_n_m2",
            "mass_kg_m",
            "element_length_m",
            "pier_mass_kg",
            "pier_stiffness_n_m",
            "foundation_stiffness_n_m",
        ):
            if not getattr(self, name) > 0:
                raise ScenarioError(name, "must be > 0")
            if not math.isfinite(getattr(self, name)):
                raise ScenarioError(name, "must be a finite number")
        if any(not s > 0 for s in self.spans_m):
            raise ScenarioError("spans_m", "every span length must be > 0 m")
        shortest = min(self.spans_m)
        if shortest < MIN_SPAN_M:
            raise ScenarioError(
                "spans_m",
                f"every span must be at least {MIN_SPAN_M:g} m long, not {shortest:g} m",
            )
        if shortest < self.element_length_m:
            raise ScenarioError(
                "spans_m",
                f"every span must be at least one beam element ({self.element_length_m:g} m, "
                f"element_length_m) long, not {shortest:g} m",
            )
        for name, unit, (low, high) in (
            ("pier_mass_kg", "kg", PIER_MASS_RANGE_KG),
            ("pier_stiffness_n_m", "N/m", PIER_STIFFNESS_RANGE_N_M),
            ("foundation_stiffness_n_m", "N/m", FOUNDATION_STIFFNESS_RANGE_N_M),
        ):
            value = getattr(self, name)
            if not low <= value <= high:
                raise ScenarioError(
                    name, f"must be in [{low:g}, {high:g}] {unit}, not {value:g} {unit}"
                )
        if not 0 <= self.damping_ratio < 1:
            raise ScenarioError("damping_ratio", "must be in [0, 1)")
        elements = sum(s / self.element_length_m for s in self.spans_m)
        if not elements <= MAX_BRIDGE_ELEMENTS:
            raise ScenarioError(
                "spans_m",
                f"the bridge ({self.length_m:g} m) would be {elements:.3g} beam elements of "
                f"{self.element_length_m:g} m; at most {MAX_BRIDGE_ELEMENTS} (the FE model and "
                "its eigen-solve grow faster than the bridge: 200 spans of 20 m take 8 s, 1000 "
                "take minutes)",
            )

    @property
    def length_m(self) -> float:
        """Total bridge length. [m]"""
        return float(sum(self.spans_m))

    @property
    def pier_positions_m(self) -> tuple[float, ...]:
        """Positions of the internal piers from the bridge start. [m]"""
        return tuple(float(x) for x in np.cumsum(self.spans_m)[:-1])


def beam_element_matrices(
    *, length_m: float, flexural_rigidity_n_m2: float, mass_kg_m: float
) -> tuple[FloatArray, FloatArray]:
    """Stiffness and consistent mass of a 2-D Euler–Bernoulli beam element.

    DOF order ``(w1, theta1, w2, theta2)``: deflection [m] and rotation [rad] at both nodes.

    Returns
    -------
    stiffness : ndarray, shape (4, 4) [N/m, N, N m]
    mass : ndarray, shape (4, 4) [kg, kg m, kg m^2]
    """
    le = float(length_m)
    k = (flexural_rigidity_n_m2 / le**3) * np.array(
        [
            [12.0, 6 * le, -12.0, 6 * le],
            [6 * le, 4 * le * le, -6 * le, 2 * le * le],
            [-12.0, -6 * le, 12.0, -6 * le],
            [6 * le, 2 * le * le, -6 * le, 4 * le * le],
        ]
    )
    m = (mass_kg_m * le / 420.0) * np.array(
        [
            [156.0, 22 * le, 54.0, -13 * le],
            [22 * le, 4 * le * le, 13 * le, -3 * le * le],
            [54.0, 13 * le, 156.0, -22 * le],
            [-13 * le, -3 * le * le, -22 * le, 4 * le * le],
        ]
    )
    return k, m


def hermite_shape(xi: float, length_m: float) -> FloatArray:
    """Cubic Hermite shape functions of the deflection at local coordinate ``xi`` in [0, 1].

    Returns
    -------
    ndarray, shape (4,)
        Weights of ``(w1, theta1, w2, theta2)``.
    """
    le = length_m
    return np.array(
        [
            1 - 3 * xi**2 + 2 * xi**3,
            le * (xi - 2 * xi**2 + xi**3),
            3 * xi**2 - 2 * xi**3,
            le * (-(xi**2) + xi**3),
        ]
    )


@dataclass(frozen=True)
class DeckElements:
    """The deck's beam elements (DOF indices in the assembler's creation order, -1 = fixed).

    Attributes
    ----------
    x_left_m : ndarray, shape (n_elements,) [m]
    length_m : ndarray, shape (n_elements,) [m]
    dofs : ndarray of int, shape (n_elements, 4)
    pier_dofs : ndarray of int, shape (n_piers,)
    """

    x_left_m: FloatArray
    length_m: FloatArray
    dofs: IntArray
    pier_dofs: IntArray


def foundation_stiffnesses(
    params: BridgeParams, *, scour_pier_m: float | None = None, severity: float = 0.0
) -> FloatArray:
    """Foundation stiffness of every internal pier, one of them reduced by ``severity`` (§2.3).

    Returns
    -------
    ndarray, shape (n_piers,) [N/m]
    """
    piers = np.asarray(params.pier_positions_m)
    k = np.full(piers.size, params.foundation_stiffness_n_m)
    if not 0 <= severity < 1:
        raise ScenarioError("severity", "must be in [0, 1)")
    if scour_pier_m is not None:
        hit = np.flatnonzero(np.isclose(piers, scour_pier_m, atol=1e-6))
        if hit.size != 1:
            raise ScenarioError("scour_pier_m", not_a_pier(scour_pier_m, params.pier_positions_m))
        k[hit[0]] *= 1.0 - severity
    return k


def not_a_pier(x_m: float, pier_positions_m: tuple[float, ...]) -> str:
    """Why ``x_m`` cannot be scoured: the internal piers there are, or that there is none."""
    if not pier_positions_m:
        return f"{x_m:g} m is not an internal pier; a bridge of one span has none"
    listed = ", ".join(f"{p:g}" for p in pier_positions_m)
    return f"{x_m:g} m is not an internal pier; piers are at {listed} m"


def add_bridge(
    asm: Assembler,
    params: BridgeParams,
    *,
    foundation_stiffness_n_m: FloatArray,
    rayleigh: tuple[float, float] = (0.0, 0.0),
) -> DeckElements:
    """Add the deck beams, hinges, piers and foundation springs to ``asm``.

    The deck runs from x = 0 (bridge start) to x = ``params.length_m``. ``rayleigh`` =
    ``(a0 [1/s], a1 [s])`` adds the damping ``a0 M + a1 K`` of every bridge block.
    """
    a0, a1 = rayleigh
    if foundation_stiffness_n_m.shape != (len(params.spans_m) - 1,):
        raise ScenarioError("foundation_stiffness_n_m", "needs one value per internal pier")
    x_left: list[float] = []
    lengths: list[float] = []
    dofs: list[list[int]] = []
    pier_dofs: list[int] = []
    x0 = 0.0
    w_prev = -1  # the support at x = 0 is pinned
    for s, span in enumerate(params.spans_m):
        n_el = max(1, round(span / params.element_length_m))
        le = span / n_el
        last_span = s == len(params.spans_m) - 1
        theta = [asm.add_dof(position_m=x0 + i * le, kind="deck_rotation") for i in range(n_el + 1)]
        w_nodes = [w_prev]
        for i in range(1, n_el + 1):
            if i == n_el and last_span:
                w_nodes.append(-1)  # roller at the far abutment
            else:
                w_nodes.append(asm.add_dof(position_m=x0 + i * le, kind="deck_deflection"))
        k_e, m_e = beam_element_matrices(
            length_m=le,
            flexural_rigidity_n_m2=params.flexural_rigidity_n_m2,
            mass_kg_m=params.mass_kg_m,
        )
        for i in range(n_el):
            d = [w_nodes[i], theta[i], w_nodes[i + 1], theta[i + 1]]
            asm.add_block(d, stiffness=k_e, mass=m_e, damping=a0 * m_e + a1 * k_e)
            x_left.append(x0 + i * le)
            lengths.append(le)
            dofs.append(d)
        x0 += span
        w_prev = w_nodes[-1]
        if not last_span:
            hinge = w_prev
            pier = asm.add_dof(position_m=x0, kind="pier")
            kp = params.pier_stiffness_n_m
            k_pier = kp * np.array([[1.0, -1.0], [-1.0, 1.0]])
            asm.add_block([hinge, pier], stiffness=k_pier, damping=a1 * k_pier)
            k_found = np.array([[foundation_stiffness_n_m[s]]])
            m_pier = np.array([[params.pier_mass_kg]])
            asm.add_block(
                [pier], stiffness=k_found, mass=m_pier, damping=a0 * m_pier + a1 * k_found
            )
            pier_dofs.append(pier)
    return DeckElements(
        x_left_m=np.asarray(x_left),
        length_m=np.asarray(lengths),
        dofs=np.asarray(dofs, dtype=np.int64),
        pier_dofs=np.asarray(pier_dofs, dtype=np.int64),
    )


def bridge_matrices(
    params: BridgeParams, *, foundation_stiffness_n_m: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Dense stiffness and mass of the bare bridge (no track), DOFs sorted by position.

    Returns
    -------
    stiffness : ndarray, shape (n, n)
    mass : ndarray, shape (n, n)
    """
    kf = (
        foundation_stiffnesses(params)
        if foundation_stiffness_n_m is None
        else (foundation_stiffness_n_m)
    )
    asm = Assembler()
    add_bridge(asm, params, foundation_stiffness_n_m=np.asarray(kf, dtype=np.float64))
    mats = finish(asm)
    return band_to_dense(mats.stiffness), band_to_dense(mats.mass)


def natural_frequencies_hz(
    params: BridgeParams,
    *,
    n_modes: int = 10,
    scour_pier_m: float | None = None,
    severity: float = 0.0,
) -> FloatArray:
    """Natural frequencies of the bare bridge (the model of §2, without track).

    Returns
    -------
    ndarray, shape (n_modes,) [Hz]
    """
    if n_modes < 1:
        raise ScenarioError("n_modes", f"must be >= 1, not {n_modes}")
    kf = foundation_stiffnesses(params, scour_pier_m=scour_pier_m, severity=severity)
    asm = Assembler()
    add_bridge(asm, params, foundation_stiffness_n_m=np.asarray(kf, dtype=np.float64))
    mats = finish(asm)
    n = mats.stiffness.shape[1]
    n_modes = min(n_modes, n)
    if n <= DENSE_EIGEN_MAX_DOFS or n_modes >= n - 1:
        k, m = band_to_dense(mats.stiffness), band_to_dense(mats.mass)
        eig = scipy.linalg.eigh(k, m, eigvals_only=True, subset_by_index=[0, n_modes - 1])
    else:
        # a long viaduct: the dense solve is O(n³) time and O(n²) memory (60 spans took 15 s
        # and 0.34 GB, 200 spans would take minutes and GBs); the banded matrices as sparse
        # ones and shift-invert about 0 Hz (K is positive definite: every support is a spring
        # or fixed) give the same lowest modes
        k_s, m_s = _band_to_sparse(mats.stiffness), _band_to_sparse(mats.mass)
        eig = scipy.sparse.linalg.eigsh(
            k_s, k=n_modes, M=m_s, sigma=0.0, which="LM", return_eigenvectors=False, tol=1e-12
        )
        eig = np.sort(eig)
    return np.sqrt(np.maximum(eig, 0.0)) / (2 * np.pi)


#: above this many DOFs (about 24 spans of 20 m) the modes come from a sparse eigensolver
DENSE_EIGEN_MAX_DOFS = 1000


def _band_to_sparse(band: FloatArray) -> scipy.sparse.csc_array:
    """A symmetric lower-banded matrix, shape (b + 1, n), as a sparse (n, n) one."""
    b1, n = band.shape
    diagonals = [band[0]]
    offsets = [0]
    for k in range(1, b1):
        diagonals += [band[k, : n - k], band[k, : n - k]]
        offsets += [-k, k]
    return scipy.sparse.diags_array(diagonals, offsets=offsets, shape=(n, n), format="csc")


def rayleigh_coefficients(
    *, frequencies_hz: tuple[float, float], damping_ratio: float
) -> tuple[float, float]:
    """Rayleigh coefficients ``(a0, a1)`` with ``C = a0 M + a1 K`` matching ``damping_ratio``
    at both frequencies.

    Returns
    -------
    a0 : float [1/s]
    a1 : float [s]
    """
    w1, w2 = (2 * np.pi * f for f in frequencies_hz)
    if np.isclose(w1, w2):
        return 2 * damping_ratio * w1, 0.0
    a0 = 2 * damping_ratio * w1 * w2 / (w1 + w2)
    a1 = 2 * damping_ratio / (w1 + w2)
    return float(a0), float(a1)


def bridge_rayleigh(params: BridgeParams) -> tuple[float, float]:
    """Rayleigh coefficients of the healthy bare bridge at ``params.rayleigh_modes``."""
    i, j = params.rayleigh_modes
    n = max(i, j)
    f = natural_frequencies_hz(params, n_modes=n)
    i = min(i, f.size)
    j = min(j, f.size)
    return rayleigh_coefficients(
        frequencies_hz=(float(f[i - 1]), float(f[j - 1])), damping_ratio=params.damping_ratio
    )
