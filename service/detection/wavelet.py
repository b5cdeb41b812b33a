"""Continuous wavelet transform with the complex Morlet wavelet (paper §3.1, Eq. 8).

Three implementations of the same transform, compared in the tests:

``cwt_moduli_reference``
    ``abs(pywt.cwt(x, scales, "cmorB-C", sampling_period=1/fs, method="fft"))``: the slow,
    obvious reference (the paper's definition).
``cwt_moduli_exact``
    The same discrete filters as PyWavelets (integrated wavelet, nearest-index resampling,
    differentiation, ``sqrt(scale)`` factor and the same crop), but all scales multiplied in the
    frequency domain at once with one FFT of the record. Equal to the reference within
    rounding (≈1e-13 relative).
``MorletFilterBank.moduli_at``
    The fast path used by the engine: the analytic Morlet spectrum
    ``sqrt(s) exp(-π² F_b (s f / fs - F_c)²)`` applied after an exact spectral decimation to a
    working rate that still holds every filter's pass band (above ``f_edge`` every filter is
    below 1e-12 of its peak), scales grouped by their FFT length, the *demodulated*
    coefficient ``W·exp(-2πi f t)`` linearly interpolated at the requested times (its modulus
    is the modulus of W; it varies far more slowly than W or even |W|). Validated against
    the full-rate transform in the tests.

Record edges: the record is zero-padded on both sides (exactly what ``pywt.cwt`` does), so
near the ends the moduli fall; the cone of influence ``coi_half_width_s`` tells the caller how
far the edge reaches at each frequency.

Scale weighting: PyWavelets multiplies by ``sqrt(scale)`` with the scale counted in *samples at
the input rate*, so a sine of amplitude A gives a modulus ``A sqrt(s) |Ψ̂|`` that grows with
``sqrt(scale) = sqrt(F_c fs / f)``. The faithful paper indicator keeps this definition; the
engine keeps every event on the scale of the first event's sample rate (see pipeline).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
import pywt
import scipy.fft
from numpy.typing import NDArray

from service.detection.errors import DetectionInputError

#: Filters are cut where the Gaussian envelope falls below this fraction of its peak.
FILTER_TOLERANCE = 1e-12


def frequency_grid_hz(*, f_min_hz: float, f_max_hz: float, f_step_hz: float) -> NDArray[np.float64]:
    """Frequencies ``f_min, f_min + step, …, f_max`` [Hz] (0.5–15 Hz by 0.1 Hz gives 146)."""
    if not (0 < f_min_hz <= f_max_hz) or f_step_hz <= 0:
        raise DetectionInputError(
            "need 0 < f_min_hz <= f_max_hz and f_step_hz > 0", field="f_min_hz"
        )
    n = math.floor((f_max_hz - f_min_hz) / f_step_hz + 1e-9) + 1
    return np.round(f_min_hz + f_step_hz * np.arange(n), 10)


def morlet_parameters(wavelet: str) -> tuple[float, float]:
    """``"cmorB-C"`` -> ``(F_b, F_c)`` (bandwidth and centre frequency of Eq. 8).

    Raises
    ------
    DetectionInputError
        (field ``wavelet``) for anything but a complex Morlet with finite ``B > 0`` and
        ``C > 0`` (the filters' Gaussian widths and the band edge divide by both).
    """
    m = (
        re.fullmatch(r"cmor(\d+(?:\.\d*)?)-(\d+(?:\.\d*)?)", wavelet)
        if isinstance(wavelet, str)
        else None
    )
    if m is None:
        raise DetectionInputError(
            f"wavelet must be a complex Morlet 'cmorB-C' (e.g. 'cmor1.0-1.5'), got {wavelet!r}",
            field="wavelet",
        )
    f_b, f_c = float(m.group(1)), float(m.group(2))
    if not (math.isfinite(f_b) and math.isfinite(f_c) and f_b > 0 and f_c > 0):
        raise DetectionInputError(
            f"wavelet {wavelet!r}: the bandwidth B and the centre frequency C of 'cmorB-C' "
            "must be finite and > 0",
            field="wavelet",
        )
    return f_b, f_c


def scales_for(
    frequencies_hz: NDArray[np.float64], *, sample_rate_hz: float, center_frequency: float
) -> NDArray[np.float64]:
    """PyWavelets scales (in samples) whose pseudo-frequency is ``frequencies_hz``.

    ``f = F_c / (s · dt)``, so ``s = F_c · fs / f``.
    """
    return center_frequency * sample_rate_hz / np.asarray(frequencies_hz, dtype=np.float64)


def band_edge_hz(f_max_hz: float, *, f_b: float, f_c: float) -> float:
    """Highest frequency where the ``f_max`` filter exceeds ``FILTER_TOLERANCE`` of its peak.

    [Hz]
    """
    du = math.sqrt(math.log(1.0 / FILTER_TOLERANCE) / (math.pi**2 * f_b))
    return f_max_hz * (1.0 + du / f_c)


def min_sample_rate_hz(f_max_hz: float, *, f_b: float, f_c: float) -> float:
    """Lowest input rate the fast CWT accepts: twice the band edge of the ``f_max`` filter. [Hz]

    Below it the input cannot hold the filters' pass band without aliasing
    (:meth:`MorletFilterBank.decimation` refuses it); above it the working rate is the input
    rate divided by the largest integer that keeps ``min_working_rate_factor · f_edge``
    (≥ 2, so never below this rate either), or the input rate itself.
    """
    return 2.0 * band_edge_hz(f_max_hz, f_b=f_b, f_c=f_c)


def coi_half_width_s(
    frequencies_hz: NDArray[np.float64], *, f_b: float, f_c: float
) -> NDArray[np.float64]:
    """Half-width of the wavelet envelope where it falls to e⁻² (≈13.5 %) [s].

    ``ψ(t/s) ∝ exp(-(t/s)²/F_b)``, so the envelope is e⁻² at ``t = s·sqrt(2 F_b)`` with
    ``s = F_c/f`` in seconds. Closer than this to a record end, the zero padding changes the
    moduli noticeably.
    """
    return f_c / np.asarray(frequencies_hz, dtype=np.float64) * math.sqrt(2.0 * f_b)


def cwt_moduli_reference(
    accel_m_s2: NDArray[np.float64],
    *,
    sample_rate_hz: float,
    frequencies_hz: NDArray[np.float64],
    wavelet: str = "cmor1.0-1.5",
) -> NDArray[np.float64]:
    """The paper's moduli through ``pywt.cwt`` (slow reference).

    Returns
    -------
    ndarray, shape (n_frequencies, n_samples)
        ``|W(s, t)|`` [m/s² · sqrt(samples)].
    """
    _, f_c = morlet_parameters(wavelet)
    scales = scales_for(frequencies_hz, sample_rate_hz=sample_rate_hz, center_frequency=f_c)
    coef, _ = pywt.cwt(
        np.asarray(accel_m_s2, dtype=np.float64),
        scales,
        wavelet,
        sampling_period=1.0 / sample_rate_hz,
        method="fft",
    )
    return np.abs(coef)


def _pywt_filter_spectra(
    scales: NDArray[np.float64], *, wavelet: str, n_samples: int
) -> tuple[NDArray[np.complex128], int]:
    """Frequency responses of PyWavelets' discrete CWT filters, crop and diff folded in."""
    int_psi, x = pywt.integrate_wavelet(pywt.ContinuousWavelet(wavelet), precision=12)
    int_psi = np.conj(np.asarray(int_psi, dtype=np.complex128))
    x = np.asarray(x, dtype=np.float64)
    step = x[1] - x[0]
    filters = []
    for scale in scales:
        j = (np.arange(scale * (x[-1] - x[0]) + 1) / (scale * step)).astype(int)
        if j[-1] >= int_psi.size:
            j = np.extract(j < int_psi.size, j)
        filters.append(int_psi[j][::-1])
    n_max = max(f.size for f in filters)
    nfft = scipy.fft.next_fast_len(n_samples + n_max - 1)
    k = np.arange(nfft)
    spectra = np.empty((scales.size, nfft), dtype=np.complex128)
    for i, (scale, filt) in enumerate(zip(scales, filters, strict=True)):
        d = (filt.size - 2) / 2.0
        if d < 0:
            raise DetectionInputError(
                f"scale {scale} too small for the sample rate", field="sample_rate_hz"
            )
        a = math.floor(d)
        shift = np.exp(2j * np.pi * k * a / nfft) * (np.exp(2j * np.pi * k / nfft) - 1.0)
        spectra[i] = -np.sqrt(scale) * scipy.fft.fft(filt, nfft) * shift
    return spectra, nfft


def cwt_moduli_exact(
    accel_m_s2: NDArray[np.float64],
    *,
    sample_rate_hz: float,
    frequencies_hz: NDArray[np.float64],
    wavelet: str = "cmor1.0-1.5",
) -> NDArray[np.float64]:
    """PyWavelets' discrete CWT with every scale in the frequency domain at once.

    Returns
    -------
    ndarray, shape (n_frequencies, n_samples)
        Equal to :func:`cwt_moduli_reference` within rounding.
    """
    x = np.asarray(accel_m_s2, dtype=np.float64)
    _, f_c = morlet_parameters(wavelet)
    scales = scales_for(frequencies_hz, sample_rate_hz=sample_rate_hz, center_frequency=f_c)
    spectra, nfft = _pywt_filter_spectra(scales, wavelet=wavelet, n_samples=x.size)
    xf = scipy.fft.fft(x, nfft)
    # the product is a temporary: transforming it in place is the same arithmetic, without a
    # copy of the (n_scales × n_fft) array
    out = scipy.fft.ifft(spectra * xf[np.newaxis, :], axis=-1, overwrite_x=True)[:, : x.size]
    return np.abs(out)


@dataclass
class _Group:
    rows: NDArray[np.intp]
    nfft: int
    response: NDArray[np.float32]  # (n_rows, nfft) real analytic Morlet response
    #: (n_rows, 1) exp(-2πi f / fs_w): the turn of each row's coefficient per working sample
    turn: NDArray[np.complex64]


@dataclass
class MorletFilterBank:
    """The fast CWT: a thin holder of cached filter responses around pure array arithmetic.

    Parameters
    ----------
    frequencies_hz : ndarray, shape (n_frequencies,)
        Pseudo-frequencies of the scales [Hz].
    wavelet : str
        ``"cmorB-C"``.
    min_working_rate_factor : float
        The working rate is the input rate divided by the largest integer ``q`` that keeps
        ``fs/q >= factor · f_edge`` (``f_edge`` from :func:`band_edge_hz`); 2.0 is Nyquist.
        The default 2.5 leaves room for the linear interpolation of the moduli.

    Notes
    -----
    The cache only stores responses computed by the same arithmetic, so results do not depend
    on what was cached before (determinism across restarts).
    """

    frequencies_hz: NDArray[np.float64]
    wavelet: str = "cmor1.0-1.5"
    min_working_rate_factor: float = 2.5
    _cache: dict[tuple[float, int], tuple[int, int, int, list[_Group]]] = field(
        default_factory=dict, repr=False
    )

    def __post_init__(self) -> None:
        self.frequencies_hz = np.asarray(self.frequencies_hz, dtype=np.float64)
        self.f_b, self.f_c = morlet_parameters(self.wavelet)
        f_max_hz = float(self.frequencies_hz.max())
        self.f_edge_hz = band_edge_hz(f_max_hz, f_b=self.f_b, f_c=self.f_c)
        self.min_sample_rate_hz = min_sample_rate_hz(f_max_hz, f_b=self.f_b, f_c=self.f_c)

    def decimation(self, sample_rate_hz: float) -> int:
        """Integer decimation factor ``q`` for this input rate (1 = no decimation)."""
        if sample_rate_hz < self.min_sample_rate_hz:
            raise DetectionInputError(
                f"sample_rate_hz {sample_rate_hz} is too low for f_max "
                f"{self.frequencies_hz.max()} Hz: need at least {self.min_sample_rate_hz:.1f} Hz",
                field="sample_rate_hz",
            )
        return max(1, int(sample_rate_hz // (self.min_working_rate_factor * self.f_edge_hz)))

    def _plan(self, sample_rate_hz: float, n_samples: int) -> tuple[int, int, int, list[_Group]]:
        key = (float(sample_rate_hz), int(n_samples))
        plan = self._cache.get(key)
        if plan is not None:
            return plan
        q = self.decimation(sample_rate_hz)
        fs_w = sample_rate_hz / q
        # Padding for the decimation low-pass tails: 0.5 s at the working rate.
        pad_w = math.ceil(0.5 * fs_w)
        n_w = math.ceil(n_samples / q) + 2 * pad_w
        scales = scales_for(
            self.frequencies_hz, sample_rate_hz=sample_rate_hz, center_frequency=self.f_c
        )
        # One-sided support of each filter at the working rate (envelope < tolerance beyond).
        support_s = (self.f_c / self.frequencies_hz) * math.sqrt(
            self.f_b * math.log(1.0 / FILTER_TOLERANCE)
        )
        nffts = np.array(
            [scipy.fft.next_fast_len(int(n_w + math.ceil(t * fs_w) + 1)) for t in support_s]
        )
        # Round the FFT lengths up to at most ~8 distinct sizes to keep the group count small.
        sizes = sorted(set(int(v) for v in nffts))
        bucket_edges = np.unique(np.quantile(np.array(sizes), np.linspace(0, 1, 9)).astype(int))
        groups: list[_Group] = []
        assigned = np.zeros(nffts.size, dtype=bool)
        for edge in bucket_edges:
            rows = np.flatnonzero((~assigned) & (nffts <= edge))
            if rows.size == 0:
                continue
            assigned[rows] = True
            nfft = scipy.fft.next_fast_len(int(nffts[rows].max()))
            f_bins = scipy.fft.fftfreq(nfft, d=1.0 / fs_w)
            u = scales[rows, np.newaxis] * f_bins[np.newaxis, :] / sample_rate_hz
            response = np.sqrt(scales[rows, np.newaxis]) * np.exp(
                -(math.pi**2) * self.f_b * (u - self.f_c) ** 2
            )
            # single precision (see moduli_at): computed in float64, rounded once
            response = response.astype(np.float32)
            turn = np.exp(-2j * np.pi * self.frequencies_hz[rows] / fs_w).astype(np.complex64)
            groups.append(_Group(rows=rows, nfft=nfft, response=response, turn=turn[:, None]))
        plan = (q, pad_w, n_w, groups)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = plan
        return plan

    def working_signal(
        self, accel_m_s2: NDArray[np.float64], *, sample_rate_hz: float
    ) -> tuple[NDArray[np.float64], float, int]:
        """Exact spectral decimation of the zero-padded record.

        Returns
        -------
        x_w : ndarray, shape (n_w,)
            The record low-passed (flat to ``f_edge``, raised cosine to the working Nyquist)
            and sampled at ``fs/q`` [m/s²], starting ``pad_w`` working samples before t = 0.
        fs_w : float
            Working rate [Hz].
        pad_w : int
            Working samples before the recording start.
        """
        x = np.asarray(accel_m_s2, dtype=np.float64)
        q, pad_w, n_w, _ = self._plan(sample_rate_hz, x.size)
        fs_w = sample_rate_hz / q
        if q == 1:
            x_w = np.zeros(n_w)
            x_w[pad_w : pad_w + x.size] = x
            return x_w, fs_w, pad_w
        n_full = n_w * q
        padded = np.zeros(n_full)
        padded[pad_w * q : pad_w * q + x.size] = x
        spec = scipy.fft.rfft(padded)
        n_keep = n_w // 2 + 1
        f_bins = np.arange(n_keep) * sample_rate_hz / n_full
        nyq_w = fs_w / 2.0
        taper = np.ones(n_keep)
        band = f_bins > self.f_edge_hz
        taper[band] = 0.5 * (
            1.0 + np.cos(np.pi * (f_bins[band] - self.f_edge_hz) / (nyq_w - self.f_edge_hz))
        )
        taper[f_bins >= nyq_w] = 0.0
        x_w = scipy.fft.irfft(spec[:n_keep] * taper, n_w) / q
        return x_w, fs_w, pad_w

    def moduli_at(
        self,
        accel_m_s2: NDArray[np.float64],
        *,
        sample_rate_hz: float,
        times_s: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """CWT moduli at the requested times from the recording start.

        Parameters
        ----------
        accel_m_s2 : ndarray, shape (n_samples,)
            The record [m/s²]; not mutated.
        sample_rate_hz : float
            Its sampling rate [Hz].
        times_s : ndarray, shape (n_times,)
            Increasing times from the recording start [s]; outside the record the zero padding
            continues (the moduli decay).

        Returns
        -------
        ndarray, shape (n_frequencies, n_times)
            ``|W|`` on the scale of ``pywt.cwt`` at the input rate [m/s² · sqrt(samples)].
        """
        x_w, fs_w, pad_w = self.working_signal(accel_m_s2, sample_rate_hz=sample_rate_hz)
        _, _, n_w, groups = self._plan(sample_rate_hz, np.asarray(accel_m_s2).size)
        pos = np.asarray(times_s, dtype=np.float64) * fs_w + pad_w
        lo = int(max(0, math.floor(pos.min()))) if pos.size else 0
        hi = int(min(n_w - 1, math.ceil(pos.max()) + 1)) if pos.size else 0
        pos = np.clip(pos, lo, hi)
        idx = (
            np.minimum(np.floor(pos).astype(np.intp), hi - 1) if hi > lo else np.full(pos.shape, lo)
        )
        frac32 = (pos - idx).astype(np.float32)
        out = np.empty((self.frequencies_hz.size, pos.size))
        # The filtering runs in single precision (complex64): a third of the float64 time on
        # 2 cores, and a relative error near 1e-7 of each row's maximum, far below the
        # decimation's 1e-3 and the float32 the ring buffer stores anyway (docs/algorithms.md §1).
        x_w32 = x_w.astype(np.float32)
        for g in groups:
            xf = scipy.fft.fft(x_w32, g.nfft)
            # in place on the temporary product: the same arithmetic, no copy (a third of the
            # CWT's time)
            w = scipy.fft.ifft(g.response * xf[np.newaxis, :], axis=-1, overwrite_x=True)[
                :, lo : hi + 1
            ]
            if hi > lo:
                # Interpolate the demodulated coefficient W·exp(-2πi f t): between two samples
                # it only turns by the constant angle 2π f / fs_w, and it is far smoother than W.
                w0 = w[:, idx - lo]
                w1 = w[:, idx - lo + 1] * g.turn
                out[g.rows] = np.abs(w0 * (1.0 - frac32) + w1 * frac32)
            else:
                out[g.rows] = np.abs(w[:, idx - lo])
        return out
