"""Shared simulator fixtures: small prepared models, built once per session."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.bridge import BridgeParams
from simulator.profile import Profile, generate_profile


@pytest.fixture(scope="session")
def fra_profile() -> Profile:
    return generate_profile(rng=np.random.default_rng(5))


@pytest.fixture(scope="session")
def eight_span() -> BridgeParams:
    return BridgeParams()
