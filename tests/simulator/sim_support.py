"""Helpers shared by the simulator's test modules (imported by name: this directory is not a
package, so that ``import simulator`` always finds the project's package, never this one)."""

from __future__ import annotations

from simulator.bridge import BridgeParams, foundation_stiffnesses
from simulator.integrate import Integrator, prepare
from simulator.interaction import build_structure

#: the paper's Table 2: natural frequencies of the eight-span bridge [Hz]
TABLE_2_HZ = [3.69, 3.74, 3.83, 3.94, 4.07, 4.20, 4.29, 4.33, 8.64, 8.96]

QC_FS_HZ = 400.0


def qc_integrator(
    bridge: BridgeParams, *, scour_pier_m: float | None = None, severity: float = 0.0, dt_s: float
) -> Integrator:
    kf = foundation_stiffnesses(bridge, scour_pier_m=scour_pier_m, severity=severity)
    return prepare(build_structure(bridge=bridge, foundation_stiffness_n_m=kf), dt_s=dt_s)
