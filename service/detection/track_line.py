"""Bridge ends from the track's sleeper-passing line (a second estimator for §5.2.2).

Why: on our simulations the bridge adds only 20-30 % of the rail profile's own wavelet
amplitude in the bands the paper reads Fig. 13 from, and the profile is the same on every
crossing, so the box fit on the average moduli (:mod:`bridge_ends`) is off by metres to tens of
metres (docs/algorithms.md §3). The track, however, changes where the bridge starts: a rail on
sleepers at a regular spacing ``L_s`` excites the wheels at the spatial frequency ``1/L_s`` (the
rail is stiffer over a sleeper than between two), and on the deck the sleepers rest on other
support (here the under-sleeper pad on the deck instead of the subgrade, paper Table 4), which
changes the amplitude and the phase of that line in the bogie's acceleration from the first
sleeper on the deck on. The line lies above the rail profile's shortest wavelength, where the
records hold only the measurement noise and weak products of the profile's response with the
sleepers' period, so nothing fixed masks it.

Algorithm (all from the baseline records, no frequency given by hand):

1. **Find the line.** Each record resampled to position (``x = v t``) over the length every
   record covers; the mean power spectrum over the events ``P(k)`` [k in cycles/m]. The noise
   floor is the median of ``P`` over the upper half of the usable band (up to 0.8 of the
   lowest spatial Nyquist ``fs / 2v`` over the records, the fastest record's at equal rates);
   candidate lines are local maxima where the running median of ``P`` (±0.1 cycles/m) is below
   twice the floor (outside the profile's band) ranked by their contrast with the spectrum on
   either side.
2. **The line along the track** (:func:`demodulated_line`). For a candidate ``k0``, each
   event's record is demodulated, ``z(t) = x(t) exp(-2πi k0 v t)``, smoothed by a Gaussian
   of ``smoothing_m`` in position and sampled every ``step_m`` metres from ``4 smoothing_m``
   after the record start to as far before its end (the records' end transients would
   dominate the fit): ``z_e(x)``. Its shape along the track ``s(x)`` is the leading
   eigenvector of the events' covariance ``(1/N) Σ_e z_e z_eᴴ`` (scaled by the root of its
   eigenvalue): a shift of one record by a trigger error rotates all its ``z_e`` by the same
   phase, which this ignores, whereas a plain mean would cancel.
3. **Which line, and how box-like.** ``s(x)`` fitted by three complex constants (approach,
   ``[x0, x0 + L]``, exit): ``R² = 1 - SSE / SST`` at the best ``x0``. The FFT bin
   (1 / record length) is too coarse for the line's frequency: a demodulation 0.002 cycles/m
   off turns its phase by 1.5 rad over 120 m. Demodulating at ``k0 + δ`` multiplies ``s`` by
   ``exp(-2πi δ x)``, so ``δ`` within ±1 bin (21 values) is searched too. The candidate with
   the highest ``R²`` is the line; the ``R²`` is reported (and flags a poor fit).
4. **Where the box sits.** The start is the maximum-likelihood one for the events themselves,
   ``z_e = a_e s + noise`` with an unknown complex gain ``a_e`` per event and ``s`` restricted
   to the box: the ``(x0, δ)`` whose box captures most of the events' energy
   (:func:`box_rank_one_energy`, 0.5 m grid refined by a parabola). The box fitted to the
   eigenvector (step 3) lets the noise shape ``s`` first; on the eight development lines its
   largest error was 2.58 m, this one's 0.53 m.
5. **How sure.** Step 4 repeated on event bootstrap replicates (the events drawn with
   replacement, :func:`box_start_bootstrap`); the 5th and 95th percentiles of their starts are
   the start's 90 % interval (``TrackLineEnds.start_interval_m``). Measured on the 40 lines of
   docs/results.md §7d (200 events): it held the true start on 36 (median half-width 2.2 m on
   the held-out ones), with 100 events on 36 of 40 (5.0 m), with 50 on 38 of the 39 that found
   the line (16 m).

It returns None (the caller falls back to the moduli box) when no candidate reaches
``min_fit_r2``: no track, a track whose support does not change on the deck, or records too
short. Measured on our simulated lines (200 healthy carriage events each, random approach
lengths): the blind test's 0.05 m off; all 8 development lines and 21 of 32 held-out lines
within 1 m, 31 of the 32 within 3 m. The misses come from the measurement noise (the paper's
5 %): noise-free records of the same lines give 0.26-0.40 m (docs/algorithms.md §3a).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import eigh
from scipy.ndimage import gaussian_filter1d, median_filter

from service.detection.errors import DetectionInputError

#: The box fit's R² below which an estimate is flagged as unreliable (the service's
#: ``bridge_ends.warning``): on the blind test's line the estimates from 8, 12 and 25 events
#: had R² 0.31-0.45 and were 33-50 m off (with the first estimator, the eigenvector's box; with
#: the maximum-likelihood start 68, 7.1 and 0.64 m), those from 50-200 events R² 0.61-0.82 and
#: within 0.6 m; set there, then measured on 40 lines for 10-200 events (docs/results.md §7c:
#: it flags most far-off estimates, not all). Not a rejection threshold (``min_fit_r2``): such
#: an estimate is still the best the records give.
CONFIDENT_FIT_R2 = 0.5

#: Half-width of the start's 90 % interval (step 5) above which the service warns [m]: the
#: §5.3 location target's tolerance, so a start that uncertain can move a location out of it.
UNCERTAIN_START_HALF_WIDTH_M = 3.0

#: One baseline record: (sample_rate_hz, speed_m_s, acceleration samples [m/s²]).
Record = tuple[float, float, NDArray[np.float64]]


@dataclass(frozen=True)
class TrackLineEnds:
    """Bridge ends from the sleeper-passing line, with what the fit saw (for reports)."""

    start_m: float
    end_m: float
    line_cycles_per_m: float
    line_contrast: float
    fit_r2: float
    positions_m: NDArray[np.float64]
    line_amplitude_m_s2: NDArray[np.float64]
    candidates_m: NDArray[np.float64]
    score: NDArray[np.float64]
    #: the start of each event bootstrap replicate (step 5; empty when none were asked for) [m]
    start_bootstrap_m: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))

    @property
    def start_interval_m(self) -> tuple[float, float]:
        """The start's 90 % event-bootstrap interval (5th and 95th percentiles of the
        replicates) [m]; ``(nan, nan)`` without replicates."""
        boot = self.start_bootstrap_m[np.isfinite(self.start_bootstrap_m)]
        if boot.size == 0:
            return math.nan, math.nan
        lo, hi = np.quantile(boot, [0.05, 0.95])
        return float(lo), float(hi)


@dataclass(frozen=True)
class _Candidate:
    k_cycles_per_m: float
    contrast: float


def common_length_m(records: Sequence[Record]) -> float:
    """Distance every record covers from the recording start [m]."""
    return min(v * (x.size - 1) / fs for fs, v, x in records)


def mean_position_spectrum(
    records: Sequence[Record],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(k [cycles/m], mean power)`` of the records resampled to position (Hann window)."""
    length = common_length_m(records)
    dx = 0.5 * min(v / fs for fs, v, _ in records)
    n = int(length / dx)
    grid = dx * np.arange(n)
    window = np.hanning(n)
    power = np.zeros(n // 2 + 1)
    for fs, v, x in records:
        y = np.interp(grid, v * np.arange(x.size) / fs, x)
        power += np.abs(np.fft.rfft((y - y.mean()) * window)) ** 2
    k = np.asarray(np.fft.rfftfreq(n, dx), dtype=np.float64)
    return k, power / len(records)


def line_candidates(
    records: Sequence[Record],
    k: NDArray[np.float64],
    power: NDArray[np.float64],
    *,
    n_lines: int,
    min_contrast: float,
    clear_contrast: float = 100.0,
) -> list[_Candidate]:
    """Narrow lines above the noise floor outside the band the profile fills (step 1).

    A line standing ``clear_contrast`` times above both sides beyond the wavenumber below which
    99 % of the records' power lies (the profile's response) is a candidate too: on quiet
    records (little measurement noise) the floor is so low that the rail profile's mixing
    products with the sleepers fill more than twice it around the line itself (measured without
    noise: the line 800-1400 times above its sides, 99 % of the power below 0.49 cycles/m; with
    the paper's 5 % noise no peak stands more than 13 times above them). Below that wavenumber a
    narrow line is the profile's or the bridge's response, not the track's period.
    """
    k_max = 0.8 * min(fs / (2.0 * v) for fs, v, _ in records)
    dk = float(k[1] - k[0])
    usable = k < k_max
    upper = usable & (k > k_max / 2)
    if not np.any(upper):
        return []
    floor = float(np.median(power[upper]))
    w = max(3, round(0.1 / dk))
    smooth = median_filter(power, size=2 * w + 1, mode="nearest")
    local = median_filter(power, size=w, mode="nearest")
    h = w // 2 + 3
    left = np.concatenate([np.full(h, np.inf), local[:-h]])
    right = np.concatenate([local[h:], np.full(h, np.inf)])
    contrast = power / np.maximum(np.maximum(left, right), floor)
    cumulative = np.cumsum(np.where(usable, power, 0.0))
    k_bulk = float(k[np.searchsorted(cumulative, 0.99 * cumulative[-1])])
    quiet = (smooth < 2.0 * floor) | ((contrast >= clear_contrast) & (k > k_bulk))
    eligible = usable & quiet & (k > 10 * dk) & (contrast >= min_contrast)
    inner = eligible[1:-1] & (power[1:-1] >= power[:-2]) & (power[1:-1] >= power[2:])
    peaks = np.flatnonzero(inner) + 1
    chosen: list[int] = []
    for i in peaks[np.argsort(-contrast[peaks], kind="stable")]:
        # one candidate per line: the side lobes of a stronger peak within 0.1 cycles/m are not
        if all(abs(int(i) - j) > w for j in chosen):
            chosen.append(int(i))
        if len(chosen) == n_lines:
            break
    return [_Candidate(float(k[i]), float(contrast[i])) for i in chosen]


def demodulated_line(
    records: Sequence[Record],
    k0: float,
    *,
    smoothing_m: float,
    step_m: float,
    margin_m: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.complex128]]:
    """``(positions [m], z)``: each record demodulated at ``k0`` and smoothed (step 2),
    ``z[e, i]`` the line's complex amplitude in event ``e`` at position ``i``.

    Positions closer than ``margin_m`` to either record end are left out: the records' end
    transients would otherwise dominate what is fitted to them.
    """
    length = common_length_m(records)
    xs = step_m * np.arange(math.floor(length / step_m) + 1)
    xs = xs[(xs >= margin_m) & (xs <= length - margin_m)]
    z_all = np.empty((len(records), xs.size), dtype=np.complex128)
    for i, (fs, v, x) in enumerate(records):
        t = np.arange(x.size) / fs
        z = (x - x.mean()) * np.exp(-2j * np.pi * k0 * v * t)
        sigma = smoothing_m * fs / v
        re = gaussian_filter1d(z.real, sigma, mode="nearest")
        im = gaussian_filter1d(z.imag, sigma, mode="nearest")
        pos = v * t
        z_all[i] = np.interp(xs, pos, re) + 1j * np.interp(xs, pos, im)
    return np.asarray(xs, dtype=np.float64), z_all


def leading_component(z: NDArray[np.complex128]) -> tuple[NDArray[np.complex128], float]:
    """``(s, λ)``: the leading eigenvector of the events' covariance ``(1/N) Σ_e z_e z_eᴴ``
    scaled by the root of its eigenvalue ``λ``, the line's amplitude along the track."""
    # cov[i, j] = mean over events of z(x_i) conj(z(x_j)): its leading eigenvector is s itself
    # (the transposed product's is conj(s), whose δ shift below would run the wrong way and make
    # the reported frequency k0 - δ instead of k0 + δ; the fit is the same either way)
    cov = (z.T @ z.conj()) / z.shape[0]
    n = cov.shape[0]
    lam, vec = eigh(cov, subset_by_index=[n - 1, n - 1])
    s = vec[:, 0] * math.sqrt(max(float(lam[0]), 0.0))
    # fix the arbitrary phase (reports plot |s|; the fit is phase-invariant)
    s = s * np.exp(-1j * np.angle(s[np.argmax(np.abs(s))]))
    return np.asarray(s, dtype=np.complex128), float(lam[0])


def box_start_candidates(
    xs: NDArray[np.float64], length_m: float, step_m: float
) -> NDArray[np.float64]:
    """Bridge starts the box is tried at: every ``step_m``, 2 m clear of the data's ends."""
    if xs.size == 0:
        return xs
    return np.arange(xs[0] + 2.0, xs[-1] - length_m - 2.0 + 1e-9, step_m)


def _refine_peak(cand: NDArray[np.float64], score: NDArray[np.float64]) -> tuple[float, int]:
    """The argmax of ``score`` over ``cand``, refined by a parabola through the best three."""
    j = int(np.argmax(score))
    start = float(cand[j])
    if 0 < j < score.size - 1:
        y0, y1, y2 = score[j - 1], score[j], score[j + 1]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            start += 0.5 * (y0 - y2) / den * float(cand[1] - cand[0])
    return start, j


def box_rank_one_energy(
    xs: NDArray[np.float64],
    z: NDArray[np.complex128],
    *,
    length_m: float,
    delta_cycles_per_m: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(starts [m], λ_box)``: how much of the events' line one box-shaped amplitude explains.

    For a start ``x0`` the line's amplitude is restricted to three complex constants
    (approach, ``[x0, x0 + L]``, exit) times ``exp(-2πi δ x)``; ``λ_box(x0)`` is the largest
    ``mean_e |sᴴ z_e|²`` over such unit ``s``, the leading eigenvalue of the 3 × 3 covariance of
    the events' normalised block sums. Maximising it over ``x0`` is the maximum-likelihood
    start for ``z_e = a_e s + white noise`` with an unknown complex ``a_e`` per event and ``s``
    box-shaped; unlike the box fitted to the unconstrained leading eigenvector it does not
    first let the noise shape ``s``.
    """
    cand, blocks = _box_blocks(xs, z, length_m=length_m, delta_cycles_per_m=delta_cycles_per_m)
    if cand.size == 0:
        return cand, np.zeros(0)
    m = np.einsum("eci,ecj->cij", blocks, blocks.conj()) / z.shape[0]
    return cand, largest_eigenvalue_3x3(m)


def largest_eigenvalue_3x3(m: NDArray[np.complex128]) -> NDArray[np.float64]:
    """The largest eigenvalue of each Hermitian 3 × 3 matrix ``m[..., 3, 3]``, in closed form
    (the trigonometric solution of the characteristic cubic; ~20× faster than
    ``numpy.linalg.eigvalsh`` on many small matrices)."""
    d = m.diagonal(axis1=-2, axis2=-1).real
    q = d.mean(axis=-1)
    off = np.abs(m[..., 0, 1]) ** 2 + np.abs(m[..., 0, 2]) ** 2 + np.abs(m[..., 1, 2]) ** 2
    p = np.sqrt((((d - q[..., None]) ** 2).sum(axis=-1) + 2.0 * off) / 6.0)
    b = m - q[..., None, None] * np.eye(3)
    det = (
        b[..., 0, 0] * (b[..., 1, 1] * b[..., 2, 2] - b[..., 1, 2] * b[..., 2, 1])
        - b[..., 0, 1] * (b[..., 1, 0] * b[..., 2, 2] - b[..., 1, 2] * b[..., 2, 0])
        + b[..., 0, 2] * (b[..., 1, 0] * b[..., 2, 1] - b[..., 1, 1] * b[..., 2, 0])
    ).real
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(p > 0, det / (2.0 * p**3), 0.0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    return np.asarray(q + 2.0 * p * np.cos(phi), dtype=np.float64)


def _box_blocks(
    xs: NDArray[np.float64],
    z: NDArray[np.complex128],
    *,
    length_m: float,
    delta_cycles_per_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.complex128]]:
    """``(starts [m], blocks[e, c, 3])``: each event's normalised sums of its line over the
    approach, the box ``[x0, x0 + L]`` and the exit, for every candidate start ``x0``."""
    cand = box_start_candidates(xs, length_m, float(xs[1] - xs[0]) if xs.size > 1 else 1.0)
    if cand.size == 0:
        return cand, np.zeros((z.shape[0], 0, 3), dtype=np.complex128)
    zd = z * np.exp(-2j * np.pi * delta_cycles_per_m * xs)[None, :]
    csum = np.concatenate(
        [np.zeros((z.shape[0], 1), dtype=np.complex128), np.cumsum(zd, axis=1)], axis=1
    )
    n = xs.size
    a = np.searchsorted(xs, cand)
    b = np.searchsorted(xs, cand + length_m)
    blocks = np.stack(
        [
            csum[:, a] / np.sqrt(np.maximum(a, 1)),
            (csum[:, b] - csum[:, a]) / np.sqrt(np.maximum(b - a, 1)),
            (csum[:, [n]] - csum[:, b]) / np.sqrt(np.maximum(n - b, 1)),
        ],
        axis=-1,
    )  # (events, starts, 3)
    return cand, np.asarray(blocks, dtype=np.complex128)


def box_start_bootstrap(
    xs: NDArray[np.float64],
    z: NDArray[np.complex128],
    *,
    length_m: float,
    deltas_cycles_per_m: NDArray[np.float64],
    replicates: int = 200,
    seed: int = 0,
) -> NDArray[np.float64]:
    """Maximum-likelihood box starts [m] of ``replicates`` event bootstraps (step 5).

    Each replicate draws the events with replacement and repeats step 4 over every start and
    every ``δ``: resampling only reweights the events' block products, so each ``δ`` costs one
    matrix product for all replicates. Deterministic for a given ``seed``.
    """
    n = z.shape[0]
    rng = np.random.default_rng(seed)
    weights = rng.multinomial(n, np.full(n, 1.0 / n), size=replicates) / n  # (B, events)
    best_energy = np.full(replicates, -np.inf)
    best_start = np.full(replicates, np.nan)
    rows = np.arange(replicates)
    for d in deltas_cycles_per_m:
        cand, blocks = _box_blocks(xs, z, length_m=length_m, delta_cycles_per_m=float(d))
        if cand.size < 3:
            return best_start
        outer = blocks[:, :, :, None] * blocks[:, :, None, :].conj()  # (events, starts, 3, 3)
        m = (weights @ outer.reshape(n, -1)).reshape(replicates, cand.size, 3, 3)
        energy = largest_eigenvalue_3x3(m)  # (B, starts)
        j = np.argmax(energy, axis=1)
        y1 = energy[rows, j]
        # the parabola through the best three, as _refine_peak does (not at the grid's ends)
        jj = np.clip(j, 1, cand.size - 2)
        y0, y2 = energy[rows, jj - 1], energy[rows, jj + 1]
        den = y0 - 2.0 * y1 + y2
        interior = (j == jj) & (den < 0)
        shift = np.where(interior, 0.5 * (y0 - y2) / np.where(interior, den, -1.0), 0.0)
        start = cand[j] + shift * float(cand[1] - cand[0])
        better = y1 > best_energy
        best_energy[better] = y1[better]
        best_start[better] = start[better]
    return best_start


def fit_three_levels(
    xs: NDArray[np.float64],
    s: NDArray[np.complex128],
    *,
    length_m: float,
    margin_m: float,
) -> tuple[float, float, NDArray[np.float64], NDArray[np.float64]]:
    """``(start, R², candidates, R² curve)``: approach / bridge / exit as constants (step 3)."""
    keep = (xs >= margin_m) & (xs <= xs[-1] - margin_m)
    x, y = xs[keep], s[keep]
    cand = box_start_candidates(x, length_m, float(xs[1] - xs[0]))
    if cand.size < 3:
        return math.nan, -math.inf, cand, np.zeros(0)
    csum = np.concatenate([[0.0], np.cumsum(y)])
    csq = np.concatenate([[0.0], np.cumsum(np.abs(y) ** 2)])
    sst = float(csq[-1] - abs(csum[-1]) ** 2 / y.size)
    a = np.searchsorted(x, cand)
    b = np.searchsorted(x, cand + length_m)
    n_total = y.size

    def sse(lo: NDArray[np.intp], hi: NDArray[np.intp]) -> NDArray[np.float64]:
        n = np.maximum(hi - lo, 1)
        return (csq[hi] - csq[lo]) - np.abs(csum[hi] - csum[lo]) ** 2 / n

    total = sse(np.zeros_like(a), a) + sse(a, b) + sse(b, np.full_like(a, n_total))
    score = 1.0 - total / sst if sst > 0 else np.zeros(cand.size)
    start, j = _refine_peak(cand, score)
    return start, float(score[j]), cand, np.asarray(score, dtype=np.float64)


def estimate_bridge_ends_track_line(
    records: Sequence[Record],
    *,
    length_m: float,
    smoothing_m: float = 2.0,
    step_m: float = 0.5,
    n_lines: int = 3,
    min_contrast: float = 1.5,
    min_fit_r2: float = 0.3,
    bootstrap_replicates: int = 0,
) -> TrackLineEnds | None:
    """Bridge (start, end) from the sleeper-passing line, or None (see the module notes).

    Parameters
    ----------
    records : sequence of (sample_rate_hz, speed_m_s, accel_m_s2)
        The baseline events, each recorded from the same nominal start.
    length_m : float
        Bridge length [m].
    smoothing_m : float
        Gaussian standard deviation of the line's envelope along the track [m].
    min_fit_r2 : float
        Smallest fraction of the line's variance the box must explain to be trusted.
    bootstrap_replicates : int
        Event bootstrap replicates of the start (step 5; 0: none).
    """
    if not records:
        raise DetectionInputError("no baseline records", field="baseline_events")
    if not (math.isfinite(length_m) and length_m > 0):
        raise DetectionInputError("bridge length must be positive", field="length_m")
    margin = 4.0 * smoothing_m
    if common_length_m(records) < length_m + 2 * margin + 4.0:
        return None
    k, power = mean_position_spectrum(records)
    dk = float(k[1] - k[0])
    deltas = np.linspace(-dk, dk, 21)
    chosen: (
        tuple[
            _Candidate,
            float,
            NDArray[np.complex128],
            float,
            NDArray[np.float64],
            NDArray[np.complex128],
        ]
        | None
    )
    chosen = None  # (candidate, R², eigenvector s0 and its λ, positions, z)
    for c in line_candidates(records, k, power, n_lines=n_lines, min_contrast=min_contrast):
        xs, z = demodulated_line(
            records, c.k_cycles_per_m, smoothing_m=smoothing_m, step_m=step_m, margin_m=margin
        )
        s0, lam1 = leading_component(z)
        # which candidate is the line, and how well a box describes it: the R² of three levels
        # fitted to the leading eigenvector. The FFT bin is coarse: 0.002 cycles/m off the line
        # turns its phase by 1.5 rad over a 120 m bridge, which constant levels cannot follow;
        # demodulating at k0 + δ is s0 times exp(-2πi δ x), so δ is searched within ±1 bin.
        r2 = max(
            fit_three_levels(
                xs, s0 * np.exp(-2j * np.pi * d * xs), length_m=length_m, margin_m=0.0
            )[1]
            for d in deltas
        )
        if math.isfinite(r2) and r2 >= min_fit_r2 and (chosen is None or r2 > chosen[1]):
            chosen = (c, r2, s0, lam1, xs, z)
    if chosen is None:
        return None
    c, r2, s0, lam1, xs, z = chosen
    # where the box sits: the maximum-likelihood start over (x0, δ) from the events themselves
    # (box_rank_one_energy), not the box fitted to the eigenvector, which the noise has shaped:
    # on the eight development lines the largest error fell from 2.58 m to 0.53 m
    best_start, best_energy, best_delta = math.nan, -math.inf, 0.0
    cand: NDArray[np.float64] = np.zeros(0)
    score: NDArray[np.float64] = np.zeros(0)
    for d in deltas:
        starts, energy = box_rank_one_energy(xs, z, length_m=length_m, delta_cycles_per_m=float(d))
        if energy.size < 3:
            return None
        start, j = _refine_peak(starts, energy)
        if energy[j] > best_energy:
            best_start, best_energy, best_delta = start, float(energy[j]), float(d)
            cand, score = starts, energy / lam1 if lam1 > 0 else energy
    boot = (
        box_start_bootstrap(
            xs, z, length_m=length_m, deltas_cycles_per_m=deltas, replicates=bootstrap_replicates
        )
        if bootstrap_replicates > 0
        else np.zeros(0)
    )
    return TrackLineEnds(
        start_bootstrap_m=boot,
        start_m=best_start,
        end_m=best_start + length_m,
        line_cycles_per_m=c.k_cycles_per_m + best_delta,
        line_contrast=c.contrast,
        fit_r2=r2,
        positions_m=xs,
        line_amplitude_m_s2=np.abs(s0),
        candidates_m=cand,
        score=np.asarray(score, dtype=np.float64),
    )
