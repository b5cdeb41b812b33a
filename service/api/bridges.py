"""Bridge routes: registration, status, events (single and bulk), S.I. series, baseline."""

from __future__ import annotations

import functools
import logging
from typing import Annotated, Any, Literal

import anyio.to_thread
import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.api import ingest
from service.api.body import (
    JSON_TYPES,
    NDJSON_TYPES,
    AuthFirstRoute,
    duplicate_key_error,
    json_body,
    read_limited,
    require_media_type,
)
from service.api.queries import Chart, Digits, computed_batch_size
from service.auth import Principal, require_admin, require_ingest, require_read
from service.config import Settings
from service.detection.pipeline import EngineConfig, minimum_sample_rate_hz
from service.detection.track_line import CONFIDENT_FIT_R2, UNCERTAIN_START_HALF_WIDTH_M
from service.errors import (
    ConflictError,
    InvalidContentError,
    NotFoundError,
    PreconditionFailedError,
    ServiceError,
    database_unavailable,
)
from service.jsonkeys import duplicate_key
from service.metrics import Metrics
from service.processing import alarm_document, engine_config_kwargs
from service.schemas import (
    BRIDGE_ID_PATTERN,
    EXCLUDED_LISTED,
    EXCLUDED_WARN_FRACTION,
    EXCLUDED_WARN_WINDOW,
    LOST_LISTED,
    AnswerKey,
    BaselineOut,
    BridgeEnds,
    BridgeIn,
    BridgeList,
    BridgeOut,
    BulkItem,
    BulkResult,
    EventStored,
    ExcludedOut,
    IndicatorSample,
    IndicatorSeries,
    LatestIndicator,
    LostRange,
    WireEvent,
)
from storage import repository
from storage.db import Database
from storage.models import Baseline, Bridge

router = APIRouter(prefix="/v1/bridges", tags=["bridges"], route_class=AuthFirstRoute)
logger = logging.getLogger("scourwatch.ingest")

BridgeId = Annotated[
    str, Path(min_length=1, max_length=64, pattern=BRIDGE_ID_PATTERN, description="Bridge id.")
]
#: BridgeIn fields that are EngineConfig keyword arguments of the same name
_ENGINE_FIELDS = (
    "batch_sizes",
    "f_min_hz",
    "f_max_hz",
    "f_step_hz",
    "wavelet",
    "indicator",
    "target_arl_trains",
    "calibration_events",
    "seed",
)

_EVENT_SCHEMA = WireEvent.model_json_schema()
_ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    s: {"description": d, "content": {"application/problem+json": {}}}
    for s, d in {
        400: "Malformed JSON",
        401: "No or unknown token",
        403: "Wrong role",
        404: "Unknown bridge",
        409: "Conflict with stored data",
        413: "Body too large",
        415: "Wrong Content-Type",
        422: "Invalid content",
    }.items()
}


def _db(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


def ends_method(bridge: Bridge) -> Literal["given", "estimated"]:
    """How the engine finds this bridge's ends: its registered start or the baseline estimate
    (fixed once the baseline is established, so it also says how the stored ends were made)."""
    return "given" if bridge.bridge_start_m is not None else "estimated"


def _baseline_provenance(session: Session, baseline: Baseline | None) -> dict[str, Any]:
    """The provenance of a baseline ({} while collecting): read once per document."""
    if baseline is None:
        return {}
    return repository.get_provenance(session=session, provenance_id=baseline.provenance_id) or {}


def _ends(bridge: Bridge, baseline: Baseline | None, data: dict[str, Any]) -> BridgeEnds | None:
    """The ends of an established baseline; ``data`` its provenance."""
    if baseline is None:
        return None
    estimator = data.get("bridge_ends_estimator")
    r2 = data.get("track_line_fit_r2")
    fit_r2 = float(r2) if isinstance(r2, int | float) else None
    iv = data.get("track_line_start_interval_m")
    interval = [float(iv[0]), float(iv[1])] if isinstance(iv, list) and len(iv) == 2 else None
    warning = None
    if data.get("bridge_ends_method") == "estimated":
        if estimator == "moduli-box":
            warning = (
                "the sleeper-passing line was not found in the baseline records, so the ends "
                "come from the moduli box fit, which is metres to tens of metres off on our "
                "simulated lines (docs/results.md §7): give bridge_start_m (a new bridge id)"
            )
        elif fit_r2 is not None and fit_r2 < CONFIDENT_FIT_R2:
            warning = (
                f"the sleeper line fits the baseline poorly (R² {fit_r2:.2f} < "
                f"{CONFIDENT_FIT_R2:g}), as with too few baseline events "
                f"({bridge.baseline_events} here): such estimates were often metres, at worst "
                "over 100 m off on our simulated lines (docs/results.md §7c); give "
                "bridge_start_m or use 200 baseline events (a new bridge id)"
            )
        elif interval is not None and interval[1] - interval[0] > 2 * UNCERTAIN_START_HALF_WIDTH_M:
            warning = (
                f"the estimated start is uncertain: its 90 % interval runs from {interval[0]:.1f} "
                f"to {interval[1]:.1f} m, wider than ±{UNCERTAIN_START_HALF_WIDTH_M:g} m, so "
                "locations may be off by as much (docs/results.md §7d); give bridge_start_m or "
                f"use more baseline events ({bridge.baseline_events} here; a new bridge id)"
            )
    return BridgeEnds(
        bridge_start_m=baseline.bridge_start_m,
        bridge_end_m=baseline.bridge_end_m,
        method=ends_method(bridge),
        estimator=estimator if isinstance(estimator, str) else None,
        fit_r2=fit_r2,
        start_interval_m=interval,
        warning=warning,
    )


def _cannot_alarm(bridge: Bridge, data: dict[str, Any]) -> list[str]:
    """The alarm-driving indicator's charts whose limit it can never reach (from the
    baseline's calibration provenance ``data``), as ``indicator/batch_size/chart``."""
    calibration = data.get("calibration")
    listed = calibration.get("limits_out_of_reach", []) if isinstance(calibration, dict) else []
    indicator = str(dict(bridge.engine_config).get("indicator", EngineConfig.indicator))
    return [str(c) for c in listed if str(c).split("/", 1)[0] == indicator]


def _speed_range(data: dict[str, Any]) -> list[float] | None:
    """The baseline's (slowest, fastest) train from its provenance ``data`` [m/s]."""
    rng = data.get("baseline_speed_range_m_s")
    if isinstance(rng, list) and len(rng) == 2 and all(isinstance(v, int | float) for v in rng):
        return [float(rng[0]), float(rng[1])]
    return None


def _speed_warning(
    session: Session, bridge: Bridge, processed: int, speeds: list[float] | None
) -> str | None:
    """The status's ``speed_warning``: many of the last processed trains after the baseline
    (at most EXCLUDED_WARN_WINDOW, at least a fifth of it; lost sequences are no trains)
    entered no batch."""
    if speeds is None:
        return None  # no baseline yet: nothing is excluded
    recent = repository.taken_in_speeds(
        session=session,
        bridge_id=bridge.id,
        through=processed,
        limit=bridge.baseline_events + EXCLUDED_WARN_WINDOW,
        newest=True,
        batch_only=False,
    )
    window = min(EXCLUDED_WARN_WINDOW, len(recent) - bridge.baseline_events)
    if window < EXCLUDED_WARN_WINDOW // 5:
        return None
    first = recent[-window][0]
    n = repository.count_excluded(session=session, bridge_id=bridge.id, after=first - 1)
    if n < EXCLUDED_WARN_FRACTION * window:
        return None
    where = f" ({speeds[0]:.2f} to {speeds[1]:.2f} m/s)" if speeds is not None else ""
    return (
        f"{n} of the last {window} processed trains ran outside the baseline's speeds{where} "
        "and entered no batch: the charts watch only the trains within them. If the timetable "
        "or a speed restriction changed the speeds for good, register a new bridge id whose "
        "baseline holds the new service (the engine setting out_of_range_speeds 'include' takes "
        "every train in, with more false alarms: docs/algorithms.md §7)"
    )


def bridge_document(session: Session, bridge: Bridge) -> BridgeOut:
    """The status of one bridge."""
    proc = repository.get_processing(session=session, bridge_id=bridge.id)
    processed = proc.processed_through_sequence if proc else 0
    baseline = repository.get_baseline(session=session, bridge_id=bridge.id)
    provenance = _baseline_provenance(session, baseline)
    speeds = _speed_range(provenance)
    top = repository.max_sequence(session=session, bridge_id=bridge.id)
    lost = repository.count_lost(session=session, bridge_id=bridge.id)
    waiting = None
    if top > processed:
        stored_next = repository.find_sequences(
            session=session, bridge_id=bridge.id, sequences=[processed + 1]
        )
        if not stored_next:
            waiting = processed + 1
    return BridgeOut(
        id=bridge.id,
        name=bridge.name,
        length_m=bridge.length_m,
        spans_m=list(bridge.spans_m),
        pier_positions_m=list(bridge.pier_positions_m),
        baseline_events=bridge.baseline_events,
        bridge_start_m=bridge.bridge_start_m,
        bridge_ends_method=ends_method(bridge),
        engine_config=dict(bridge.engine_config),
        events_stored=repository.count_events(session=session, bridge_id=bridge.id),
        processed_through_sequence=processed,
        events_processed=max(processed - lost, 0),
        max_sequence=top,
        lost_sequences=[
            {"sequence": r.sequence, "reason": r.reason}
            for r in repository.latest_lost(session=session, bridge_id=bridge.id, limit=LOST_LISTED)
        ],
        lost_count=lost,
        lost_ranges=[
            LostRange(first=first, last=last, reason=reason)
            for first, last, reason in repository.latest_lost_runs(
                session=session, bridge_id=bridge.id, limit=LOST_LISTED
            )
        ],
        waiting_for_sequence=waiting,
        baseline_speed_range_m_s=speeds,
        events_excluded=repository.count_excluded(session=session, bridge_id=bridge.id),
        excluded_recent=[
            ExcludedOut(sequence=r.sequence, speed_m_s=r.speed_m_s)
            for r in repository.latest_excluded(
                session=session, bridge_id=bridge.id, limit=EXCLUDED_LISTED
            )
        ],
        speed_warning=_speed_warning(session, bridge, processed, speeds),
        baseline_state="established" if baseline is not None else "collecting",
        bridge_ends=_ends(bridge, baseline, provenance),
        charts_that_cannot_alarm=_cannot_alarm(bridge, provenance),
        latest=[
            LatestIndicator(
                batch_size=p.batch_size,
                indicator=p.indicator,
                chart=p.chart,
                sequence=p.sequence,
                si=p.si,
                location_m=p.location_m,
                limit=p.limit,
            )
            for p in repository.latest_points(session=session, bridge_id=bridge.id)
        ],
        open_alarms=[
            alarm_document(a)  # type: ignore[misc]
            for a in repository.list_alarms(session=session, bridge_id=bridge.id, open_only=True)
        ],
        last_error=proc.last_error if proc else None,
    )


def _refuse_stranding(
    session: Session, bridge: Bridge, after_sequence: int, processed: int
) -> None:
    """Refuse (409, rolling the registration back) new settings under which the engine would
    refuse an event already stored that it has yet to process, or to process again:
    accepted events are never lost to a re-registration.

    ``after_sequence``: the events the engine keeps (``processed_through_sequence``, or 0 when
    the new settings make it rebuild from the first event, as a new ``bridge_start_m`` while
    the baseline is collecting does); ``processed``: ``processed_through_sequence``.
    Sequences already skipped as lost stay skipped.
    """
    needs = ingest.EngineNeeds.of(
        bridge, established=repository.baseline_end(session=session, bridge_id=bridge.id)
    )
    lost = set(
        repository.lost_sequence_numbers(session=session, bridge_id=bridge.id, after=after_sequence)
    )
    for row in repository.pending_event_metadata(
        session=session, bridge_id=bridge.id, after_sequence=after_sequence
    ):
        if int(row.sequence) in lost:
            continue
        refusal = ingest.stored_event_refusal(
            sequence=int(row.sequence),
            sample_rate_hz=float(row.sample_rate_hz),
            speed_m_s=float(row.speed_m_s),
            n_samples=int(row.n_samples),
            bridge=bridge,
            needs=needs,
        )
        if refusal is not None:
            field, why = refusal
            state = (
                "processed, and to be processed again from the first event with these settings"
                if row.sequence <= processed
                else "not processed yet"
            )
            raise ConflictError(
                f"bridge '{bridge.id}': with these settings the engine would refuse the stored "
                f"event '{row.event_id}' (sequence {row.sequence}, {state}): {field}: {why}; "
                "keep settings that suit the stored events, or register a new bridge id",
                errors=[{"field": "body", "message": f"stored event {row.sequence}: {field}"}],
            )


def _sample_rate_problem(body: BridgeIn, config: dict[str, Any], settings: Settings) -> None:
    """Refuse settings whose minimum sampling rate is above what the service accepts: no event
    could ever be accepted (422 naming ``f_max_hz``, or ``wavelet`` when only that was given)."""
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
    engine = EngineConfig(**kwargs)  # type: ignore[arg-type] # validated by engine_config_kwargs
    need_hz = minimum_sample_rate_hz(engine)
    if need_hz <= settings.max_sample_rate_hz:
        return
    field = "wavelet" if body.wavelet is not None and body.f_max_hz is None else "f_max_hz"
    message = (
        f"f_max_hz {engine.f_max_hz:g} Hz with the wavelet {engine.wavelet} needs records "
        f"sampled at {need_hz:.1f} Hz or more, above the service's max_sample_rate_hz "
        f"{settings.max_sample_rate_hz:g} Hz: no event could be accepted (a lower f_max_hz or a "
        "wider-band wavelet)"
    )
    raise InvalidContentError(
        f"engine settings refused: {message}", errors=[{"field": field, "message": message}]
    )


def _put_bridge(
    db: Database, bridge_id: str, body: BridgeIn, settings: Settings, *, create_only: bool = False
) -> tuple[BridgeOut, bool]:
    values: dict[str, Any] = {"baseline_events": body.baseline_events}
    for name in _ENGINE_FIELDS:
        value = getattr(body, name)
        if value is not None:
            values[name] = value
    # BridgeIn refuses an engine_options entry that has a top-level field of its own
    values.update(body.engine_options)
    try:
        config = engine_config_kwargs(values, geometry=body.geometry())
    except KeyError as exc:
        field = f"engine_options.{exc.args[0]}"
        raise InvalidContentError(
            f"unknown engine setting {exc.args[0]!r}",
            errors=[{"field": field, "message": "not an EngineConfig field"}],
        ) from None
    except (TypeError, ValueError) as exc:
        field = getattr(exc, "field", None) or "engine_options"
        if field in body.engine_options:
            field = f"engine_options.{field}"  # where the client put it
        raise InvalidContentError(
            f"engine settings refused: {exc}", errors=[{"field": field, "message": str(exc)}]
        ) from None
    _sample_rate_problem(body, config, settings)
    try:
        return _register(db, bridge_id, body, config, create_only=create_only)
    except IntegrityError:
        # a concurrent registration created the bridge first: this one is an update now (or,
        # create-only, a 412)
        return _register(db, bridge_id, body, config, create_only=create_only)


#: the engine setting a re-registration that leaves it out keeps as stored
OUT_OF_RANGE_KEY = "out_of_range_speeds"


def _same_engine(stored: dict[str, Any], given: dict[str, Any]) -> bool:
    """Whether two registrations' engine settings are the same once the defaults are filled
    in (a default spelled out changes nothing)."""

    def effective(values: dict[str, Any]) -> EngineConfig | None:
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        try:
            return EngineConfig(**kwargs)  # type: ignore[arg-type]
        except TypeError:  # a stored setting this release does not know
            return None

    if stored == given:
        return True
    before = effective(stored)
    return before is not None and before == effective(given)


def _register(
    db: Database, bridge_id: str, body: BridgeIn, config: dict[str, Any], *, create_only: bool
) -> tuple[BridgeOut, bool]:
    """Store a validated registration in one transaction (the checks against what is stored
    and processed included); ``create_only``: refuse (412) if the bridge exists."""
    with db.write() as session:
        # locked first (PostgreSQL; SQLite serialises writers anyway): no processing commit
        # may land between the checks below and this registration's commit
        proc = repository.get_processing(session=session, bridge_id=bridge_id, for_update=True)
        existing = repository.get_bridge(session=session, bridge_id=bridge_id)
        if create_only and existing is not None:
            raise PreconditionFailedError(
                f"bridge '{bridge_id}' is already registered and If-None-Match: * asks to "
                "create it only: nothing was changed (send the PUT without If-None-Match to "
                "update it)",
                errors=[{"field": "If-None-Match", "message": "the bridge exists"}],
            )
        changed = start_changed = False
        if existing is not None:
            # a new bridge_start_m (only while collecting) replays the processed events too
            start_changed = existing.bridge_start_m != body.bridge_start_m
            started = (proc.processed_through_sequence if proc else 0) > 0
            stored_policy = dict(existing.engine_config).get(OUT_OF_RANGE_KEY)
            if stored_policy is not None and OUT_OF_RANGE_KEY not in config:
                # left out: kept as stored (migration 0003 wrote "include" into the bridges
                # analysed before engine 1.2, whose clients re-register the body they had)
                config = {**config, OUT_OF_RANGE_KEY: stored_policy}
            same_but_start = (
                list(existing.spans_m) == list(body.spans_m)
                and list(existing.pier_positions_m) == list(body.pier_positions_m)
                and existing.length_m == body.bridge_length_m()
                and _same_engine(dict(existing.engine_config), config)
            )
            if _same_engine(dict(existing.engine_config), config):
                config = dict(existing.engine_config)  # e.g. defaults spelled out: kept as is
            changed = not same_but_start or start_changed
            # nothing derived depends on bridge_start_m before the baseline is complete, so it
            # may still change then (e.g. to resume processing halted by a start beyond the
            # records); everything else is fixed once processing has started
            collecting = repository.get_baseline(session=session, bridge_id=bridge_id) is None
            if started and changed and not (same_but_start and collecting):
                fixed = "bridge_start_m" if same_but_start else "body"
                raise ConflictError(
                    f"bridge '{bridge_id}' has processed events; its geometry and engine "
                    "settings can no longer change (bridge_start_m only while the baseline "
                    "is collecting; register a new bridge id)",
                    errors=[{"field": fixed, "message": "settings differ from the stored ones"}],
                )
        bridge, created = repository.put_bridge(
            session=session,
            bridge_id=bridge_id,
            name=body.name,
            length_m=body.bridge_length_m(),
            spans_m=list(body.spans_m),
            pier_positions_m=list(body.pier_positions_m),
            baseline_events=body.baseline_events,
            engine_config=config,
            bridge_start_m=body.bridge_start_m,
        )
        if changed and existing is not None:
            processed = proc.processed_through_sequence if proc is not None else 0
            _refuse_stranding(session, bridge, 0 if start_changed else processed, processed)
        if changed and proc is not None and proc.last_error is not None:
            proc.last_error = None  # a new registration: processing resumes
            proc.updated_at = repository.utcnow()
        doc = bridge_document(session, bridge)
    return doc, created


@router.put(
    "/{bridge_id}",
    response_model=BridgeOut,
    status_code=200,
    responses={
        201: {"model": BridgeOut, "description": "Created"},
        **_ERROR_RESPONSES,
        412: {
            "description": "If-None-Match: * and the bridge exists (nothing changed)",
            "content": {"application/problem+json": {}},
        },
    },
    summary="Create or update a bridge (admin)",
)
async def put_bridge(
    bridge_id: BridgeId,
    body: BridgeIn,
    request: Request,
    response: Response,
    _p: Annotated[Principal, Depends(require_admin)],
    _json: Annotated[None, Depends(json_body)],
) -> BridgeOut:
    """Register a bridge or update it (geometry and engine settings are fixed once processing
    has started); with ``If-None-Match: *`` only create it (412 if it exists)."""
    create_only = any(
        tag.strip() == "*" for tag in request.headers.get("if-none-match", "").split(",")
    )
    doc, created = await anyio.to_thread.run_sync(
        functools.partial(
            _put_bridge,
            _db(request),
            bridge_id,
            body,
            request.app.state.settings,
            create_only=create_only,
        )
    )
    response.status_code = 201 if created else 200
    request.app.state.scheduler.kick(bridge_id)
    return doc


def _list(db: Database) -> BridgeList:
    with db.read() as session:
        return BridgeList(
            bridges=[bridge_document(session, b) for b in repository.list_bridges(session=session)]
        )


@router.get("", response_model=BridgeList, summary="All bridges with their status (read)")
async def list_bridges(
    request: Request, _p: Annotated[Principal, Depends(require_read)]
) -> BridgeList:
    """Every bridge with counts, baseline state, bridge ends, latest S.I. and open alarms."""
    return await anyio.to_thread.run_sync(_list, _db(request))


def _get(db: Database, bridge_id: str) -> BridgeOut:
    with db.read() as session:
        bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
        if bridge is None:
            raise NotFoundError(f"unknown bridge '{bridge_id}'")
        return bridge_document(session, bridge)


@router.get(
    "/{bridge_id}",
    response_model=BridgeOut,
    responses=_ERROR_RESPONSES,
    summary="One bridge with its status (read)",
)
async def get_bridge(
    bridge_id: BridgeId, request: Request, _p: Annotated[Principal, Depends(require_read)]
) -> BridgeOut:
    """Counts stored and processed, baseline state, bridge ends, latest S.I., open alarms."""
    return await anyio.to_thread.run_sync(_get, _db(request), bridge_id)


def _without_duplicate_keys(
    item: WireEvent | ingest.Invalid, body: bytes
) -> WireEvent | ingest.Invalid:
    """``item``, parsed from ``body``, or a 400 if ``body`` holds a key twice (which value the
    parser kept would be a guess). Only a valid event is scanned: it has a dozen strings, so
    the scan costs about what parsing its samples does."""
    if isinstance(item, ingest.Invalid):
        return item
    path = duplicate_key(body)
    if path is None:
        return item
    return ingest.Invalid(
        duplicate_key_error(path),
        event_id=None if path == "event_id" else item.event_id,
        sequence=None if path == "sequence" else item.sequence,
    )


def _parse_event(body: bytes) -> WireEvent | ingest.Invalid:
    return _without_duplicate_keys(ingest.parse_event(body), body)


def _ingest_one(
    request: Request, bridge_id: str, item: WireEvent | ingest.Invalid
) -> ingest.Outcome:
    if isinstance(item, ingest.Invalid):
        return ingest.refused(item)  # refused before the bridge is looked up
    settings = request.app.state.settings
    [outcome] = ingest.store(_db(request), bridge_id=bridge_id, items=[item], settings=settings)
    return outcome


def _event_fields(
    bridge_id: str, *, sequence: int | None, event_id: str | None, status: int, reason: str
) -> dict[str, Any]:
    """The fields of an ingest log line about one event (sequence, event_id, reason if known)."""
    fields: dict[str, Any] = {"bridge_id": bridge_id}
    if sequence is not None:
        fields["sequence"] = sequence
    if event_id is not None:
        fields["event_id"] = event_id
    fields["status"] = status
    if reason:
        fields["reason"] = reason
    return fields


def _count_outcome(metrics: Metrics, outcome: ingest.Outcome) -> None:
    if outcome.error is None:
        metrics.event_accepted(duplicate=outcome.status == 200)
        return
    field = outcome.error.errors[0]["field"] if outcome.error.errors else None
    metrics.event_rejected(reason=outcome.reason or "other", field_path=field)


def _count_failure(metrics: Metrics, exc: Exception, *, n: int) -> None:
    """``n`` events refused by an exception raised while parsing or storing them."""
    if isinstance(exc, ServiceError):
        reason, field = ingest.rejection_reason(exc)
    elif database_unavailable(exc):
        # answered 503, retried by the client: not an event the service refused
        reason, field = "unavailable", None
    else:
        reason, field = "other", None
    metrics.event_rejected(reason=reason, field_path=field, n=n)


def _failure_status(exc: Exception) -> int:
    """The HTTP status an exception raised while ingesting is answered with (for the log)."""
    if isinstance(exc, ServiceError):
        return exc.status
    return 503 if database_unavailable(exc) else 500


@router.post(
    "/{bridge_id}/events",
    response_model=EventStored,
    status_code=201,
    responses={
        200: {"model": EventStored, "description": "Exact duplicate of a stored event"},
        **_ERROR_RESPONSES,
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": _EVENT_SCHEMA}},
        }
    },
    summary="Post one event (ingest)",
)
async def post_event(
    bridge_id: BridgeId,
    request: Request,
    response: Response,
    _p: Annotated[Principal, Depends(require_ingest)],
) -> EventStored:
    """Store one event in the ``scour-events/1`` shape: 201 stored, 200 exact duplicate."""
    require_media_type(request, JSON_TYPES)
    settings = request.app.state.settings
    body = await read_limited(request, limit_bytes=settings.max_event_bytes)
    metrics: Metrics = request.app.state.metrics
    # the body is read: from here on the event is counted here, not as a refused request
    request.state.ingest_counted = True
    item: WireEvent | ingest.Invalid | None = None
    try:
        item = await anyio.to_thread.run_sync(_parse_event, body)
        outcome = await anyio.to_thread.run_sync(_ingest_one, request, bridge_id, item)
    except Exception as exc:  # e.g. an unknown bridge (404)
        _count_failure(metrics, exc, n=1)
        logger.info(
            "event refused",
            extra=_event_fields(
                bridge_id,
                sequence=item.sequence if item is not None else None,
                event_id=item.event_id if item is not None else None,
                status=_failure_status(exc),
                reason=ingest.rejection_reason(exc)[0] if isinstance(exc, ServiceError) else "",
            ),
        )
        raise
    _count_outcome(metrics, outcome)
    logger.info(
        "event "
        + (
            "stored"
            if outcome.status == 201
            else "duplicate"
            if outcome.status == 200
            else "refused"
        ),
        extra=_event_fields(
            bridge_id,
            sequence=outcome.sequence,
            event_id=outcome.event_id,
            status=outcome.status,
            reason=outcome.reason,
        ),
    )
    if outcome.error is not None:
        raise outcome.error
    response.status_code = outcome.status
    response.headers["Location"] = f"/v1/bridges/{bridge_id}/events/{outcome.event_id}"
    if outcome.status == 201:
        request.app.state.scheduler.kick(bridge_id)
    return EventStored(
        bridge_id=bridge_id,
        event_id=str(outcome.event_id),
        sequence=int(outcome.sequence or 0),
        status="stored" if outcome.status == 201 else "duplicate",
        n_samples=outcome.n_samples,
        content_sha256=outcome.content_sha256,
    )


def _parse_bulk(request: Request, body: bytes, ndjson: bool) -> list[WireEvent | ingest.Invalid]:
    settings = request.app.state.settings
    items = ingest.parse_bulk(body, ndjson=ndjson, max_events=settings.max_bulk_events)
    if ndjson:
        # each line is a JSON text of its own, refused by itself (as a malformed line is)
        lines = [ln for ln in body.split(b"\n") if ln.strip()]  # as ingest.parse_bulk splits
        return [_without_duplicate_keys(i, ln) for i, ln in zip(items, lines, strict=True)]
    # one JSON text: a duplicate key anywhere refuses it whole (as malformed JSON does); when
    # no item is a valid event, every one is refused anyway
    if any(isinstance(i, WireEvent) for i in items):
        path = duplicate_key(body)
        if path is not None:
            raise duplicate_key_error(path)
    return items


def _store_bulk(
    request: Request, bridge_id: str, items: list[WireEvent | ingest.Invalid]
) -> list[ingest.Outcome]:
    settings = request.app.state.settings
    return ingest.store(_db(request), bridge_id=bridge_id, items=items, settings=settings)


def _bulk_result(
    items: list[WireEvent | ingest.Invalid], outcomes: list[ingest.Outcome]
) -> BulkResult:
    results = []
    for i, (item, o) in enumerate(zip(items, outcomes, strict=True)):
        # the identifiers the item carried valid, whatever became of it
        results.append(
            BulkItem(
                index=i,
                event_id=o.event_id if o.event_id is not None else item.event_id,
                sequence=o.sequence if o.sequence is not None else item.sequence,
                status=o.status,
                detail=o.error.detail if o.error else None,
                errors=o.error.errors if o.error and o.error.errors else None,
            )
        )
    return BulkResult(
        results=results,
        stored=sum(1 for o in outcomes if o.status == 201),
        duplicates=sum(1 for o in outcomes if o.status == 200),
        rejected=sum(1 for o in outcomes if o.status >= 300),
    )


@router.post(
    "/{bridge_id}/events:bulk",
    response_model=BulkResult,
    responses=_ERROR_RESPONSES,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"type": "array", "items": _EVENT_SCHEMA}},
                "application/x-ndjson": {"schema": {"type": "string"}},
            },
        }
    },
    summary="Post many events, JSON array or NDJSON (ingest)",
)
async def post_events_bulk(
    bridge_id: BridgeId,
    request: Request,
    _p: Annotated[Principal, Depends(require_ingest)],
) -> BulkResult:
    """Store up to ``max_bulk_events`` events; a per-event result (201/200/409/422)."""
    mt = require_media_type(request, JSON_TYPES + NDJSON_TYPES)
    settings = request.app.state.settings
    body = await read_limited(request, limit_bytes=settings.max_bulk_bytes)
    items = await anyio.to_thread.run_sync(_parse_bulk, request, body, mt in NDJSON_TYPES)
    metrics: Metrics = request.app.state.metrics
    # the events are read: from here on they are counted here, not as a refused request
    request.state.ingest_counted = True
    try:
        outcomes = await anyio.to_thread.run_sync(_store_bulk, request, bridge_id, items)
    except Exception as exc:
        _count_failure(metrics, exc, n=len(items))
        logger.info(
            "bulk refused",
            extra={
                "bridge_id": bridge_id,
                "events": len(items),
                "status": _failure_status(exc),
            },
        )
        raise
    for o in outcomes:
        _count_outcome(metrics, o)
    result = _bulk_result(items, outcomes)
    sequences = [o.sequence for o in outcomes if o.sequence is not None]
    logger.info(
        "bulk ingested",
        extra={
            "bridge_id": bridge_id,
            "events": len(items),
            "stored": result.stored,
            "duplicates": result.duplicates,
            "rejected": result.rejected,
            "first_sequence": min(sequences, default=None),
            "last_sequence": max(sequences, default=None),
        },
    )
    if result.stored:
        request.app.state.scheduler.kick(bridge_id)
    return result


def _indicator(
    db: Database,
    bridge_id: str,
    batch_size: int,
    indicator: str | None,
    chart: str | None,
    after: int,
    limit: int,
) -> IndicatorSeries:
    with db.read() as session:
        bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
        if bridge is None:
            raise NotFoundError(f"unknown bridge '{bridge_id}'")
        # batch_size: checked against the bridge's sizes by the route's dependency
        points = repository.indicator_series(
            session=session,
            bridge_id=bridge_id,
            batch_size=batch_size,
            indicator=indicator,
            chart=chart,
            after_sequence=after,
            limit=limit,
        )
        provenance = (
            repository.get_provenance(session=session, provenance_id=points[0].provenance_id)
            if points
            else None
        )
        return IndicatorSeries(
            bridge_id=bridge_id,
            batch_size=batch_size,
            points=[
                IndicatorSample(
                    sequence=p.sequence,
                    indicator=p.indicator,
                    chart=p.chart,
                    si=p.si,
                    location_m=p.location_m,
                    limit=p.limit,
                )
                for p in points
            ],
            next_after_sequence=points[-1].sequence if points else after,
            provenance=provenance,
        )


@router.get(
    "/{bridge_id}/indicator",
    response_model=IndicatorSeries,
    responses=_ERROR_RESPONSES,
    summary="The S.I. series of one batch size (read)",
)
async def get_indicator(
    bridge_id: BridgeId,
    request: Request,
    _p: Annotated[Principal, Depends(require_read)],
    batch_size: Annotated[int, Depends(computed_batch_size)],
    after_sequence: Annotated[int, Digits, Query(ge=0, le=2**31 - 1)] = 0,
    indicator: Annotated[str | None, Query(pattern=r"^(improved|paper)$")] = None,
    chart: Annotated[Chart | None, Query()] = None,
    limit: Annotated[int, Digits, Query(ge=1, le=100_000)] = 10_000,
) -> IndicatorSeries:
    """(sequence, S.I., location, limit) points after ``after_sequence``, for plots/clients;
    a page holds whole sequences only (``next_after_sequence``: its last), at most ``limit``
    points unless its one sequence alone has more."""
    return await anyio.to_thread.run_sync(
        _indicator, _db(request), bridge_id, batch_size, indicator, chart, after_sequence, limit
    )


def _baseline(db: Database, bridge_id: str) -> BaselineOut:
    with db.read() as session:
        bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
        if bridge is None:
            raise NotFoundError(f"unknown bridge '{bridge_id}'")
        b = repository.get_baseline(session=session, bridge_id=bridge_id)
        if b is None:
            return BaselineOut(
                bridge_id=bridge_id,
                state="collecting",
                baseline_events=bridge.baseline_events,
                sequence=None,
                bridge_ends=None,
                n_frequencies=None,
                n_positions=None,
                frequency_range_hz=None,
                position_range_m=None,
                limits=None,
                provenance=None,
            )
        f = np.frombuffer(b.frequencies_hz, "<f8")
        x = np.frombuffer(b.positions_m, "<f8")
        m = np.frombuffer(b.mean_moduli, "<f8")
        provenance = _baseline_provenance(session, b)
        return BaselineOut(
            bridge_id=bridge_id,
            state="established",
            baseline_events=bridge.baseline_events,
            sequence=b.sequence,
            bridge_ends=_ends(bridge, b, provenance),
            n_frequencies=b.n_frequencies,
            n_positions=b.n_positions,
            frequency_range_hz=[float(f.min()), float(f.max())] if f.size else None,
            position_range_m=[float(x.min()), float(x.max())] if x.size else None,
            mean_modulus={"min": float(m.min()), "mean": float(m.mean()), "max": float(m.max())}
            if m.size
            else None,
            limits=list(b.limits),
            provenance=provenance or None,
        )


@router.get(
    "/{bridge_id}/baseline",
    response_model=BaselineOut,
    responses=_ERROR_RESPONSES,
    summary="Bridge ends and the baseline summary (read)",
)
async def get_baseline(
    bridge_id: BridgeId, request: Request, _p: Annotated[Principal, Depends(require_read)]
) -> BaselineOut:
    """The estimated bridge ends and a summary of the baseline moduli matrix."""
    return await anyio.to_thread.run_sync(_baseline, _db(request), bridge_id)


def _score(db: Database, bridge_id: str, answer: AnswerKey) -> dict[str, Any]:
    from service.scoring import (
        AnswerError,
        check_answer,
        check_answer_covers_stored,
        check_answer_fits,
        check_answer_speed,
        coverage,
        score,
    )

    key = answer.model_dump()
    with db.read() as session:
        bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
        if bridge is None:
            raise NotFoundError(f"unknown bridge '{bridge_id}'")
        stored_through = repository.max_sequence(session=session, bridge_id=bridge_id)
        try:
            check_answer(key)
            check_answer_fits(
                key,
                length_m=bridge.length_m,
                pier_positions_m=bridge.pier_positions_m,
                baseline_events=bridge.baseline_events,
            )
            # the key must describe every stored event, also those not yet processed
            check_answer_covers_stored(key, stored_through=stored_through)
            # ... and the trains of this bridge's events: a key of the same bridge and length
            # but of another dataset is refused, not scored (as scourwatch analyze does)
            for row in repository.pending_event_metadata(
                session=session, bridge_id=bridge_id, after_sequence=0
            ):
                check_answer_speed(key, sequence=row.sequence, speed_m_s=row.speed_m_s)
        except AnswerError as exc:
            raise InvalidContentError(
                f"answer key refused: {exc}", errors=[{"field": exc.field, "message": str(exc)}]
            ) from None
        baseline = repository.get_baseline(session=session, bridge_id=bridge_id)
        alarms = [
            {
                "kind": "raised",
                "raised_at_sequence": a.raised_at_sequence,
                "batch_size": a.batch_size,
                "chart": a.chart,
                "location_m": a.location_m,
            }
            for a in repository.list_alarms(session=session, bridge_id=bridge_id)
        ]
        proc = repository.get_processing(session=session, bridge_id=bridge_id)
    result = score(
        alarms,
        answer.model_dump(exclude={"events"}),
        bridge_start_m_estimate=None if baseline is None else baseline.bridge_start_m,
    )
    result["alarms"] = len(alarms)
    through = proc.processed_through_sequence if proc else 0
    result["processed_through_sequence"] = through
    result.update(coverage(key, events_analysed=through))
    return result


@router.post(
    "/{bridge_id}/score",
    responses=_ERROR_RESPONSES,
    summary="Score the bridge's alarms against an answer key (read)",
)
async def score_bridge(
    bridge_id: BridgeId,
    answer: AnswerKey,
    request: Request,
    _p: Annotated[Principal, Depends(require_read)],
    _json: Annotated[None, Depends(json_body)],
) -> dict[str, Any]:
    """``scourwatch analyze --answer-dir`` semantics (``service.scoring.score``) over the
    alarms this service raised: detected, delay, location error, false alarms, bridge-start
    error, and ``complete`` (false while processing has not reached the key's last event:
    the score is provisional). The body is the simulator's ``answer.json``, checked with
    strict JSON types and against itself and this bridge (422 naming the field: another
    bridge's length or pier, or events beyond the key's)."""
    return await anyio.to_thread.run_sync(_score, _db(request), bridge_id, answer)
