"""Vehicle models: the 2-DOF quarter car of §2.1 (Table 1) and the 10-DOF carriage (Table 3).

Both are linear multi-body models with vertical DOFs positive upwards. The wheel masses are DOFs
too; the interaction (:mod:`simulator.interaction`) constrains each wheel to follow the rail
profile plus the deflection of the structure under it (Eq. 1). A rotation ``theta`` [rad] is
positive when the front (the direction of travel) rises: a point at ``d`` metres ahead of the
centre moves ``z + d * theta``.

DOF order
---------
quarter car: ``(y_c body, y_b bogie, w wheel)``; sensor: ``y_b``.
carriage: ``(z_v, theta_v, z_b1, theta_b1, z_b2, theta_b2, w1, w2, w3, w4)``, bogie 1 leading,
wheelsets numbered from the front; sensor: ``z_b1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simulator.errors import ScenarioError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class QuarterCarParams:
    """Quarter car of Table 1 (half a carriage on one bogie).

    Attributes are masses [kg], stiffnesses [N/m] and dampings [N s/m].
    """

    body_mass_kg: float = 18.4e3
    bogie_mass_kg: float = 3.9e3
    wheel_mass_kg: float = 2.8e3
    primary_stiffness_n_m: float = 5.6e6
    secondary_stiffness_n_m: float = 1.0e6
    primary_damping_n_s_m: float = 58.8e3
    secondary_damping_n_s_m: float = 60e3


@dataclass(frozen=True)
class CarriageParams:
    """2-D carriage of Table 3 (Manchester benchmark vehicle, Iwnicki).

    Attributes are masses [kg], inertias [kg m^2], stiffnesses [N/m], dampings [N s/m] and
    lengths [m]; ``axle_spacing_m`` is the distance between the axles of one bogie and
    ``bogie_offset_m`` the distance from the body centre to each bogie centre.
    """

    body_mass_kg: float = 32e3
    body_inertia_kg_m2: float = 1.97e6
    bogie_mass_kg: float = 2615.0
    bogie_inertia_kg_m2: float = 1476.0
    wheel_mass_kg: float = 1813.0
    primary_stiffness_n_m: float = 2.40e6
    secondary_stiffness_n_m: float = 0.86e6
    primary_damping_n_s_m: float = 7e3
    secondary_damping_n_s_m: float = 16e3
    axle_spacing_m: float = 2.56
    bogie_offset_m: float = 9.50


@dataclass(frozen=True)
class VehicleModel:
    """Matrices of a vehicle, ready for the integrator.

    Attributes
    ----------
    mass, damping, stiffness : ndarray, shape (n_v, n_v) [kg | N s/m | N/m and rotational SI]
    gravity_n : ndarray, shape (n_v,)
        Weight forces (negative, downwards). [N]
    wheel_dofs : ndarray of int, shape (n_w,)
    wheel_offsets_m : ndarray, shape (n_w,)
        Wheel position relative to the sensor (leading bogie centre), + ahead. [m]
    sensor_dof : int
    length_behind_m, length_ahead_m : float
        Extent of the wheelbase behind / ahead of the sensor. [m]
    """

    mass: FloatArray
    damping: FloatArray
    stiffness: FloatArray
    gravity_n: FloatArray
    wheel_dofs: IntArray
    wheel_offsets_m: FloatArray
    sensor_dof: int

    @property
    def n_dofs(self) -> int:
        return int(self.mass.shape[0])

    @property
    def length_behind_m(self) -> float:
        return float(-self.wheel_offsets_m.min())

    @property
    def length_ahead_m(self) -> float:
        return float(self.wheel_offsets_m.max())

    @property
    def total_weight_n(self) -> float:
        """Total weight of the vehicle. [N]"""
        return float(-self.gravity_n.sum())


def _spring(n: int, plus: dict[int, float], minus: dict[int, float]) -> FloatArray:
    """Unit spring matrix between the points ``sum(plus)`` and ``sum(minus)`` of DOF combos."""
    v = np.zeros(n)
    for i, c in plus.items():
        v[i] += c
    for i, c in minus.items():
        v[i] -= c
    return np.outer(v, v)


def quarter_car(params: QuarterCarParams, *, body_mass_kg: float | None = None) -> VehicleModel:
    """Matrices of the quarter car (Eqs. 2–4), body mass optionally replaced (§4.1 fleet)."""
    mc = params.body_mass_kg if body_mass_kg is None else float(body_mass_kg)
    if not mc > 0:
        raise ScenarioError("body_mass_kg", "must be > 0")
    n = 3
    ks = _spring(n, {0: 1.0}, {1: 1.0})
    kp = _spring(n, {1: 1.0}, {2: 1.0})
    k = params.secondary_stiffness_n_m * ks + params.primary_stiffness_n_m * kp
    c = params.secondary_damping_n_s_m * ks + params.primary_damping_n_s_m * kp
    m = np.diag([mc, params.bogie_mass_kg, params.wheel_mass_kg])
    return VehicleModel(
        mass=m,
        damping=c,
        stiffness=k,
        gravity_n=-GRAVITY_M_S2 * np.diag(m).copy(),
        wheel_dofs=np.array([2], dtype=np.int64),
        wheel_offsets_m=np.array([0.0]),
        sensor_dof=1,
    )


def carriage(
    params: CarriageParams,
    *,
    body_mass_kg: float | None = None,
    body_inertia_kg_m2: float | None = None,
) -> VehicleModel:
    """Matrices of the 10-DOF carriage, body mass and inertia optionally replaced (Table 5)."""
    mv = params.body_mass_kg if body_mass_kg is None else float(body_mass_kg)
    jv = params.body_inertia_kg_m2 if body_inertia_kg_m2 is None else float(body_inertia_kg_m2)
    if not mv > 0:
        raise ScenarioError("body_mass_kg", "must be > 0")
    if not jv > 0:
        raise ScenarioError("body_inertia_kg_m2", "must be > 0")
    n = 10
    lv = params.bogie_offset_m
    a = params.axle_spacing_m / 2
    sec = [
        _spring(n, {0: 1.0, 1: lv}, {2: 1.0}),
        _spring(n, {0: 1.0, 1: -lv}, {4: 1.0}),
    ]
    pri = [
        _spring(n, {2: 1.0, 3: a}, {6: 1.0}),
        _spring(n, {2: 1.0, 3: -a}, {7: 1.0}),
        _spring(n, {4: 1.0, 5: a}, {8: 1.0}),
        _spring(n, {4: 1.0, 5: -a}, {9: 1.0}),
    ]
    ks = sum(sec, np.zeros((n, n)))
    kp = sum(pri, np.zeros((n, n)))
    k = params.secondary_stiffness_n_m * ks + params.primary_stiffness_n_m * kp
    c = params.secondary_damping_n_s_m * ks + params.primary_damping_n_s_m * kp
    mb, jb, mw = params.bogie_mass_kg, params.bogie_inertia_kg_m2, params.wheel_mass_kg
    m = np.diag([mv, jv, mb, jb, mb, jb, mw, mw, mw, mw])
    g = -GRAVITY_M_S2 * np.array([mv, 0.0, mb, 0.0, mb, 0.0, mw, mw, mw, mw])
    return VehicleModel(
        mass=m,
        damping=c,
        stiffness=k,
        gravity_n=g,
        wheel_dofs=np.array([6, 7, 8, 9], dtype=np.int64),
        wheel_offsets_m=np.array([a, -a, -2 * lv + a, -2 * lv - a]),
        sensor_dof=2,
    )


def fixed_wheel_frequencies_hz(vehicle: VehicleModel) -> FloatArray:
    """Natural frequencies of the vehicle with its wheels held fixed. [Hz], ascending."""
    free = np.setdiff1d(np.arange(vehicle.n_dofs), vehicle.wheel_dofs)
    k = vehicle.stiffness[np.ix_(free, free)]
    m = vehicle.mass[np.ix_(free, free)]
    lam = np.linalg.eigvals(np.linalg.solve(m, k)).real
    return np.sort(np.sqrt(np.maximum(lam, 0.0))) / (2 * np.pi)
