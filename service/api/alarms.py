"""The alarm feed (long-poll and Server-Sent Events) and the operators' ack/resolve."""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any

import anyio.to_thread
from fastapi import APIRouter, Depends, Header, Path, Query, Request
from fastapi.responses import StreamingResponse

from service.api.body import AuthFirstRoute, optional_json_body
from service.api.queries import Digits
from service.auth import Principal, require_admin, require_read
from service.errors import ConflictError, InvalidContentError, NotFoundError, ServiceError
from service.processing import alarm_document
from service.schemas import (
    BRIDGE_ID_PATTERN,
    AlarmAction,
    AlarmChangeOut,
    AlarmFeed,
    AlarmOut,
)
from storage import repository
from storage.db import Database
from storage.models import AlarmChange

router = APIRouter(prefix="/v1/alarms", tags=["alarms"], route_class=AuthFirstRoute)
logger = logging.getLogger("scourwatch.alarms")

_ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"description": d, "content": {"application/problem+json": {}}}
    for s, d in {
        401: "No or unknown token",
        403: "Wrong role",
        404: "Unknown alarm or bridge",
        409: "Not possible in this state",
        422: "Invalid parameters",
    }.items()
}
_ACTION_ERRORS: dict[int | str, dict[str, Any]] = {
    **_ERRORS,
    400: {"description": "Malformed JSON", "content": {"application/problem+json": {}}},
    415: {"description": "Wrong Content-Type", "content": {"application/problem+json": {}}},
}


class FeedNotifier:
    """Wakes long-polls and streams of this process when new feed entries were committed."""

    def __init__(self) -> None:
        self._event = asyncio.Event()
        #: set when the server shuts down: waiting long-polls answer what they have, streams end
        self.closing = False

    def notify(self) -> None:
        """Wake every waiter (call on the event loop)."""
        self._event.set()
        self._event = asyncio.Event()

    def close(self) -> None:
        """The server is shutting down: wake every waiter for good (call on the event loop)."""
        self.closing = True
        self.notify()

    async def wait(self, timeout_s: float) -> None:
        """Wait for a notification or ``timeout_s`` (at once while closing)."""
        if self.closing:
            return
        event = self._event
        try:
            await asyncio.wait_for(event.wait(), timeout=max(0.0, timeout_s))
        except TimeoutError:
            pass


#: how often waiters re-read the database (changes committed by other workers/hosts) [s]
POLL_INTERVAL_S = 0.25
#: a stream sends a comment line this often when nothing happens, after checking that the
#: caller's token still holds [s]
HEARTBEAT_S = 15.0


def _change_out(row: AlarmChange) -> AlarmChangeOut:
    return AlarmChangeOut(
        cursor=int(row.cursor),
        change=row.kind,  # type: ignore[arg-type]
        at=repository.as_utc(row.at).strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
        sequence=row.sequence,
        bridge_id=row.bridge_id,
        alarm=dict(row.alarm),
    )


def _check_feed_query(db: Database, bridge_id: str | None, cursor: int, field: str) -> None:
    """404 for a ``bridge_id`` filter naming no bridge, 422 naming ``field`` for a cursor past
    the newest change: neither may be answered with an empty feed for ever (a cursor this
    database never handed out, of a restored or recreated one, would skip every change up to
    it)."""
    with db.read() as session:
        if (
            bridge_id is not None
            and repository.get_bridge(session=session, bridge_id=bridge_id) is None
        ):
            raise NotFoundError(
                f"unknown bridge '{bridge_id}'",
                errors=[{"field": "bridge_id", "message": "no bridge has this id"}],
            )
        newest = repository.last_cursor(session=session)
    if cursor > newest:
        raise InvalidContentError(
            f"{field} {cursor} is past the newest change, cursor {newest}: this service never "
            "handed it out (a cursor of a restored or recreated database?); resume from "
            f"{newest}, or from 0 for every change again",
            errors=[{"field": field, "message": f"past the newest cursor {newest}"}],
        )


def _read_feed(db: Database, after: int, bridge_id: str | None, limit: int) -> list[AlarmChangeOut]:
    with db.read() as session:
        return [
            _change_out(r)
            for r in repository.feed(session=session, after=after, bridge_id=bridge_id, limit=limit)
        ]


def _parse_cursor(value: str | None, *, field: str = "after") -> int:
    """A cursor given as ``field`` (the query parameter ``after`` or the ``Last-Event-ID``
    header), else a 422 naming it."""
    if value is None or value == "":
        return 0
    if not (value.isascii() and value.isdigit()) or len(value) > 18:
        raise InvalidContentError(
            f"{field} is a cursor: the next_cursor (or an event id) of an earlier answer",
            errors=[{"field": field, "message": "expected a non-negative integer cursor"}],
        )
    return int(value)


Cursor = Annotated[
    str | None,
    Query(max_length=18, description="Return changes after this cursor (next_cursor)."),
]
BridgeFilter = Annotated[
    str | None, Query(max_length=64, pattern=BRIDGE_ID_PATTERN, description="Only this bridge.")
]


@router.get(
    "",
    response_model=AlarmFeed,
    responses=_ERRORS,
    summary="Alarm changes after a cursor, long-polling (read)",
)
async def alarm_feed(
    request: Request,
    _p: Annotated[Principal, Depends(require_read)],
    after: Cursor = None,
    bridge_id: BridgeFilter = None,
    wait_s: Annotated[
        float, Query(ge=0, le=3600, allow_inf_nan=False, description="Long-poll up to. [s]")
    ] = 0.0,
    limit: Annotated[int, Digits, Query(ge=1, le=1000)] = 100,
) -> AlarmFeed:
    """Changes (raised, cleared, acknowledged, resolved) in strict cursor order; waits up to
    ``wait_s`` for the first one."""
    db: Database = request.app.state.db
    notifier: FeedNotifier = request.app.state.notifier
    cursor = _parse_cursor(after)
    await anyio.to_thread.run_sync(_check_feed_query, db, bridge_id, cursor, "after")
    wait = min(wait_s, request.app.state.settings.long_poll_max_s)
    deadline = time.monotonic() + wait
    waited = False
    while True:
        changes = await anyio.to_thread.run_sync(_read_feed, db, cursor, bridge_id, limit)
        remaining = deadline - time.monotonic()
        if changes or remaining <= 0 or notifier.closing:
            break
        await notifier.wait(min(POLL_INTERVAL_S, remaining))
        waited = True
    if waited:  # a token revoked while the poll waited gets nothing committed after that
        await anyio.to_thread.run_sync(require_read, request)
    return AlarmFeed(changes=changes, next_cursor=changes[-1].cursor if changes else cursor)


@router.get(
    "/stream",
    responses={
        200: {"content": {"text/event-stream": {}}, "description": "SSE stream"},
        **_ERRORS,
    },
    response_class=StreamingResponse,
    summary="The alarm feed as Server-Sent Events (read)",
)
async def alarm_stream(
    request: Request,
    _p: Annotated[Principal, Depends(require_read)],
    after: Cursor = None,
    bridge_id: BridgeFilter = None,
    close_after_s: Annotated[
        float | None,
        Query(gt=0, le=86_400, allow_inf_nan=False, description="Close the stream after. [s]"),
    ] = None,
    # checked by _parse_cursor, which names the header as clients write it
    last_event_id: Annotated[str | None, Header()] = None,
) -> StreamingResponse:
    """``id: CURSOR`` / ``event: raised|cleared|acknowledged|resolved`` / ``data: change``;
    resumes after ``Last-Event-ID``. A comment line is sent every 15 s as a heartbeat. The token
    is checked again before changes are sent and at each heartbeat: once it is revoked the
    stream ends."""
    db: Database = request.app.state.db
    notifier: FeedNotifier = request.app.state.notifier
    field = "Last-Event-ID" if last_event_id else "after"
    cursor = _parse_cursor(last_event_id if last_event_id else after, field=field)
    await anyio.to_thread.run_sync(_check_feed_query, db, bridge_id, cursor, field)
    end = None if close_after_s is None else time.monotonic() + close_after_s

    async def still_allowed() -> bool:
        """Whether the caller's token still holds (revoked: the stream ends)."""
        try:
            await anyio.to_thread.run_sync(require_read, request)
        except ServiceError:
            return False
        return True

    async def events() -> AsyncIterator[bytes]:
        nonlocal cursor
        last_beat = time.monotonic()
        yield b": scourwatch alarm stream\n\n"
        while end is None or time.monotonic() < end:
            changes = await anyio.to_thread.run_sync(_read_feed, db, cursor, bridge_id, 100)
            if changes and not await still_allowed():
                yield b": the token is no longer valid; the stream ends\n\n"
                return
            for c in changes:
                cursor = c.cursor
                data = json.dumps(c.model_dump(), separators=(",", ":"))
                yield f"id: {c.cursor}\nevent: {c.change}\ndata: {data}\n\n".encode()
            if changes:
                continue
            if time.monotonic() - last_beat > HEARTBEAT_S:
                last_beat = time.monotonic()
                if not await still_allowed():
                    yield b": the token is no longer valid; the stream ends\n\n"
                    return
                yield b": keep-alive\n\n"
            if await request.is_disconnected():
                break
            if notifier.closing:  # the server shuts down: the client resumes from its cursor
                yield b": the server is shutting down; resume with Last-Event-ID\n\n"
                return
            wait = POLL_INTERVAL_S if end is None else min(POLL_INTERVAL_S, end - time.monotonic())
            await notifier.wait(wait)

    return StreamingResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


def _act(
    db: Database, alarm_id: int, action: str, by: str, comment: str | None
) -> tuple[AlarmOut, bool]:
    """Acknowledge or resolve; the alarm and whether it changed (idempotent repeats do not)."""
    with db.write() as session:
        alarm = repository.get_alarm(session=session, alarm_id=alarm_id, for_update=True)
        if alarm is None:
            raise NotFoundError(f"unknown alarm {alarm_id}")
        now = repository.utcnow()
        changed = False
        if action == "acknowledged":
            if alarm.status == "resolved":
                raise ConflictError(f"alarm {alarm_id} is resolved; it cannot be acknowledged")
            if alarm.status == "firing":
                alarm.status = "acknowledged"
                alarm.acknowledged_at = now
                alarm.acknowledged_by = by
                changed = True
        elif alarm.status != "resolved":
            alarm.status = "resolved"
            alarm.ends_at = now
            alarm.resolved_by = by
            changed = True
        if changed:
            if comment:
                alarm.annotations = {**alarm.annotations, f"{action}_comment": comment}
            session.flush()
            cursor = repository.next_cursors(session=session, n=1)
            repository.add_alarm_change(
                session=session,
                cursor=cursor,
                alarm=alarm,
                kind=action,
                sequence=None,
                snapshot=alarm_document(alarm),
            )
        return AlarmOut(**alarm_document(alarm)), changed


async def _act_and_count(
    request: Request, alarm_id: int, action: str, by: str, comment: str | None
) -> AlarmOut:
    out, changed = await anyio.to_thread.run_sync(
        _act, request.app.state.db, alarm_id, action, by, comment
    )
    if changed:
        request.app.state.metrics.alarm_changes.labels(kind=action).inc()
        logger.info(
            f"alarm {action}",
            extra={"alarm_id": alarm_id, "bridge_id": out.labels.get("bridge"), "by": by},
        )
        request.app.state.notifier.notify()
    return out


AlarmId = Annotated[int, Digits, Path(ge=1, le=2**62, description="Alarm id.")]


@router.post(
    "/{alarm_id}/ack",
    response_model=AlarmOut,
    responses=_ACTION_ERRORS,
    summary="Acknowledge an alarm (admin)",
)
async def ack_alarm(
    alarm_id: AlarmId,
    request: Request,
    principal: Annotated[Principal, Depends(require_admin)],
    _json: Annotated[None, Depends(optional_json_body)],
    body: AlarmAction | None = None,
) -> AlarmOut:
    """Acknowledge: someone is looking. The alarm stays open."""
    by = (body.by if body and body.by else None) or principal.name
    return await _act_and_count(
        request, alarm_id, "acknowledged", by, body.comment if body else None
    )


@router.post(
    "/{alarm_id}/resolve",
    response_model=AlarmOut,
    responses=_ACTION_ERRORS,
    summary="Resolve an alarm (admin)",
)
async def resolve_alarm(
    alarm_id: AlarmId,
    request: Request,
    principal: Annotated[Principal, Depends(require_admin)],
    _json: Annotated[None, Depends(optional_json_body)],
    body: AlarmAction | None = None,
) -> AlarmOut:
    """Resolve: a person checked the bridge. Scour does not heal itself, so only this ends an
    alarm (``ends_at``)."""
    by = (body.by if body and body.by else None) or principal.name
    return await _act_and_count(request, alarm_id, "resolved", by, body.comment if body else None)


def _get_alarm(db: Database, alarm_id: int) -> AlarmOut:
    with db.read() as session:
        alarm = repository.get_alarm(session=session, alarm_id=alarm_id)
        if alarm is None:
            raise NotFoundError(f"unknown alarm {alarm_id}")
        prov = repository.get_provenance(session=session, provenance_id=alarm.provenance_id)
        return AlarmOut(**alarm_document(alarm, provenance=prov))


@router.get("/{alarm_id}", response_model=AlarmOut, responses=_ERRORS, summary="One alarm (read)")
async def get_alarm(
    alarm_id: AlarmId, request: Request, _p: Annotated[Principal, Depends(require_read)]
) -> AlarmOut:
    """One alarm with the provenance of the results that raised it."""
    return await anyio.to_thread.run_sync(_get_alarm, request.app.state.db, alarm_id)
