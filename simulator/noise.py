"""Measurement noise of Eq. (7): ``a = a_calc + E_p N_noise sigma(a_calc)``."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from simulator.errors import ScenarioError

FloatArray = NDArray[np.float64]


def add_noise(accel_m_s2: FloatArray, *, level: float, rng: np.random.Generator) -> FloatArray:
    """Return a noisy copy of a signal (Eq. 7); the input is not modified.

    Parameters
    ----------
    accel_m_s2 : ndarray, shape (n,)
        Clean acceleration. [m/s²]
    level : float
        Noise level ``E_p`` (0.05 for 5 %). [-]
    rng : numpy.random.Generator
        Source of the unit normal vector ``N_noise``.

    Returns
    -------
    ndarray, shape (n,) [m/s²]
    """
    if not level >= 0:
        raise ScenarioError("noise_level", "must be >= 0")
    a = np.asarray(accel_m_s2, dtype=np.float64)
    noise = rng.standard_normal(a.size)
    return a + level * noise * float(np.std(a))
