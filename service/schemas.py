"""Pydantic models of the wire format (``scour-events/1``) and of the HTTP API.

Units are in every physical name and in the Field descriptions.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import itertools
import math
import re
import typing
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from service.detection.pipeline import BridgeGeometry, EngineConfig


def _no_nul(value: Any) -> Any:
    """Refuse U+0000 anywhere in a string, a list or a dict (PostgreSQL text and JSON cannot
    hold it, and no name or comment needs it)."""
    if isinstance(value, str):
        if "\x00" in value:
            raise ValueError("must not contain the NUL character (U+0000)")
    elif isinstance(value, dict):
        for k, v in value.items():
            _no_nul(k)
            _no_nul(v)
    elif isinstance(value, list):
        for v in value:
            _no_nul(v)
    return value


#: a string that can be stored (no NUL)
Text = Annotated[str, AfterValidator(_no_nul)]


def has_control_character(value: str) -> bool:
    """Whether ``value`` holds a C0 or C1 control character or DEL (U+0000-U+001F,
    U+007F-U+009F), which a name shown in a list or a log must not."""
    return any(ord(c) < 32 or 127 <= ord(c) < 160 for c in value)


def check_name(value: str) -> str:
    """A bridge name people can tell it by: not blank, no control characters (ValueError)."""
    if not value.strip():
        raise ValueError("must not be blank (a name to tell the bridge by)")
    if has_control_character(value):
        raise ValueError("must not contain control characters")
    return value


#: a name shown to people: not blank, no control characters
Name = Annotated[str, AfterValidator(_no_nul), AfterValidator(check_name)]

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveLength = Annotated[float, Field(gt=0, allow_inf_nan=False)]
BRIDGE_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
EVENT_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:-]*$"
#: ASCII digits only ([0-9]: ``\d`` would also take other scripts' digits, e.g. fullwidth ones)
RECORDED_AT_PATTERN = r"^[0-9]{4}-[0-9]{2}-[0-9]{2}T[0-9]{2}:[0-9]{2}:[0-9]{2}(\.[0-9]+)?Z$"
#: RECORDED_AT_PATTERN with groups: year, month, day, hour, minute, second, fraction
_RECORDED_AT = re.compile(
    r"^([0-9]{4})-([0-9]{2})-([0-9]{2})T([0-9]{2}):([0-9]{2}):([0-9]{2})(\.[0-9]+)?Z$"
)
MAX_SEQUENCE = 2_147_483_647
#: the wire format's most spans of one bridge (docs/wire-format.md), and most baseline events
MAX_SPANS = 200
MAX_BASELINE_EVENTS = 100_000
#: the longest bridge name [characters]
MAX_NAME_CHARS = 200
Role = Literal["ingest", "read", "admin"]


#: how far a pier may lie from its span boundary, and length_m from the sum of the spans [m]
GEOMETRY_TOLERANCE_M = 1e-6


def geometry_problems(
    *, spans_m: list[float], pier_positions_m: list[float], length_m: float | None
) -> list[tuple[str, str]]:
    """What contradicts itself in a bridge's geometry, as ``(field, message)`` pairs.

    The wire format's rule (docs/wire-format.md; the simulator writes exactly this): the piers
    are the interior span boundaries, i.e. the running sums of ``spans_m`` without the last,
    strictly increasing and inside (0, length); ``length_m``, when given, is the sum of the
    spans. Both within :data:`GEOMETRY_TOLERANCE_M`.

    Parameters
    ----------
    spans_m : list of float
        Span lengths in the direction of travel, each > 0. [m]
    pier_positions_m : list of float
        Internal piers from the bridge start. [m]
    length_m : float or None
        Total bridge length, None: the sum of the spans. [m]
    """
    problems: list[tuple[str, str]] = []
    bounds = list(itertools.accumulate(spans_m))
    total = bounds.pop() if bounds else 0.0  # the same running sum as the piers'
    if not math.isfinite(total):
        return [("spans_m", "the spans add up to more than the largest finite number")]
    if length_m is not None and abs(length_m - total) > GEOMETRY_TOLERANCE_M:
        problems.append(("length_m", f"{length_m:g} m is not the sum of spans_m ({total:g} m)"))
    if any(b <= a for a, b in itertools.pairwise(pier_positions_m)):
        problems.append(("pier_positions_m", "pier positions must be strictly increasing"))
    elif any(not 0 < p < total for p in pier_positions_m):
        problems.append(
            ("pier_positions_m", f"pier positions must lie inside the bridge (0, {total:g}) m")
        )
    elif len(pier_positions_m) != len(bounds) or any(
        abs(p - b) > GEOMETRY_TOLERANCE_M for p, b in zip(pier_positions_m, bounds, strict=False)
    ):
        expected = ", ".join(f"{b:g}" for b in bounds)
        problems.append(
            (
                "pier_positions_m",
                f"must be the interior span boundaries of spans_m, [{expected}] m "
                f"({len(bounds)} piers between {len(spans_m)} spans)",
            )
        )
    return problems


def _field_errors(title: str, problems: list[tuple[str, str, Any]]) -> ValidationError:
    """A ValidationError whose errors name the given fields (raised in a model validator,
    pydantic keeps their locations, so FastAPI's 422 names ``length_m`` and not ``body``)."""
    return ValidationError.from_exception_data(
        title,
        [
            InitErrorDetails(
                type=PydanticCustomError("value_error", "{reason}", {"reason": message}),
                loc=tuple(field.split(".")),
                input=value,
            )
            for field, message, value in problems
        ],
    )


def recorded_at_datetime(value: str) -> dt.datetime:
    """The UTC time of a ``recorded_at`` string: an RFC 3339 date-time ending in ``Z``
    (``YYYY-MM-DDTHH:MM:SS[.fraction]Z``) that names a real calendar date and time of day.

    Seconds are 00-59 (no leap second ``:60``: the times are used as ordinary UTC times), and
    the fraction is kept to the microsecond.

    Raises
    ------
    ValueError
        Saying what is wrong (the shape, or the day, hour, minute or second out of range).
    """
    m = _RECORDED_AT.fullmatch(value)  # not .match: "$" also matches before a final newline
    if m is None:
        raise ValueError("must be an RFC 3339 UTC date-time ending in Z, e.g. 2026-01-01T06:00:00Z")
    year, month, day, hour, minute, second = (int(g) for g in m.groups()[:6])
    fraction = m.group(7)
    micro = int((fraction[1:] + "000000")[:6]) if fraction else 0
    try:
        return dt.datetime(year, month, day, hour, minute, second, micro, tzinfo=dt.UTC)
    except ValueError as exc:
        raise ValueError(f"not a real date and time ({exc})") from None


def _real_recorded_at(value: str) -> str:
    recorded_at_datetime(value)
    return value  # stored and echoed as received


class WireEvent(BaseModel):
    """One train crossing in the ``scour-events/1`` shape (see docs/wire-format.md)."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)

    event_id: str = Field(
        min_length=1,
        max_length=128,
        pattern=EVENT_ID_PATTERN,
        description="Unique identifier; a retry with the same id and content is idempotent.",
    )
    sequence: int = Field(
        ge=1, le=MAX_SEQUENCE, description="1-based arrival order on this bridge, no gaps."
    )
    recorded_at: Annotated[str, AfterValidator(_real_recorded_at)] = Field(
        pattern=RECORDED_AT_PATTERN,
        max_length=40,
        description="UTC time of the recording start, an RFC 3339 date-time with a trailing Z "
        "(a real date; seconds 00-59). Stored and echoed as received; its order is not checked.",
    )
    sample_rate_hz: float = Field(
        gt=0, allow_inf_nan=False, description="Sampling rate of accel_m_s2. [Hz]"
    )
    speed_m_s: float = Field(
        gt=0, allow_inf_nan=False, description="Train speed, constant over the crossing. [m/s]"
    )
    accel_m_s2: list[FiniteFloat] = Field(
        min_length=1,
        description="Vertical acceleration of the leading bogie from the recording start. [m/s²]",
    )


ANSWER_FORMAT = "scour-events-answer/1"


class AnswerEvent(BaseModel):
    """The truth about one event in an answer key (``events[]`` of ``answer.json``)."""

    model_config = ConfigDict(strict=True, extra="ignore", frozen=True)

    sequence: int = Field(ge=1, le=MAX_SEQUENCE)
    speed_m_s: PositiveLength
    body_mass_kg: PositiveLength
    body_inertia_kg_m2: FiniteFloat | None
    trigger_offset_s: FiniteFloat
    scoured: bool


class AnswerKey(BaseModel):
    """The answer key ``answer.json`` (``scour-events-answer/1``, see docs/wire-format.md and
    docs/schemas/scour-events-1.answer.schema.json): the body of ``POST …/score`` and what
    ``scourwatch analyze --answer-dir`` reads.

    Strict JSON types, as for events (no strings for numbers, no booleans for integers, finite
    numbers); the fields the simulator adds besides the schema's (``model``, ``scenario``, …)
    are allowed and not checked."""

    model_config = ConfigDict(strict=True, extra="ignore", frozen=True)

    format: Literal["scour-events-answer/1"]
    seed: int = Field(ge=0)
    onset_sequence: int | None = Field(
        ge=1, le=MAX_SEQUENCE, description="First scoured event; null: none is scoured."
    )
    pier_position_m: FiniteFloat | None = Field(
        description="Scoured pier from the bridge start; null if none. [m]"
    )
    severity: float = Field(ge=0, lt=1, allow_inf_nan=False)
    bridge_start_m: FiniteFloat = Field(
        description="From the nominal recording start to the bridge start. [m]"
    )
    bridge_length_m: PositiveLength
    approach_m: PositiveLength
    exit_m: PositiveLength
    note: str | None = None
    events: list[AnswerEvent]


def _json_type(annotation: Any) -> Any:
    """The strict JSON type of an EngineConfig annotation: a tuple is a JSON list, a float a
    finite number (an integer is one too)."""
    if typing.get_origin(annotation) is tuple:
        item, *_ = typing.get_args(annotation)
        return list[_json_type(item)]  # type: ignore[misc]
    if annotation is float:
        return FiniteFloat
    return annotation


def _engine_options_model() -> type[BaseModel]:
    """A strict model of the EngineConfig fields, built from the dataclass's annotations, that
    checks the JSON type of each given option (the engine's ``validate_config`` checks ranges)."""
    hints = typing.get_type_hints(EngineConfig)
    fields: dict[str, Any] = {
        f.name: (_json_type(hints[f.name]), None) for f in dataclasses.fields(EngineConfig)
    }
    return create_model(
        "EngineOptions", __config__=ConfigDict(strict=True, extra="ignore"), **fields
    )


_ENGINE_OPTIONS = _engine_options_model()


class BridgeIn(BaseModel):
    """``PUT /v1/bridges/{bridge_id}``: the bridge as the analyst knows it and engine settings.

    Strict JSON types, as for events: no strings for numbers, no booleans for numbers, no
    floats for integers (an integer is a valid float)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    name: Name = Field(min_length=1, max_length=MAX_NAME_CHARS, description="Human-readable name.")
    length_m: PositiveLength | None = Field(
        default=None, description="Total bridge length, the sum of spans_m (its default). [m]"
    )
    spans_m: list[PositiveLength] = Field(
        min_length=1,
        max_length=MAX_SPANS,
        description="Span lengths in the direction of travel. [m]",
    )
    pier_positions_m: list[PositiveLength] = Field(
        max_length=MAX_SPANS - 1,
        description="Internal piers from the bridge start: the interior span boundaries "
        "(running sums of spans_m without the last). [m]",
    )
    baseline_events: int = Field(
        ge=1, le=MAX_BASELINE_EVENTS, description="The first N events are known to be healthy."
    )
    bridge_start_m: float | None = Field(
        default=None,
        ge=0,
        allow_inf_nan=False,
        strict=True,
        description="Known distance from the recording start to the bridge start, e.g. from "
        "the position of the recording trigger; null: estimated from the baseline. [m]",
    )
    batch_sizes: list[Annotated[int, Field(ge=1, le=100_000)]] | None = Field(
        default=None, min_length=1, max_length=16, description="Moving-batch sizes. [events]"
    )
    f_min_hz: PositiveLength | None = Field(default=None, description="Lowest CWT frequency. [Hz]")
    f_max_hz: PositiveLength | None = Field(default=None, description="Highest CWT frequency. [Hz]")
    f_step_hz: PositiveLength | None = Field(default=None, description="CWT frequency step. [Hz]")
    wavelet: Annotated[str, Field(max_length=40), AfterValidator(_no_nul)] | None = Field(
        default=None, description="PyWavelets name, e.g. cmor1.0-1.5."
    )
    indicator: Literal["improved", "paper"] | None = Field(
        default=None, description="The scour indicator that drives the alarms."
    )
    target_arl_trains: PositiveLength | None = Field(
        default=None, description="Target in-control average run length of the charts. [events]"
    )
    calibration_events: int | None = Field(
        default=None, ge=0, le=100_000, description="Declared healthy calibration window. [events]"
    )
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1, description="Bootstrap seed.")
    engine_options: Annotated[dict[str, Any], AfterValidator(_no_nul)] = Field(
        default_factory=dict,
        description="Further EngineConfig fields (JSON scalars or lists of the field's type), "
        "by name; not those with a field of their own above (baseline_events, batch_sizes, ...).",
    )

    @field_validator("engine_options")
    @classmethod
    def _options(cls, value: dict[str, Any]) -> dict[str, Any]:
        own = [name for name in value if name in cls.model_fields]
        if own:
            raise _field_errors(
                "EngineOptions",
                [(name, "use the top-level field of that name", value[name]) for name in own],
            )
        # unknown names are refused when the settings are built (engine_config_kwargs)
        _ENGINE_OPTIONS.model_validate(value)
        return value  # stored as given

    @model_validator(mode="after")
    def _consistent(self) -> BridgeIn:
        problems = [
            (field, message, getattr(self, field))
            for field, message in geometry_problems(
                spans_m=self.spans_m, pier_positions_m=self.pier_positions_m, length_m=self.length_m
            )
        ]
        if self.f_min_hz is not None and self.f_max_hz is not None:
            if self.f_min_hz > self.f_max_hz:
                problems.append(("f_min_hz", "f_min_hz must not exceed f_max_hz", self.f_min_hz))
        if problems:
            raise _field_errors(type(self).__name__, problems)
        return self

    def bridge_length_m(self) -> float:
        """``length_m`` or the sum of the spans. [m]"""
        return float(self.length_m) if self.length_m is not None else float(sum(self.spans_m))

    def geometry(self) -> BridgeGeometry:
        """The bridge as the detection engine takes it (spans, piers, length, known start)."""
        return BridgeGeometry(
            spans_m=tuple(self.spans_m),
            pier_positions_m=tuple(self.pier_positions_m),
            length_m=self.bridge_length_m(),
            bridge_start_m=self.bridge_start_m,
        )


class BridgeEnds(BaseModel):
    """The bridge ends the engine uses, from the recording start. [m]"""

    bridge_start_m: float = Field(description="Bridge start from the recording start. [m]")
    bridge_end_m: float = Field(description="Bridge end from the recording start. [m]")
    method: Literal["given", "estimated"] = Field(
        description="given: the registered bridge_start_m; estimated: from the baseline."
    )
    estimator: str | None = Field(
        default=None,
        description="For estimated ends: track-line (the sleeper-passing line) or moduli-box "
        "(its fallback); null when given.",
    )
    fit_r2: float | None = Field(
        default=None, description="The sleeper line's box-fit R² (track-line only)."
    )
    start_interval_m: list[float] | None = Field(
        default=None,
        min_length=2,
        max_length=2,
        description="The estimated start's 90 % event-bootstrap interval [low, high] from the "
        "recording start (track-line only; it held the true start on 36 of 40 simulated lines "
        "with 200 baseline events). [m]",
    )
    warning: str | None = Field(
        default=None,
        description="Why estimated ends may be far off (a poor sleeper-line fit, e.g. from too "
        "few baseline events; a start interval wider than ±3 m; or the moduli-box fallback), "
        "else null.",
    )


class LatestIndicator(BaseModel):
    """The newest S.I. value of one series."""

    batch_size: int
    indicator: str
    chart: str
    sequence: int
    si: float
    location_m: float = Field(description="Estimated location from the bridge start. [m]")
    limit: float | None


class AlarmOut(BaseModel):
    """An alarm, in the shape operators know from Alertmanager plus scour fields."""

    id: int
    fingerprint: str
    labels: dict[str, str]
    annotations: dict[str, str]
    starts_at: str = Field(description="recorded_at of the event that raised it (UTC).")
    ends_at: str | None = Field(description="When a person resolved it (UTC), else null.")
    status: Literal["firing", "acknowledged", "resolved"]
    engine_state: Literal["active", "cleared"]
    raised_at_sequence: int
    cleared_at_sequence: int | None
    location_m: float = Field(description="Estimated scour location from the bridge start. [m]")
    nearest_pier_m: float | None = Field(description="Nearest pier position. [m]")
    si: float
    limit: float
    acknowledged_by: str | None = None
    resolved_by: str | None = None
    provenance: dict[str, Any] | None = None


#: most entries of the bridge status's ``lost_sequences`` and ``lost_ranges`` (the highest)
LOST_LISTED = 100
#: most entries of the bridge status's ``excluded_recent`` (the highest)
EXCLUDED_LISTED = 20
#: the status warns (``speed_warning``) when at least EXCLUDED_WARN_FRACTION of the last
#: EXCLUDED_WARN_WINDOW processed events after the baseline entered no batch (a healthy run of
#: the blind test's fleet excludes 0.6 %; a new timetable or a speed restriction, far more)
EXCLUDED_WARN_WINDOW = 100
EXCLUDED_WARN_FRACTION = 0.1


class ExcludedOut(BaseModel):
    """A processed event that entered no batch: its train ran outside the baseline's speeds."""

    sequence: int
    speed_m_s: float = Field(description="The train's speed. [m/s]")


class LostRange(BaseModel):
    """A run of consecutive skipped sequences with the same reason."""

    first: int
    last: int
    reason: str


class BridgeOut(BaseModel):
    """A bridge with its processing status."""

    id: str
    name: str
    length_m: float
    spans_m: list[float]
    pier_positions_m: list[float]
    baseline_events: int
    bridge_start_m: float | None = Field(
        description="The registered bridge start from the recording start, null: estimated. [m]"
    )
    bridge_ends_method: Literal["given", "estimated"] = Field(
        description="How the engine finds the bridge ends: the registered bridge_start_m "
        "(given) or from the baseline (estimated)."
    )
    engine_config: dict[str, Any]
    events_stored: int
    processed_through_sequence: int
    events_processed: int = Field(
        default=0,
        description="Events the engine has taken in: processed_through_sequence minus the "
        "skipped (lost or refused) sequences, none of which is part of the baseline or a batch.",
    )
    max_sequence: int
    lost_sequences: list[dict[str, Any]] = Field(
        description="The most recent skipped sequences (at most LOST_LISTED, the highest, "
        "ascending), each with its reason: declared lost after the gap timeout or refused by "
        "the engine. lost_count says how many there are in all."
    )
    lost_count: int = Field(
        default=0, description="How many sequences were skipped in all (lost or refused)."
    )
    lost_ranges: list[LostRange] = Field(
        default_factory=list,
        description="The skipped sequences as runs of consecutive sequences with the same "
        "reason (at most LOST_LISTED, the highest, ascending): a gap declared lost is one run.",
    )
    waiting_for_sequence: int | None = Field(
        description="The missing sequence holding later events back, if any."
    )
    baseline_speed_range_m_s: list[float] | None = Field(
        default=None,
        description="The slowest and fastest baseline train, once the baseline is established; "
        "with out_of_range_speeds 'exclude' (the default) later trains outside it enter no "
        "batch. [m/s]",
    )
    events_excluded: int = Field(
        default=0,
        description="Processed events after the baseline that entered no batch: their train "
        "ran slower or faster than every baseline train (out_of_range_speeds 'exclude'). They "
        "count in events_processed.",
    )
    excluded_recent: list[ExcludedOut] = Field(
        default_factory=list,
        description="The most recent excluded events (at most EXCLUDED_LISTED, the highest, "
        "ascending).",
    )
    speed_warning: str | None = Field(
        default=None,
        description="Set when many recent trains ran outside the baseline's speeds (at least "
        "EXCLUDED_WARN_FRACTION of the last EXCLUDED_WARN_WINDOW processed): the charts then "
        "watch only the trains within them, and too few of those leave the bridge unwatched.",
    )
    baseline_state: Literal["collecting", "established"]
    bridge_ends: BridgeEnds | None
    charts_that_cannot_alarm: list[str] = Field(
        default_factory=list,
        description="Charts of the alarm-driving indicator (`indicator/batch_size/chart`) whose "
        "control limit, calibrated from the baseline, lies at or above the most the indicator "
        "can ever reach: they never raise an alarm. Empty while the baseline is collecting. "
        "A larger baseline or larger batches lower the limits (register a new bridge id).",
    )
    latest: list[LatestIndicator]
    open_alarms: list[AlarmOut]
    last_error: str | None = Field(
        description="Why processing of this bridge is halted (e.g. a bridge_start_m the "
        "baseline records do not cover), else null."
    )


class BridgeList(BaseModel):
    """``GET /v1/bridges``."""

    bridges: list[BridgeOut]


class EventStored(BaseModel):
    """Answer to one stored (201) or duplicate (200) event."""

    bridge_id: str
    event_id: str
    sequence: int
    status: Literal["stored", "duplicate"]
    n_samples: int
    content_sha256: str


class EventOut(BaseModel):
    """``GET /v1/bridges/{bridge_id}/events/{event_id}``: a stored event without its samples."""

    bridge_id: str
    event_id: str
    sequence: int
    recorded_at: str = Field(description="As received (UTC).")
    received_at: str = Field(description="When the service stored it (UTC).")
    sample_rate_hz: float = Field(description="Sampling rate of the samples. [Hz]")
    speed_m_s: float = Field(description="Train speed. [m/s]")
    n_samples: int = Field(description="Number of stored samples.")
    content_sha256: str = Field(description="SHA-256 of the canonical received content.")
    excluded_reason: str | None = Field(
        default=None,
        description="Why a processed event entered no batch (its train ran outside the "
        "baseline's speeds), else null.",
    )
    processing: Literal["pending", "processed", "lost"] = Field(
        description="pending: not processed yet (waiting for earlier sequences, or processing "
        "is halted, see the bridge's last_error); processed: the engine has used it; lost: "
        "skipped, see lost_reason."
    )
    lost_reason: str | None = Field(description="Why it was skipped (lost only), else null.")


class BulkItem(BaseModel):
    """The result of one event of a bulk POST."""

    index: int
    event_id: str | None
    sequence: int | None
    status: int = Field(description="201 stored, 200 duplicate, 409 conflict, 422 invalid.")
    detail: str | None = None
    errors: list[dict[str, str]] | None = None


class BulkResult(BaseModel):
    """``POST /v1/bridges/{bridge_id}/events:bulk``."""

    results: list[BulkItem]
    stored: int
    duplicates: int
    rejected: int


class IndicatorSample(BaseModel):
    """One point of an S.I. series."""

    sequence: int
    indicator: str
    chart: str
    si: float
    location_m: float = Field(description="Estimated location from the bridge start. [m]")
    limit: float | None


class IndicatorSeries(BaseModel):
    """``GET /v1/bridges/{bridge_id}/indicator``."""

    bridge_id: str
    batch_size: int
    points: list[IndicatorSample]
    next_after_sequence: int
    provenance: dict[str, Any] | None


class BaselineOut(BaseModel):
    """``GET /v1/bridges/{bridge_id}/baseline``."""

    bridge_id: str
    state: Literal["collecting", "established"]
    baseline_events: int
    sequence: int | None
    bridge_ends: BridgeEnds | None
    n_frequencies: int | None
    n_positions: int | None
    frequency_range_hz: list[float] | None
    position_range_m: list[float] | None
    mean_modulus: dict[str, float] | None = Field(
        default=None, description="min, mean, max of the baseline moduli matrix. [m/s²]"
    )
    limits: list[dict[str, Any]] | None
    provenance: dict[str, Any] | None


class AlarmChangeOut(BaseModel):
    """One entry of the alarm feed."""

    cursor: int
    change: Literal["raised", "cleared", "relocated", "acknowledged", "resolved"]
    at: str
    sequence: int | None
    bridge_id: str
    alarm: dict[str, Any]


class AlarmFeed(BaseModel):
    """``GET /v1/alarms``."""

    changes: list[AlarmChangeOut]
    next_cursor: int


def _name(value: str) -> str | None:
    """A person's name without surrounding blanks; only blanks: none given (the token's name
    is used), never a name of spaces."""
    return value.strip() or None


_PersonName = Annotated[str, Field(max_length=200), AfterValidator(_no_nul), AfterValidator(_name)]


class AlarmAction(BaseModel):
    """Body of ack/resolve (optional)."""

    model_config = ConfigDict(extra="forbid")

    # the length inside the optional type, so that it is checked (and named) as a string's
    by: _PersonName | None = Field(default=None, description="Who acts (blank: the token's name).")
    comment: Annotated[str, Field(max_length=2000), AfterValidator(_no_nul)] | None = None


class Health(BaseModel):
    """Liveness/readiness."""

    status: str
    detail: str | None = None
