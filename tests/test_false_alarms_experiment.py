"""The false-alarm experiment's tail probability (experiments/false_alarms.py) against scipy."""

from __future__ import annotations

import pytest
from scipy import stats

from experiments.false_alarms import _poisson_tail


@pytest.mark.parametrize("mean", [0.05, 0.83, 1.0, 4.5])
@pytest.mark.parametrize("k", [0, 1, 2, 3, 7])
def test_poisson_tail_matches_scipy(k: int, mean: float) -> None:
    assert _poisson_tail(k, mean) == pytest.approx(stats.poisson.sf(k - 1, mean), abs=1e-12)
