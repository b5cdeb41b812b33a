"""The imperative shell around the detection engine: load from storage, run, persist.

Processing runs per bridge in ``sequence`` order, each event exactly once:

* The guarantee lives in the database. The outputs of processed events (S.I. points, the
  baseline, alarm changes, lost sequences, a checkpoint now and then) and the bridge's
  ``processed_through_sequence`` are written in **one** transaction that first locks the
  bridge's processing row (``SELECT … FOR UPDATE`` on PostgreSQL, ``BEGIN IMMEDIATE`` on SQLite)
  and checks that ``processed_through_sequence`` is still what the computation started from
  (and, for a gap that timed out, that none of its sequences has been stored since: ingest
  takes the same row lock, ``FOR KEY SHARE``, before it checks for lost sequences). A worker
  that lost the race discards its work.
* A lease on the processing row keeps other workers/hosts from doing the same work twice; it is
  an optimisation only (it expires, and nothing depends on it for correctness). A pass renews
  it while it computes (:class:`_LeaseKeeper`), not only when it commits. A worker on
  the same host takes the lease of a process that no longer runs at once
  (:mod:`service.process_identity`), so a restart after a crash does not wait for the expiry.
* The in-memory :class:`Engine` is a cache, valid only while its ``next_sequence`` is
  ``processed_through_sequence + 1`` of the database and the bridge's settings are the ones it
  was built with; otherwise it is rebuilt from the newest stored checkpoint
  (``Engine.restore``) and the stored events after it (from 1 if there is none).
* The engine always sees exactly what is stored: the float32 samples widened to float64.
* A gap times out as a whole: when the first event received beyond it has waited the gap
  timeout, every missing sequence below the next stored one is declared lost in one
  transaction (one bulk insert, O(gap)).
* A sequence declared lost (gap timeout) or refused by the engine is skipped: the engine sees
  the remaining events renumbered without gaps (engine sequence = wire sequence minus the
  skipped sequences before it), and its results are mapped back to wire sequences. Without
  gaps the two numberings coincide, which is what ``scourwatch analyze`` sees.
* A registered ``bridge_start_m`` that the baseline records do not cover is refused by the
  engine at the event that completes the baseline. That is the registration's fault, not the
  event's: nothing of the failing pass's engine state is kept, the events before it are
  committed, the reason goes into the processing row's ``last_error`` and the bridge's
  processing halts there (the events stay stored and unprocessed) until the bridge is
  registered with another ``bridge_start_m``.
* Processing halts the same way (``last_error``, nothing blamed on an event) when the
  baseline's events cannot form a baseline (:class:`BaselineError`), when the engine cannot be
  built from the bridge's stored settings or checkpoint, or fails on an event with
  anything but a :class:`DetectionInputError` (an engine fault): retrying cannot help, so the
  bridge waits for a new registration instead of failing on every pass.
* The engine's CPU work runs in the calling (worker) thread, never on the event loop.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import json
import logging
import threading
import time
import uuid
from bisect import bisect_right
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from service.detection.errors import BaselineError, DetectionInputError, DetectionStateError
from service.detection.pipeline import (
    AlarmChange,
    BridgeGeometry,
    Engine,
    EngineConfig,
    EventInput,
    EventResult,
    OpenAlarm,
    engine_provenance,
    validate_config,
    validate_resources,
)
from service.process_identity import lease_owner, owner_is_gone
from service.schemas import MAX_SEQUENCE
from storage import repository
from storage.db import Database
from storage.models import Alarm, Baseline, Bridge, Event

_log = logging.getLogger("scourwatch.processing")


def samples_from_bytes(data: bytes) -> NDArray[np.float64]:
    """Stored little-endian float32 samples -> float64 (what the engine processes). [m/s²]"""
    return np.frombuffer(data, dtype="<f4").astype(np.float64)


def bridge_geometry(bridge: Bridge) -> BridgeGeometry:
    """The geometry of a stored bridge, as the engine takes it."""
    return BridgeGeometry(
        spans_m=tuple(float(s) for s in bridge.spans_m),
        pier_positions_m=tuple(float(p) for p in bridge.pier_positions_m),
        length_m=float(bridge.length_m),
        bridge_start_m=None if bridge.bridge_start_m is None else float(bridge.bridge_start_m),
    )


def engine_inputs(bridge: Bridge) -> tuple[BridgeGeometry, EngineConfig]:
    """The geometry and engine configuration of a stored bridge."""
    geometry = bridge_geometry(bridge)
    kwargs = {
        k: tuple(v) if isinstance(v, list) else v for k, v in dict(bridge.engine_config).items()
    }
    return geometry, EngineConfig(**kwargs)  # type: ignore[arg-type]


def engine_config_kwargs(values: dict[str, Any], *, geometry: BridgeGeometry) -> dict[str, Any]:
    """Validate engine settings for a bridge of ``geometry`` by building an ``EngineConfig``
    (``validate_config``, then ``validate_resources``); JSON-ready kwargs back.

    Raises
    ------
    KeyError
        For an unknown field (its name).
    ValueError
        Naming the field, for a value the engine refuses.
    """
    names = {f.name for f in dataclasses.fields(EngineConfig)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise KeyError(unknown[0])
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    config = EngineConfig(**kwargs)  # type: ignore[arg-type]
    validate_config(config)  # DetectionInputError (a ValueError) names the field
    validate_resources(geometry, config)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in kwargs.items()}


def _config_key(bridge: Bridge) -> str:
    blob = json.dumps(
        [
            bridge.spans_m,
            bridge.pier_positions_m,
            bridge.length_m,
            bridge.engine_config,
            bridge.bridge_start_m,
        ],
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def fingerprint(*, bridge_id: str, batch_size: int, indicator: str, chart: str) -> str:
    """Alertmanager-style fingerprint (16 hex digits) of an alarm's labels."""
    labels = f"batch_size={batch_size},bridge={bridge_id},chart={chart},indicator={indicator}"
    return hashlib.sha256(labels.encode()).hexdigest()[:16]


def _iso(value: dt.datetime | None) -> str | None:
    if value is None:
        return None
    return repository.as_utc(value).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def alarm_document(alarm: Alarm, *, provenance: dict[str, Any] | None = None) -> dict[str, Any]:
    """The public JSON shape of an alarm (also the feed's snapshot)."""
    doc: dict[str, Any] = {
        "id": int(alarm.id),
        "fingerprint": alarm.fingerprint,
        "labels": {
            "alertname": "ScourIndicatorOutOfControl",
            "bridge": alarm.bridge_id,
            "batch_size": str(alarm.batch_size),
            "indicator": alarm.indicator,
            "chart": alarm.chart,
        },
        "annotations": dict(alarm.annotations),
        "starts_at": alarm.starts_at,
        "ends_at": _iso(alarm.ends_at),
        "status": alarm.status,
        "engine_state": alarm.engine_state,
        "raised_at_sequence": alarm.raised_at_sequence,
        "cleared_at_sequence": alarm.cleared_at_sequence,
        "location_m": alarm.location_m,
        "nearest_pier_m": alarm.nearest_pier_m,
        "si": alarm.si,
        "limit": alarm.limit,
        "acknowledged_by": alarm.acknowledged_by,
        "resolved_by": alarm.resolved_by,
    }
    if provenance is not None:
        doc["provenance"] = provenance
    return doc


@dataclass
class _Cached:
    engine: Engine
    config_key: str


@dataclass
class _Outcome:
    sequence: int
    event: Event | None  # None: lost (gap timeout) or refused
    result: EventResult | None
    lost_reason: str | None


@dataclass(frozen=True)
class AlarmNote:
    """One alarm change written by a processing transaction (for metrics and logs)."""

    kind: str
    alarm_id: int
    sequence: int
    batch_size: int
    indicator: str
    chart: str
    location_m: float
    nearest_pier_m: float | None

    @classmethod
    def of(cls, kind: str, alarm: Alarm, sequence: int) -> AlarmNote:
        """The note of a change of kind ``kind`` at event ``sequence`` to the stored ``alarm``
        (as it is after the change)."""
        return cls(
            kind=kind,
            alarm_id=int(alarm.id),
            sequence=int(sequence),
            batch_size=int(alarm.batch_size),
            indicator=str(alarm.indicator),
            chart=str(alarm.chart),
            location_m=float(alarm.location_m),
            nearest_pier_m=alarm.nearest_pier_m,
        )


@dataclass(frozen=True)
class ChunkReport:
    """What one committed processing transaction did (passed to ``on_processed``)."""

    bridge_id: str
    processed: int
    #: (sequence, reason) of the sequences declared lost or refused
    lost: tuple[tuple[int, str], ...]
    alarm_changes: tuple[AlarmNote, ...]
    #: from each processed event's receipt to this commit, in sequence order [s]
    delays_s: tuple[float, ...]
    processed_through_sequence: int
    #: processed events that entered no batch (speed outside the baseline's)
    excluded: int = 0


@dataclass(frozen=True)
class PassResult:
    """What one call of :meth:`Processor.process_bridge` did."""

    processed: int
    lost: int
    alarm_changes: int
    backlog: int
    #: the reason this pass halted the bridge's processing (stored as ``last_error``), else None
    halted: str | None = None


#: the engine refuses these fields at processing time because of the bridge's registration
#: (not of the event): processing halts instead of skipping the event
_REGISTRATION_FIELDS = frozenset({"bridge_start_m"})


class EngineFailedError(Exception):
    """The engine could not be built for a bridge, or failed on an event, for a reason that
    retrying cannot change (its registration, its stored state, an engine fault).

    ``reason`` is what the processing row's ``last_error`` says.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


#: a pass that has committed nothing for this many leases stops renewing its lease, so a hung
#: pass in a live process cannot hold its bridge for ever (with 30 s leases: 10 minutes)
MAX_LEASE_HOLD_PERIODS = 20


class _LeaseKeeper:
    """Renews a worker's lease on a bridge while its pass computes, in a thread of its own.

    A pass renews its lease when it commits, but the event completing a baseline can take
    longer than a lease to compute (minutes on a busy host): without the keeper another worker
    took the expired lease and computed the same chunk again, only for the commit-time check to
    discard one of the two. The keeper stops when the pass ends, when the lease is someone
    else's, or after ``max_hold_s`` without a commit (:meth:`committed`). A failed renewal (the
    database away) is only logged: the lease is an optimisation, never the guarantee.
    """

    def __init__(
        self, db: Database, bridge_id: str, *, owner: str, lease_s: float, max_hold_s: float
    ) -> None:
        self.db, self.bridge_id, self.owner = db, bridge_id, owner
        self.lease_s, self.max_hold_s = lease_s, max_hold_s
        self.renewals = 0
        self._last_commit = time.monotonic()
        self._done = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"scourwatch-lease-{bridge_id}", daemon=True
        )

    def __enter__(self) -> _LeaseKeeper:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()

    def committed(self) -> None:
        """The pass committed (which renewed the lease): the hold time starts again."""
        self._last_commit = time.monotonic()

    def _run(self) -> None:
        while not self._done.wait(self.lease_s / 3.0):
            if time.monotonic() - self._last_commit > self.max_hold_s:
                _log.warning(
                    "processing pass on %s has committed nothing for %.0f s: its lease is no "
                    "longer renewed",
                    self.bridge_id,
                    self.max_hold_s,
                )
                return
            try:
                with self.db.write() as session:
                    mine = repository.renew_lease(
                        session=session,
                        bridge_id=self.bridge_id,
                        owner=self.owner,
                        seconds=self.lease_s,
                    )
            except Exception as exc:  # the database away: the next commit or the expiry decides
                _log.debug("lease renewal on %s failed: %r", self.bridge_id, exc)
                continue
            if not mine:
                return
            self.renewals += 1


@contextlib.contextmanager
def _engine_step(sequence: int, *, building: bool) -> Iterator[None]:
    """Turn what the engine raises into :class:`EngineFailedError` (``building``: every error,
    while the engine is made or replayed; else all but an event's own
    :class:`DetectionInputError`, which refuses that event)."""
    try:
        yield
    except EngineFailedError:
        raise
    except DetectionInputError as exc:
        if not building:
            raise
        raise EngineFailedError(
            f"processing halted at sequence {sequence}: the engine cannot be built with the "
            f"bridge's registration: {exc.field}: {exc}; the events are kept: register the "
            "bridge with settings the engine accepts to resume (a new bridge id once events "
            "are processed)"
        ) from exc
    except Exception as exc:
        what = "built" if building else "run"
        raise EngineFailedError(
            f"processing halted at sequence {sequence}: the engine could not be {what} "
            f"({type(exc).__name__}, an engine fault); the events are kept: processing "
            "resumes when the bridge is registered with other settings"
        ) from exc


def _same_inputs(engine: Engine, geometry: BridgeGeometry, config: EngineConfig) -> bool:
    """Whether a restored engine was built with this geometry and configuration."""

    def canonical(value: Any) -> str:
        return json.dumps(dataclasses.asdict(value), sort_keys=True)

    return canonical(engine.geometry) == canonical(geometry) and canonical(
        engine.config
    ) == canonical(config)


class Processor:
    """Processes stored events of bridges; one instance per worker process.

    Parameters
    ----------
    db : Database
        The service database.
    chunk_events : int
        Most events per persisting transaction.
    checkpoint_every_events : int
        Engine snapshot interval. [events]
    gap_timeout_s : float
        How long a missing sequence may hold later events back [s], counted from the later
        event's arrival or from this processor's start, whichever is later: time the service
        was down, when nothing could be delivered, does not count.
    lease_s : float
        Processing lease duration [s]: renewed every third of it while a pass computes, for at
        most ``MAX_LEASE_HOLD_PERIODS`` leases without a commit.
    on_processed : callable, optional
        Called with a :class:`ChunkReport` after each commit.
    on_rebuild : callable, optional
        Called (no arguments) whenever an engine state is rebuilt from the database.
    """

    def __init__(
        self,
        db: Database,
        *,
        chunk_events: int = 25,
        checkpoint_every_events: int = 100,
        gap_timeout_s: float = 300.0,
        lease_s: float = 30.0,
        on_processed: Callable[[ChunkReport], None] | None = None,
        on_rebuild: Callable[[], None] | None = None,
    ) -> None:
        self.db = db
        self.chunk_events = chunk_events
        self.checkpoint_every_events = checkpoint_every_events
        self.gap_timeout_s = gap_timeout_s
        # the gap clock starts no earlier than this: after an outage, clients still retrying
        # the events in flight get the whole timeout to deliver them
        self.started_at = repository.utcnow()
        self.lease_s = lease_s
        self.max_lease_hold_s = MAX_LEASE_HOLD_PERIODS * lease_s
        self.owner = lease_owner(uuid.uuid4().hex[:12])
        self._on_processed = on_processed
        self._on_rebuild = on_rebuild
        self._cache: dict[str, _Cached] = {}
        # per bridge, (through, the lost sequences <= through): such rows never change (a
        # sequence is declared lost only as processing passes it), so each chunk reads only
        # the lost sequences above ``through``
        self._lost_known: dict[str, tuple[int, list[int]]] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._locks_guard = threading.Lock()
        self._stopping = threading.Event()

    def stop(self) -> None:
        """Ask every running and later pass to end after its current transaction (shutdown).

        Thread-safe; nothing committed is lost and nothing half-done is written (the next
        start resumes from ``processed_through_sequence``).
        """
        self._stopping.set()

    def _lock(self, bridge_id: str) -> threading.Lock:
        with self._locks_guard:
            return self._locks.setdefault(bridge_id, threading.Lock())

    # --- engine state -------------------------------------------------------------------

    def _engine_for(self, bridge: Bridge, processed_through: int, lost: list[int]) -> Engine:
        """The engine whose state is 'after processed_through' (cached or rebuilt)."""
        key = _config_key(bridge)
        expected_next = processed_through - bisect_right(lost, processed_through) + 1
        cached = self._cache.get(bridge.id)
        if (
            cached is not None
            and cached.config_key == key
            and cached.engine.next_sequence == expected_next
        ):
            return cached.engine
        self._cache.pop(bridge.id, None)
        engine = self.rebuild(bridge, processed_through, lost)
        self._cache[bridge.id] = _Cached(engine=engine, config_key=key)
        return engine

    def rebuild(self, bridge: Bridge, processed_through: int, lost: list[int]) -> Engine:
        """Rebuild the engine state after ``processed_through`` from the database.

        The newest checkpoint at or before it (of this engine version and of the bridge's
        current geometry and settings: ``bridge_start_m`` may change while the baseline is
        collecting), then the stored events after the checkpoint, skipping the lost/refused
        sequences.
        """
        if self._on_rebuild is not None:
            self._on_rebuild()
        with _engine_step(processed_through + 1, building=True):
            geometry, config = engine_inputs(bridge)
        lost_set = set(lost)
        with self.db.read() as session:
            cp = repository.latest_checkpoint(
                session=session,
                bridge_id=bridge.id,
                at_most=processed_through,
                engine_version=Engine.ENGINE_VERSION,
            )
        with _engine_step(processed_through + 1, building=True):
            try:
                restored = Engine.restore(cp.data) if cp is not None else None
            except DetectionStateError as exc:
                # a checkpoint is a cache of the stored events: a damaged one is rebuilt
                _log.warning(
                    "bridge %s: checkpoint at sequence %s unusable (%s); rebuilding the engine "
                    "from the stored events",
                    bridge.id,
                    cp.sequence if cp is not None else None,
                    exc,
                )
                restored = cp = None
            if restored is not None and not _same_inputs(restored, geometry, config):
                restored = cp = None
            engine = restored if restored is not None else Engine(geometry, config)
        first = cp.sequence + 1 if cp is not None else 1
        while first <= processed_through:
            last = min(processed_through, first + 49)
            with self.db.read() as session:
                events = repository.events_from(
                    session=session, bridge_id=bridge.id, first_sequence=first, last_sequence=last
                )
            for ev in events:
                if ev.sequence in lost_set:
                    continue
                with _engine_step(processed_through + 1, building=True):
                    engine.process(_input(ev, to_engine(ev.sequence, lost)))
            first = last + 1
        return engine

    def _lost_through(self, session: Session, bridge_id: str, start: int) -> list[int]:
        """Every lost sequence of the bridge, ascending, reading only those not seen before."""
        known = self._lost_known.get(bridge_id)
        if known is None or known[0] > start:
            through, lost = 0, []  # first pass (or the state went back): read them all
        else:
            through, lost = known[0], list(known[1])
        lost.extend(
            repository.lost_sequence_numbers(session=session, bridge_id=bridge_id, after=through)
        )
        self._lost_known[bridge_id] = (start, lost[: bisect_right(lost, start)])
        return lost

    # --- one pass -----------------------------------------------------------------------

    def process_bridge(self, bridge_id: str, *, max_events: int | None = None) -> PassResult:
        """Process what is ready on one bridge; returns counts. Blocking (run in a thread)."""
        if self._stopping.is_set():
            return PassResult(0, 0, 0, -1)
        lock = self._lock(bridge_id)
        if not lock.acquire(blocking=False):
            return PassResult(0, 0, 0, -1)
        try:
            with self.db.write() as session:
                proc = repository.get_processing(session=session, bridge_id=bridge_id)
                if proc is None:
                    return PassResult(0, 0, 0, 0)
                holder = proc.lease_owner
                if not repository.try_take_lease(
                    session=session,
                    bridge_id=bridge_id,
                    owner=self.owner,
                    seconds=self.lease_s,
                    from_owner=holder if owner_is_gone(holder) else None,
                ):
                    return PassResult(0, 0, 0, -1)
            keeper = _LeaseKeeper(
                self.db,
                bridge_id,
                owner=self.owner,
                lease_s=self.lease_s,
                max_hold_s=self.max_lease_hold_s,
            )
            try:
                with keeper:
                    return self._drain(bridge_id, max_events=max_events, on_commit=keeper.committed)
            finally:
                with self.db.write() as session:
                    repository.release_lease(session=session, bridge_id=bridge_id, owner=self.owner)
        finally:
            lock.release()

    def _drain(
        self, bridge_id: str, *, max_events: int | None, on_commit: Callable[[], None]
    ) -> PassResult:
        processed = lost_total = changes_total = 0
        backlog = 0
        halted: str | None = None
        while max_events is None or processed + lost_total < max_events:
            if self._stopping.is_set():
                break  # shutting down: between transactions, nothing is lost
            with self.db.read() as session:
                bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
                proc = repository.get_processing(session=session, bridge_id=bridge_id)
                if bridge is None or proc is None or proc.last_error is not None:
                    break  # gone, or halted until the registration changes
                start = proc.processed_through_sequence
                n = self.chunk_events
                if max_events is not None:
                    n = min(n, max_events - processed - lost_total)
                events = repository.events_from(
                    session=session,
                    bridge_id=bridge_id,
                    first_sequence=start + 1,
                    # a sequence is a 32-bit integer (PostgreSQL refuses a larger bound)
                    last_sequence=min(start + n, MAX_SEQUENCE),
                )
                top = repository.max_sequence(session=session, bridge_id=bridge_id)
                lost = self._lost_through(session, bridge_id, start)
                backlog = max(0, top - start)
                waiting_since = next_stored = None
                if not events or events[0].sequence != start + 1:
                    waiting_since = repository.earliest_received_after(
                        session=session, bridge_id=bridge_id, sequence=start
                    )
                    next_stored = repository.next_stored_sequence(
                        session=session, bridge_id=bridge_id, after=start
                    )
            run = _contiguous(events, start + 1)
            outcomes: list[_Outcome] = []
            if not run:
                if waiting_since is None or next_stored is None:
                    break  # nothing beyond: all done
                since = max(waiting_since, self.started_at)  # downtime does not count
                age = (repository.utcnow() - since).total_seconds()
                if age < self.gap_timeout_s:
                    break  # hold later events back
                # the whole gap below the next stored event timed out together: declare it
                # lost in one transaction (O(gap) work, not a pass per missing sequence)
                last_lost = next_stored - 1
                if max_events is not None:
                    last_lost = min(last_lost, start + max_events - processed - lost_total)
                reason = (
                    f"gap timeout: not received within {self.gap_timeout_s:g} s of a later event"
                )
                outcomes.extend(
                    _Outcome(s, None, None, reason) for s in range(start + 1, last_lost + 1)
                )
            try:
                engine = self._engine_for(bridge, start, lost)
            except EngineFailedError as exc:
                # the registration (or the stored state) cannot give an engine: say why in
                # last_error and stop; nothing is blamed on an event
                self._cache.pop(bridge_id, None)
                halted = exc.reason
                if self._persist(bridge, start, [], None, halted=halted) is None:
                    halted = None  # another worker got there first: it decides
                break
            try:
                skipped = list(lost)
                for ev in run:
                    try:
                        with _engine_step(ev.sequence, building=False):
                            result = engine.process(_input(ev, to_engine(ev.sequence, skipped)))
                    except EngineFailedError as exc:
                        halted = exc.reason
                        break
                    except DetectionInputError as exc:
                        if exc.field in _REGISTRATION_FIELDS:
                            halted = (
                                f"processing halted at sequence {ev.sequence}: {exc.field}: "
                                f"{exc}; the events are kept: register the bridge with a "
                                f"{exc.field} that the records cover (or null to estimate the "
                                "bridge ends) to resume"
                            )
                            break
                        if isinstance(exc, BaselineError):
                            # the baseline's events together do not make one: not an event's
                            # fault, and skipping the event would corrupt the engine state
                            halted = (
                                f"processing halted at sequence {ev.sequence}: {exc.field}: "
                                f"{exc}; the events are kept: register the bridge again (e.g. "
                                "with a known bridge_start_m, allowed while the baseline is "
                                "collecting) to resume"
                            )
                            break
                        outcomes.append(
                            _Outcome(ev.sequence, ev, None, f"refused: {exc.field}: {exc}")
                        )
                        skipped.append(ev.sequence)
                    else:
                        outcomes.append(
                            _Outcome(ev.sequence, ev, to_wire_result(result, skipped), None)
                        )
                if halted is not None:
                    # the engine is half-way through the refused event: never keep or
                    # checkpoint it; commit what came before and the reason
                    self._cache.pop(bridge_id, None)
                    notes = self._persist(bridge, start, outcomes, None, halted=halted)
                else:
                    open_now = [
                        dataclasses.replace(
                            a, raised_at_sequence=to_wire(a.raised_at_sequence, skipped)
                        )
                        for a in engine.open_alarms()
                    ]
                    notes = self._persist(bridge, start, outcomes, engine, open_alarms=open_now)
            except BaseException:
                self._cache.pop(bridge_id, None)
                raise
            if notes is None:
                self._cache.pop(bridge_id, None)
                halted = None  # another worker got there first: it decides
                break
            on_commit()
            committed_at = repository.utcnow()
            n_proc = sum(1 for o in outcomes if o.result is not None)
            n_lost = len(outcomes) - n_proc
            n_changes = sum(len(o.result.alarm_changes) for o in outcomes if o.result is not None)
            processed += n_proc
            lost_total += n_lost
            changes_total += n_changes
            backlog = max(0, backlog - len(outcomes))
            if self._on_processed is not None and outcomes:
                self._on_processed(
                    ChunkReport(
                        bridge_id=bridge_id,
                        processed=n_proc,
                        lost=tuple(
                            (o.sequence, str(o.lost_reason)) for o in outcomes if o.result is None
                        ),
                        alarm_changes=tuple(notes),
                        delays_s=tuple(
                            max(
                                0.0,
                                (
                                    committed_at - repository.as_utc(o.event.received_at)
                                ).total_seconds(),
                            )
                            for o in outcomes
                            if o.result is not None and o.event is not None
                        ),
                        processed_through_sequence=outcomes[-1].sequence,
                        excluded=sum(
                            1
                            for o in outcomes
                            if o.result is not None and o.result.excluded is not None
                        ),
                    )
                )
            if halted is not None:
                break
        return PassResult(processed, lost_total, changes_total, backlog, halted)

    def _persist(
        self,
        bridge: Bridge,
        start: int,
        outcomes: list[_Outcome],
        engine: Engine | None,
        *,
        halted: str | None = None,
        open_alarms: Sequence[OpenAlarm] = (),
    ) -> list[AlarmNote] | None:
        """Write the outcomes and advance ``processed_through_sequence``, atomically.

        ``engine`` is checkpointed now and then (``None``: never); ``halted`` is stored as the
        processing row's ``last_error``; each of ``open_alarms`` (wire sequences) moves its
        stored alarm to the robust location over the batches since it was raised. Returns the
        alarm changes written, or ``None`` when another worker got there first (nothing
        written).
        """
        last = outcomes[-1].sequence if outcomes else start
        gap = [o.sequence for o in outcomes if o.event is None]
        state: bytes | None = None  # the checkpoint, if one is due
        if (
            engine is not None
            and last // self.checkpoint_every_events > start // self.checkpoint_every_events
        ):
            state = engine.snapshot()  # before the row lock: it takes a while (15 MB)
        with self.db.write() as session:
            # only a commit that declares a gap lost must exclude ingest (FOR UPDATE against
            # ingest's FOR KEY SHARE); the others exclude processing and registrations only,
            # so that ingest never waits for them (PostgreSQL; SQLite serialises writers)
            proc = repository.get_processing(
                session=session, bridge_id=bridge.id, for_update=True, no_key_update=not gap
            )
            current = repository.get_bridge(session=session, bridge_id=bridge.id)
            if (
                proc is None
                or current is None
                or proc.processed_through_sequence != start
                or proc.last_error is not None
                or _config_key(current) != _config_key(bridge)
            ):
                session.rollback()
                return None
            if gap and repository.any_event_between(
                session=session, bridge_id=bridge.id, first=gap[0], last=gap[-1]
            ):
                # an event of the gap was stored (and acknowledged) since the gap was found
                # timed out: it is processed, not declared lost (ingest checks for lost
                # sequences under the same row lock)
                session.rollback()
                return None
            prov_id = 0  # only results reference it (an engine that ran had valid settings)
            if any(o.result is not None for o in outcomes):
                _, config = engine_inputs(bridge)
                prov = dict(engine_provenance(config))
                prov.setdefault("engine_version", Engine.ENGINE_VERSION)
                prov_id = repository.provenance_id(session=session, data=prov)
            points: list[dict[str, Any]] = []
            changes: list[tuple[Any, Event]] = []
            repository.add_lost_sequences(
                session=session,
                bridge_id=bridge.id,
                lost=[(o.sequence, str(o.lost_reason)) for o in outcomes if o.result is None],
            )
            for o in outcomes:
                if o.result is None:
                    continue
                assert o.event is not None
                if o.result.baseline is not None:
                    self._store_baseline(session, bridge, o.result, prov_id)
                    proc.baseline_sequence = o.sequence
                for p in o.result.points:
                    points.append(
                        {
                            "bridge_id": bridge.id,
                            "sequence": p.sequence,
                            "batch_size": p.batch_size,
                            "indicator": p.indicator,
                            "chart": p.chart,
                            "si": float(p.si),
                            "location_m": float(p.location_m),
                            "limit": None if p.limit is None else float(p.limit),
                            "provenance_id": prov_id,
                        }
                    )
                changes.extend((c, o.event) for c in o.result.alarm_changes)
            repository.add_points(session=session, rows=points)
            repository.add_excluded_events(
                session=session,
                bridge_id=bridge.id,
                rows=[
                    (o.sequence, float(o.event.speed_m_s), o.result.excluded)
                    for o in outcomes
                    if o.result is not None
                    and o.result.excluded is not None
                    and o.event is not None
                ],
            )
            # every alarm row first (each locked as it is read: an ack or resolve committed
            # meanwhile is read, not overwritten), the feed counter last, as ack and resolve
            # take them: the two never wait for each other in opposite orders (a deadlock)
            stored = [self._store_change(session, bridge, c, e, prov_id) for c, e in changes]
            stored.extend(self._relocate(session, bridge, a, last) for a in open_alarms)
            notes: list[AlarmNote] = []
            feed = [x for x in stored if x is not None]
            if feed:
                cursor = repository.next_cursors(session=session, n=len(feed))
                for i, (alarm, snapshot, note) in enumerate(feed):
                    repository.add_alarm_change(
                        session=session,
                        cursor=cursor + i,
                        alarm=alarm,
                        kind=note.kind,
                        sequence=note.sequence,
                        snapshot=snapshot,
                    )
                    notes.append(note)
            proc.processed_through_sequence = last
            proc.updated_at = repository.utcnow()
            proc.lease_until = repository.utcnow() + dt.timedelta(seconds=self.lease_s)
            if halted is not None:
                proc.last_error = halted
            if state is not None:
                repository.save_checkpoint(
                    session=session,
                    bridge_id=bridge.id,
                    sequence=last,
                    engine_version=Engine.ENGINE_VERSION,
                    data=state,
                )
        return notes

    @staticmethod
    def _store_baseline(session: Any, bridge: Bridge, result: EventResult, prov_id: int) -> None:
        b = result.baseline
        assert b is not None
        moduli = np.ascontiguousarray(b.mean_moduli, dtype="<f8")
        existing = repository.get_baseline(session=session, bridge_id=bridge.id)
        if existing is not None:
            session.delete(existing)
            session.flush()
        # the baseline's own provenance: the engine settings plus how its ends and limits were
        # found (estimator, the line's frequency and fit, the start's standard error, calibration)
        data = dict(b.provenance)
        data.setdefault("engine_version", Engine.ENGINE_VERSION)
        prov_id = repository.provenance_id(session=session, data=data)
        repository.put_baseline(
            session=session,
            baseline=Baseline(
                bridge_id=bridge.id,
                sequence=result.sequence,
                bridge_start_m=float(b.bridge_start_m),
                bridge_end_m=float(b.bridge_end_m),
                n_frequencies=int(moduli.shape[0]),
                n_positions=int(moduli.shape[1]),
                frequencies_hz=np.ascontiguousarray(b.frequencies_hz, dtype="<f8").tobytes(),
                positions_m=np.ascontiguousarray(b.positions_m, dtype="<f8").tobytes(),
                mean_moduli=moduli.tobytes(),
                limits=[
                    {"batch_size": k[0], "indicator": k[1], "chart": k[2], "limit": float(v)}
                    for k, v in sorted(b.limits.items())
                ],
                provenance_id=prov_id,
                created_at=repository.utcnow(),
            ),
        )

    @staticmethod
    def _relocate(
        session: Any, bridge: Bridge, a: OpenAlarm, sequence: int
    ) -> tuple[Alarm, dict[str, Any], AlarmNote] | None:
        """An open, active alarm's location follows the batches since it was raised. When it
        comes to name another pier, that is a ``relocated`` change of the feed (returned as
        ``_store_change`` returns one; ``sequence``: the last event processed); a move that
        keeps the pier is not (the feed's snapshots keep the location each change reported).
        A resolved alarm keeps the location it was resolved on: that is what a person
        inspected."""
        alarm = _episode(session, bridge, a)
        if alarm is None or alarm.engine_state != "active" or alarm.location_m == a.location_m:
            return None
        if alarm.status == "resolved":
            return None
        moved_pier = a.nearest_pier_m is not None and alarm.nearest_pier_m != a.nearest_pier_m
        _locate(alarm, bridge, a.location_m, a.nearest_pier_m)
        if not moved_pier:
            return None
        session.flush()
        return alarm, alarm_document(alarm), AlarmNote.of("relocated", alarm, sequence)

    @staticmethod
    def _store_change(
        session: Any, bridge: Bridge, change: Any, event: Event, prov_id: int
    ) -> tuple[Alarm, dict[str, Any], AlarmNote] | None:
        """Write one alarm change to its alarm; the alarm, its feed snapshot (as it is right
        after this change) and the note, or None (no stored alarm to clear)."""
        if change.kind == "raised":
            pier = None if change.nearest_pier_m is None else float(change.nearest_pier_m)
            alarm = Alarm(
                bridge_id=bridge.id,
                fingerprint=fingerprint(
                    bridge_id=bridge.id,
                    batch_size=change.batch_size,
                    indicator=change.indicator,
                    chart=change.chart,
                ),
                batch_size=change.batch_size,
                indicator=change.indicator,
                chart=change.chart,
                raised_at_sequence=change.raised_at_sequence,
                status="firing",
                engine_state="active",
                cleared_at_sequence=None,
                starts_at=event.recorded_at,
                ends_at=None,
                si=float(change.si),
                limit=float(change.limit),
                location_m=float(change.location_m),
                nearest_pier_m=pier,
                annotations={
                    **_inspect(bridge, pier),
                    **_speeds(session, bridge, change.raised_at_sequence, change.batch_size),
                    "summary": _summary(bridge, change.location_m, pier),
                    "description": (
                        f"{change.indicator} scour indicator ({change.chart} chart, batches of "
                        f"{change.batch_size} events) {float(change.si):.4g} above its control "
                        f"limit {float(change.limit):.4g} at event {change.sequence}. "
                        "Inspect the foundations; resolve when done."
                    ),
                },
                provenance_id=prov_id,
            )
            session.add(alarm)
            session.flush()
        else:
            found = _episode(session, bridge, change)
            if found is None:
                return None
            alarm = found
            alarm.engine_state = "cleared"
            alarm.cleared_at_sequence = change.sequence
            # the robust location over the whole episode (as ``scourwatch analyze`` reports),
            # unless a person resolved the alarm on the location it had then
            if alarm.status != "resolved":
                _locate(alarm, bridge, change.location_m, change.nearest_pier_m)
            session.flush()
        return alarm, alarm_document(alarm), AlarmNote.of(str(change.kind), alarm, change.sequence)


def _summary(bridge: Bridge, location_m: float, nearest_pier_m: float | None) -> str:
    """An alarm's one-line summary; the location [m from the bridge start], the pier [m]."""
    where = f"{float(location_m):.1f} m from the bridge start"
    if nearest_pier_m is not None:
        where += f", nearest pier at {float(nearest_pier_m):g} m"
    return f"Possible scour on {bridge.name}: {where}"


def _speeds(session: Any, bridge: Bridge, raised_at: int, batch_size: int) -> dict[str, str]:
    """The ``speeds`` annotation of a raised alarm whose first out-of-control batch holds trains
    slower or faster than every baseline train; empty otherwise.

    The speed compensation is extrapolated for such trains, and on a 10,000-train healthy run
    every false alarm was raised while its batch held one (docs/algorithms.md §7): before a
    diver goes, the person on call should know.
    """
    baseline = repository.taken_in_speeds(
        session=session,
        bridge_id=bridge.id,
        through=raised_at,
        limit=bridge.baseline_events,
        newest=False,
    )
    batch = repository.taken_in_speeds(
        session=session, bridge_id=bridge.id, through=raised_at, limit=batch_size, newest=True
    )
    if len(baseline) < bridge.baseline_events or not batch:
        return {}
    lo = min(v for _, v in baseline)
    hi = max(v for _, v in baseline)
    outside = [(q, v) for q, v in batch if v < lo or v > hi]
    if not outside:
        return {}
    listed = ", ".join(f"event {q} at {v:.2f} m/s" for q, v in outside[:5])
    more = f" and {len(outside) - 5} more" if len(outside) > 5 else ""
    return {
        "speeds": (
            f"{len(outside)} of the {len(batch)} trains of the batch that raised this alarm "
            f"ran outside the baseline's speeds ({lo:.2f} to {hi:.2f} m/s): {listed}{more}. "
            "Their speed compensation is extrapolated, and such trains raised false alarms on "
            "healthy bridges: look at the following batches before sending a diver"
        )
    }


def _inspect(bridge: Bridge, nearest_pier_m: float | None) -> dict[str, str]:
    """The ``inspect`` annotation: the nearest pier first, then its neighbours [m].

    On the §5.3 grids of four simulated lines (two held out) the location named the scoured
    pier in 11 to 19 of 20 cases per line and a pier next to it in all 16 others
    (docs/results.md §6), so the neighbours are part of the advice. Empty without piers.
    """
    if nearest_pier_m is None:
        return {}
    piers = sorted(float(p) for p in bridge.pier_positions_m)
    k = min(range(len(piers)), key=lambda i: abs(piers[i] - float(nearest_pier_m)))
    text = f"the pier at {piers[k]:g} m first"
    neighbours = [f"{piers[i]:g} m" for i in (k - 1, k + 1) if 0 <= i < len(piers)]
    if neighbours:
        text += f", then its neighbour{'s' if len(neighbours) > 1 else ''} at "
        text += " and ".join(neighbours)
        text += " (the location names the scoured pier or one next to it)"
    return {"inspect": text}


def _episode(session: Any, bridge: Bridge, key: AlarmChange | OpenAlarm) -> Alarm | None:
    """The stored alarm of one engine episode (chart, batch size, raised-at sequence),
    row-locked: an ack or resolve is not overwritten by what was read before it."""
    return repository.find_episode(
        session=session,
        bridge_id=bridge.id,
        batch_size=key.batch_size,
        indicator=key.indicator,
        chart=key.chart,
        raised_at_sequence=key.raised_at_sequence,
        for_update=True,
    )


def _locate(alarm: Alarm, bridge: Bridge, location_m: float, nearest_pier_m: float | None) -> None:
    """Move an alarm to a location [m from the bridge start], its summary with it."""
    alarm.location_m = float(location_m)
    alarm.nearest_pier_m = None if nearest_pier_m is None else float(nearest_pier_m)
    annotations = {k: v for k, v in alarm.annotations.items() if k != "inspect"}
    alarm.annotations = {
        **annotations,
        **_inspect(bridge, nearest_pier_m),
        "summary": _summary(bridge, location_m, nearest_pier_m),
    }


def to_engine(sequence: int, skipped: list[int]) -> int:
    """Wire sequence -> the engine's gap-free sequence (``skipped`` sorted ascending)."""
    return sequence - bisect_right(skipped, sequence)


def to_wire(engine_sequence: int, skipped: list[int]) -> int:
    """The engine's gap-free sequence -> wire sequence (``skipped`` sorted ascending).

    The least wire sequence ``w`` with ``to_engine(w) == engine_sequence`` (it is never a
    skipped one), by bisection: O(log² n) however long the gaps are.
    """
    lo, hi = engine_sequence, engine_sequence + len(skipped)
    while lo < hi:
        mid = (lo + hi) // 2
        if to_engine(mid, skipped) < engine_sequence:
            lo = mid + 1
        else:
            hi = mid
    return lo


def to_wire_result(result: EventResult, skipped: list[int]) -> EventResult:
    """An engine result with every sequence mapped back to wire sequences."""
    if not skipped:
        return result
    return dataclasses.replace(
        result,
        sequence=to_wire(result.sequence, skipped),
        points=tuple(
            dataclasses.replace(p, sequence=to_wire(p.sequence, skipped)) for p in result.points
        ),
        alarm_changes=tuple(
            dataclasses.replace(
                c,
                sequence=to_wire(c.sequence, skipped),
                raised_at_sequence=to_wire(c.raised_at_sequence, skipped),
            )
            for c in result.alarm_changes
        ),
    )


def _input(ev: Event, engine_sequence: int) -> EventInput:
    return EventInput(
        sequence=engine_sequence,
        sample_rate_hz=float(ev.sample_rate_hz),
        speed_m_s=float(ev.speed_m_s),
        accel_m_s2=samples_from_bytes(ev.accel_f32),
    )


def _contiguous(events: Iterable[Event], first: int) -> list[Event]:
    out = []
    expect = first
    for ev in events:
        if ev.sequence != expect:
            break
        out.append(ev)
        expect += 1
    return out
