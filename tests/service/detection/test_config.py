"""Engine settings: every EngineConfig field is checked, with the offending field named."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from service.detection.errors import DetectionInputError
from service.detection.pipeline import (
    BridgeGeometry,
    Engine,
    EngineConfig,
    EventInput,
    minimum_sample_rate_hz,
    validate_config,
)

GEOMETRY = BridgeGeometry(spans_m=(20.0,) * 6, pier_positions_m=(20.0, 40.0, 60.0, 80.0, 100.0))

# (field, bad value): each of these used to pass validate_config and then fail (or silently
# misbehave) when the engine was built or ran
BAD: list[tuple[str, Any]] = [
    ("wavelet", "haar"),
    ("wavelet", "cmorx-y"),
    ("wavelet", "cmor0-1.5"),
    ("wavelet", "cmor1.0-0"),
    ("wavelet", "cmor" + "9" * 400 + "-1.5"),  # B overflows to infinity
    ("wavelet", 1.5),
    ("speed_degree", -1),
    ("speed_degree", 50),
    ("speed_degree", 2.0),
    ("speed_degree", True),
    ("working_rate_factor", 0),
    ("working_rate_factor", 1.5),  # below Nyquist: the working rate would alias the band
    ("working_rate_factor", float("nan")),
    ("ewma_lambda", True),
    ("ewma_lambda", 0.0),
    ("ewma_lambda", 1.5),
    ("ewma_lambda", "0.2"),
    ("baseline_events", 2),
    ("baseline_events", 10.0),
    ("baseline_events", True),
    ("batch_sizes", ()),
    ("batch_sizes", (5, 5)),
    ("batch_sizes", (5, True)),
    ("batch_sizes", (5.0,)),
    ("batch_sizes", 5),
    ("f_min_hz", 0.0),
    ("f_min_hz", 20.0),  # above f_max_hz
    ("f_max_hz", float("inf")),
    ("f_step_hz", float("nan")),
    ("f_step_hz", -0.1),
    ("f_max_hz", True),
    ("position_step_m", 0.0),
    ("record_step_m", -0.25),
    ("record_step_m", "0.25"),
    ("indicator", "best"),
    ("indicator", ["improved"]),
    ("target_arl_trains", 1.0),
    ("target_arl_trains", float("inf")),
    ("calibration_events", -1),
    ("calibration_events", 1.5),
    ("seed", -1),
    ("seed", None),
    ("calibration_stream_events", 0),
    ("calibration_replicates", 0),
    ("location_footprint_m", 0.0),
]


@pytest.mark.parametrize(("field", "value"), BAD)
def test_a_bad_setting_is_refused_naming_its_field(field: str, value: Any) -> None:
    config = dataclasses.replace(
        EngineConfig(batch_sizes=(5,), baseline_events=20), **{field: value}
    )
    with pytest.raises(DetectionInputError) as err:
        validate_config(config)
    assert err.value.field == field, str(err.value)
    with pytest.raises(DetectionInputError):  # the engine refuses it as it is built
        Engine(GEOMETRY, config)


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"wavelet": "cmor2-1"},
        {"wavelet": "cmor1.5-1.0"},
        {"speed_degree": 0},
        {"speed_degree": 5, "baseline_events": 20},
        {"working_rate_factor": 2},
        {"ewma_lambda": 1},
        {"f_max_hz": 15},
        {"batch_sizes": [5, 10]},  # JSON gives lists
        {"indicator": "paper", "baseline_events": 3},
    ],
)
def test_good_settings_pass(changes: dict[str, Any]) -> None:
    config = dataclasses.replace(EngineConfig(), **changes)
    validate_config(config)
    Engine(GEOMETRY, config)


@pytest.mark.parametrize(
    "changes",
    [{}, {"f_max_hz": 10.0}, {"f_max_hz": 15.05}, {"wavelet": "cmor2-1"}, {"f_step_hz": 0.7}],
)
def test_minimum_sample_rate_is_the_engines_own(changes: dict[str, Any]) -> None:
    """The rate ingest checks against is exactly where the engine starts refusing records."""
    config = dataclasses.replace(EngineConfig(), **changes)
    minimum = minimum_sample_rate_hz(config)
    record = np.zeros(4000)

    def refused(rate_hz: float) -> bool:
        try:
            Engine(GEOMETRY, config).process(EventInput(1, rate_hz, 30.0, record))
        except DetectionInputError as err:
            assert err.field == "sample_rate_hz"
            return True
        return False

    assert not refused(minimum)
    assert refused(float(np.nextafter(minimum, 0.0)))
    if not changes:
        assert minimum == pytest.approx(63.464, abs=1e-3)
