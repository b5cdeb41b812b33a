"""Shared simulator fixtures: small prepared models, built once per session."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.bridge import BridgeParams, foundation_stiffnesses
from simulator.integrate import Integrator, prepare
from simulator.interaction import build_structure
from simulator.profile import Profile, generate_profile

QC_FS_HZ = 400.0


def qc_integrator(
    bridge: BridgeParams, *, scour_pier_m: float | None = None, severity: float = 0.0, dt_s: float
) -> Integrator:
    kf = foundation_stiffnesses(bridge, scour_pier_m=scour_pier_m, severity=severity)
    return prepare(build_structure(bridge=bridge, foundation_stiffness_n_m=kf), dt_s=dt_s)


@pytest.fixture(scope="session")
def fra_profile() -> Profile:
    return generate_profile(rng=np.random.default_rng(5))


@pytest.fixture(scope="session")
def eight_span() -> BridgeParams:
    return BridgeParams()
