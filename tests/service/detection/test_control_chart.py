"""Control-chart arithmetic against Monte Carlo and known normal quantiles."""

from __future__ import annotations

import math

import numpy as np

from service.detection.control_chart import ewma_arl, ewma_limit_factor, upcrossing_limit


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
