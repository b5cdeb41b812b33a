"""The structure the wheels run on, and the wheel–rail contact geometry.

The structure is the bridge of :mod:`simulator.bridge` with (optionally) the track of
:mod:`simulator.track` over the approach, the bridge and the exit. Its DOFs are numbered by
position, so its matrices are narrow-banded. The wheels run on the *contact elements*: the rail
elements with the track, the deck elements without it (§2 model: the wheel follows profile plus
bridge deflection, Eq. 1); off the contact elements the ground is rigid.

Coupling (see :mod:`simulator.integrate`): each wheel ``j`` at position ``x_j`` is held on the
rail, ``w_j = N(x_j)^T u + r(x_j)`` (Eq. 1), by a contact force ``lambda_j`` acting on the wheel
(+ up) and on the rail (- down, distributed by the Hermite shape functions ``N``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simulator.assembly import AssembledMatrices, Assembler, finish
from simulator.bridge import BridgeParams, add_bridge, bridge_rayleigh
from simulator.track import TrackParams, add_track

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class Structure:
    """Banded matrices of the structure plus the geometry the wheels need.

    Attributes
    ----------
    matrices : AssembledMatrices
        Stiffness, mass and damping in lower banded storage, DOFs sorted by position.
    contact_x_left_m, contact_length_m : ndarray, shape (n_contact,)
        Elements the wheels run on, sorted by position. [m]
    contact_dofs : ndarray of int, shape (n_contact, 4)
        ``(w1, theta1, w2, theta2)`` of each contact element; -1 for a fixed DOF.
    pier_dofs : ndarray of int, shape (n_piers,)
    bridge_length_m : float [m]
    with_track : bool
    deck_x_left_m, deck_length_m : ndarray, shape (n_deck,)
        The deck's beam elements. [m]
    deck_dofs : ndarray of int, shape (n_deck, 4)
        Their ``(w1, theta1, w2, theta2)``; -1 for a support.
    """

    matrices: AssembledMatrices
    contact_x_left_m: FloatArray
    contact_length_m: FloatArray
    contact_dofs: IntArray
    pier_dofs: IntArray
    bridge_length_m: float
    with_track: bool
    deck_x_left_m: FloatArray
    deck_length_m: FloatArray
    deck_dofs: IntArray

    @property
    def n_dofs(self) -> int:
        return self.matrices.n_dofs

    def contact_x_end_m(self) -> float:
        return float(self.contact_x_left_m[-1] + self.contact_length_m[-1])


def build_structure(
    *,
    bridge: BridgeParams,
    foundation_stiffness_n_m: FloatArray,
    track: TrackParams | None = None,
    x_start_m: float = 0.0,
    x_end_m: float = 0.0,
    rayleigh: tuple[float, float] | None = None,
) -> Structure:
    """Assemble bridge (+ track from ``x_start_m`` to ``x_end_m`` [m], bridge start at x = 0).

    ``rayleigh`` (a0 [1/s], a1 [s]) defaults to the bridge's healthy Rayleigh coefficients, so a
    scoured and a healthy structure share the same damping model.
    """
    asm = Assembler()
    ray = bridge_rayleigh(bridge) if rayleigh is None else rayleigh
    deck = add_bridge(
        asm, bridge, foundation_stiffness_n_m=np.asarray(foundation_stiffness_n_m), rayleigh=ray
    )
    if track is not None:
        rail = add_track(
            asm,
            track,
            x_start_m=x_start_m,
            x_end_m=x_end_m,
            deck=deck,
            bridge_length_m=bridge.length_m,
        )
        x_left, length, dofs = rail.x_left_m, rail.length_m, rail.dofs
    else:
        x_left, length, dofs = deck.x_left_m, deck.length_m, deck.dofs
    mats = finish(asm)
    remap = np.where(dofs >= 0, mats.old_to_new[np.maximum(dofs, 0)], -1)
    deck_remap = np.where(deck.dofs >= 0, mats.old_to_new[np.maximum(deck.dofs, 0)], -1)
    return Structure(
        matrices=mats,
        contact_x_left_m=np.asarray(x_left, dtype=np.float64),
        contact_length_m=np.asarray(length, dtype=np.float64),
        contact_dofs=remap.astype(np.int64),
        pier_dofs=mats.old_to_new[deck.pier_dofs],
        bridge_length_m=bridge.length_m,
        with_track=track is not None,
        deck_x_left_m=deck.x_left_m,
        deck_length_m=deck.length_m,
        deck_dofs=deck_remap.astype(np.int64),
    )
