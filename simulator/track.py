"""The ballastless two-layer track of §5.1 (Fig. 12, Table 4).

The rail (both rails of the track together) is a 2-D Euler–Bernoulli beam with nodes at the
sleepers. Each sleeper is a lumped vertical mass below the rail, joined to the rail by the rail
pad (``pad_stiffness_n_m``/``pad_damping_n_s_m``). Over the bridge the sleeper sits on the
under-sleeper pad joined to the deck at the sleeper's position (through the deck element's Hermite
shape functions); off the bridge it sits on the subgrade, a spring-damper to the rigid ground.
The rail's axial stiffness (``rail_area_m2``) plays no part in this vertical model; it is kept
as a documented parameter of Table 4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simulator.assembly import Assembler
from simulator.bridge import DeckElements, beam_element_matrices, hermite_shape
from simulator.errors import ScenarioError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class TrackParams:
    """Track parameters (defaults: paper Table 4).

    Attributes
    ----------
    rail_young_modulus_pa : [Pa]
    rail_area_m2 : [m^2] (not used by the vertical bending model)
    rail_second_moment_m4 : [m^4]
    rail_mass_kg_m : [kg/m]
    pad_stiffness_n_m, pad_damping_n_s_m : rail pad above the sleeper. [N/m], [N s/m]
    sleeper_mass_kg : [kg]
    sleeper_spacing_m : [m]
    subgrade_stiffness_n_m, subgrade_damping_n_s_m : under the sleeper off the bridge.
    under_pad_stiffness_n_m, under_pad_damping_n_s_m : under the sleeper on the bridge deck.
    first_sleeper_offset_m : a sleeper sits at ``offset + k * spacing`` from the bridge start. [m]
    """

    rail_young_modulus_pa: float = 2.059e11
    rail_area_m2: float = 15.400e-3
    rail_second_moment_m4: float = 6.434e-5
    rail_mass_kg_m: float = 121.280
    pad_stiffness_n_m: float = 6.500e7
    pad_damping_n_s_m: float = 7.500e4
    sleeper_mass_kg: float = 251.0
    sleeper_spacing_m: float = 0.600
    subgrade_stiffness_n_m: float = 77.500e6
    subgrade_damping_n_s_m: float = 3.115e4
    under_pad_stiffness_n_m: float = 120e6
    under_pad_damping_n_s_m: float = 60e4
    first_sleeper_offset_m: float = 0.3

    def __post_init__(self) -> None:
        for name in (
            "rail_young_modulus_pa",
            "rail_second_moment_m4",
            "rail_mass_kg_m",
            "pad_stiffness_n_m",
            "sleeper_mass_kg",
            "sleeper_spacing_m",
            "subgrade_stiffness_n_m",
            "under_pad_stiffness_n_m",
        ):
            if not getattr(self, name) > 0:
                raise ScenarioError(name, "must be > 0")


@dataclass(frozen=True)
class RailElements:
    """Beam elements the wheels run on (DOF indices in creation order, -1 = fixed).

    Attributes
    ----------
    x_left_m : ndarray, shape (n_elements,), increasing [m]
    length_m : ndarray, shape (n_elements,) [m]
    dofs : ndarray of int, shape (n_elements, 4)
    """

    x_left_m: FloatArray
    length_m: FloatArray
    dofs: IntArray


def sleeper_positions_m(params: TrackParams, *, x_start_m: float, x_end_m: float) -> FloatArray:
    """Sleeper positions covering ``[x_start_m, x_end_m]`` (one spacing beyond each end). [m]"""
    s = params.sleeper_spacing_m
    k0 = int(np.floor((x_start_m - params.first_sleeper_offset_m) / s)) - 1
    k1 = int(np.ceil((x_end_m - params.first_sleeper_offset_m) / s)) + 1
    return np.asarray(params.first_sleeper_offset_m + s * np.arange(k0, k1 + 1), dtype=np.float64)


def add_track(
    asm: Assembler,
    params: TrackParams,
    *,
    x_start_m: float,
    x_end_m: float,
    deck: DeckElements | None,
    bridge_length_m: float,
) -> RailElements:
    """Add rail, pads, sleepers and their supports between ``x_start_m`` and ``x_end_m`` [m].

    Sleepers with ``0 < x < bridge_length_m`` rest on the deck (if ``deck`` is given), the
    others on the subgrade.
    """
    if x_end_m <= x_start_m:
        raise ScenarioError("track", "the track must have a positive length")
    xs = sleeper_positions_m(params, x_start_m=x_start_m, x_end_m=x_end_m)
    ei = params.rail_young_modulus_pa * params.rail_second_moment_m4
    rail_w: list[int] = []
    rail_t: list[int] = []
    kp, cp = params.pad_stiffness_n_m, params.pad_damping_n_s_m
    pad_k = kp * np.array([[1.0, -1.0], [-1.0, 1.0]])
    pad_c = cp * np.array([[1.0, -1.0], [-1.0, 1.0]])
    for x in xs:
        w = asm.add_dof(position_m=x, kind="rail_deflection")
        t = asm.add_dof(position_m=x, kind="rail_rotation")
        s = asm.add_dof(position_m=x, kind="sleeper")
        rail_w.append(w)
        rail_t.append(t)
        asm.add_block([w, s], stiffness=pad_k, damping=pad_c)
        asm.add_block([s], mass=np.array([[params.sleeper_mass_kg]]))
        on_deck = deck is not None and 0.0 < x < bridge_length_m
        if on_deck:
            assert deck is not None
            e = int(np.searchsorted(deck.x_left_m, x, side="right")) - 1
            le = float(deck.length_m[e])
            n_vec = hermite_shape((x - float(deck.x_left_m[e])) / le, le)
            vec = np.concatenate(([1.0], -n_vec))
            dofs = [s, *[int(d) for d in deck.dofs[e]]]
            asm.add_block(
                dofs,
                stiffness=params.under_pad_stiffness_n_m * np.outer(vec, vec),
                damping=params.under_pad_damping_n_s_m * np.outer(vec, vec),
            )
        else:
            asm.add_block(
                [s],
                stiffness=np.array([[params.subgrade_stiffness_n_m]]),
                damping=np.array([[params.subgrade_damping_n_s_m]]),
            )
    x_left = xs[:-1]
    lengths = np.diff(xs)
    dofs_list = []
    for i in range(xs.size - 1):
        d = [rail_w[i], rail_t[i], rail_w[i + 1], rail_t[i + 1]]
        k_e, m_e = beam_element_matrices(
            length_m=float(lengths[i]), flexural_rigidity_n_m2=ei, mass_kg_m=params.rail_mass_kg_m
        )
        asm.add_block(d, stiffness=k_e, mass=m_e)
        dofs_list.append(d)
    return RailElements(
        x_left_m=np.asarray(x_left, dtype=np.float64),
        length_m=np.asarray(lengths, dtype=np.float64),
        dofs=np.asarray(dofs_list, dtype=np.int64),
    )
