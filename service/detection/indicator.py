"""Scour indicators: the paper's (Eqs. 9–11) and a speed-compensated, standardised one.

Paper (§4.2)
    ``M`` = batch mean of the per-event moduli matrices (Eq. 9),
    ``C = |M_healthy - M_batch|`` (Eq. 10), ``S_j = Σ_i C_ij`` over the N_s scales (Eq. 11),
    S.I. = max_j S_j, location = argmax_j.

Improved
    The rail profile is the same on every crossing, so a cell's modulus is, up to noise and the
    vehicle's mass, a smooth function of the speed v. Per cell (f, x) the baseline moduli are
    regressed on ``φ(v) = [1, u, u²]`` with ``u = (v - v̄)/s_v`` (least squares over the
    baseline events), leaving a residual standard deviation ``σ_fx``. For a batch of B events
    with mean feature vector φ̄ and mean moduli M̄::

        ē_fx = M̄_fx - β_fxᵀ φ̄
        z_fx = ē_fx / (σ_fx · sqrt(1/B + φ̄ᵀ (ΦᵀΦ)⁻¹ φ̄))   # the batch's and the fit's noise
        T_x  = (1/N_s) Σ_f min(z_fx², 100)
        S.I. = max_x T_x
        location = median over the rows f with footprint(f) <= 5 m of argmax_x z_fx²
                   (argmax_x T_x when no cell of those rows reaches z² = 25)

    The location reads only the rows whose wavelet is short along the track: the envelope's
    standard deviation is ``v̄ (F_c / f) sqrt(F_b / 2)`` (v̄ the baseline's mean speed), 10.3 m
    at 3 Hz and 29 m/s but 3.1 m at 10 Hz. Each row places the change where its own z² peaks,
    and the median over those rows ignores the rows that carry none (docs/algorithms.md §6).

    For an in-control batch of new events E[z²] ≈ 1, so T ≈ 1 whatever the cell's scale, speed
    mix or frequency; the √scale growth of the moduli and the speed mix no longer weight the sum.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.detection.wavelet import coi_half_width_s

#: Floor on the residual standard deviation, relative to the median over cells.
SIGMA_FLOOR = 1e-3
#: Rows of the z map whose wavelet envelope is longer than this along the track (standard
#: deviation, at the baseline's mean speed) are left out of the location estimate. [m]
LOCATION_FOOTPRINT_M = 5.0
#: The short rows give the location only when one of their cells reaches this z² (5 σ: of
#: 10⁴ independent healthy cells, one exceeds it with probability 0.6 %).
LOCATION_MIN_Z2 = 25.0
#: Each cell's z² is clipped here (10 σ): no single cell (e.g. a cancellation point of the
#: moduli, where the residuals are far from normal) can dominate the sum over frequencies.
Z2_CLIP = 100.0


def paper_profile(
    mean_healthy: NDArray[np.float64], mean_batch: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The vector S of Eq. 11.

    Parameters
    ----------
    mean_healthy, mean_batch : ndarray, shape (n_frequencies, n_positions)

    Returns
    -------
    ndarray, shape (n_positions,)
    """
    return np.abs(mean_healthy - mean_batch).sum(axis=0)


def speed_features(
    speed_m_s: float, *, center_m_s: float, scale_m_s: float, degree: int
) -> NDArray[np.float64]:
    """``[1, u, …, u^degree]`` with ``u = (v - center)/scale``."""
    u = (speed_m_s - center_m_s) / scale_m_s
    return u ** np.arange(degree + 1, dtype=np.float64)


@dataclass(frozen=True)
class SpeedModel:
    """Per-cell speed regression of the baseline moduli.

    Attributes
    ----------
    beta : ndarray, shape (n_features, n_frequencies, n_positions)
    sigma : ndarray, shape (n_frequencies, n_positions)
        Residual standard deviation (dof n - p), floored.
    gram_inv : ndarray, shape (n_features, n_features)
        ``(ΦᵀΦ)⁻¹``.
    center_m_s, scale_m_s : float
    degree : int
    """

    beta: NDArray[np.float64]
    sigma: NDArray[np.float64]
    gram_inv: NDArray[np.float64]
    center_m_s: float
    scale_m_s: float
    degree: int


def fit_speed_model(
    matrices: NDArray[np.float64],
    speeds_m_s: NDArray[np.float64],
    *,
    degree: int = 2,
    weights: NDArray[np.float64] | None = None,
    center_m_s: float | None = None,
    scale_m_s: float | None = None,
) -> SpeedModel:
    """Least-squares fit of every cell on ``φ(v)`` (optionally with integer bootstrap weights).

    Parameters
    ----------
    matrices : ndarray, shape (n_events, n_frequencies, n_positions)
    speeds_m_s : ndarray, shape (n_events,)
    degree : int
        Polynomial degree in speed (2: quadratic).
    weights : ndarray, shape (n_events,), optional
        Event multiplicities (bootstrap counts).
    """
    v = np.asarray(speeds_m_s, dtype=np.float64)
    w = np.ones(v.size) if weights is None else np.asarray(weights, dtype=np.float64)
    c = float(np.average(v, weights=w)) if center_m_s is None else center_m_s
    s = float(np.sqrt(np.average((v - c) ** 2, weights=w))) if scale_m_s is None else scale_m_s
    s = s if s > 0 else 1.0
    u = (v - c) / s
    p = degree + 1
    phi = u[:, None] ** np.arange(p, dtype=np.float64)[None, :]
    n_eff = float(w.sum())
    if n_eff <= p + 1 or np.linalg.matrix_rank(phi[w > 0]) < p:
        # Too few distinct speeds to fit a slope: fall back to a constant.
        p = 1
        phi = phi[:, :1]
    shape = matrices.shape[1:]
    r = np.asarray(matrices, dtype=np.float64).reshape(v.size, -1)
    gram = phi.T @ (w[:, None] * phi)
    gram_inv: NDArray[np.float64] = np.asarray(np.linalg.inv(gram), dtype=np.float64)
    xty = (phi * w[:, None]).T @ r
    beta = gram_inv @ xty
    rss = (w[:, None] * r * r).sum(axis=0) - np.einsum("pc,pc->c", beta, xty)
    dof = max(n_eff - p, 1.0)
    var = np.maximum(rss, 0.0) / dof
    sigma = np.sqrt(var)
    floor = SIGMA_FLOOR * float(np.median(sigma)) if np.any(sigma > 0) else 1.0
    sigma = np.maximum(sigma, floor)
    if p < degree + 1:
        full = np.zeros((degree + 1, beta.shape[1]))
        full[:p] = beta
        beta = full
        gi = np.zeros((degree + 1, degree + 1))
        gi[:p, :p] = gram_inv
        gram_inv = gi
    return SpeedModel(
        beta=beta.reshape(degree + 1, *shape),
        sigma=sigma.reshape(shape),
        gram_inv=gram_inv,
        center_m_s=c,
        scale_m_s=s,
        degree=degree,
    )


def improved_scores(
    model: SpeedModel,
    *,
    batch_sum: NDArray[np.float64],
    feature_sum: NDArray[np.float64],
    batch_size: int,
) -> NDArray[np.float64]:
    """The standardised batch residuals ``z_fx`` of the improved indicator (module notes).

    Parameters
    ----------
    batch_sum : ndarray, shape (n_frequencies, n_positions)
        Sum of the batch's matrices.
    feature_sum : ndarray, shape (n_features,)
        Sum of the batch's feature vectors φ(v).
    batch_size : int

    Returns
    -------
    ndarray, shape (n_frequencies, n_positions)
        Dimensionless; ≈ N(0, 1) per cell for an in-control batch of new events.
    """
    phi_bar = feature_sum / batch_size
    pred = np.tensordot(phi_bar, model.beta, axes=(0, 0))
    resid = batch_sum / batch_size - pred
    lev = float(phi_bar @ model.gram_inv @ phi_bar)
    z: NDArray[np.float64] = resid / (model.sigma * np.sqrt(1.0 / batch_size + lev))
    return z


def profile_from_scores(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """``T_x = mean_f min(z_fx², 100)`` from a z map of shape (n_frequencies, n_positions)."""
    return np.mean(np.minimum(z * z, Z2_CLIP), axis=0)


def wavelet_footprint_m(
    frequencies_hz: NDArray[np.float64], *, f_b: float, f_c: float, speed_m_s: float
) -> NDArray[np.float64]:
    """Standard deviation of the complex Morlet's envelope along the track [m], per frequency.

    ``ψ(t/s) ∝ exp(-(t/s)²/F_b)`` has standard deviation ``s sqrt(F_b/2)`` in time (``s = F_c/f``
    seconds), half the e⁻² half-width of :func:`wavelet.coi_half_width_s`; at ``speed_m_s``
    that is ``v (F_c/f) sqrt(F_b/2)`` metres.
    """
    half_width_s = coi_half_width_s(frequencies_hz, f_b=f_b, f_c=f_c)
    out: NDArray[np.float64] = 0.5 * speed_m_s * half_width_s
    return out


def location_rows(
    frequencies_hz: NDArray[np.float64],
    *,
    f_b: float,
    f_c: float,
    speed_m_s: float,
    footprint_m: float = LOCATION_FOOTPRINT_M,
) -> NDArray[np.bool_]:
    """The rows whose footprint is at most ``footprint_m`` (all rows if none is)."""
    rows = wavelet_footprint_m(frequencies_hz, f_b=f_b, f_c=f_c, speed_m_s=speed_m_s)
    keep: NDArray[np.bool_] = rows <= footprint_m
    return keep if keep.any() else np.ones(rows.shape, dtype=bool)


def location_from_scores(
    z: NDArray[np.float64],
    positions_m: NDArray[np.float64],
    rows: NDArray[np.bool_],
    *,
    profile: NDArray[np.float64] | None = None,
) -> float:
    """The improved indicator's location [m]: the median over the selected rows of the
    position where each row's z² peaks, when at least one cell of those rows reaches
    ``LOCATION_MIN_Z2`` (a 5 σ change); else the argmax of ``T_x`` over all rows (the change,
    if any, is only in the long rows). ``profile``, when given, must be
    ``profile_from_scores(z)`` (the caller has it already)."""
    short_z2 = z[rows] ** 2
    if not short_z2.size or float(short_z2.max()) < LOCATION_MIN_Z2:
        t = profile_from_scores(z) if profile is None else profile
        return float(positions_m[int(np.argmax(t))])
    return float(np.median(positions_m[np.argmax(short_z2, axis=1)]))


def peak(profile: NDArray[np.float64], positions_m: NDArray[np.float64]) -> tuple[float, float]:
    """``(max, position of the max)`` of a profile over the bridge grid."""
    j = int(np.argmax(profile))
    return float(profile[j]), float(positions_m[j])
