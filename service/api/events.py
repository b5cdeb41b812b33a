"""A stored event's metadata and processing state (the ``Location`` of an event POST)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import anyio.to_thread
from fastapi import APIRouter, Depends, Path, Request

from service.api.body import AuthFirstRoute
from service.api.bridges import BridgeId
from service.auth import Principal, require_read
from service.errors import NotFoundError
from service.schemas import EVENT_ID_PATTERN, EventOut
from storage import repository
from storage.db import Database

router = APIRouter(prefix="/v1/bridges", tags=["bridges"], route_class=AuthFirstRoute)

EventId = Annotated[
    str,
    Path(min_length=1, max_length=128, pattern=EVENT_ID_PATTERN, description="Event id."),
]

_ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"description": d, "content": {"application/problem+json": {}}}
    for s, d in {
        401: "No or unknown token",
        403: "Wrong role",
        404: "Unknown bridge or event",
        422: "Invalid parameters",
    }.items()
}


def _event(db: Database, bridge_id: str, event_id: str) -> EventOut:
    with db.read() as session:
        if repository.get_bridge(session=session, bridge_id=bridge_id) is None:
            raise NotFoundError(f"unknown bridge '{bridge_id}'")
        event = repository.event_metadata(session=session, bridge_id=bridge_id, event_id=event_id)
        if event is None:
            raise NotFoundError(f"no event '{event_id}' is stored on bridge '{bridge_id}'")
        lost = repository.get_lost_sequence(
            session=session, bridge_id=bridge_id, sequence=event.sequence
        )
        proc = repository.get_processing(session=session, bridge_id=bridge_id)
        processed = proc.processed_through_sequence if proc else 0
        excluded = repository.get_excluded(
            session=session, bridge_id=bridge_id, sequence=event.sequence
        )
        state: Literal["pending", "processed", "lost"] = (
            "lost"
            if lost is not None
            else "processed"
            if event.sequence <= processed
            else "pending"
        )
        return EventOut(
            bridge_id=bridge_id,
            event_id=event.event_id,
            sequence=event.sequence,
            recorded_at=event.recorded_at,
            received_at=repository.as_utc(event.received_at).strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
            sample_rate_hz=event.sample_rate_hz,
            speed_m_s=event.speed_m_s,
            n_samples=event.n_samples,
            content_sha256=event.content_sha256,
            processing=state,
            lost_reason=lost.reason if lost is not None else None,
            excluded_reason=excluded.reason if excluded is not None else None,
        )


@router.get(
    "/{bridge_id}/events/{event_id}",
    response_model=EventOut,
    responses=_ERRORS,
    summary="One stored event's metadata and processing state (read)",
)
async def get_event(
    bridge_id: BridgeId,
    event_id: EventId,
    request: Request,
    _p: Annotated[Principal, Depends(require_read)],
) -> EventOut:
    """What was stored (without the samples) and whether the engine has processed it: the
    ``Location`` of ``POST …/events``."""
    return await anyio.to_thread.run_sync(_event, request.app.state.db, bridge_id, event_id)
