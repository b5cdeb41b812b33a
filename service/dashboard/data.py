"""Read what the dashboard's figures need from storage (imperative shell around :mod:`figures`).

Every function takes a :class:`storage.db.Database`, opens its own read transaction and returns
plain JSON-ready dicts. The CWT recomputation of Fig. 13 and Fig. 9 is cached per app
(:class:`FigureCache`) because stored records and a baseline never change.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

from service.dashboard import figures
from service.errors import ConflictError, InvalidContentError, NotFoundError
from service.processing import alarm_document, engine_inputs, samples_from_bytes
from storage import repository
from storage.db import Database
from storage.models import Bridge, Event

#: most matrix columns sent to a browser (the heat maps are a few hundred pixels wide)
MAX_COLUMNS = 480
#: grid step of the Fig. 13 recomputation (the engine uses record_step_m for the estimate) [m]
DISPLAY_STEP_M = 0.5


class FigureCache:
    """A small thread-safe LRU of computed figure documents."""

    def __init__(self, *, max_entries: int = 16) -> None:
        self.max_entries = max_entries
        self._items: OrderedDict[tuple[Any, ...], dict[str, Any]] = OrderedDict()
        self._lock = threading.Lock()

    def get_or_compute(
        self, key: tuple[Any, ...], compute: Callable[[], dict[str, Any]]
    ) -> dict[str, Any]:
        """The cached document for ``key`` or ``compute()`` (stored)."""
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        doc = compute()
        with self._lock:
            self._items[key] = doc
            self._items.move_to_end(key)
            while len(self._items) > self.max_entries:
                self._items.popitem(last=False)
        return doc


def _round(matrix: np.ndarray) -> list[list[float]]:
    out: list[list[float]] = np.asarray(matrix, dtype=np.float32).round(6).tolist()
    return out


def _bridge(session: Any, bridge_id: str, *, field: str | None = None) -> Bridge:
    """The bridge, else 404 (naming ``field`` when the id came as a query parameter)."""
    bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
    if bridge is None:
        errors = [] if field is None else [{"field": field, "message": "no bridge has this id"}]
        raise NotFoundError(f"unknown bridge '{bridge_id}'", errors=errors)
    return bridge


def _records(events: list[Event]) -> list[figures.Record]:
    return [
        figures.Record(
            sample_rate_hz=float(e.sample_rate_hz),
            speed_m_s=float(e.speed_m_s),
            accel_m_s2=samples_from_bytes(e.accel_f32),
        )
        for e in events
    ]


def _usable(
    session: Any, bridge_id: str, first: int, last: int, *, batch_only: bool = False
) -> list[Event]:
    """Stored events in ``[first, last]`` that the engine processed (lost ones skipped); with
    ``batch_only`` also without those that entered no batch (their speed outside the
    baseline's)."""
    skip = {r.sequence for r in repository.lost_sequences(session=session, bridge_id=bridge_id)}
    if batch_only:
        skip |= repository.excluded_between(
            session=session, bridge_id=bridge_id, first=first, last=last
        )
    rows = repository.events_from(
        session=session, bridge_id=bridge_id, first_sequence=first, last_sequence=last
    )
    return [e for e in rows if e.sequence not in skip]


def _ref_rate_hz(session: Any, bridge_id: str) -> float:
    first = _usable(session, bridge_id, 1, 50)
    if not first:
        raise ConflictError(f"bridge '{bridge_id}' has no processed events yet")
    return float(first[0].sample_rate_hz)


def _baseline_or_409(session: Any, bridge: Bridge) -> Any:
    baseline = repository.get_baseline(session=session, bridge_id=bridge.id)
    if baseline is None:
        proc = repository.get_processing(session=session, bridge_id=bridge.id)
        through = proc.processed_through_sequence if proc else 0
        # the baseline is the first events taken in: a skipped sequence is not one of them
        done = max(through - repository.count_lost(session=session, bridge_id=bridge.id), 0)
        raise ConflictError(
            f"bridge '{bridge.id}' is still collecting its baseline "
            f"({done} of {bridge.baseline_events} events processed)"
        )
    return baseline


def baseline_moduli(db: Database, bridge_id: str, cache: FigureCache) -> dict[str, Any]:
    """Fig. 13: the baseline's mean moduli against distance from the recording start.

    Raises
    ------
    NotFoundError, ConflictError
        Unknown bridge; baseline not established yet.
    """
    with db.read() as session:
        bridge = _bridge(session, bridge_id)
        baseline = _baseline_or_409(session, bridge)
        key = ("baseline", bridge_id, baseline.sequence, baseline.provenance_id)

        def compute() -> dict[str, Any]:
            _, config = engine_inputs(bridge)
            events = _usable(session, bridge_id, 1, int(baseline.sequence))
            events = events[: config.baseline_events]
            bank = figures.filter_bank(config)
            step = max(DISPLAY_STEP_M, config.record_step_m)
            x, m = figures.record_mean_moduli(
                _records(events),
                bank=bank,
                step_m=step,
                ref_rate_hz=_ref_rate_hz(session, bridge_id),
            )
            x, m = figures.downsample_columns(x, m, max_columns=MAX_COLUMNS)
            return {
                "bridge_id": bridge_id,
                "baseline_events": len(events),
                "first_sequence": events[0].sequence if events else None,
                "last_sequence": events[-1].sequence if events else None,
                "frequencies_hz": bank.frequencies_hz.round(6).tolist(),
                "positions_m": x.round(4).tolist(),
                "mean_moduli": _round(m),
                "bridge_start_m": float(baseline.bridge_start_m),
                "bridge_end_m": float(baseline.bridge_end_m),
                "bridge_ends_method": "given" if bridge.bridge_start_m is not None else "estimated",
                "length_m": float(bridge.length_m),
                "pier_positions_m": [float(p) for p in bridge.pier_positions_m],
            }

        return cache.get_or_compute(key, compute)


def delta_moduli(
    db: Database, bridge_id: str, batch_size: int | None, cache: FigureCache
) -> dict[str, Any]:
    """Fig. 9: ``|M_healthy - M_batch|`` of the newest batch over frequency and position.

    Raises
    ------
    NotFoundError, ConflictError, InvalidContentError
        Unknown bridge; baseline not established; a batch size the bridge does not use.
    """
    with db.read() as session:
        bridge = _bridge(session, bridge_id)
        baseline = _baseline_or_409(session, bridge)
        _, config = engine_inputs(bridge)
        sizes = list(config.batch_sizes)
        b = max(sizes) if batch_size is None else batch_size
        if b not in sizes:
            raise InvalidContentError(
                f"batch_size {b} is not computed for this bridge (one of {sizes})",
                errors=[{"field": "batch_size", "message": f"one of {sizes}"}],
            )
        proc = repository.get_processing(session=session, bridge_id=bridge_id)
        last = proc.processed_through_sequence if proc else 0
        key = ("delta", bridge_id, b, last, baseline.provenance_id)

        def compute() -> dict[str, Any]:
            events = _usable(session, bridge_id, max(1, last - 2 * b - 10), last, batch_only=True)[
                -b:
            ]
            bank = figures.filter_bank(config)
            positions = np.frombuffer(baseline.positions_m, "<f8")
            healthy = np.frombuffer(baseline.mean_moduli, "<f8").reshape(
                baseline.n_frequencies, baseline.n_positions
            )
            batch = figures.bridge_mean_moduli(
                _records(events),
                bank=bank,
                bridge_start_m=float(baseline.bridge_start_m),
                positions_m=positions,
                ref_rate_hz=_ref_rate_hz(session, bridge_id),
            )
            c = figures.delta_moduli(healthy, batch)
            x, cz = figures.downsample_columns(positions, c, max_columns=MAX_COLUMNS)
            return {
                "bridge_id": bridge_id,
                "batch_size": b,
                "events_in_batch": len(events),
                "first_sequence": events[0].sequence if events else None,
                "last_sequence": events[-1].sequence if events else None,
                "frequencies_hz": np.frombuffer(baseline.frequencies_hz, "<f8").round(6).tolist(),
                "positions_m": x.round(4).tolist(),
                "delta_moduli": _round(cz),
                "profile": c.sum(axis=0).round(6).tolist(),
                "profile_positions_m": positions.round(4).tolist(),
                "length_m": float(bridge.length_m),
                "pier_positions_m": [float(p) for p in bridge.pier_positions_m],
            }

        return cache.get_or_compute(key, compute)


def alarm_list(db: Database, bridge_id: str | None) -> dict[str, Any]:
    """Every alarm (current state) and the feed cursor they are current at; a ``bridge_id``
    naming no bridge is a 404 (not an empty list)."""
    with db.read() as session:
        if bridge_id is not None:
            _bridge(session, bridge_id, field="bridge_id")
        cursor = repository.last_cursor(session=session)
        alarms = repository.list_alarms(session=session, bridge_id=bridge_id)
        return {"alarms": [alarm_document(a) for a in alarms], "cursor": cursor}


def bridge_summaries(db: Database) -> dict[str, Any]:
    """Every bridge's status document plus its newest event's times (the bridges table)."""
    from service.api.bridges import bridge_document

    out = []
    with db.read() as session:
        for bridge in repository.list_bridges(session=session):
            doc = bridge_document(session, bridge).model_dump()
            top = int(doc["max_sequence"])
            newest = (
                repository.events_from(
                    session=session, bridge_id=bridge.id, first_sequence=top, last_sequence=top
                )
                if top
                else []
            )
            doc["last_event"] = (
                {
                    "sequence": newest[0].sequence,
                    "recorded_at": newest[0].recorded_at,
                    "received_at": repository.as_utc(newest[0].received_at).strftime(
                        "%Y-%m-%dT%H:%M:%SZ"
                    ),
                }
                if newest
                else None
            )
            doc["driving_indicator"] = str(bridge.engine_config.get("indicator", "improved"))
            out.append(doc)
    return {"bridges": out}
