"""The detection engine (contract 3): one event at a time, in sequence order, deterministic.

``Engine`` is a thin holder of state around the pure functions of the sibling modules:

1. events 1 … N_b (the baseline): CWT moduli against distance from the recording start,
   accumulated on a fine grid (``record_step_m``); the raw records are kept;
2. at event N_b: bridge ends (given, else :mod:`track_line`, else :mod:`bridge_ends`),
   per-event matrices on the bridge grid (``position_step_m``) for every baseline event,
   ``M_healthy`` (Eq. 9), the speed model of the improved indicator, the moving batches
   filled with the baseline;
3. after the optional calibration window (``calibration_events`` more healthy events, which
   join the bootstrap pool), the control limits (:mod:`control_chart`); the event that
   completes this emits the :class:`BaselineResult`;
4. then every event whose speed lies within the baseline's speeds (``out_of_range_speeds``
   "exclude", the default; see :data:`OUT_OF_RANGE_SPEEDS`): its matrix enters the moving
   batches, every batch size gives a point of
   each indicator on the moving chart, every B events a point on the EWMA chart; the driving
   indicator's charts raise and clear alarms. An event outside the baseline's speeds is
   validated and counted but enters no batch and the bootstrap pool neither: its
   :class:`EventResult` has no points and says why in ``excluded``.

Memory per bridge (defaults: 146 frequencies, 1 m grid over a 120 m bridge = 121 positions,
B_max = 200): ring buffer 200 × 146 × 121 float32 = 14.1 MB, four running sums 0.57 MB, speed
model 0.57 MB, M_healthy 0.14 MB; during the baseline also the raw records (≈ 7.7 MB for 200
records of 4800 samples), released when the baseline completes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import statistics
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.detection.batches import MovingBatches
from service.detection.bridge_ends import estimate_bridge_ends, min_record_length_m
from service.detection.control_chart import ChartCalibration, calibrate
from service.detection.errors import BaselineError, DetectionInputError, DetectionStateError
from service.detection.indicator import (
    SpeedModel,
    fit_speed_model,
    improved_scores,
    location_from_scores,
    location_rows,
    paper_profile,
    peak,
    profile_from_scores,
    speed_features,
)
from service.detection.limits import MAX_ABS_ACCEL_M_S2, MAX_SAMPLE_RATE_HZ
from service.detection.positioning import position_grid_m, record_length_m
from service.detection.track_line import TrackLineEnds, estimate_bridge_ends_track_line
from service.detection.wavelet import (
    MorletFilterBank,
    frequency_grid_hz,
    min_sample_rate_hz,
    morlet_parameters,
)

INDICATORS = ("paper", "improved")
CHARTS = ("moving", "ewma")
#: What the engine does with a train after the baseline whose speed lies outside the
#: baseline's speeds (below the slowest or above the fastest baseline train):
#:
#: ``"exclude"`` (default)
#:     leave it out of the batches (and of the calibration's bootstrap pool): the improved
#:     indicator's speed model would be extrapolated for it. Each bootstrap replicate then
#:     also streams only pool events within its own resampled baseline's speeds, so the
#:     limits are calibrated on what the charts will see. On the 9,800-train healthy run this
#:     took the false alarms over bootstrap seeds 0-5 from 20 to about 1 (docs/algorithms.md §7).
#: ``"include"``
#:     every train enters the batches (the engine of scourwatch-detection/1.1).
OUT_OF_RANGE_SPEEDS = ("exclude", "include")


@dataclass(frozen=True)
class BridgeGeometry:
    """What the analyst knows of the bridge [m]; positions from the bridge start."""

    spans_m: tuple[float, ...]
    pier_positions_m: tuple[float, ...]
    length_m: float | None = None  # None -> sum(spans_m)
    #: Known distance from the recording start to the bridge start [m] (e.g. from the position
    #: of the recording trigger); None -> estimated from the baseline (§5.2.2, bridge_ends.py).
    bridge_start_m: float | None = None

    @property
    def total_length_m(self) -> float:
        return float(self.length_m) if self.length_m is not None else float(sum(self.spans_m))


@dataclass(frozen=True)
class EngineConfig:
    """Engine settings (all JSON-serialisable scalars or tuples)."""

    baseline_events: int = 200
    batch_sizes: tuple[int, ...] = (20, 50, 100, 200)
    f_min_hz: float = 0.5
    f_max_hz: float = 15.0
    f_step_hz: float = 0.1
    wavelet: str = "cmor1.0-1.5"
    position_step_m: float = 1.0  # bridge grid [m]
    indicator: str = "improved"  # or "paper"; both are computed, this one drives alarms
    target_arl_trains: float = 10_000.0  # in-control ARL of the whole alarm system [trains]
    calibration_events: int = 0  # declared healthy calibration window after the baseline
    seed: int = 0  # bootstrap seed
    record_step_m: float = 0.25  # grid for the bridge-end estimate [m]
    speed_degree: int = 2  # polynomial degree of the speed model
    ewma_lambda: float = 0.2
    calibration_stream_events: int = 300  # bootstrap stream length per replicate
    calibration_replicates: int = 12
    working_rate_factor: float = 2.5  # working rate >= factor x band edge (see wavelet.py)
    #: improved indicator's location: rows whose wavelet envelope (standard deviation along the
    #: track at the baseline's mean speed) is at most this long [m] (indicator.py)
    location_footprint_m: float = 5.0
    #: trains outside the baseline's speed range after the baseline (OUT_OF_RANGE_SPEEDS)
    out_of_range_speeds: str = "exclude"


@dataclass(frozen=True)
class EventInput:
    sequence: int
    sample_rate_hz: float
    speed_m_s: float
    accel_m_s2: NDArray[np.float64]  # never mutated


@dataclass(frozen=True)
class BaselineResult:
    bridge_start_m: float
    bridge_end_m: float
    frequencies_hz: NDArray[np.float64]
    positions_m: NDArray[np.float64]
    mean_moduli: NDArray[np.float64]
    limits: dict[tuple[int, str, str], float]
    provenance: dict[str, object]


@dataclass(frozen=True)
class IndicatorPoint:
    sequence: int
    batch_size: int
    indicator: str
    chart: str
    si: float
    location_m: float
    limit: float | None


@dataclass(frozen=True)
class AlarmChange:
    kind: str
    sequence: int
    batch_size: int
    indicator: str
    chart: str
    raised_at_sequence: int
    si: float
    limit: float
    location_m: float
    nearest_pier_m: float | None


@dataclass(frozen=True)
class OpenAlarm:
    """A chart out of control now: its robust location over the batches since it was raised."""

    batch_size: int
    indicator: str
    chart: str
    raised_at_sequence: int
    location_m: float
    nearest_pier_m: float | None


@dataclass(frozen=True)
class EventResult:
    sequence: int
    baseline: BaselineResult | None
    points: tuple[IndicatorPoint, ...]
    alarm_changes: tuple[AlarmChange, ...]
    #: why the event entered no batch (its speed outside the baseline's), else None
    excluded: str | None = None


def engine_provenance(config: EngineConfig) -> dict[str, object]:
    """What made a result: engine version, wavelet, band, grid and chart settings."""
    return {
        "engine_version": Engine.ENGINE_VERSION,
        "wavelet": config.wavelet,
        "f_min_hz": config.f_min_hz,
        "f_max_hz": config.f_max_hz,
        "f_step_hz": config.f_step_hz,
        "position_step_m": config.position_step_m,
        "batch_sizes": list(config.batch_sizes),
        "indicator": config.indicator,
        "target_arl_trains": config.target_arl_trains,
        "baseline_events": config.baseline_events,
        "calibration_events": config.calibration_events,
        "seed": config.seed,
        "speed_degree": config.speed_degree,
        "ewma_lambda": config.ewma_lambda,
        "location_footprint_m": config.location_footprint_m,
        "out_of_range_speeds": config.out_of_range_speeds,
    }


#: Event bootstrap replicates of the estimated bridge start (its 90 % interval, reported in
#: the provenance as ``track_line_start_interval_m``; about 0.7 s at baseline completion for
#: 200 events). Seeded: the interval is deterministic.
START_BOOTSTRAP_REPLICATES = 200
#: Highest polynomial degree of the speed model: a monomial basis in the standardised speed is
#: ill-conditioned beyond it (the calibration works in float32), and the paper's speed effect
#: is smooth.
MAX_SPEED_DEGREE = 5
#: The improved indicator divides each cell's residual by σ estimated from the baseline with
#: ν = baseline_events - (speed_degree + 1) degrees of freedom, so an in-control z² follows a
#: scaled F(1, ν), whose variance is finite only for ν > 4: with fewer the tail of the chart
#: statistic, which the control limits are extrapolated from, is not defined.
MIN_IMPROVED_RESIDUAL_DOF = 5


# Resource bounds of the settings (validate_config, validate_resources): far above every
# documented use (the defaults: 146 CWT frequencies, a 1 m grid over a 120 m bridge = 121
# positions, batches up to 200, 12 replicates of 800 calibration events), so that no accepted
# registration exhausts the memory or the CPU of the service (e.g. f_step_hz 1e-9 asked for
# 10¹⁰ frequencies, a MemoryError on every event).

#: most CWT frequencies (the defaults' 146 × 13.7; the filter bank, every matrix and the work
#: per event grow with them)
MAX_FREQUENCIES = 2_000
#: lowest f_min_hz [Hz] (the defaults' 0.5 / 50): the lowest wavelet lasts 5.26 s · C / f
#: (790 s at 0.01 Hz with C = 1.5), and the record is zero-padded to it
MIN_F_MIN_HZ = 0.01
#: highest f_max_hz [Hz] (the defaults' 15 × 66; the sleeper-passing line is at 48 Hz); the
#: service also refuses a band whose minimum sampling rate is above its max_sample_rate_hz
MAX_F_MAX_HZ = 1_000.0
#: finest position_step_m and record_step_m [m] (the defaults' 1 m / 100 and 0.25 m / 25)
MIN_GRID_STEP_M = 0.01
#: coarsest position_step_m and record_step_m [m] (the defaults' 1 m × 5 and 0.25 m × 20: a
#: quarter of the shortest common span, and five times the bridge ends' 1 m target)
MAX_GRID_STEP_M = 5.0
#: most points of the monitoring grid over the bridge (the defaults' 121 × 165; a 20 km
#: bridge at 1 m)
MAX_BRIDGE_POSITIONS = 20_001
#: most cells of one event's matrix, frequencies × positions (the defaults' 17,666 × 57; 4 MB
#: of float32)
MAX_MATRIX_CELLS = 1_000_000
#: most matrix values held at once: the ring buffer of the largest batch, or the bootstrap
#: pool of the baseline and calibration events, × cells (2²⁷ float32 = 512 MiB; the
#: defaults' ring buffer holds 3.5 M = 14.1 MB, 38 × less)
MAX_HELD_VALUES = 2**27
#: most bootstrap draws of the calibration, calibration_replicates × the stream length
#: max(calibration_stream_events, 4 B_max) (the defaults' 12 × 800 = 9,600 × 26)
MAX_CALIBRATION_DRAWS = 250_000
#: most points of the baseline's fine grid (``record_step_m``) one record may cover: its moduli
#: there are 146 × 2¹⁸ float64 = 306 MB with the default band (65.5 km of track at the default
#: 0.25 m; a 12 s record at 30 m/s covers 360 m, 182 × less). A longer record is refused: one
#: event of the service's 4 M samples at 150 m/s had asked for some 30 GB.
MAX_RECORD_POINTS = 2**18
#: smallest ewma_lambda: the Markov-chain ARL of the EWMA limit (control_chart.ewma_limit)
#: becomes singular near 1e-3 (0.2 by default; 0.05-0.3 is the usual range)
MIN_EWMA_LAMBDA = 0.01
#: highest target_arl_trains (the defaults' 10⁴ × 10⁵: a train a minute for 1,900 years)
MAX_TARGET_ARL_TRAINS = 1e9
#: highest working_rate_factor (the defaults' 2.5 × 400: at 100 the usual records are not
#: decimated at all)
MAX_WORKING_RATE_FACTOR = 1_000.0


def _is_integer(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _is_real(value: object) -> bool:
    return (
        isinstance(value, int | float | np.integer | np.floating)
        and not isinstance(value, bool | np.bool_)
        and math.isfinite(value)
    )


def _integer(value: object, name: str, *, low: int, high: int | None = None) -> None:
    """Refuse anything but an integer in ``[low, high]`` (booleans are not integers here)."""
    span = f">= {low}" if high is None else f"from {low} to {high}"
    if not _is_integer(value):
        raise DetectionInputError(f"{name} must be an integer {span}, got {value!r}", field=name)
    assert isinstance(value, int | np.integer)
    if value < low or (high is not None and value > high):
        raise DetectionInputError(f"{name} must be an integer {span}, got {value}", field=name)


def _positive(value: object, name: str, unit: str) -> None:
    """Refuse anything but a finite number > 0 (booleans are not numbers here)."""
    if not (_is_real(value) and value > 0):  # type: ignore[operator]
        raise DetectionInputError(
            f"{name} must be a finite number > 0 [{unit}], got {value!r}", field=name
        )


def validate_config(config: EngineConfig) -> None:
    """Check every setting the engine uses; raise :class:`DetectionInputError` naming the
    first bad field.

    Types are checked too (the settings may come from JSON): integers where the engine counts,
    finite numbers where it measures, booleans nowhere.
    """
    _integer(config.baseline_events, "baseline_events", low=3)
    sizes = config.batch_sizes
    if (
        not isinstance(sizes, tuple | list)
        or not sizes
        or not all(_is_integer(b) and b >= 1 for b in sizes)
    ):
        raise DetectionInputError(
            f"batch_sizes must be a non-empty list of positive integers, got {sizes!r}",
            field="batch_sizes",
        )
    if len(set(sizes)) != len(sizes):
        raise DetectionInputError("batch_sizes must be distinct", field="batch_sizes")
    for name in ("f_min_hz", "f_max_hz", "f_step_hz"):
        _positive(getattr(config, name), name, "Hz")
    if config.f_min_hz > config.f_max_hz:
        raise DetectionInputError(
            f"f_min_hz ({config.f_min_hz:g} Hz) must not exceed f_max_hz ({config.f_max_hz:g} Hz)",
            field="f_min_hz",
        )
    if config.f_min_hz < MIN_F_MIN_HZ:
        raise DetectionInputError(
            f"f_min_hz must be at least {MIN_F_MIN_HZ:g} Hz (its wavelet lasts 5.26 s · C / "
            f"f_min_hz), got {config.f_min_hz:g}",
            field="f_min_hz",
        )
    if config.f_max_hz > MAX_F_MAX_HZ:
        raise DetectionInputError(
            f"f_max_hz must be at most {MAX_F_MAX_HZ:g} Hz, got {config.f_max_hz:g}",
            field="f_max_hz",
        )
    # a subnormal step makes the count infinite (floor raised OverflowError): say so as well
    span = (config.f_max_hz - config.f_min_hz) / config.f_step_hz
    n_frequencies = n_frequencies_of(config) if span <= MAX_FREQUENCIES else MAX_FREQUENCIES + 1
    if n_frequencies > MAX_FREQUENCIES:
        raise DetectionInputError(
            f"f_step_hz {config.f_step_hz:g} Hz from {config.f_min_hz:g} to "
            f"{config.f_max_hz:g} Hz gives {n_frequencies_text(span)} CWT frequencies; at most "
            f"{MAX_FREQUENCIES} (a coarser step or a narrower band)",
            field="f_step_hz",
        )
    morlet_parameters(config.wavelet)  # a complex Morlet with positive B and C
    for name in ("position_step_m", "record_step_m"):
        _positive(getattr(config, name), name, "m")
        if not MIN_GRID_STEP_M <= getattr(config, name) <= MAX_GRID_STEP_M:
            raise DetectionInputError(
                f"{name} must be between {MIN_GRID_STEP_M:g} m and {MAX_GRID_STEP_M:g} m, got "
                f"{getattr(config, name):g}",
                field=name,
            )
    if not isinstance(config.indicator, str) or config.indicator not in INDICATORS:
        raise DetectionInputError(f"indicator must be one of {INDICATORS}", field="indicator")
    if not (
        _is_real(config.target_arl_trains) and 1 < config.target_arl_trains <= MAX_TARGET_ARL_TRAINS
    ):
        raise DetectionInputError(
            f"target_arl_trains must be a number > 1 and at most {MAX_TARGET_ARL_TRAINS:g} "
            f"[trains], got {config.target_arl_trains!r}",
            field="target_arl_trains",
        )
    _integer(config.calibration_events, "calibration_events", low=0)
    _integer(config.seed, "seed", low=0)
    _integer(config.speed_degree, "speed_degree", low=0, high=MAX_SPEED_DEGREE)
    if not (_is_real(config.ewma_lambda) and MIN_EWMA_LAMBDA <= config.ewma_lambda <= 1):
        raise DetectionInputError(
            f"ewma_lambda must be a number in [{MIN_EWMA_LAMBDA:g}, 1], got "
            f"{config.ewma_lambda!r} (below it the chart's limit cannot be calibrated)",
            field="ewma_lambda",
        )
    _integer(config.calibration_stream_events, "calibration_stream_events", low=1)
    _integer(config.calibration_replicates, "calibration_replicates", low=1)
    stream = max(config.calibration_stream_events, 4 * max(sizes))
    if config.calibration_replicates * stream > MAX_CALIBRATION_DRAWS:
        # name what makes the stream long: the stream setting, or the largest batch
        name = (
            "calibration_stream_events"
            if config.calibration_stream_events >= 4 * max(sizes)
            else "batch_sizes"
        )
        if config.calibration_replicates > stream:
            name = "calibration_replicates"
        raise DetectionInputError(
            f"the calibration would draw calibration_replicates {config.calibration_replicates}"
            f" × max(calibration_stream_events, 4 × the largest batch) {stream} = "
            f"{config.calibration_replicates * stream} events; at most {MAX_CALIBRATION_DRAWS}",
            field=name,
        )
    if not (
        _is_real(config.working_rate_factor)
        and 2.0 <= config.working_rate_factor <= MAX_WORKING_RATE_FACTOR
    ):
        raise DetectionInputError(
            "working_rate_factor must be a number >= 2 (the working rate may not fall below "
            f"the Nyquist rate of the band edge) and at most {MAX_WORKING_RATE_FACTOR:g}, got "
            f"{config.working_rate_factor!r}",
            field="working_rate_factor",
        )
    _positive(config.location_footprint_m, "location_footprint_m", "m")
    if (
        not isinstance(config.out_of_range_speeds, str)
        or config.out_of_range_speeds not in OUT_OF_RANGE_SPEEDS
    ):
        raise DetectionInputError(
            f"out_of_range_speeds must be one of {OUT_OF_RANGE_SPEEDS}, got "
            f"{config.out_of_range_speeds!r}",
            field="out_of_range_speeds",
        )
    if config.indicator == "improved":
        least = config.speed_degree + 1 + MIN_IMPROVED_RESIDUAL_DOF
        if config.baseline_events < least:
            raise DetectionInputError(
                f"baseline_events must be at least {least} for the improved indicator with "
                f"speed_degree {config.speed_degree}: it standardises by a spread estimated "
                f"with baseline_events - {config.speed_degree + 1} degrees of freedom, and "
                f"its control limits need more than 4 of them (use more baseline events, a "
                f"lower speed_degree, or the paper indicator)",
                field="baseline_events",
            )


def n_frequencies_text(span: float) -> str:
    """The frequency count of ``(f_max - f_min) / f_step`` = ``span`` as words: the number, or
    "more than 1e308" where a float cannot count it."""
    return str(math.floor(span + 1e-9) + 1) if math.isfinite(span) else "more than 1e308"


def n_frequencies_of(config: EngineConfig) -> int:
    """How many CWT frequencies the settings give (:func:`wavelet.frequency_grid_hz`'s count,
    without making the grid); the band and step must be finite and positive."""
    return math.floor((config.f_max_hz - config.f_min_hz) / config.f_step_hz + 1e-9) + 1


def n_positions_of(geometry: BridgeGeometry, config: EngineConfig) -> int:
    """Points of the monitoring grid over the bridge (:func:`positioning.position_grid_m`'s
    count); the length and step must be finite and positive."""
    return math.floor(geometry.total_length_m / config.position_step_m + 1e-9) + 1


def validate_resources(geometry: BridgeGeometry, config: EngineConfig) -> None:
    """Check that settings :func:`validate_config` accepts stay within the engine's memory
    bounds for this bridge; raise :class:`DetectionInputError` naming a field.

    The monitoring grid over the bridge (at most :data:`MAX_BRIDGE_POSITIONS` points), one
    event's matrix (at most :data:`MAX_MATRIX_CELLS` frequencies × positions) and the matrices
    held at once (:data:`MAX_HELD_VALUES`: the ring buffer of the largest batch, or the
    bootstrap pool of the baseline and calibration events).
    """
    length = geometry.total_length_m
    if not (math.isfinite(length) and length > 0):
        raise DetectionInputError("bridge length must be positive", field="length_m")
    if geometry.bridge_start_m is not None:
        # every record must reach the bridge end, and no record the engine takes is longer:
        # such a start would refuse every event (1e308 had overflowed into a 500 on each)
        most_m = maximum_record_length_m(config)
        end_m = geometry.bridge_start_m + length
        if not end_m <= most_m:
            raise DetectionInputError(
                f"bridge_start_m {geometry.bridge_start_m:g} m puts the bridge end "
                f"{end_m:g} m from the recording start, beyond the {most_m:.7g} m of the longest "
                f"record the engine takes ({MAX_RECORD_POINTS} points of record_step_m "
                f"{config.record_step_m:g} m): no event could reach it",
                field="bridge_start_m",
            )
    shortest = min(geometry.spans_m, default=length)
    if not shortest >= config.position_step_m:
        # a span without a grid point cannot be told from its neighbours (2 spans of 1e-300 m
        # had been registered and monitored on a grid of one point)
        raise DetectionInputError(
            f"a span of {shortest:g} m is shorter than position_step_m "
            f"{config.position_step_m:g} m, the monitoring grid's step: every span must hold "
            "a grid point (check the span lengths, or give a finer position_step_m)",
            field="spans_m",
        )
    n_positions = n_positions_of(geometry, config)
    if n_positions > MAX_BRIDGE_POSITIONS:
        raise DetectionInputError(
            f"position_step_m {config.position_step_m:g} m over the bridge's {length:g} m gives "
            f"{n_positions} grid points; at most {MAX_BRIDGE_POSITIONS}",
            field="position_step_m",
        )
    cells = n_frequencies_of(config) * n_positions
    if cells > MAX_MATRIX_CELLS:
        raise DetectionInputError(
            f"{n_frequencies_of(config)} CWT frequencies × {n_positions} positions over the "
            f"bridge = {cells} cells per event; at most {MAX_MATRIX_CELLS} (a coarser "
            "position_step_m or f_step_hz)",
            field="position_step_m",
        )
    pool = config.baseline_events + config.calibration_events
    held = max(max(config.batch_sizes), pool)
    if held * cells > MAX_HELD_VALUES:
        if max(config.batch_sizes) >= pool:
            name = "batch_sizes"
        else:
            name = (
                "calibration_events"
                if config.calibration_events > config.baseline_events
                else "baseline_events"
            )
        raise DetectionInputError(
            f"the engine would hold {held} event matrices of {cells} cells (the largest batch "
            f"{max(config.batch_sizes)}, or the {pool} baseline and calibration events): "
            f"{held * cells} values, at most {MAX_HELD_VALUES} (smaller batches or baseline, "
            "or a coarser grid)",
            field=name,
        )


def minimum_sample_rate_hz(config: EngineConfig) -> float:
    """Lowest sampling rate the engine accepts with these settings [Hz].

    Twice the band edge of the highest CWT frequency (:func:`wavelet.min_sample_rate_hz`,
    which the engine's filter bank checks every event against): 63.46 Hz with the defaults
    (15 Hz, ``cmor1.0-1.5``). ``working_rate_factor`` (validated ≥ 2) only chooses how far a
    faster record is decimated, never a working rate below this one. ``config`` must pass
    :func:`validate_config`.
    """
    frequencies_hz = frequency_grid_hz(
        f_min_hz=config.f_min_hz, f_max_hz=config.f_max_hz, f_step_hz=config.f_step_hz
    )
    f_b, f_c = morlet_parameters(config.wavelet)
    return min_sample_rate_hz(float(frequencies_hz.max()), f_b=f_b, f_c=f_c)


def _fine_points(length_m: float, step_m: float) -> int:
    """Points of the baseline's fine grid (``record_step_m``) a record of ``length_m`` covers."""
    return math.floor(length_m / step_m) + 1


def baseline_coverage_m(
    *, n_samples: int, sample_rate_hz: float, speed_m_s: float, config: EngineConfig
) -> float:
    """How far from the recording start the baseline's fine grid reaches on a record [m]
    (the record's length rounded down to ``record_step_m``; the baseline covers the shortest)."""
    length = record_length_m(
        n_samples=n_samples, sample_rate_hz=sample_rate_hz, speed_m_s=speed_m_s
    )
    step = config.record_step_m
    return step * float(_fine_points(length, step) - 1)


def maximum_record_length_m(config: EngineConfig) -> float:
    """The greatest :func:`baseline_coverage_m` of a record the engine takes [m]: a record
    whose fine grid would hold more than :data:`MAX_RECORD_POINTS` points is refused."""
    return config.record_step_m * float(MAX_RECORD_POINTS - 1)


def minimum_record_length_m(
    geometry: BridgeGeometry, config: EngineConfig, *, speed_m_s: float
) -> float:
    """The least :func:`baseline_coverage_m` of a record at ``speed_m_s`` the engine can use [m].

    With the bridge ends to estimate (no ``bridge_start_m``): the bridge, the margins of the
    box fit (:data:`bridge_ends.MIN_OUTSIDE_M` either side) and the edge zones of the shortest
    wavelet (:func:`bridge_ends.min_record_length_m`). With a given ``bridge_start_m`` the
    bridge end, ``bridge_start_m + length`` from the recording start: a baseline that does
    not reach it cannot be formed (:class:`BaselineError` naming ``bridge_start_m``).
    ``config`` must pass :func:`validate_config`.
    """
    length = geometry.total_length_m
    if geometry.bridge_start_m is not None:
        return geometry.bridge_start_m + length
    frequencies_hz = frequency_grid_hz(
        f_min_hz=config.f_min_hz, f_max_hz=config.f_max_hz, f_step_hz=config.f_step_hz
    )
    f_b, f_c = morlet_parameters(config.wavelet)
    return min_record_length_m(
        length_m=length,
        f_max_hz=float(frequencies_hz.max()),
        f_b=f_b,
        f_c=f_c,
        speed_m_s=speed_m_s,
        step_m=config.record_step_m,
    )


@contextlib.contextmanager
def _forming_baseline() -> Iterator[None]:
    """What is refused while the baseline is formed is refused as :class:`BaselineError`."""
    try:
        yield
    except BaselineError:
        raise
    except DetectionInputError as exc:
        raise BaselineError(f"the baseline cannot be formed: {exc}", field=exc.field) from exc


@dataclass
class _Alarm:
    active: bool = False
    raised_at: int = 0
    below: int = 0
    locations: list[float] = field(default_factory=list)


def _distinguishing_decimals(a: float, b: float, *, least: int = 2, most: int = 12) -> int:
    """The fewest decimals (at least ``least``) that write ``a`` and ``b`` differently, so that
    a message never says 32.37 is faster than a range up to 32.37."""
    for digits in range(least, most + 1):
        if f"{a:.{digits}f}" != f"{b:.{digits}f}":
            return digits
    return most


class Engine:
    """Incremental scour detection for one bridge (see the module notes)."""

    ENGINE_VERSION = "scourwatch-detection/1.2"

    def __init__(self, geometry: BridgeGeometry, config: EngineConfig) -> None:
        validate_config(config)
        validate_resources(geometry, config)
        if geometry.bridge_start_m is not None and not (
            math.isfinite(geometry.bridge_start_m) and geometry.bridge_start_m >= 0
        ):
            raise DetectionInputError(
                "bridge_start_m must be a finite distance >= 0 from the recording start",
                field="bridge_start_m",
            )
        self.geometry = geometry
        self.config = config
        self.frequencies_hz = frequency_grid_hz(
            f_min_hz=config.f_min_hz, f_max_hz=config.f_max_hz, f_step_hz=config.f_step_hz
        )
        self._bank = MorletFilterBank(
            self.frequencies_hz, config.wavelet, min_working_rate_factor=config.working_rate_factor
        )
        self._next = 1
        self._ref_rate_hz: float | None = None
        # baseline phase
        self._raw: list[tuple[float, float, NDArray[np.float64]]] = []
        self._fine_sum = np.zeros((self.frequencies_hz.size, 0))
        self._fine_count = np.zeros(0)
        # after the baseline
        self._bridge_start_m: float | None = None
        self._bridge_end_m: float | None = None
        self._positions_m = position_grid_m(
            start_m=0.0, length_m=geometry.total_length_m, step_m=config.position_step_m
        )
        self._mean_healthy: NDArray[np.float64] | None = None
        self._model: SpeedModel | None = None
        self._batches: MovingBatches | None = None
        self._pool: list[NDArray[np.float32]] = []
        self._pool_speeds: list[float] = []
        self._calibration: ChartCalibration | None = None
        self._calibrated_at: int | None = None
        self._calibrated_count = 0  # events in the batches when the limits were set
        #: (slowest, fastest) baseline speed [m/s], once the baseline is complete
        self._speed_range_m_s: tuple[float, float] | None = None
        self._excluded = 0  # events left out of the batches (out_of_range_speeds "exclude")
        self._ewma: dict[tuple[int, str], float] = {}
        self._alarms: dict[tuple[int, str], _Alarm] = {
            (b, c): _Alarm() for b in config.batch_sizes for c in CHARTS
        }
        self._provenance_extra: dict[str, object] = {}
        self._fine_mean: NDArray[np.float64] | None = None
        self._track_line: TrackLineEnds | None = None
        self._location_rows: NDArray[np.bool_] | None = None  # derived from the speed model

    # ------------------------------------------------------------------ public API
    @property
    def next_sequence(self) -> int:
        return self._next

    def open_alarms(self) -> list[OpenAlarm]:
        """Every chart out of control now, located as its clearing will be: the median of the
        locations of its out-of-control batches since it was raised (the issue's "robust over
        the batches since the alarm began"); the raise itself reports the first batch only."""
        out = []
        for (b, chart), st in sorted(self._alarms.items()):
            if st.active and st.locations:
                loc = self._robust_location_m(st, st.locations[0])
                out.append(
                    OpenAlarm(
                        batch_size=b,
                        indicator=self.config.indicator,
                        chart=chart,
                        raised_at_sequence=st.raised_at,
                        location_m=loc,
                        nearest_pier_m=self._nearest_pier(loc),
                    )
                )
        return out

    @property
    def speed_range_m_s(self) -> tuple[float, float] | None:
        """(slowest, fastest) baseline train [m/s], once the baseline is complete."""
        return self._speed_range_m_s

    @property
    def events_excluded(self) -> int:
        """How many events after the baseline entered no batch (their speed outside the
        baseline's, ``out_of_range_speeds`` "exclude")."""
        return self._excluded

    def excluded_reason(self, speed_m_s: float) -> str | None:
        """Why an event at ``speed_m_s`` would enter no batch now, else None."""
        rng = self._speed_range_m_s
        if self.config.out_of_range_speeds != "exclude" or rng is None:
            return None
        lo, hi = rng
        if lo <= speed_m_s <= hi:
            return None
        side = "slower" if speed_m_s < lo else "faster"
        digits = _distinguishing_decimals(speed_m_s, lo if speed_m_s < lo else hi)
        return (
            f"speed_m_s {speed_m_s:.{digits}f} is {side} than every baseline train "
            f"({lo:.{digits}f} to {hi:.{digits}f} m/s): the speed compensation would be "
            "extrapolated, so the event enters no batch (out_of_range_speeds: exclude)"
        )

    @property
    def positions_m(self) -> NDArray[np.float64]:
        """The bridge grid [m from the bridge start] of every profile and matrix."""
        return self._positions_m.copy()

    @property
    def bridge_ends_m(self) -> tuple[float, float] | None:
        """Estimated bridge (start, end) from the recording start [m], once known."""
        if self._bridge_start_m is None or self._bridge_end_m is None:
            return None
        return self._bridge_start_m, self._bridge_end_m

    @property
    def baseline_record_mean(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(positions from the recording start [m], baseline mean moduli (n_f, n_x)) — Fig. 13.

        Available in the engine that processed the baseline (not carried by snapshots).
        """
        if self._fine_mean is None:
            return None
        step = self.config.record_step_m
        return step * np.arange(self._fine_mean.shape[1], dtype=np.float64), self._fine_mean

    @property
    def track_line(self) -> TrackLineEnds | None:
        """The sleeper-passing line's fit when it gave the bridge ends (not in snapshots)."""
        return self._track_line

    def improved_scores(self, batch_size: int) -> NDArray[np.float64] | None:
        """The improved indicator's standardised residuals ``z`` of the current moving batch of
        ``batch_size`` events, shape (frequencies, positions) — the map whose mean square over
        frequencies is the S.I. profile; None until that batch is full."""
        if batch_size not in self.config.batch_sizes:
            raise DetectionInputError(
                f"batch_size must be one of {self.config.batch_sizes}", field="batch_size"
            )
        if self._batches is None or self._model is None:
            return None
        i = self.config.batch_sizes.index(batch_size)
        return self._batch_scores(i) if self._batches.available(i) else None

    def _batch_scores(self, i: int) -> NDArray[np.float64]:
        """z map of the full moving batch ``batch_sizes[i]`` (the engine is past its baseline)."""
        assert self._batches is not None and self._model is not None
        return improved_scores(
            self._model,
            batch_sum=self._batches.sums[i],
            feature_sum=self._batches.feature_sums[i],
            batch_size=self.config.batch_sizes[i],
        )

    def _short_rows(self) -> NDArray[np.bool_]:
        """Rows of the z map the improved location reads; fixed once the speed model is."""
        assert self._model is not None
        if self._location_rows is None:
            self._location_rows = location_rows(
                self.frequencies_hz,
                f_b=self._bank.f_b,
                f_c=self._bank.f_c,
                speed_m_s=self._model.center_m_s,
                footprint_m=self.config.location_footprint_m,
            )
        return self._location_rows

    def process(self, event: EventInput) -> EventResult:
        """Feed the next event (``sequence == next_sequence``); see the module notes."""
        self._validate(event)
        x = np.asarray(event.accel_m_s2, dtype=np.float64)
        fs = float(event.sample_rate_hz)
        v = float(event.speed_m_s)
        self._bank.decimation(fs)  # raises if the rate is too low for f_max
        if self._ref_rate_hz is None:
            self._ref_rate_hz = fs
        seq = event.sequence
        cfg = self.config
        baseline: BaselineResult | None = None
        points: list[IndicatorPoint] = []
        changes: list[AlarmChange] = []
        excluded: str | None = None
        if seq <= cfg.baseline_events:
            self._accumulate_baseline(x, fs, v)
            if seq == cfg.baseline_events:
                with _forming_baseline():
                    self._finish_baseline()
                    if cfg.calibration_events == 0:
                        baseline = self._calibrate(seq)
        else:
            assert self._batches is not None and self._model is not None
            excluded = self.excluded_reason(v)
            if excluded is None:
                self._batches.push(self._bridge_matrix(x, fs, v), self._features(v))
            else:
                self._excluded += 1
            if self._calibration is None:
                if excluded is None:
                    self._pool.append(
                        self._batches.ring[(self._batches.count - 1) % self._batches.b_max].copy()
                    )
                    self._pool_speeds.append(v)
                if seq == cfg.baseline_events + cfg.calibration_events:
                    with _forming_baseline():
                        baseline = self._calibrate(seq)
        if self._batches is not None and seq >= cfg.baseline_events and excluded is None:
            # an excluded event changed no batch: no point (also when it closed the
            # calibration window: the limits then apply from the next event taken in)
            points, changes = self._indicators(seq)
        self._next = seq + 1
        return EventResult(
            sequence=seq,
            baseline=baseline,
            points=tuple(points),
            alarm_changes=tuple(changes),
            excluded=excluded,
        )

    # ------------------------------------------------------------------ steps
    def _validate(self, event: EventInput) -> None:
        if event.sequence != self._next:
            raise DetectionInputError(
                f"expected sequence {self._next}, got {event.sequence}", field="sequence"
            )
        fs = event.sample_rate_hz
        if not (isinstance(fs, int | float) and math.isfinite(fs) and fs > 0):
            raise DetectionInputError(
                "sample_rate_hz must be a positive number", field="sample_rate_hz"
            )
        if fs > MAX_SAMPLE_RATE_HZ:
            raise DetectionInputError(
                f"sample_rate_hz {fs:g} Hz is above the engine's {MAX_SAMPLE_RATE_HZ:g} Hz",
                field="sample_rate_hz",
            )
        v = event.speed_m_s
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise DetectionInputError("speed_m_s must be a positive number", field="speed_m_s")
        x = np.asarray(event.accel_m_s2)
        if x.ndim != 1 or x.size < 16:
            raise DetectionInputError(
                "accel_m_s2 must be a 1-D record of at least 16 samples", field="accel_m_s2"
            )
        if not np.all(np.isfinite(x)):
            raise DetectionInputError("accel_m_s2 contains non-finite samples", field="accel_m_s2")
        peak = int(np.argmax(np.abs(x)))
        if abs(float(x[peak])) > MAX_ABS_ACCEL_M_S2:
            raise DetectionInputError(
                f"accel_m_s2[{peak}] is {float(x[peak]):g} m/s²: beyond ±{MAX_ABS_ACCEL_M_S2:g} "
                "m/s² (about 10,000 g) a sample is a sensor fault",
                field="accel_m_s2",
            )
        covered = baseline_coverage_m(
            n_samples=x.size, sample_rate_hz=fs, speed_m_s=v, config=self.config
        )
        most = maximum_record_length_m(self.config)
        if covered > most:
            raise DetectionInputError(
                f"record covers {covered:.7g} m of track at {v:g} m/s, more than the "
                f"{most:.7g} m the engine takes ({MAX_RECORD_POINTS} points of record_step_m "
                f"{self.config.record_step_m:g} m)",
                field="accel_m_s2",
            )
        if self._bridge_end_m is not None:
            covered = record_length_m(n_samples=x.size, sample_rate_hz=fs, speed_m_s=v)
            if covered < self._bridge_end_m:
                raise DetectionInputError(
                    f"record covers {covered:.1f} m at {v:.2f} m/s but the bridge ends at "
                    f"{self._bridge_end_m:.1f} m from the recording start",
                    field="accel_m_s2",
                )

    def _rate_factor(self, fs: float) -> float:
        assert self._ref_rate_hz is not None
        return math.sqrt(self._ref_rate_hz / fs)

    def _moduli(
        self, x: NDArray[np.float64], fs: float, v: float, positions_m: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        m = self._bank.moduli_at(x, sample_rate_hz=fs, times_s=positions_m / v)
        factor = self._rate_factor(fs)
        return m if factor == 1.0 else m * factor

    def _accumulate_baseline(self, x: NDArray[np.float64], fs: float, v: float) -> None:
        length = record_length_m(n_samples=x.size, sample_rate_hz=fs, speed_m_s=v)
        step = self.config.record_step_m
        n = _fine_points(length, step)
        if self._raw:
            # only the part every baseline record covers is used (_finish_baseline): keep the
            # sums no longer than that, and take this record's moduli no further (the moduli
            # at a point do not depend on the other points, so the sums are unchanged)
            n = min(n, int(np.sum(self._fine_count >= len(self._raw))))
            if n < self._fine_sum.shape[1]:
                self._fine_sum = self._fine_sum[:, :n].copy()
                self._fine_count = self._fine_count[:n].copy()
        grid = step * np.arange(n, dtype=np.float64)
        m = self._moduli(x, fs, v, grid)
        if self._raw:
            self._fine_sum += m
        else:
            self._fine_sum = np.array(m, dtype=np.float64)
            self._fine_count = np.zeros(n)
        self._fine_count += 1
        self._raw.append((fs, v, x.copy()))

    def _finish_baseline(self) -> None:
        cfg = self.config
        n_b = len(self._raw)
        common = int(np.sum(self._fine_count >= n_b))
        grid = cfg.record_step_m * np.arange(common, dtype=np.float64)
        mean = self._fine_sum[:, :common] / n_b
        f_b, f_c = self._bank.f_b, self._bank.f_c
        speeds = np.array([v for _, v, _ in self._raw])
        known = self.geometry.bridge_start_m
        if known is not None:
            covered = float(grid[-1]) if grid.size else 0.0
            if known + self.geometry.total_length_m > covered:
                raise DetectionInputError(
                    f"the baseline records cover {covered:.1f} m from the recording start but "
                    f"the bridge given at {known:.1f} m ends at "
                    f"{known + self.geometry.total_length_m:.1f} m",
                    field="bridge_start_m",
                )
            self._bridge_start_m = float(known)
            self._bridge_end_m = float(known) + self.geometry.total_length_m
            self._provenance_extra["bridge_ends_method"] = "given"
        else:
            self._provenance_extra["bridge_ends_method"] = "estimated"
            line = estimate_bridge_ends_track_line(
                self._raw,
                length_m=self.geometry.total_length_m,
                bootstrap_replicates=START_BOOTSTRAP_REPLICATES,
            )
            if line is not None:
                self._track_line = line
                self._bridge_start_m, self._bridge_end_m = line.start_m, line.end_m
                self._provenance_extra["bridge_ends_estimator"] = "track-line"
                self._provenance_extra["track_line_cycles_per_m"] = round(line.line_cycles_per_m, 6)
                self._provenance_extra["track_line_fit_r2"] = round(line.fit_r2, 4)
                lo, hi = line.start_interval_m
                if math.isfinite(lo) and math.isfinite(hi):
                    interval = [round(lo, 3), round(hi, 3)]
                    self._provenance_extra["track_line_start_interval_m"] = interval
            else:
                ends = estimate_bridge_ends(
                    mean,
                    positions_m=grid,
                    frequencies_hz=self.frequencies_hz,
                    length_m=self.geometry.total_length_m,
                    mean_speed_m_s=float(speeds.mean()),
                    f_b=f_b,
                    f_c=f_c,
                )
                self._bridge_start_m, self._bridge_end_m = ends.start_m, ends.end_m
                self._provenance_extra["bridge_ends_estimator"] = "moduli-box"
                self._provenance_extra["bridge_end_rows_used"] = ends.rows_used
        mats = np.empty((n_b, self.frequencies_hz.size, self._positions_m.size), dtype=np.float32)
        for i, (fs, v, x) in enumerate(self._raw):
            mats[i] = self._bridge_matrix(x, fs, v)
        self._mean_healthy = mats.astype(np.float64).mean(axis=0)
        self._model = fit_speed_model(mats.astype(np.float64), speeds, degree=cfg.speed_degree)
        self._batches = MovingBatches.empty(
            batch_sizes=cfg.batch_sizes,
            cell_shape=(self.frequencies_hz.size, self._positions_m.size),
            n_features=cfg.speed_degree + 1,
        )
        for i in range(n_b):
            self._batches.push(mats[i], self._features(float(speeds[i])))
        self._pool = [mats[i] for i in range(n_b)]
        self._pool_speeds = [float(s) for s in speeds]
        self._speed_range_m_s = (float(speeds.min()), float(speeds.max()))
        self._raw = []
        self._fine_sum = self._fine_sum[:, :0]
        self._fine_count = self._fine_count[:0]
        self._fine_mean = mean  # kept for the figure of the bridge ends (not in snapshots)

    def _bridge_matrix(self, x: NDArray[np.float64], fs: float, v: float) -> NDArray[np.float64]:
        assert self._bridge_start_m is not None
        return self._moduli(x, fs, v, self._bridge_start_m + self._positions_m)

    def _features(self, v: float) -> NDArray[np.float64]:
        assert self._model is not None
        return speed_features(
            v,
            center_m_s=self._model.center_m_s,
            scale_m_s=self._model.scale_m_s,
            degree=self._model.degree,
        )

    def _calibrate(self, seq: int) -> BaselineResult:
        cfg = self.config
        assert self._model is not None and self._mean_healthy is not None
        assert self._bridge_start_m is not None and self._bridge_end_m is not None
        pool = np.stack(self._pool)
        rng = np.random.default_rng(cfg.seed)
        self._calibration = calibrate(
            pool,
            np.array(self._pool_speeds),
            n_baseline=cfg.baseline_events,
            batch_sizes=cfg.batch_sizes,
            speed_model=self._model,
            target_arl_trains=cfg.target_arl_trains,
            n_alarm_charts=len(cfg.batch_sizes) * len(CHARTS),
            ewma_lambda=cfg.ewma_lambda,
            stream_events=cfg.calibration_stream_events,
            replicates=cfg.calibration_replicates,
            rng=rng,
            in_range_streams=cfg.out_of_range_speeds == "exclude",
        )
        self._calibrated_at = seq
        assert self._batches is not None
        self._calibrated_count = self._batches.count
        self._pool = []
        self._pool_speeds = []
        for b in cfg.batch_sizes:
            for ind in INDICATORS:
                self._ewma[(b, ind)] = self._calibration.ewma_center[(b, ind)]
        prov = engine_provenance(cfg)
        prov.update(self._provenance_extra)
        prov["calibration"] = self._calibration.details
        prov["calibrated_at_sequence"] = seq
        if self._speed_range_m_s is not None:
            # unrounded: the range the engine excludes by (rounded, a train at 32.37388 m/s was
            # excluded although the status said the range went up to 32.3739)
            prov["baseline_speed_range_m_s"] = [float(v) for v in self._speed_range_m_s]
        return BaselineResult(
            bridge_start_m=self._bridge_start_m,
            bridge_end_m=self._bridge_end_m,
            frequencies_hz=self.frequencies_hz.copy(),
            positions_m=self._positions_m.copy(),
            mean_moduli=self._mean_healthy.copy(),
            limits=dict(self._calibration.limits),
            provenance=prov,
        )

    def _indicators(self, seq: int) -> tuple[list[IndicatorPoint], list[AlarmChange]]:
        cfg = self.config
        batches = self._batches
        assert batches is not None and self._mean_healthy is not None and self._model is not None
        cal = self._calibration
        points: list[IndicatorPoint] = []
        changes: list[AlarmChange] = []
        rows = self._short_rows()
        for i, b in enumerate(cfg.batch_sizes):
            if not batches.available(i):
                continue
            z_map = self._batch_scores(i)
            t_imp = profile_from_scores(z_map)
            located = {
                "paper": peak(
                    paper_profile(self._mean_healthy, batches.mean(i)), self._positions_m
                ),
                "improved": (
                    float(t_imp.max()),
                    location_from_scores(z_map, self._positions_m, rows, profile=t_imp),
                ),
            }
            for ind, (si, loc) in located.items():
                lim = cal.limits[(b, ind, "moving")] if cal is not None else None
                pt = IndicatorPoint(seq, b, ind, "moving", si, loc, lim)
                points.append(pt)
                if cal is not None and ind == cfg.indicator:
                    changes.extend(self._alarm_moving(pt))
                if cal is not None and self._calibrated_at is not None:
                    # batches of B events taken in since the limits were set (an excluded
                    # event is no part of any batch)
                    since = batches.count - self._calibrated_count
                    if since > 0 and since % b == 0:
                        lam = cfg.ewma_lambda
                        z = lam * math.log(max(si, 1e-300)) + (1 - lam) * self._ewma[(b, ind)]
                        self._ewma[(b, ind)] = z
                        ept = IndicatorPoint(
                            seq, b, ind, "ewma", math.exp(z), loc, cal.limits[(b, ind, "ewma")]
                        )
                        points.append(ept)
                        if ind == cfg.indicator:
                            changes.extend(self._alarm_ewma(ept))
        return points, changes

    def _nearest_pier(self, location_m: float) -> float | None:
        piers = self.geometry.pier_positions_m
        if not piers:
            return None
        return float(min(piers, key=lambda p: (abs(p - location_m), p)))

    @staticmethod
    def _robust_location_m(state: _Alarm, fallback_m: float) -> float:
        """Median location [m from the bridge start] of an episode's out-of-control batches."""
        return float(statistics.median(state.locations)) if state.locations else fallback_m

    def _change(self, kind: str, pt: IndicatorPoint, state: _Alarm) -> AlarmChange:
        loc = self._robust_location_m(state, pt.location_m)
        assert pt.limit is not None
        return AlarmChange(
            kind=kind,
            sequence=pt.sequence,
            batch_size=pt.batch_size,
            indicator=pt.indicator,
            chart=pt.chart,
            raised_at_sequence=state.raised_at,
            si=pt.si,
            limit=pt.limit,
            location_m=loc,
            nearest_pier_m=self._nearest_pier(loc),
        )

    def _alarm_moving(self, pt: IndicatorPoint) -> list[AlarmChange]:
        assert pt.limit is not None
        st = self._alarms[(pt.batch_size, "moving")]
        above = pt.si > pt.limit
        if not st.active:
            if above:
                st.active, st.raised_at, st.below, st.locations = (
                    True,
                    pt.sequence,
                    0,
                    [pt.location_m],
                )
                return [self._change("raised", pt, st)]
            return []
        if above:
            st.below = 0
            st.locations.append(pt.location_m)
            return []
        st.below += 1
        if st.below >= pt.batch_size:  # a whole batch turned over in control
            change = self._change("cleared", pt, st)
            st.active, st.below, st.locations = False, 0, []
            return [change]
        return []

    def _alarm_ewma(self, pt: IndicatorPoint) -> list[AlarmChange]:
        assert pt.limit is not None
        st = self._alarms[(pt.batch_size, "ewma")]
        above = pt.si > pt.limit
        if not st.active and above:
            st.active, st.raised_at, st.locations = True, pt.sequence, [pt.location_m]
            return [self._change("raised", pt, st)]
        if st.active and above:
            st.locations.append(pt.location_m)
            return []
        if st.active and not above:
            change = self._change("cleared", pt, st)
            st.active, st.locations = False, []
            return [change]
        return []

    # ------------------------------------------------------------------ snapshots
    def snapshot(self) -> bytes:
        """Complete state as ``numpy.savez`` bytes (arrays + one JSON document, no pickle)."""
        arrays: dict[str, NDArray[Any]] = {}
        meta: dict[str, Any] = {
            "engine_version": self.ENGINE_VERSION,
            "geometry": dataclasses.asdict(self.geometry),
            "config": dataclasses.asdict(self.config),
            "next": self._next,
            "ref_rate_hz": self._ref_rate_hz,
            "bridge_start_m": self._bridge_start_m,
            "bridge_end_m": self._bridge_end_m,
            "calibrated_at": self._calibrated_at,
            "calibrated_count": self._calibrated_count,
            "speed_range_m_s": self._speed_range_m_s,
            "excluded": self._excluded,
            "raw": [[fs, v] for fs, v, _ in self._raw],
            "pool_speeds": self._pool_speeds,
            "ewma": [[b, ind, z] for (b, ind), z in self._ewma.items()],
            "alarms": [
                [b, c, st.active, st.raised_at, st.below, st.locations]
                for (b, c), st in self._alarms.items()
            ],
            "provenance_extra": self._provenance_extra,
        }
        for i, (_, _, x) in enumerate(self._raw):
            arrays[f"raw_{i}"] = x
        arrays["fine_sum"] = self._fine_sum
        arrays["fine_count"] = self._fine_count
        if self._mean_healthy is not None:
            arrays["mean_healthy"] = self._mean_healthy
        if self._model is not None:
            m = self._model
            arrays["model_beta"] = m.beta
            arrays["model_sigma"] = m.sigma
            arrays["model_gram_inv"] = m.gram_inv
            meta["model"] = [m.center_m_s, m.scale_m_s, m.degree]
        if self._batches is not None:
            bt = self._batches
            arrays["ring"] = bt.ring
            arrays["ring_features"] = bt.features
            arrays["sums"] = bt.sums
            arrays["feature_sums"] = bt.feature_sums
            meta["batch_count"] = bt.count
        if self._pool:
            arrays["pool"] = np.stack(self._pool)
        if self._calibration is not None:
            c = self._calibration
            meta["calibration"] = {
                "limits": [[b, i, ch, v] for (b, i, ch), v in c.limits.items()],
                "centers": [[b, i, v] for (b, i), v in c.ewma_center.items()],
                "details": c.details,
            }
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    @classmethod
    def restore(cls, data: bytes) -> Engine:
        """Rebuild an engine from :meth:`snapshot` bytes; it continues bit-identically."""
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            meta = json.loads(bytes(z["meta"]).decode("utf-8"))
        except Exception as exc:
            raise DetectionStateError(f"not an engine snapshot: {exc}") from exc
        if not isinstance(meta, dict) or meta.get("engine_version") != cls.ENGINE_VERSION:
            version = meta.get("engine_version") if isinstance(meta, dict) else None
            raise DetectionStateError(f"snapshot from {version!r}, this is {cls.ENGINE_VERSION!r}")
        try:
            return cls._restore(z, meta)
        except DetectionStateError:
            raise
        except Exception as exc:  # a damaged archive: a bad CRC, a missing key, a wrong type
            raise DetectionStateError(
                f"damaged engine snapshot: {type(exc).__name__}: {exc}"
            ) from exc

    @classmethod
    def _restore(cls, z: Any, meta: dict[str, Any]) -> Engine:
        g = meta["geometry"]
        geometry = BridgeGeometry(
            spans_m=tuple(g["spans_m"]),
            pier_positions_m=tuple(g["pier_positions_m"]),
            length_m=g["length_m"],
            bridge_start_m=g.get("bridge_start_m"),
        )
        c = dict(meta["config"])
        c["batch_sizes"] = tuple(c["batch_sizes"])
        eng = cls(geometry, EngineConfig(**c))
        eng._next = meta["next"]
        eng._ref_rate_hz = meta["ref_rate_hz"]
        eng._bridge_start_m = meta["bridge_start_m"]
        eng._bridge_end_m = meta["bridge_end_m"]
        eng._calibrated_at = meta["calibrated_at"]
        eng._calibrated_count = int(meta["calibrated_count"])
        rng_m_s = meta["speed_range_m_s"]
        eng._speed_range_m_s = None if rng_m_s is None else (float(rng_m_s[0]), float(rng_m_s[1]))
        eng._excluded = int(meta["excluded"])
        eng._raw = [(fs, v, np.array(z[f"raw_{i}"])) for i, (fs, v) in enumerate(meta["raw"])]
        eng._fine_sum = np.array(z["fine_sum"])
        eng._fine_count = np.array(z["fine_count"])
        if "mean_healthy" in z:
            eng._mean_healthy = np.array(z["mean_healthy"])
        if "model" in meta:
            center, scale, degree = meta["model"]
            eng._model = SpeedModel(
                beta=np.array(z["model_beta"]),
                sigma=np.array(z["model_sigma"]),
                gram_inv=np.array(z["model_gram_inv"]),
                center_m_s=center,
                scale_m_s=scale,
                degree=degree,
            )
        if "ring" in z:
            eng._batches = MovingBatches(
                batch_sizes=eng.config.batch_sizes,
                ring=np.array(z["ring"]),
                features=np.array(z["ring_features"]),
                sums=np.array(z["sums"]),
                feature_sums=np.array(z["feature_sums"]),
                count=meta["batch_count"],
            )
        if "pool" in z:
            eng._pool = list(np.array(z["pool"]))
        eng._pool_speeds = list(meta["pool_speeds"])
        if "calibration" in meta:
            cal = meta["calibration"]
            eng._calibration = ChartCalibration(
                limits={(int(b), i, ch): float(v) for b, i, ch, v in cal["limits"]},
                ewma_center={(int(b), i): float(v) for b, i, v in cal["centers"]},
                details=cal["details"],
            )
        eng._ewma = {(int(b), ind): float(v) for b, ind, v in meta["ewma"]}
        for b, ch, active, raised, below, locs in meta["alarms"]:
            eng._alarms[(int(b), ch)] = _Alarm(
                active=active, raised_at=raised, below=below, locations=list(locs)
            )
        eng._provenance_extra = dict(meta["provenance_extra"])
        return eng
