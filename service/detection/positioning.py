"""From time to position (paper §4.2, the vector P): moduli of each event on a fixed grid.

The sensor (leading bogie centre) is at ``speed_m_s * t`` from the recording start at time t.
A grid position ``x`` [m from the recording start] is therefore reached at ``t = x / v``; the
moduli are evaluated at those times (linear interpolation between working-rate samples).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from service.detection.errors import DetectionInputError


def position_grid_m(*, start_m: float, length_m: float, step_m: float) -> NDArray[np.float64]:
    """Positions ``start, start + step, …, start + length`` [m] (both ends included)."""
    if step_m <= 0 or length_m <= 0:
        raise DetectionInputError("need step_m > 0 and length_m > 0", field="position_step_m")
    n = math.floor(length_m / step_m + 1e-9) + 1
    return start_m + step_m * np.arange(n, dtype=np.float64)


def record_length_m(*, n_samples: int, sample_rate_hz: float, speed_m_s: float) -> float:
    """Distance covered by the sensor during the record [m]."""
    return (n_samples - 1) / sample_rate_hz * speed_m_s


def times_for_positions_s(
    positions_m: NDArray[np.float64], *, speed_m_s: float
) -> NDArray[np.float64]:
    """Times [s from the recording start] at which the sensor is at ``positions_m`` [m]."""
    return np.asarray(positions_m, dtype=np.float64) / speed_m_s
