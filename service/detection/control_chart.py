"""Control charts for the S.I. (paper §5.4), calibrated on healthy data only.

Two charts per batch size and indicator:

``moving``
    The S.I. of the overlapping moving batch at every event, single-point rule ``S.I. > h``.
    Consecutive points share B-1 of B events, so textbook Shewhart limits (which assume
    independent points) are wrong. The limit comes from an *event bootstrap*: many in-control
    streams are simulated by drawing healthy events with replacement from the pool (baseline
    plus the optional calibration window). Each replicate also draws its own bootstrap
    baseline (n_baseline events with replacement) and refits M_healthy and the speed model on
    it, so the bootstrap batches are independent of "their" baseline exactly as future batches
    are independent of the real one (batches drawn from the very events that define the mean
    would be biased low: for B = n the variance of M_batch - M_healthy would be halved). The
    upcrossing rate ν(u) of each stream is counted at many levels; log ν(u) is fitted by a
    concave quadratic in log u (Rice's Gaussian form) and extrapolated to ν = 1/ARL_chart
    (see :func:`upcrossing_limit`).
``ewma``
    An EWMA of log S.I. over *non-overlapping* batches, ``z_m = λ log y_m + (1-λ) z_{m-1}``,
    ``z_0 = μ``, alarm when ``z > μ + L σ sqrt(λ/(2-λ))``. μ and σ are the bootstrap mean and
    standard deviation of log S.I.; L is solved so that the Brook–Evans Markov-chain ARL of the
    chart (normal batches) equals ARL_chart / B batches. Reported in S.I. units
    (``exp(z)`` against ``exp(limit)``).

``ARL_chart = target_arl_trains × n_alarm_charts``: the target is the in-control ARL of the
whole alarm system of a bridge (every chart of the driving indicator), split evenly
(Bonferroni).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.special
from numpy.typing import NDArray

from service.detection.errors import DetectionInputError
from service.detection.indicator import Z2_CLIP, SpeedModel, fit_speed_model


@dataclass(frozen=True)
class ChartCalibration:
    """Limits and EWMA parameters.

    Attributes
    ----------
    limits : dict
        (batch_size, indicator, chart) -> limit in S.I. units.
    ewma_center : dict
        (batch_size, indicator) -> μ of log S.I.
    details : dict
        JSON-serialisable diagnostics (stream length, tail fits).
    """

    limits: dict[tuple[int, str, str], float]
    ewma_center: dict[tuple[int, str], float]
    details: dict[str, object] = field(default_factory=dict)


def _norm_cdf(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return 0.5 * scipy.special.erfc(-x / math.sqrt(2.0))


def ewma_arl(h: float, *, lam: float, n_states: int = 151) -> float:
    """In-control ARL of an upper EWMA on N(0, 1) data with limit ``h`` (Brook–Evans).

    The chart ``z_m = (1-λ) z_{m-1} + λ x_m``, ``z_0 = 0``, signals when ``z_m > h``; the
    region ``[-h_low, h]`` (``h_low = 8 sqrt(λ/(2-λ))``, the lowest cell absorbing all below) is
    split into ``n_states`` cells.
    """
    sd = math.sqrt(lam / (2.0 - lam))
    lo = -8.0 * sd
    edges = np.linspace(lo, h, n_states + 1)
    centers = 0.5 * (edges[:-1] + edges[1:])
    mu = (1.0 - lam) * centers[:, None]
    cdf = _norm_cdf((edges[None, :] - mu) / lam)
    q = np.diff(cdf, axis=1)
    q[:, 0] = cdf[:, 1]  # everything below the lowest edge stays in the lowest cell
    arl = np.linalg.solve(np.eye(n_states) - q, np.ones(n_states))
    start = int(np.searchsorted(edges, 0.0) - 1)
    return float(arl[min(max(start, 0), n_states - 1)])


def ewma_limit_factor(target_arl_batches: float, *, lam: float) -> float:
    """L such that the upper EWMA (limit ``L σ sqrt(λ/(2-λ))``) has the target in-control ARL."""
    sd = math.sqrt(lam / (2.0 - lam))
    lo_l, hi_l = 0.5, 8.0
    for _ in range(30):
        mid = 0.5 * (lo_l + hi_l)
        if ewma_arl(mid * sd, lam=lam) < target_arl_batches:
            lo_l = mid
        else:
            hi_l = mid
    return 0.5 * (lo_l + hi_l)


def upcrossing_limit(
    series: list[NDArray[np.float64]], *, target_rate: float, n_levels: int = 60
) -> tuple[float, dict[str, float]]:
    """Level whose upcrossing rate is ``target_rate`` per event, by tail extrapolation.

    The upcrossing rate ``ν(u)`` (exceedance episodes per event) is counted at levels from the
    median to the largest value seen, and ``log ν`` is fitted by a concave quadratic (the
    Rice form ``ν(u) = ν₀ exp(-(w - m)²/2s²)`` of a Gaussian process) in ``w = log u`` when the
    statistic is positive (S.I. values are skewed) or ``w = u`` otherwise, using levels crossed
    at least 5 times. The fitted curve is solved for ``ν = target_rate``; if the fit is not
    concave, a straight line through the upper half of the levels is used instead (more
    conservative). Never below the largest value seen.

    Parameters
    ----------
    series : list of ndarray
        In-control chart statistics of independent streams, one point per event.
    target_rate : float
        Wanted upcrossings per event (1/ARL).
    """
    allv = np.concatenate(series)
    positive = bool(np.all(allv > 0))
    total = float(sum(s.size for s in series))
    levels = np.quantile(allv, np.linspace(0.5, 1.0, n_levels, endpoint=False))
    counts = np.zeros(levels.size)
    for s in series:
        above = s[None, :] > levels[:, None]
        counts += np.sum(above[:, 1:] & ~above[:, :-1], axis=1) + above[:, 0]
    keep = counts >= 5
    w_all = np.log(levels) if positive else levels
    w, lr = w_all[keep], np.log(counts[keep] / total)
    vmax = float(allv.max())
    target = math.log(target_rate)
    method = "fallback 1.5 x max"
    limit = 1.5 * vmax
    coef = np.zeros(3)
    if w.size >= 4:
        coef = np.polyfit(w, lr, 2)
        a2, a1, a0 = coef
        disc = a1 * a1 - 4 * a2 * (a0 - target)
        if a2 < 0 and disc >= 0:
            root = (-a1 - math.sqrt(disc)) / (2 * a2)  # the larger root (a2 < 0)
            limit = math.exp(root) if positive else root
            method = "quadratic tail"
        else:
            upper = w >= np.median(w)
            slope, intercept = np.polyfit(w[upper], lr[upper], 1)
            if slope < 0:
                root = (target - intercept) / slope
                limit = math.exp(root) if positive else root
                method = "linear tail"
    limit = max(float(limit), vmax)
    return limit, {
        "tail_a2": float(coef[0]),
        "tail_a1": float(coef[1]),
        "tail_a0": float(coef[2]),
        "max_seen": vmax,
        "levels_used": float(w.size),
        "method_quadratic": float(method == "quadratic tail"),
    }


#: Most draws of one bootstrap baseline before the pool is declared too small (see
#: :func:`draw_baseline`; with the minimum baselines validate_config allows, fewer than one
#: draw in ten is refused).
MAX_BASELINE_DRAWS = 1000


def draw_baseline(
    rng: np.random.Generator, *, n_pool: int, n_baseline: int, features: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Multiplicities of one bootstrap baseline: ``n_baseline`` pool events drawn with
    replacement, drawn again while they cannot fit the speed model with a residual left.

    A draw of at most ``p`` distinct events (``p`` = the real model's number of speed features,
    the columns of ``features``) or of speeds that do not span them fits every cell exactly:
    σ = 0, ``1/σ`` infinite and the replicate's improved S.I. undefined (NaN limits). The
    real baseline is never such a draw (its events are distinct and its model was fitted
    with ``p`` features), so the bootstrap is conditioned on baselines that, like it, leave a
    residual: at least ``p + 1`` distinct events whose features have rank ``p``. Draws that
    pass are used as drawn (no reweighting); the same generator state gives the same draws.

    Parameters
    ----------
    features : ndarray, shape (n_pool, p)
        The speed features ``[1, u, …]`` of the pool events that the real model used.

    Returns
    -------
    ndarray, shape (n_pool,)
        How often each pool event was drawn (sums to ``n_baseline``).
    """
    p = features.shape[1]
    for _ in range(MAX_BASELINE_DRAWS):
        counts = np.bincount(rng.integers(0, n_pool, n_baseline), minlength=n_pool)
        used = counts > 0
        if int(used.sum()) > p and int(np.linalg.matrix_rank(features[used])) == p:
            return counts.astype(np.float64)
    raise DetectionInputError(
        f"no bootstrap baseline of {n_baseline} events out of {n_pool} in "
        f"{MAX_BASELINE_DRAWS} draws can fit the speed model ({p} features) with a residual: "
        "the baseline is too small for the control limits",
        field="baseline_events",
    )


def bootstrap_streams(
    pool: NDArray[np.float32],
    pool_speeds_m_s: NDArray[np.float64],
    *,
    n_baseline: int,
    batch_sizes: tuple[int, ...],
    speed_model: SpeedModel,
    stream_events: int,
    replicates: int,
    rng: np.random.Generator,
    chunk: int = 96,
    in_range_streams: bool = False,
) -> dict[tuple[int, str], list[NDArray[np.float64]]]:
    """In-control S.I. series of both indicators from resampled healthy events.

    Parameters
    ----------
    pool : ndarray, shape (n_pool, n_frequencies, n_positions), float32
        Healthy per-event matrices.
    pool_speeds_m_s : ndarray, shape (n_pool,)
    n_baseline : int
        Size of each bootstrap baseline.
    speed_model : SpeedModel
        The real model (its centre, scale and degree are reused).
    stream_events : int
        Points per replicate and batch size.
    in_range_streams : bool
        Draw each replicate's stream only from pool events whose speed lies within that
        replicate's bootstrap baseline's speeds: the engine's ``out_of_range_speeds``
        "exclude" keeps the other trains out of the batches, so the bootstrap must too (a
        replicate's baseline misses the pool's extremes more often than not, and streaming
        them would calibrate on extrapolated trains the charts never see).

    Returns
    -------
    dict
        (batch_size, indicator) -> list (one per replicate) of S.I. series, shape (stream_events,)
    """
    n_pool = pool.shape[0]
    shape = pool.shape[1:]
    # the features the real model was fitted with (a fit that fell back to a constant pads
    # gram_inv with zeros): every bootstrap baseline must be able to fit the same ones
    n_fit = int(np.count_nonzero(np.diag(speed_model.gram_inv)))
    u64 = (np.asarray(pool_speeds_m_s, dtype=np.float64) - speed_model.center_m_s) / (
        speed_model.scale_m_s
    )
    fit_features = u64[:, None] ** np.arange(n_fit, dtype=np.float64)[None, :]
    # float32 arithmetic: the calibration needs 1e-5 relative accuracy, not bit identity.
    flat = np.ascontiguousarray(pool.reshape(n_pool, -1), dtype=np.float32)
    u = (pool_speeds_m_s - speed_model.center_m_s) / speed_model.scale_m_s
    phi = (u[:, None] ** np.arange(speed_model.degree + 1, dtype=np.float64)[None, :]).astype(
        np.float32
    )
    out: dict[tuple[int, str], list[NDArray[np.float64]]] = {}
    b_max = max(batch_sizes)
    for _ in range(replicates):
        counts = draw_baseline(rng, n_pool=n_pool, n_baseline=n_baseline, features=fit_features)
        m_h = ((counts @ flat.astype(np.float64)) / counts.sum()).astype(np.float32)
        model = fit_speed_model(
            pool.astype(np.float64),
            pool_speeds_m_s,
            degree=speed_model.degree,
            weights=counts,
            center_m_s=speed_model.center_m_s,
            scale_m_s=speed_model.scale_m_s,
        )
        beta = model.beta.reshape(model.beta.shape[0], -1).astype(np.float32)
        inv_sigma = (1.0 / model.sigma.reshape(-1)).astype(np.float32)
        gram_inv = model.gram_inv.astype(np.float32)
        longest = max(stream_events, 4 * b_max)
        if in_range_streams:
            speeds = np.asarray(pool_speeds_m_s, dtype=np.float64)
            drawn = speeds[counts > 0]
            allowed = np.flatnonzero((speeds >= drawn.min()) & (speeds <= drawn.max()))
            idx = allowed[rng.integers(0, allowed.size, longest + b_max)]
        else:
            idx = rng.integers(0, n_pool, longest + b_max)
        for b in batch_sizes:
            n_points = max(stream_events, 4 * b)  # at least four batch lengths per replicate
            paper = np.empty(n_points)
            improved = np.empty(n_points)
            first = b_max  # stream time index of the first point
            window = np.bincount(idx[first - b + 1 : first + 1], minlength=n_pool).astype(
                np.float64
            )
            s0 = window @ flat
            f0 = window @ phi
            s_prev: NDArray[np.float64] = np.zeros_like(s0)
            p_prev: NDArray[np.float64] = np.zeros_like(f0)
            k = 0
            while k < n_points:
                kk = min(chunk, n_points - k)
                t = first + k + np.arange(kk)
                if k == 0:
                    dr = np.vstack([s0[None, :], flat[idx[t[1:]]] - flat[idx[t[1:] - b]]])
                    dp = np.vstack([f0[None, :], phi[idx[t[1:]]] - phi[idx[t[1:] - b]]])
                else:
                    dr = flat[idx[t]] - flat[idx[t - b]]
                    dp = phi[idx[t]] - phi[idx[t - b]]
                    dr[0] += s_prev
                    dp[0] += p_prev
                sums = np.cumsum(dr, axis=0)
                psum = np.cumsum(dp, axis=0)
                s_prev, p_prev = sums[-1].copy(), psum[-1].copy()
                mean = sums / b
                paper[k : k + kk] = (
                    np.abs(mean - m_h[None, :]).reshape(kk, *shape).sum(axis=1).max(axis=1)
                )
                phi_bar = psum / b
                resid = mean - phi_bar @ beta
                lev = np.einsum("kp,pq,kq->k", phi_bar, gram_inv, phi_bar)
                z = resid * (
                    inv_sigma[None, :] / np.sqrt(1.0 / b + lev).astype(np.float32)[:, None]
                )
                z2 = np.minimum(z * z, Z2_CLIP)
                improved[k : k + kk] = z2.reshape(kk, *shape).mean(axis=1).max(axis=1)
                k += kk
            out.setdefault((b, "paper"), []).append(paper)
            out.setdefault((b, "improved"), []).append(improved)
    return out


_GH_NODES, _GH_WEIGHTS = np.polynomial.hermite_e.hermegauss(9)
_GH_WEIGHTS = _GH_WEIGHTS / _GH_WEIGHTS.sum()


def variance_components(
    series: list[NDArray[np.float64]], *, batch_size: int = 1
) -> tuple[float, float, list[NDArray[np.float64]]]:
    """Split log statistics of bootstrap replicates into a baseline offset and a batch part.

    Each replicate has its own bootstrap baseline, whose estimation error shifts the whole
    series (a fixed offset for the life of a bridge). Returns the grand mean μ, the standard
    deviation σ_b of the replicate means (the offset; slightly overestimated, conservative) and
    the replicate series centred on their own means (the batch-to-batch part).
    """
    means = np.array([float(x.mean()) for x in series])
    mu = float(means.mean())
    centred = [x - m for x, m in zip(series, means, strict=True)]
    if means.size < 2:
        return mu, 0.0, centred
    # The mean of a moving average of B events over T points still carries ≈ σ_w² B/T of
    # batch noise: remove it from the between-replicate variance.
    var_w = float(np.mean([c.var() for c in centred]))
    length = float(np.mean([x.size for x in series]))
    var_b = float(means.var(ddof=1)) - var_w * min(1.0, batch_size / length)
    return mu, math.sqrt(max(var_b, 0.0)), centred


def _tail_fit(series: list[NDArray[np.float64]], *, n_levels: int = 60) -> NDArray[np.float64]:
    """Quadratic fit of log upcrossing rate per event against level (Rice form), see above."""
    allv = np.concatenate(series)
    total = float(sum(x.size for x in series))
    levels = np.quantile(allv, np.linspace(0.5, 1.0, n_levels, endpoint=False))
    counts = np.zeros(levels.size)
    for x in series:
        above = x[None, :] > levels[:, None]
        counts += np.sum(above[:, 1:] & ~above[:, :-1], axis=1) + above[:, 0]
    keep = counts >= 5
    lv, lr = levels[keep], np.log(counts[keep] / total)
    if lv.size >= 4:
        coef = np.polyfit(lv, lr, 2)
        if coef[0] < 0:
            return coef
    if lv.size >= 2:
        slope, intercept = (
            np.polyfit(lv[lv >= np.median(lv)], lr[lv >= np.median(lv)], 1)
            if lv.size >= 4
            else np.polyfit(lv, lr, 1)
        )
        if slope < 0:
            return np.array([0.0, slope, intercept])
    # no usable tail: a steep exponential through the largest value seen
    return np.array(
        [
            0.0,
            -10.0 / max(float(np.std(allv)), 1e-12),
            10.0 * float(allv.max()) / max(float(np.std(allv)), 1e-12) + math.log(1.0 / total),
        ]
    )


def _solve_decreasing(
    fn: Callable[[float], float], target: float, lo: float, hi: float, iters: int = 60
) -> float:
    """Bisection for a decreasing function ``fn(x) = target`` on [lo, hi]."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if fn(mid) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def moving_limit(
    log_series: list[NDArray[np.float64]], *, target_rate: float, batch_size: int = 1
) -> tuple[float, dict[str, float]]:
    """Limit (in log S.I.) of the moving chart: upcrossing rate averaged over baseline offsets.

    ``ν(u) = E_δ[ν_w(u - μ - δ)]`` with ``ν_w`` the Rice-form tail fit of the centred
    replicate series and ``δ ~ N(0, σ_b²)`` (9-point Gauss–Hermite), solved for
    ``ν(u) = target_rate``; never below the largest value seen.
    """
    mu, sd_b, centred = variance_components(log_series, batch_size=batch_size)
    coef = _tail_fit(centred)

    def rate(u: float) -> float:
        w = u - mu - sd_b * _GH_NODES
        return float(np.sum(_GH_WEIGHTS * np.exp(np.minimum(np.polyval(coef, w), 0.0))))

    vmax = float(max(x.max() for x in log_series))
    spread = float(np.concatenate(centred).std()) + sd_b + 1e-12
    limit = _solve_decreasing(rate, target_rate, mu, vmax + 50.0 * spread)
    return max(limit, vmax), {
        "log_mean": mu,
        "log_sd_between": sd_b,
        "log_sd_within": float(np.concatenate(centred).std()),
        "tail_a2": float(coef[0]),
        "tail_a1": float(coef[1]),
        "tail_a0": float(coef[2]),
        "log_max_seen": vmax,
    }


def ewma_limit(
    mu: float, sd_within: float, sd_between: float, *, target_arl_batches: float, lam: float
) -> float:
    """EWMA limit (log S.I.) whose alarm rate averaged over baseline offsets is 1/ARL.

    Conditional on an offset δ the chart is an EWMA of N(μ + δ, σ_w²) batches; its ARL is the
    Brook–Evans value. The rate ``E_δ[1/ARL]`` (9-point Gauss–Hermite) is set to the target.
    """
    sd_w = max(sd_within, 1e-12)
    sd = math.sqrt(lam / (2.0 - lam))

    def rate(h: float) -> float:
        r = 0.0
        for x, w in zip(_GH_NODES, _GH_WEIGHTS, strict=True):
            hz = (h - mu - sd_between * x) / sd_w
            r += w * (1.0 if hz <= -7.5 * sd else 1.0 / ewma_arl(hz, lam=lam, n_states=101))
        return r

    return _solve_decreasing(
        rate, 1.0 / target_arl_batches, mu - 5 * sd_w, mu + 12 * (sd_w + sd_between), iters=30
    )


def calibrate(
    pool: NDArray[np.float32],
    pool_speeds_m_s: NDArray[np.float64],
    *,
    n_baseline: int,
    batch_sizes: tuple[int, ...],
    speed_model: SpeedModel,
    target_arl_trains: float,
    n_alarm_charts: int,
    ewma_lambda: float,
    stream_events: int,
    replicates: int,
    rng: np.random.Generator,
    in_range_streams: bool = False,
) -> ChartCalibration:
    """Limits of every (batch size, indicator, chart) from healthy events (module notes;
    ``in_range_streams``: :func:`bootstrap_streams`)."""
    streams = bootstrap_streams(
        pool,
        pool_speeds_m_s,
        n_baseline=n_baseline,
        batch_sizes=batch_sizes,
        speed_model=speed_model,
        stream_events=stream_events,
        replicates=replicates,
        rng=rng,
        in_range_streams=in_range_streams,
    )
    arl_chart = target_arl_trains * n_alarm_charts
    limits: dict[tuple[int, str, str], float] = {}
    centers: dict[tuple[int, str], float] = {}
    details: dict[str, object] = {
        "stream_events": stream_events,
        "replicates": replicates,
        "arl_per_chart_trains": arl_chart,
        "ewma_lambda": ewma_lambda,
        "in_range_streams": in_range_streams,
    }
    for (b, ind), series in streams.items():
        logs = [np.log(np.maximum(x, 1e-300)) for x in series]
        lim, fit = moving_limit(logs, target_rate=1.0 / arl_chart, batch_size=b)
        limits[(b, ind, "moving")] = math.exp(lim)
        # EWMA on non-overlapping batches: the batch-to-batch part is the marginal spread of
        # the centred series (overlapping points are identically distributed).
        mu, sd_b, centred = variance_components(logs, batch_size=b)
        sd_w = float(np.concatenate(centred).std(ddof=1))
        h = ewma_limit(mu, sd_w, sd_b, target_arl_batches=arl_chart / b, lam=ewma_lambda)
        limits[(b, ind, "ewma")] = math.exp(h)
        centers[(b, ind)] = mu
        details[f"{ind}/{b}"] = {**fit, "ewma_log_limit": h}
    # the improved S.I. (and the exp of its EWMA) never exceeds Z2_CLIP: a limit at or above
    # it can never be crossed; say so instead of leaving a chart that cannot alarm unnoticed
    out_of_reach = [
        f"{ind}/{b}/{chart}"
        for (b, ind, chart), v in sorted(limits.items())
        if ind == "improved" and v >= Z2_CLIP
    ]
    if out_of_reach:
        details["limits_out_of_reach"] = out_of_reach
    bad = sorted(k for k, v in limits.items() if not math.isfinite(v))
    if bad:
        b, ind, chart = bad[0]
        raise DetectionInputError(
            f"the {ind} indicator's {chart} control limit for batches of {b} events is not a "
            "finite number: the healthy events give no usable in-control distribution (too "
            "few baseline events?)",
            field="baseline_events",
        )
    return ChartCalibration(limits=limits, ewma_center=centers, details=details)
