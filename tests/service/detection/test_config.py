"""Engine settings: every EngineConfig field is checked, with the offending field named."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from service.detection.errors import DetectionInputError
from service.detection.pipeline import (
    MAX_BRIDGE_POSITIONS,
    MAX_CALIBRATION_DRAWS,
    MAX_F_MAX_HZ,
    MAX_FREQUENCIES,
    MAX_HELD_VALUES,
    MAX_MATRIX_CELLS,
    MAX_TARGET_ARL_TRAINS,
    MAX_WORKING_RATE_FACTOR,
    MIN_F_MIN_HZ,
    MIN_GRID_STEP_M,
    BridgeGeometry,
    Engine,
    EngineConfig,
    EventInput,
    minimum_sample_rate_hz,
    n_frequencies_of,
    n_positions_of,
    validate_config,
    validate_resources,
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
    ("ewma_lambda", 1e-3),  # accepted before: the EWMA limit's calibration was singular
    ("ewma_lambda", 1e-9),
    ("f_step_hz", 1e-320),  # subnormal: the frequency count overflowed (OverflowError)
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
    # beyond the resource bounds (MAX_FREQUENCIES, MIN_F_MIN_HZ, ...): accepted, then a
    # MemoryError or hours of work
    ("f_step_hz", 1e-9),
    ("f_step_hz", 0.007),  # 2072 frequencies over 0.5-15 Hz
    ("f_max_hz", 1e6),
    ("f_max_hz", 1000.01),
    ("f_min_hz", 1e-300),
    ("f_min_hz", 0.0099),
    ("position_step_m", 1e-6),
    ("record_step_m", 1e-6),
    ("record_step_m", 0.0099),
    ("calibration_replicates", 10**8),
    ("calibration_stream_events", 10**9),
    ("calibration_stream_events", 250_001),
    ("batch_sizes", (5, 100_000)),  # a 400,000-event calibration stream
    ("working_rate_factor", 1e300),
    ("working_rate_factor", 1000.5),
    ("target_arl_trains", 1e308),
    ("target_arl_trains", 1.01e9),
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
        # at the resource bounds
        {"f_min_hz": MIN_F_MIN_HZ},
        {"f_max_hz": MAX_F_MAX_HZ, "f_step_hz": 1.0},
        {"f_min_hz": 0.5, "f_max_hz": 0.5 + 0.01 * (MAX_FREQUENCIES - 1), "f_step_hz": 0.01},
        {"record_step_m": MIN_GRID_STEP_M},
        {"target_arl_trains": MAX_TARGET_ARL_TRAINS},
        {"working_rate_factor": MAX_WORKING_RATE_FACTOR},
        {"calibration_replicates": MAX_CALIBRATION_DRAWS // 800},  # × 4 × 200 events
        {"calibration_replicates": 1, "calibration_stream_events": MAX_CALIBRATION_DRAWS},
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


def test_the_defaults_are_far_inside_the_resource_bounds() -> None:
    """The documented use (146 frequencies, 121 positions over 120 m, batches up to 200,
    12 × max(300, 800) calibration events) and the bounds' stated margins."""
    config = EngineConfig()
    n_f, n_x = n_frequencies_of(config), n_positions_of(GEOMETRY, config)
    assert (n_f, n_x) == (146, 121)
    assert MAX_FREQUENCIES >= 10 * n_f and MAX_BRIDGE_POSITIONS >= 100 * n_x
    assert MAX_MATRIX_CELLS >= 50 * n_f * n_x
    assert MAX_HELD_VALUES >= 30 * 200 * n_f * n_x
    assert MAX_CALIBRATION_DRAWS >= 20 * 12 * 800
    validate_resources(GEOMETRY, config)


# (geometry, settings, the field named): within validate_config's bounds, beyond the engine's
# memory bounds for the bridge
LONG = BridgeGeometry(spans_m=(30_000.0,), pier_positions_m=())
BAD_FOR_THE_BRIDGE: list[tuple[BridgeGeometry, dict[str, Any], str]] = [
    (LONG, {}, "position_step_m"),  # 30,001 grid points
    (GEOMETRY, {"position_step_m": 0.01}, "position_step_m"),  # 146 × 12,001 cells
    (GEOMETRY, {"f_step_hz": 0.01, "position_step_m": 0.1}, "position_step_m"),
    (GEOMETRY, {"batch_sizes": (20, 10_000), "calibration_replicates": 1}, "batch_sizes"),
    (GEOMETRY, {"baseline_events": 8_000}, "baseline_events"),
    (GEOMETRY, {"calibration_events": 8_000}, "calibration_events"),
]


@pytest.mark.parametrize(("geometry", "changes", "field"), BAD_FOR_THE_BRIDGE)
def test_settings_beyond_the_memory_bounds_of_the_bridge_are_refused(
    geometry: BridgeGeometry, changes: dict[str, Any], field: str
) -> None:
    config = dataclasses.replace(EngineConfig(), **changes)
    validate_config(config)
    with pytest.raises(DetectionInputError) as err:
        validate_resources(geometry, config)
    assert err.value.field == field, str(err.value)
    with pytest.raises(DetectionInputError):  # before it allocates anything
        Engine(geometry, config)
