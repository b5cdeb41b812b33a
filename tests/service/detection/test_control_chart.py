"""Control-chart arithmetic against Monte Carlo, known normal quantiles and the indicators'
definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.detection.control_chart import (
    bootstrap_streams,
    draw_baseline,
    ewma_arl,
    ewma_limit_factor,
    upcrossing_limit,
)
from service.detection.indicator import (
    Z2_CLIP,
    fit_speed_model,
    improved_scores,
    speed_features,
)


def test_ewma_arl_matches_monte_carlo() -> None:
    lam, h = 0.2, 0.9
    arl = ewma_arl(h, lam=lam)
    rng = np.random.default_rng(0)
    n_chains, horizon = 4000, 4000
    z = np.zeros(n_chains)
    alive = np.ones(n_chains, dtype=bool)
    run = np.full(n_chains, horizon)
    for t in range(1, horizon + 1):
        z = (1 - lam) * z + lam * rng.standard_normal(n_chains)
        hit = alive & (z > h)
        run[hit] = t
        alive &= ~hit
        if not alive.any():
            break
    mc = run.mean()
    assert abs(arl - mc) / mc < 0.06, (arl, mc)


def test_ewma_limit_factor_reaches_the_target() -> None:
    lam = 0.2
    big_l = ewma_limit_factor(400.0, lam=lam)
    sd = math.sqrt(lam / (2 - lam))
    assert abs(ewma_arl(big_l * sd, lam=lam) - 400.0) / 400.0 < 1e-3
    assert 2.0 < big_l < 3.5


def test_upcrossing_limit_on_white_noise_is_near_the_normal_quantile() -> None:
    rng = np.random.default_rng(1)
    series = [rng.standard_normal(20000) for _ in range(3)]
    limit, fit = upcrossing_limit(series, target_rate=1e-5)
    # iid N(0,1): the rate of upcrossings of u is ≈ P(X > u) = 1e-5 at u = 4.26; a log-linear
    # tail fit is conservative for the Gaussian tail, so the limit is a little higher.
    assert 4.0 < limit < 5.5, (limit, fit)


@pytest.mark.parametrize("in_range", [False, True])
def test_the_bootstrap_streams_are_the_indicators_of_their_resampled_batches(
    in_range: bool,
) -> None:
    """The vectorised float32 bootstrap against the definitions, batch by batch: each
    replicate's baseline fits its own speed model and mean, and the stream's trains are scored
    against them as the engine scores a batch (Eqs. 9-11 and the improved z map). Without
    ``in_range_streams`` the stream holds trains faster or slower than any the replicate's
    baseline drew; with it (the engine's ``out_of_range_speeds`` "exclude") none."""
    rng = np.random.default_rng(11)
    n_pool, shape = 30, (3, 4)
    speeds = np.linspace(18.0, 34.0, n_pool)
    u = (speeds - 26.0) / 4.0
    pool = (
        1.0 + 0.3 * u[:, None, None] + 0.2 * u[:, None, None] ** 2 * np.ones(shape)
    ) + 0.05 * rng.normal(size=(n_pool, *shape))
    pool = pool.astype(np.float32)
    real = fit_speed_model(pool.astype(np.float64), speeds, degree=2)
    b, stream = 5, 20
    streams = bootstrap_streams(
        pool,
        speeds,
        n_baseline=12,
        batch_sizes=(b,),
        speed_model=real,
        stream_events=stream,
        replicates=1,
        rng=np.random.default_rng(2),
        in_range_streams=in_range,
    )
    # the same draws, in the order bootstrap_streams makes them
    again = np.random.default_rng(2)
    features = ((speeds - real.center_m_s) / real.scale_m_s)[:, None] ** np.arange(3)[None, :]
    counts = draw_baseline(again, n_pool=n_pool, n_baseline=12, features=features)
    model = fit_speed_model(
        pool.astype(np.float64),
        speeds,
        degree=2,
        weights=counts,
        center_m_s=real.center_m_s,
        scale_m_s=real.scale_m_s,
    )
    drawn = speeds[counts > 0]
    if in_range:
        allowed = np.flatnonzero((speeds >= drawn.min()) & (speeds <= drawn.max()))
        assert allowed.size < n_pool  # this replicate's baseline missed the pool's extremes
        idx = allowed[again.integers(0, allowed.size, 4 * b + b)]
    else:
        idx = again.integers(0, n_pool, 4 * b + b)
    m_h = (counts @ pool.reshape(n_pool, -1).astype(np.float64)).reshape(shape) / counts.sum()
    n_points = max(stream, 4 * b)
    outside = 0
    for k in range(n_points):
        batch = idx[b + k - b + 1 : b + k + 1]
        mats = pool[batch].astype(np.float64)
        v = speeds[batch]
        outside += int(np.sum((v < drawn.min()) | (v > drawn.max())))
        z = improved_scores(
            model,
            batch_sum=mats.sum(axis=0),
            feature_sum=np.sum(
                [
                    speed_features(
                        float(x), center_m_s=model.center_m_s, scale_m_s=model.scale_m_s, degree=2
                    )
                    for x in v
                ],
                axis=0,
            ),
            batch_size=b,
        )
        improved = float(np.minimum(z * z, Z2_CLIP).mean(axis=0).max())
        paper = float(np.abs(mats.mean(axis=0) - m_h).sum(axis=0).max())
        assert streams[(b, "improved")][0][k] == pytest.approx(improved, rel=1e-4)
        assert streams[(b, "paper")][0][k] == pytest.approx(paper, rel=1e-4)
    if in_range:
        assert outside == 0
    else:
        assert outside > 0  # the stream holds trains outside the replicate baseline's speeds
