"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from typing import Annotated

import anyio.to_thread
from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.api.body import AuthFirstRoute
from service.auth import Principal, require_read
from service.schemas import Health
from storage import migrate

router = APIRouter(tags=["health"], route_class=AuthFirstRoute)

#: routes that deliberately need no token (probes and the API description)
PUBLIC_PATHS = frozenset(
    {"/healthz", "/readyz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}
)


@router.get("/healthz", response_model=Health, summary="Liveness (public)")
async def healthz() -> Health:
    """The process is up."""
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    responses={503: {"model": Health, "description": "Not ready"}},
    summary="Readiness (public)",
)
async def readyz(request: Request) -> Response:
    """The database answers and its schema is current."""
    url = request.app.state.db.url

    def check() -> str | None:
        try:
            current = migrate.current_revision(url)
        except Exception as exc:
            return f"database unreachable ({type(exc).__name__})"
        if migrate.too_new_message(current) is not None:
            return "database schema newer than this release"
        if current != migrate.head_revision():
            return "database schema out of date"
        return None

    problem = await anyio.to_thread.run_sync(check)
    if problem is not None:
        return JSONResponse({"status": "unavailable", "detail": problem}, status_code=503)
    return JSONResponse({"status": "ok", "detail": None})


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus exposition"}},
    summary="Prometheus metrics of this worker (read)",
)
async def metrics(request: Request, _p: Annotated[Principal, Depends(require_read)]) -> Response:
    """Prometheus text exposition: this worker's counters and the database's gauges."""
    registry = request.app.state.metrics.registry
    # the per-bridge gauges query the database: not on the event loop
    body = await anyio.to_thread.run_sync(generate_latest, registry)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
