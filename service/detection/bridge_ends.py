"""Where the bridge starts and ends in the records (paper §5.2.2, Fig. 13), without an expert.

The paper reads the bridge ends off the baseline average of the moduli against distance from the
recording start (Fig. 13): inside the bridge some frequency bands (bridge modes, span-crossing
frequency) stand out. Automated here as a least-squares fit of a box of the known length L:

for every frequency row f, and every candidate start x0, the row is modelled as two constants
(inside ``[x0, x0 + L]`` and outside), and the fraction of the row's variance this explains is

    R²_f(x0) = n_in n_out / n · (mean_in - mean_out)² / Σ (M_f - mean)²,

computed over the row's *valid* positions only: positions closer to a record end than the
wavelet's e⁻² half-width (``coi_half_width_s · mean speed``) are dropped, because there the zero
padding, not the bridge, shapes the moduli. Rows are standardised by construction (R² is
scale-free), no frequency is chosen by hand. The start estimate maximises ``Σ_f R²_f(x0)``
on the fine grid, refined by a parabola through the three best points; the end is ``x0 + L``.
Symmetric wavelet smoothing leaves the box centre unbiased.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.detection.errors import DetectionInputError
from service.detection.wavelet import coi_half_width_s

#: Least record length the box fit keeps outside the bridge on either side [m].
MIN_OUTSIDE_M = 5.0


def min_record_length_m(
    *, length_m: float, f_max_hz: float, f_b: float, f_c: float, speed_m_s: float, step_m: float
) -> float:
    """Shortest record from which :func:`estimate_bridge_ends` can place the bridge [m].

    The bridge, ``MIN_OUTSIDE_M`` on either side, and on either side the edge zone of the
    shortest wavelet (``coi_half_width_s`` at ``f_max_hz`` times the speed), which the fit
    leaves out of every row; two more grid steps (``step_m``) for the rounding to the grid.
    At 30 m/s with the defaults: 120 m + 2 × 5 m + 2 × 4.24 m + 0.5 m = 139.0 m. The fit
    turns the edge zone into metres with the baseline's mean speed: records of one speed each
    as long as this always suffice.
    """
    edge_m = float(coi_half_width_s(np.array([f_max_hz]), f_b=f_b, f_c=f_c)[0]) * speed_m_s
    return length_m + 2.0 * MIN_OUTSIDE_M + 2.0 * edge_m + 2.0 * step_m


@dataclass(frozen=True)
class BridgeEnds:
    """Estimated bridge ends [m from the recording start] and the fit's score curve."""

    start_m: float
    end_m: float
    candidates_m: NDArray[np.float64]
    score: NDArray[np.float64]
    rows_used: int


def estimate_bridge_ends(
    mean_moduli: NDArray[np.float64],
    *,
    positions_m: NDArray[np.float64],
    frequencies_hz: NDArray[np.float64],
    length_m: float,
    mean_speed_m_s: float,
    f_b: float,
    f_c: float,
    min_outside_m: float = MIN_OUTSIDE_M,
) -> BridgeEnds:
    """Fit a box of length ``length_m`` to the baseline average moduli (see module notes).

    Parameters
    ----------
    mean_moduli : ndarray, shape (n_frequencies, n_positions)
        Baseline average moduli against distance from the recording start.
    positions_m : ndarray, shape (n_positions,)
        Uniform grid from the recording start [m].
    frequencies_hz : ndarray, shape (n_frequencies,)
        [Hz]
    length_m : float
        Bridge length [m].
    mean_speed_m_s : float
        Mean speed of the baseline events [m/s] (turns the cone of influence into metres).
    f_b, f_c : float
        Morlet bandwidth and centre frequency.
    min_outside_m : float
        Least record length to keep outside the box on each side [m].

    Returns
    -------
    BridgeEnds
    """
    m = np.asarray(mean_moduli, dtype=np.float64)
    x = np.asarray(positions_m, dtype=np.float64)
    # a grid of one point (or none): a record that covers less than a grid step [m]
    total = float(x[-1] - x[0]) if x.size >= 2 else 0.0
    if total < length_m + 2 * min_outside_m:
        raise DetectionInputError(
            f"records cover {total:.1f} m, too short for a {length_m:.1f} m bridge with "
            f"{min_outside_m} m on either side",
            field="accel_m_s2",
        )
    step = float(x[1] - x[0])
    n_box = round(length_m / step)
    starts = np.arange(round(min_outside_m / step), x.size - n_box - round(min_outside_m / step))
    margins_m = coi_half_width_s(frequencies_hz, f_b=f_b, f_c=f_c) * mean_speed_m_s
    score = np.zeros(starts.size)
    rows_used = 0
    for f_idx in range(m.shape[0]):
        valid = (x - x[0] >= margins_m[f_idx]) & (x[-1] - x >= margins_m[f_idx])
        if valid.sum() < n_box + 2 * round(min_outside_m / step):
            continue
        y = m[f_idx]
        yv = np.where(valid, y, 0.0)
        cnt = np.concatenate([[0.0], np.cumsum(valid.astype(np.float64))])
        csum = np.concatenate([[0.0], np.cumsum(yv)])
        n = cnt[-1]
        tot = csum[-1]
        mean = tot / n
        ss = float(np.sum((y[valid] - mean) ** 2))
        if ss <= 0:
            continue
        n_in = cnt[starts + n_box + 1] - cnt[starts]
        s_in = csum[starts + n_box + 1] - csum[starts]
        n_out = n - n_in
        ok = (n_in > 0) & (n_out > 0)
        r2 = np.zeros(starts.size)
        mi = s_in[ok] / n_in[ok]
        mo = (tot - s_in[ok]) / n_out[ok]
        r2[ok] = n_in[ok] * n_out[ok] / n * (mi - mo) ** 2 / ss
        score += r2
        rows_used += 1
    if rows_used == 0:
        raise DetectionInputError(
            "records too short: no frequency row is free of edge effects over the bridge",
            field="accel_m_s2",
        )
    best = int(np.argmax(score))
    offset = 0.0
    if 0 < best < score.size - 1:
        a, b, c = score[best - 1], score[best], score[best + 1]
        denom = a - 2 * b + c
        if denom < 0:
            offset = 0.5 * (a - c) / denom
    start_m = float(x[starts[best]] + offset * step)
    return BridgeEnds(
        start_m=start_m,
        end_m=start_m + length_m,
        candidates_m=x[starts],
        score=score,
        rows_used=rows_used,
    )
