"""Synthetic signals for the detection unit tests (no physics: known answers by construction)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from service.detection.pipeline import EventInput

#: A fixed "rail profile": the same on every crossing, sampled against position [m].
_PROFILE_X_M = np.arange(0.0, 800.0, 0.05)
_PROFILE = np.convolve(
    np.random.default_rng(5).standard_normal(_PROFILE_X_M.size), np.hanning(40) / 20, mode="same"
)


def synthetic_event(
    sequence: int,
    rng: np.random.Generator,
    *,
    approach_m: float = 90.0,
    length_m: float = 120.0,
    exit_m: float = 60.0,
    scour: float = 0.0,
    pier_m: float = 40.0,
    sample_rate_hz: float = 400.0,
    mean_speed_m_s: float = 29.2,
    profile_gain: float = 3.0,
) -> EventInput:
    """A bogie-like record: profile response scaled with speed, a 4 Hz 'bridge mode' and a
    span-crossing component while on the bridge, optionally a bump near ``pier_m``, 5 % noise."""
    v = float(rng.normal(mean_speed_m_s, 1.1))
    duration_s = (approach_m + length_m + exit_m) / v
    t = np.arange(int(duration_s * sample_rate_hz)) / sample_rate_hz
    x = v * t
    a = np.interp(x, _PROFILE_X_M, _PROFILE) * (v / 29.0) ** 2 * profile_gain
    on = (x >= approach_m) & (x <= approach_m + length_m)
    xb = x - approach_m
    a = a + on * 0.5 * np.sin(2 * np.pi * 4.0 * t)
    a = a + on * 0.3 * np.sin(2 * np.pi * v / 20.0 * t)
    if scour:
        a = a + on * scour * np.exp(-(((xb - pier_m) / 6.0) ** 2)) * np.sin(2 * np.pi * 3.6 * t)
    a = a + 0.05 * np.std(a) * rng.standard_normal(t.size)
    return EventInput(sequence, sample_rate_hz, v, a)


@pytest.fixture
def make_event() -> Callable[..., EventInput]:
    return synthetic_event
