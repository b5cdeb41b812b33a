"""Ingestion: parse, validate against the bridge, store. Blocking code (run in a thread).

Accepting an event means it is committed. Samples are stored as little-endian float32 bytes;
the SHA-256 of the canonical received content (the float64 values as received) decides between
an exact duplicate (200) and a conflicting re-use of an ``event_id`` (409).
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pydantic_core
from pydantic import ValidationError
from sqlalchemy.exc import IntegrityError

from service.config import Settings
from service.dataset import accel_limit_message, limit_problems
from service.detection.bridge_ends import MIN_OUTSIDE_M
from service.detection.pipeline import (
    MAX_ABS_ACCEL_M_S2,
    MAX_RECORD_POINTS,
    BridgeGeometry,
    EngineConfig,
    baseline_coverage_m,
    maximum_record_length_m,
    minimum_record_length_m,
    minimum_sample_rate_hz,
    validate_config,
    validate_resources,
)
from service.detection.positioning import record_length_m
from service.errors import (
    BadRequestError,
    ConflictError,
    InvalidContentError,
    NotFoundError,
    PayloadTooLargeError,
    ServiceError,
    pydantic_errors,
)
from service.processing import bridge_geometry, engine_inputs
from service.schemas import WireEvent
from storage import repository
from storage.db import Database
from storage.models import Bridge


@dataclass(frozen=True)
class EngineNeeds:
    """What the bridge's detection engine requires of every record (from the engine itself).

    ``config`` and the minimums are ``None`` when the bridge's stored settings are ones the
    engine refuses (a row of an older release): its processing halts with that reason in
    ``last_error``, and events are checked against the bridge alone until it is registered
    again.
    """

    geometry: BridgeGeometry
    config: EngineConfig | None
    #: the lowest sampling rate the engine accepts [Hz]
    min_sample_rate_hz: float | None
    #: once the baseline is established: the sequence it was formed at and the bridge end
    #: [m from the recording start] every later record must reach (the engine refuses a
    #: shorter one), else None
    established: tuple[int, float] | None = None

    @classmethod
    def of(cls, bridge: Bridge, *, established: tuple[int, float] | None = None) -> EngineNeeds:
        """The needs of ``bridge``'s engine (``established``: see
        :func:`storage.repository.baseline_end`)."""
        try:
            geometry, config = engine_inputs(bridge)
            validate_config(config)
            validate_resources(geometry, config)
        except (TypeError, ValueError):
            return cls(
                geometry=bridge_geometry(bridge),
                config=None,
                min_sample_rate_hz=None,
                established=established,
            )
        return cls(
            geometry=geometry,
            config=config,
            min_sample_rate_hz=minimum_sample_rate_hz(config),
            established=established,
        )


def _round_up(value: float, step: float) -> float:
    """``value`` rounded up to a multiple of ``step`` (for messages: never below the need)."""
    return math.ceil(value / step) * step


@dataclass(frozen=True)
class Prepared:
    """A validated event, ready to store."""

    event: WireEvent
    accel_f32: bytes
    content_sha256: str


@dataclass(frozen=True)
class Outcome:
    """What storing one event did: 201 stored, 200 duplicate, or an error."""

    status: int
    event_id: str | None
    sequence: int | None
    n_samples: int = 0
    content_sha256: str = ""
    error: ServiceError | None = None
    #: why it was refused (``service.metrics.EVENT_REJECTION_REASONS``), else ""
    reason: str = ""


def _conflict(
    event_id: str, sequence: int, message: str, *, field: str, detail: str, reason: str
) -> Outcome:
    """A 409 outcome naming the conflicting field."""
    return Outcome(
        409,
        event_id,
        sequence,
        error=ConflictError(message, errors=[{"field": field, "message": detail}]),
        reason=reason,
    )


def _too_far(event: WireEvent, *, highest: int, limit: int) -> Outcome:
    """A 422 outcome for a sequence implausibly far past the bridge's highest stored one: the
    sequences between would all be declared lost (e.g. a recorder posting a timestamp)."""
    after = f"the highest stored sequence {highest}" if highest else "0 (no event is stored)"
    message = (
        f"sequence {event.sequence} is {event.sequence - highest} past {after}; at most "
        f"{limit} are accepted (max_sequence_gap): the sequences between would all be "
        "declared lost"
    )
    error = InvalidContentError(
        f"invalid event: sequence: {message}", errors=[{"field": "sequence", "message": message}]
    )
    return Outcome(422, event.event_id, event.sequence, error=error, reason="invalid")


def rejection_reason(error: ServiceError) -> tuple[str, str | None]:
    """The metrics ``reason`` of a refused event and its first offending field (or None)."""
    field = error.errors[0]["field"] if error.errors else None
    if isinstance(error, BadRequestError):
        return "malformed", field
    if isinstance(error, InvalidContentError):
        return "invalid", field
    if isinstance(error, NotFoundError):
        return "unknown_bridge", None
    return "other", field


def refused(item: Invalid) -> Outcome:
    """The outcome of an event refused before it was stored."""
    return Outcome(
        item.error.status,
        item.event_id,
        item.sequence,
        error=item.error,
        reason=rejection_reason(item.error)[0],
    )


def canonical_sha256(event: WireEvent, accel_f64: np.ndarray) -> str:
    """SHA-256 of the canonical content: the fields and the float64 samples as received."""
    h = hashlib.sha256()
    h.update(b"scour-events/1\x00")
    h.update(event.event_id.encode() + b"\x00")
    h.update(str(event.sequence).encode() + b"\x00")
    h.update(event.recorded_at.encode() + b"\x00")
    h.update(struct.pack("<dd", event.sample_rate_hz, event.speed_m_s))
    h.update(np.ascontiguousarray(accel_f64, dtype="<f8").tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class Invalid:
    """An event refused before it reached the bridge, with the ``event_id`` and ``sequence`` it
    carried when they are valid by themselves (else None), for its result and log line."""

    error: ServiceError
    event_id: str | None = None
    sequence: int | None = None


def _identifiers(raw: Any, exc: ValidationError) -> tuple[str | None, int | None]:
    """The ``event_id`` and ``sequence`` of a refused event's decoded JSON, each when present
    and valid (the wire schema found nothing wrong with it), else None."""
    if not isinstance(raw, dict):
        return None, None
    bad = {str(e["loc"][0]) for e in exc.errors(include_input=False) if e["loc"]}
    event_id, sequence = raw.get("event_id"), raw.get("sequence")
    return (
        event_id if "event_id" not in bad and isinstance(event_id, str) else None,
        sequence if "sequence" not in bad and type(sequence) is int else None,
    )


def parse_event(body: bytes) -> WireEvent | Invalid:
    """Parse one event body (strict JSON types, finite numbers, no unknown fields)."""
    try:
        return WireEvent.model_validate_json(body)
    except ValidationError as exc:
        error = _as_service_error(exc)
        try:
            raw = pydantic_core.from_json(body)
        except ValueError:
            return Invalid(error)  # not JSON: nothing to report
        return Invalid(error, *_identifiers(raw, exc))


def _validate_item(item: Any) -> WireEvent | Invalid:
    """One element of a bulk JSON array (already decoded)."""
    try:
        return WireEvent.model_validate(item, strict=True)
    except ValidationError as exc:
        return Invalid(_as_service_error(exc), *_identifiers(item, exc))


def _as_service_error(exc: ValidationError) -> ServiceError:
    errs: list[Any] = list(exc.errors(include_input=False))
    if any(e["type"] == "json_invalid" for e in errs):
        return BadRequestError(
            "the body is not valid JSON", errors=[{"field": "body", "message": "malformed JSON"}]
        )
    if any(e["type"] == "model_type" and not e["loc"] for e in errs):
        return InvalidContentError(
            "an event must be a JSON object",
            errors=[{"field": "body", "message": "expected a JSON object"}],
        )
    # one error per field is plenty (a bad sample array would list every element)
    seen: set[str] = set()
    items = []
    for item in pydantic_errors(errs):
        key = item["field"].split("[", 1)[0]
        if key in seen:
            continue
        seen.add(key)
        items.append(item)
    fields = ", ".join(i["field"] for i in items)
    return InvalidContentError(f"invalid event: {fields}", errors=items)


def parse_bulk(body: bytes, *, ndjson: bool, max_events: int) -> list[WireEvent | Invalid]:
    """Split a bulk body into events (or the error of each bad one, with its identifiers)."""
    items: list[Any]
    if ndjson:
        lines = [ln for ln in body.split(b"\n") if ln.strip()]
        if len(lines) > max_events:
            raise PayloadTooLargeError(
                f"{len(lines)} events in one bulk request; at most {max_events} are accepted"
            )
        return [parse_event(line) for line in lines]
    try:
        items = pydantic_core.from_json(body)
    except ValueError:
        raise BadRequestError(
            "the body is not valid JSON", errors=[{"field": "body", "message": "malformed JSON"}]
        ) from None
    if not isinstance(items, list):
        raise InvalidContentError(
            "a bulk body is a JSON array of events (or NDJSON, one event per line)",
            errors=[{"field": "body", "message": "expected a JSON array"}],
        )
    if len(items) > max_events:
        raise PayloadTooLargeError(
            f"{len(items)} events in one bulk request; at most {max_events} are accepted"
        )
    return [_validate_item(item) for item in items]


def _rate_too_low(fs: float, needs: EngineNeeds) -> str | None:
    """Why ``fs`` [Hz] is below what the bridge's engine accepts, or None."""
    if needs.min_sample_rate_hz is None or fs >= needs.min_sample_rate_hz:
        return None
    assert needs.config is not None
    return (
        f"{fs:g} Hz is too low for this bridge's engine settings (f_max_hz "
        f"{needs.config.f_max_hz:g} Hz, wavelet {needs.config.wavelet}): it needs at "
        f"least {_round_up(needs.min_sample_rate_hz, 0.1):.1f} Hz"
    )


def _count_text(count: float | None) -> str:
    """A least sample count for a message; None or beyond any record (an absurd speed): so."""
    if count is None or not math.isfinite(count) or count >= _COUNT_BEYOND:
        return "more samples than any record holds"
    return f"{math.ceil(count)} samples"


#: sample counts from here on are stated as beyond any record (2**53: float steps exceed 1)
_COUNT_BEYOND = 2**53


def _least_count(ok: Callable[[int], bool], *, above: int, estimate: float) -> int | None:
    """The least count k > ``above`` with ``ok(k)`` (``ok`` false at ``above``, monotone), from
    an ``estimate`` that float rounding may put a few counts off: steps that double away from
    it, then bisection, so a count of 10**20 costs some 70 calls, not an endless walk by ones
    (counts above 2**53 no longer change a float by one). None beyond :data:`_COUNT_BEYOND`."""
    if not math.isfinite(estimate) or estimate >= _COUNT_BEYOND:
        return None
    lo, hi = above, max(above + 1, math.ceil(estimate))
    step = 1
    while not ok(hi):
        lo, hi = hi, hi + step
        step *= 2
        if hi >= _COUNT_BEYOND:
            return None
    while hi - lo > 1:  # ok(hi), not ok(lo)
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi


def _too_short(
    n: int, *, fs: float, v: float, sequence: int, bridge: Bridge, needs: EngineNeeds
) -> str | None:
    """Why a record of ``n`` samples at ``fs`` [Hz] and ``v`` [m/s] is too short for the
    bridge's engine, or None."""
    known_end = needs.established
    given = needs.geometry.bridge_start_m
    if known_end is None and given is not None and needs.config is not None:
        # a given start: the bridge end is known from the registration, and every record
        # after the baseline's must reach it (those of the baseline: below)
        known_end = (needs.config.baseline_events, given + needs.geometry.total_length_m)
    if known_end is not None and sequence > known_end[0]:
        # after the baseline the engine maps every record onto the established bridge: it
        # refuses one that stops short of the bridge end (Engine._validate, the same test)
        end_m = known_end[1]
        if record_length_m(n_samples=n, sample_rate_hz=fs, speed_m_s=v) >= end_m:
            return None

        def reaches(k: int) -> bool:
            return record_length_m(n_samples=k, sample_rate_hz=fs, speed_m_s=v) >= end_m

        needed = _least_count(reaches, above=n, estimate=end_m / v * fs + 1)
        covered_m = record_length_m(n_samples=n, sample_rate_hz=fs, speed_m_s=v)
        why = (
            f"its baseline was established at sequence {needs.established[0]}"
            if needs.established is not None
            else f"bridge_start_m {given:g} m as registered"
        )
        return (
            f"{n} samples at {fs:g} Hz and {v:g} m/s cover {covered_m:.2f} m; the bridge ends "
            f"{end_m:.2f} m from the recording start ({why}): at least {_count_text(needed)}"
        )
    if needs.config is None:  # settings the engine refuses: the bridge's length at least
        least = bridge.length_m / v * fs
        if n >= least:
            return None
        return (
            f"{n} samples ({n / fs:.3g} s) are shorter than the bridge ({bridge.length_m:g} m) "
            f"at {v:g} m/s: need at least {_count_text(least)}"
        )
    config = needs.config
    least_m = minimum_record_length_m(needs.geometry, config, speed_m_s=v)

    def covers(k: int) -> bool:
        cover = baseline_coverage_m(n_samples=k, sample_rate_hz=fs, speed_m_s=v, config=config)
        return cover >= least_m

    if covers(n):
        return None
    # the coverage is the record's length (n - 1) / fs · v rounded down to record_step_m: start
    # just below the count that reaches the next grid point past least_m (rounding aside)
    step = config.record_step_m
    needed = _least_count(covers, above=n, estimate=math.ceil(least_m / step) * step / v * fs - 1)
    covered_m = baseline_coverage_m(n_samples=n, sample_rate_hz=fs, speed_m_s=v, config=config)
    why = (
        f"the bridge given at {needs.geometry.bridge_start_m:g} m and "
        f"{needs.geometry.total_length_m:g} m long, as registered"
        if needs.geometry.bridge_start_m is not None
        else f"the bridge's {needs.geometry.total_length_m:g} m, {MIN_OUTSIDE_M:g} m on either "
        "side to estimate its ends and the wavelet's edge zone at either record end"
    )
    return (
        f"{n} samples at {fs:g} Hz and {v:g} m/s cover {covered_m:.2f} m; the engine needs "
        f"{least_m:.2f} m ({why}): at least {_count_text(needed)}"
    )


def _too_long(n: int, *, fs: float, v: float, needs: EngineNeeds) -> str | None:
    """Why a record of ``n`` samples at ``fs`` [Hz] and ``v`` [m/s] covers more track than the
    bridge's engine takes (``Engine._validate``, the same test), or None."""
    if needs.config is None:
        return None
    covered_m = baseline_coverage_m(
        n_samples=n, sample_rate_hz=fs, speed_m_s=v, config=needs.config
    )
    most_m = maximum_record_length_m(needs.config)
    if covered_m <= most_m:
        return None
    return (
        f"{n} samples at {fs:g} Hz and {v:g} m/s cover {covered_m:.7g} m of track; the engine "
        f"takes records of at most {most_m:.7g} m ({MAX_RECORD_POINTS} points of its "
        f"record_step_m {needs.config.record_step_m:g} m): record less of the approach and exit"
    )


def stored_event_refusal(
    *,
    sequence: int,
    sample_rate_hz: float,
    speed_m_s: float,
    n_samples: int,
    bridge: Bridge,
    needs: EngineNeeds,
) -> tuple[str, str] | None:
    """``(field, why)`` when the engine of ``bridge`` (as registered now) would refuse a stored
    event with this metadata, else None: the checks of :func:`prepare` that depend on the
    registration (a re-registration must not strand events already accepted)."""
    low = _rate_too_low(sample_rate_hz, needs)
    if low is not None:
        return "sample_rate_hz", low
    short = _too_short(
        n_samples, fs=sample_rate_hz, v=speed_m_s, sequence=sequence, bridge=bridge, needs=needs
    )
    if short is not None:
        return "accel_m_s2", short
    long = _too_long(n_samples, fs=sample_rate_hz, v=speed_m_s, needs=needs)
    if long is not None:
        return "accel_m_s2", long
    return None


def prepare(
    event: WireEvent, *, bridge: Bridge, settings: Settings, needs: EngineNeeds | None = None
) -> Prepared:
    """Check an event against the bridge, its engine's needs and the limits; compute the
    stored form (``needs``: ``EngineNeeds.of(bridge)``, computed once per request)."""
    needs = EngineNeeds.of(bridge) if needs is None else needs
    errors: list[dict[str, str]] = []
    fs = event.sample_rate_hz
    low = _rate_too_low(fs, needs)
    if low is not None:
        errors.append({"field": "sample_rate_hz", "message": low})
    n = len(event.accel_m_s2)
    errors += [
        {"field": field, "message": message}
        for field, message in limit_problems(
            sample_rate_hz=fs,
            speed_m_s=event.speed_m_s,
            n_samples=n,
            max_sample_rate_hz=settings.max_sample_rate_hz,
            min_speed_m_s=settings.min_speed_m_s,
            max_speed_m_s=settings.max_speed_m_s,
            max_samples=settings.max_samples,
        )
    ]
    if not errors:
        short = _too_short(
            n,
            fs=event.sample_rate_hz,
            v=event.speed_m_s,
            sequence=event.sequence,
            bridge=bridge,
            needs=needs,
        )
        if short is not None:
            errors.append({"field": "accel_m_s2", "message": short})
    if not errors:
        long = _too_long(n, fs=event.sample_rate_hz, v=event.speed_m_s, needs=needs)
        if long is not None:
            errors.append({"field": "accel_m_s2", "message": long})
    accel = np.asarray(event.accel_m_s2, dtype=np.float64)
    if not errors:
        big = np.flatnonzero(np.abs(accel) > MAX_ABS_ACCEL_M_S2)
        if big.size:
            i = int(big[0])
            errors.append(
                {"field": f"accel_m_s2[{i}]", "message": accel_limit_message(float(accel[i]))}
            )
    if errors:
        fields = ", ".join(e["field"] for e in errors)
        raise InvalidContentError(f"invalid event: {fields}", errors=errors)
    return Prepared(
        event=event,
        accel_f32=accel.astype("<f4").tobytes(),
        content_sha256=canonical_sha256(event, accel),
    )


def store(
    db: Database, *, bridge_id: str, items: list[WireEvent | Invalid], settings: Settings
) -> list[Outcome]:
    """Validate and store events in one transaction; one outcome per item, in order."""
    for attempt in range(5):
        try:
            return _store_once(db, bridge_id=bridge_id, items=items, settings=settings)
        except IntegrityError:
            # a concurrent writer stored one of these first: classify again
            if attempt == 4:
                raise
    raise AssertionError("unreachable")


def _store_once(
    db: Database, *, bridge_id: str, items: list[WireEvent | Invalid], settings: Settings
) -> list[Outcome]:
    with db.write() as session:
        # not beside a processing commit (PostgreSQL; SQLite serialises writers anyway): a
        # sequence is either declared lost before this reads the lost ones (409) or stored
        # before the processor checks the gap for stored events (then processed). Nor beside
        # a registration, which holds this row FOR UPDATE: the bridge is read only once the
        # lock is held, so the events are checked against the registration that is committed
        # then (read before it, under READ COMMITTED, a registration committed meanwhile had
        # been missed: events it refuses were answered 201 and then skipped as lost)
        repository.get_processing(session=session, bridge_id=bridge_id, key_share=True)
        bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
        if bridge is None:
            raise NotFoundError(f"unknown bridge '{bridge_id}' (PUT /v1/bridges/{bridge_id})")
        # each item with the event it decoded to (None: it did not), checked against the
        # bridge as it is now; a check that depends on that state (the record's length once
        # the baseline is established) may refuse what was accepted before, so a stored
        # event, a taken or a lost sequence is answered as such first, refused or not: a
        # retry of a stored event stays a 200 duplicate (docs/api.md)
        checked: list[tuple[WireEvent | None, Prepared | Invalid]] = []
        needs = EngineNeeds.of(
            bridge, established=repository.baseline_end(session=session, bridge_id=bridge_id)
        )
        for item in items:
            if isinstance(item, Invalid):
                checked.append((None, item))
                continue
            try:
                checked.append((item, prepare(item, bridge=bridge, settings=settings, needs=needs)))
            except ServiceError as exc:
                checked.append((item, Invalid(exc, item.event_id, item.sequence)))
        decoded = [ev for ev, _ in checked if ev is not None]
        # by sequence first, then by event_id: an event committed by a concurrent request
        # between the two reads (PostgreSQL reads what is committed at each statement) is
        # then found by its event_id, which is checked first (an exact duplicate: 200), not
        # seen only as a taken sequence (it was a 409 naming the same event)
        by_seq = repository.find_sequences(
            session=session, bridge_id=bridge_id, sequences=[ev.sequence for ev in decoded]
        )
        by_id = repository.find_events_by_event_ids(
            session=session, bridge_id=bridge_id, event_ids=[ev.event_id for ev in decoded]
        )
        lost = repository.lost_among(
            session=session, bridge_id=bridge_id, sequences=[ev.sequence for ev in decoded]
        )
        # the highest sequence stored, including what this request stored before
        highest = repository.max_sequence(session=session, bridge_id=bridge_id)
        outcomes: list[Outcome] = []
        for ev, p in checked:
            if ev is None:
                assert isinstance(p, Invalid)
                outcomes.append(refused(p))
                continue
            n = len(ev.accel_m_s2)
            if ev.event_id in by_id:
                seq, sha = by_id[ev.event_id]
                content_sha256 = (
                    p.content_sha256
                    if isinstance(p, Prepared)
                    else canonical_sha256(ev, np.asarray(ev.accel_m_s2, dtype=np.float64))
                )
                if sha == content_sha256 and seq == ev.sequence:
                    outcomes.append(Outcome(200, ev.event_id, ev.sequence, n, sha))
                else:
                    outcomes.append(
                        _conflict(
                            ev.event_id,
                            ev.sequence,
                            f"event_id '{ev.event_id}' is already stored with different content",
                            field="event_id",
                            detail="stored differently",
                            reason="event_id_conflict",
                        )
                    )
                continue
            if ev.sequence in by_seq:
                outcomes.append(
                    _conflict(
                        ev.event_id,
                        ev.sequence,
                        f"sequence {ev.sequence} already holds event '{by_seq[ev.sequence]}'",
                        field="sequence",
                        detail="repeated sequence",
                        reason="sequence_taken",
                    )
                )
                continue
            if ev.sequence in lost:
                outcomes.append(
                    _conflict(
                        ev.event_id,
                        ev.sequence,
                        f"sequence {ev.sequence} was declared lost (gap timeout) and skipped; "
                        "it can no longer be accepted",
                        field="sequence",
                        detail="declared lost",
                        reason="sequence_lost",
                    )
                )
                continue
            if isinstance(p, Invalid):
                outcomes.append(refused(p))
                continue
            if ev.sequence > highest + settings.max_sequence_gap:
                outcomes.append(_too_far(ev, highest=highest, limit=settings.max_sequence_gap))
                continue
            repository.add_event(
                session=session,
                bridge_id=bridge_id,
                event_id=ev.event_id,
                sequence=ev.sequence,
                recorded_at=ev.recorded_at,
                sample_rate_hz=ev.sample_rate_hz,
                speed_m_s=ev.speed_m_s,
                accel_f32=p.accel_f32,
                content_sha256=p.content_sha256,
            )
            by_id[ev.event_id] = (ev.sequence, p.content_sha256)
            by_seq[ev.sequence] = ev.event_id
            highest = max(highest, ev.sequence)
            outcomes.append(Outcome(201, ev.event_id, ev.sequence, n, p.content_sha256))
        session.flush()
    return outcomes
