"""Small baselines: the control limits are finite numbers (never NaN from a bootstrap baseline
that fits every cell exactly), and a baseline too small for the improved indicator is refused."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from service.detection.control_chart import draw_baseline
from service.detection.errors import DetectionInputError
from service.detection.indicator import Z2_CLIP
from service.detection.pipeline import (
    BridgeGeometry,
    Engine,
    EngineConfig,
    EventInput,
    validate_config,
)

GEOMETRY = BridgeGeometry(spans_m=(20.0,) * 6, pier_positions_m=(20.0, 40.0, 60.0, 80.0, 100.0))


def _quadratic(speeds_m_s: list[float]) -> np.ndarray:
    u = (np.array(speeds_m_s) - np.mean(speeds_m_s)) / np.std(speeds_m_s)
    return u[:, None] ** np.arange(3)[None, :]


def test_bootstrap_baselines_always_leave_a_residual() -> None:
    features = _quadratic([27.0, 28.0, 29.0, 30.0, 31.0])
    rng = np.random.default_rng(0)
    for _ in range(500):
        counts = draw_baseline(rng, n_pool=5, n_baseline=5, features=features)
        used = counts > 0
        assert counts.sum() == 5 and used.sum() >= 4
        assert np.linalg.matrix_rank(features[used]) == 3
    # the same generator state, the same draws
    a = draw_baseline(np.random.default_rng(3), n_pool=5, n_baseline=5, features=features)
    b = draw_baseline(np.random.default_rng(3), n_pool=5, n_baseline=5, features=features)
    np.testing.assert_array_equal(a, b)


def test_a_pool_that_cannot_leave_a_residual_is_refused() -> None:
    with pytest.raises(DetectionInputError) as err:
        draw_baseline(
            np.random.default_rng(0),
            n_pool=3,
            n_baseline=3,
            features=_quadratic([28.0, 29.0, 30.0]),
        )
    assert err.value.field == "baseline_events"


@pytest.mark.filterwarnings("error")  # the divide by zero in bootstrap_streams was a warning
def test_a_five_event_baseline_has_finite_limits(make_event: Callable[..., EventInput]) -> None:
    """The reported case: baseline_events 5, batch_sizes [5] (the paper indicator drives the
    alarms: the improved one needs more baseline events, see the next test)."""
    config = EngineConfig(
        baseline_events=5,
        batch_sizes=(5,),
        indicator="paper",
        f_step_hz=0.5,
        position_step_m=2.0,
        calibration_stream_events=200,
        calibration_replicates=12,
    )
    engine = Engine(GEOMETRY, config)
    rng = np.random.default_rng(11)
    result = None
    for k in range(1, 6):
        result = engine.process(make_event(k, rng))
    assert result is not None and result.baseline is not None
    limits = result.baseline.limits
    assert set(limits) == {(5, i, c) for i in ("paper", "improved") for c in ("moving", "ewma")}
    assert all(math.isfinite(v) and v > 0 for v in limits.values()), limits
    # a limit the improved S.I. can never reach (it is at most Z2_CLIP) is said so
    calibration = result.baseline.provenance["calibration"]
    assert isinstance(calibration, dict)
    unreachable = [
        f"improved/5/{c}" for c in ("ewma", "moving") if limits[(5, "improved", c)] >= Z2_CLIP
    ]
    assert calibration.get("limits_out_of_reach", []) == unreachable


@pytest.mark.parametrize(("speed_degree", "least"), [(2, 8), (0, 6), (5, 11)])
def test_the_improved_indicator_needs_enough_baseline_events(speed_degree: int, least: int) -> None:
    for indicator, n in (("improved", least - 1), ("improved", 5)):
        config = EngineConfig(baseline_events=n, indicator=indicator, speed_degree=speed_degree)
        with pytest.raises(DetectionInputError) as err:
            validate_config(config)
        assert err.value.field == "baseline_events"
        assert f"at least {least}" in str(err.value)
    validate_config(EngineConfig(baseline_events=least, speed_degree=speed_degree))
    validate_config(EngineConfig(baseline_events=3, indicator="paper", speed_degree=speed_degree))
