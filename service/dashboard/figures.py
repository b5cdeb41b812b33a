"""The data behind the dashboard's and the report's pictures that the engine does not store.

Fig. 13 of the paper (the baseline's average CWT moduli against distance from the recording
start, with the estimated bridge ends) and Fig. 9 (the matrix ``C = |M_healthy - M_batch|`` of
Eq. 10 over frequency and position on the bridge) need moduli matrices that the engine keeps
only in memory. They are recomputed here from the stored records with the engine's own filter
bank and grid conventions (:class:`service.detection.wavelet.MorletFilterBank`, moduli at
``t = x / v``, the ``sqrt(fs_ref / fs)`` rate factor), so they show what the engine saw.

Pure functions on arrays; no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.detection.pipeline import EngineConfig
from service.detection.positioning import record_length_m
from service.detection.wavelet import MorletFilterBank, frequency_grid_hz


@dataclass(frozen=True)
class Record:
    """One stored crossing as the engine sees it."""

    sample_rate_hz: float
    speed_m_s: float
    accel_m_s2: NDArray[np.float64]


def filter_bank(config: EngineConfig) -> MorletFilterBank:
    """The engine's filter bank for ``config`` (same frequencies, wavelet, working rate)."""
    freqs = frequency_grid_hz(
        f_min_hz=config.f_min_hz, f_max_hz=config.f_max_hz, f_step_hz=config.f_step_hz
    )
    return MorletFilterBank(
        freqs, config.wavelet, min_working_rate_factor=config.working_rate_factor
    )


def _moduli(
    bank: MorletFilterBank, record: Record, positions_m: NDArray[np.float64], ref_rate_hz: float
) -> NDArray[np.float64]:
    m = bank.moduli_at(
        record.accel_m_s2,
        sample_rate_hz=record.sample_rate_hz,
        times_s=positions_m / record.speed_m_s,
    )
    factor = math.sqrt(ref_rate_hz / record.sample_rate_hz)
    return m if factor == 1.0 else m * factor


def record_mean_moduli(
    records: Sequence[Record],
    *,
    bank: MorletFilterBank,
    step_m: float,
    ref_rate_hz: float | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Average CWT moduli of ``records`` against distance from the recording start (Fig. 13).

    Parameters
    ----------
    records : sequence of Record
        The baseline crossings.
    bank : MorletFilterBank
        The engine's filter bank.
    step_m : float
        Grid step [m]; the grid runs from 0 to the shortest record's length.
    ref_rate_hz : float, optional
        Reference sampling rate of the rate factor [Hz]; default the first record's.

    Returns
    -------
    positions_m : ndarray, shape (n_positions,)
        Distance from the recording start [m].
    mean_moduli : ndarray, shape (n_frequencies, n_positions)
        Mean ``|W|`` (Eq. 9) [m/s² · sqrt(samples)].
    """
    if not records:
        raise ValueError("records: at least one record is needed")
    if not step_m > 0:
        raise ValueError("step_m must be > 0 m")
    ref = float(records[0].sample_rate_hz if ref_rate_hz is None else ref_rate_hz)
    length_m = min(
        record_length_m(
            n_samples=r.accel_m_s2.size, sample_rate_hz=r.sample_rate_hz, speed_m_s=r.speed_m_s
        )
        for r in records
    )
    grid = step_m * np.arange(math.floor(length_m / step_m) + 1, dtype=np.float64)
    total = np.zeros((bank.frequencies_hz.size, grid.size))
    for r in records:
        total += _moduli(bank, r, grid, ref)
    return grid, total / len(records)


def bridge_mean_moduli(
    records: Sequence[Record],
    *,
    bank: MorletFilterBank,
    bridge_start_m: float,
    positions_m: NDArray[np.float64],
    ref_rate_hz: float,
) -> NDArray[np.float64]:
    """Average moduli of a batch on the bridge grid, ``M`` of Eq. 9.

    Parameters
    ----------
    records : sequence of Record
        The batch.
    bank : MorletFilterBank
        The engine's filter bank.
    bridge_start_m : float
        Estimated bridge start from the recording start [m].
    positions_m : ndarray, shape (n_positions,)
        Positions from the bridge start [m].
    ref_rate_hz : float
        Reference sampling rate of the rate factor [Hz].

    Returns
    -------
    ndarray, shape (n_frequencies, n_positions) [m/s² · sqrt(samples)]
    """
    if not records:
        raise ValueError("records: at least one record is needed")
    at = bridge_start_m + np.asarray(positions_m, dtype=np.float64)
    total = np.zeros((bank.frequencies_hz.size, at.size))
    for r in records:
        total += _moduli(bank, r, at, ref_rate_hz)
    return total / len(records)


def delta_moduli(
    mean_healthy: NDArray[np.float64], mean_batch: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The matrix ``C = |M_healthy - M_batch|`` of Eq. 10 (Fig. 9).

    Parameters
    ----------
    mean_healthy, mean_batch : ndarray, shape (n_frequencies, n_positions)

    Returns
    -------
    ndarray, shape (n_frequencies, n_positions)
    """
    a = np.asarray(mean_healthy, dtype=np.float64)
    b = np.asarray(mean_batch, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: mean_healthy {a.shape}, mean_batch {b.shape}")
    return np.abs(a - b)


def downsample_columns(
    positions_m: NDArray[np.float64], matrix: NDArray[np.float64], *, max_columns: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Average neighbouring columns so that at most ``max_columns`` remain (for the wire).

    Returns
    -------
    positions_m : ndarray, shape (n,) [m]
    matrix : ndarray, shape (n_rows, n)
    """
    n = positions_m.size
    if n <= max_columns:
        return positions_m, matrix
    k = math.ceil(n / max_columns)
    m = n // k
    x = positions_m[: m * k].reshape(m, k).mean(axis=1)
    z = matrix[:, : m * k].reshape(matrix.shape[0], m, k).mean(axis=2)
    return x, z
