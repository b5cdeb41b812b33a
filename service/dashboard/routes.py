"""The operator dashboard: pages, the login form, static files and the figure data routes.

Pages and data carry the service's :class:`service.auth.Authorizer` (``read``; the alarm actions
are the service's own ``admin`` routes). A browser cannot send a bearer header on a page load
or an ``EventSource``, so the login form stores the token in an HttpOnly, SameSite=Strict
cookie that :mod:`service.auth` accepts in place of the header. The login form (GET and POST
``/login``) is the only public route: it is how a token gets into that cookie, it shows no
data, and the POST only tells whether the token it was given is valid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any
from urllib.parse import quote

import anyio.to_thread
from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from starlette.routing import Route

from service import auth
from service.api.body import AuthFirstRoute
from service.api.bridges import BridgeId
from service.api.queries import computed_batch_size
from service.auth import Authorizer, Principal
from service.config import Settings
from service.dashboard import data
from service.errors import NotFoundError, UnauthorizedError, error_response
from service.schemas import BRIDGE_ID_PATTERN
from storage import repository
from storage.db import Database

HERE = Path(__file__).parent
STATIC_DIR = HERE / "static"
#: the files served under /dashboard/static (nothing else is reachable)
STATIC_FILES = {
    "dashboard.js": ("dashboard.js", "text/javascript"),
    "dashboard.css": ("dashboard.css", "text/css"),
    "uPlot.iife.min.js": ("vendor/uPlot.iife.min.js", "text/javascript"),
    "uPlot.min.css": ("vendor/uPlot.min.css", "text/css"),
    "uPlot.LICENSE": ("vendor/uPlot.LICENSE", "text/plain"),
}
LOGIN_PATH = "/login"
#: lifetime of the login cookie [s]
COOKIE_MAX_AGE_S = 12 * 3600


class LoginRequiredError(Exception):
    """A page was requested without a valid token: send the browser to the login form."""

    def __init__(self, next_url: str, detail: str) -> None:
        super().__init__(next_url)
        self.next_url = next_url
        self.detail = detail


class PageAuthorizer(Authorizer):
    """:class:`Authorizer` for HTML pages: a browser (``Accept: text/html``) without a valid
    token is sent to ``/login``; other clients get the usual 401 problem."""

    def __call__(self, request: Request) -> Principal:
        try:
            return super().__call__(request)
        except UnauthorizedError as exc:
            target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
            raise LoginRequiredError(target, exc.detail) from None


page_read = PageAuthorizer("read")

templates = Jinja2Templates(directory=str(HERE / "templates"))

router = APIRouter(tags=["dashboard"], route_class=AuthFirstRoute)


def _db(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


def _cache(request: Request) -> data.FigureCache:
    cache: data.FigureCache = request.app.state.dashboard_cache
    return cache


def _context(request: Request, principal: Principal, **extra: Any) -> dict[str, Any]:
    return {
        "principal": principal,
        "is_admin": principal.role == "admin",
        "static": lambda name: f"/dashboard/static/{name}",
        **extra,
    }


# ---------------------------------------------------------------------- pages


@router.get("/", response_class=HTMLResponse, summary="Dashboard: bridges and alarms (read)")
async def index_page(
    request: Request, principal: Annotated[Principal, Depends(page_read)]
) -> HTMLResponse:
    """The bridges with their state and the live alarm list."""
    return templates.TemplateResponse(
        request, "index.html", _context(request, principal, title="Bridges")
    )


@router.get(
    "/bridges/{bridge_id}",
    response_class=HTMLResponse,
    responses={
        404: {
            "description": "Unknown bridge: an HTML page for a browser, else a problem document",
            "content": {"text/html": {}, "application/problem+json": {}},
        }
    },
    summary="Dashboard: one bridge's figures (read)",
)
async def bridge_page(
    bridge_id: BridgeId, request: Request, principal: Annotated[Principal, Depends(page_read)]
) -> HTMLResponse:
    """S.I. (Fig. 14), location (Fig. 15), baseline moduli (Fig. 13), |ΔM| (Fig. 9), alarms.

    An unknown bridge is a 404: an HTML page for a browser (``Accept: text/html``), the usual
    problem document for other clients."""
    if not await anyio.to_thread.run_sync(_bridge_exists, _db(request), bridge_id):
        if "text/html" not in request.headers.get("accept", ""):
            raise NotFoundError(f"unknown bridge '{bridge_id}'")
        return templates.TemplateResponse(
            request,
            "not_found.html",
            _context(
                request, principal, title="Not found", message=f"unknown bridge '{bridge_id}'"
            ),
            status_code=404,
        )
    return templates.TemplateResponse(
        request,
        "bridge.html",
        _context(request, principal, title=bridge_id, bridge_id=bridge_id),
    )


def _bridge_exists(db: Database, bridge_id: str) -> bool:
    with db.read() as session:
        return repository.get_bridge(session=session, bridge_id=bridge_id) is not None


@router.get("/dashboard/static/{name}", summary="Dashboard scripts and styles (read)")
async def static_file(name: str, _p: Annotated[Principal, Depends(page_read)]) -> Response:
    """The dashboard's JavaScript and CSS, and the vendored uPlot (no CDN)."""
    found = STATIC_FILES.get(name)
    if found is None:
        raise NotFoundError(f"no dashboard file {name!r}")
    path, media = found
    return FileResponse(
        STATIC_DIR / path, media_type=media, headers={"Cache-Control": "private, max-age=300"}
    )


def _safe_next(value: str | None) -> str:
    """Only local absolute paths (no scheme, no host, no ``//``, and no whitespace or control
    character, which a browser drops from a link: ``/\t/host`` is ``//host``)."""
    if not value or not value.startswith("/") or value.startswith("//") or "\\" in value:
        return "/"
    if any(c.isspace() or not c.isprintable() for c in value):
        return "/"
    return value


def _open_mode(db: Database) -> bool:
    with db.read() as session:
        return repository.count_tokens(session=session, include_revoked=True) == 0


async def login_form(request: Request) -> Response:
    """Public: a form that puts a token into the dashboard's HttpOnly cookie."""
    next_url = _safe_next(request.query_params.get("next"))
    open_mode = await anyio.to_thread.run_sync(_open_mode, _db(request))
    return templates.TemplateResponse(
        request,
        "login.html",
        {"next": next_url, "error": None, "open_mode": open_mode, "title": "Log in"},
    )


def _check_token(db: Database, token: str) -> str | None:
    with db.read() as session:
        row = repository.find_token(session=session, token=token)
        return None if row is None else str(row.role)


async def login(request: Request) -> Response:
    """Public: a valid ``read`` or ``admin`` token is stored in the cookie."""
    form = await request.form()
    token = str(form.get("token") or "").strip()
    next_url = _safe_next(str(form.get("next") or "/"))
    refusal = auth.cross_site_refusal(request)
    if refusal is not None:  # login CSRF: another site logging the browser in as someone else
        return templates.TemplateResponse(
            request,
            "login.html",
            {"next": "/", "error": f"refused: {refusal[1]}", "open_mode": False, "title": "Log in"},
            status_code=403,
        )
    role = None
    if 0 < len(token) <= 200:
        role = await anyio.to_thread.run_sync(_check_token, _db(request), token)
    if role is None or role == "ingest":
        error = (
            "an ingest token cannot read the dashboard: use a read or admin token"
            if role == "ingest"
            else "unknown or revoked token"
        )
        return templates.TemplateResponse(
            request,
            "login.html",
            {"next": next_url, "error": error, "open_mode": False, "title": "Log in"},
            status_code=401,
        )
    response = RedirectResponse(next_url, status_code=303)
    secure = request.url.scheme == "https" or request.headers.get("x-forwarded-proto") == "https"
    response.set_cookie(
        auth.TOKEN_COOKIE,
        token,
        max_age=COOKIE_MAX_AGE_S,
        httponly=True,
        samesite="strict",
        secure=secure,
        path="/",
    )
    return response


@router.post("/logout", summary="Dashboard logout (read)")
async def logout(_p: Annotated[Principal, Depends(page_read)]) -> Response:
    """Forget the cookie."""
    response = RedirectResponse("/login", status_code=303)
    response.delete_cookie(auth.TOKEN_COOKIE, path="/")
    return response


# ---------------------------------------------------------------------- figure data

_ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"description": d, "content": {"application/problem+json": {}}}
    for s, d in {
        401: "No or unknown token",
        403: "Wrong role",
        404: "Unknown bridge",
        409: "Baseline not established yet",
        422: "Invalid parameters",
    }.items()
}


@router.get(
    "/v1/bridges/{bridge_id}/baseline/moduli",
    responses=_ERRORS,
    summary="Baseline mean CWT moduli over distance from the recording start (read)",
    tags=["figures"],
)
async def get_baseline_moduli(
    bridge_id: BridgeId,
    request: Request,
    _p: Annotated[Principal, Depends(auth.require_read)],
) -> dict[str, Any]:
    """Fig. 13: ``mean_moduli[f][x]`` (Eq. 9 over the baseline) with ``frequencies_hz`` [Hz],
    ``positions_m`` from the recording start [m], the estimated ``bridge_start_m`` and
    ``bridge_end_m`` [m] and ``pier_positions_m`` from the bridge start [m]."""
    return await anyio.to_thread.run_sync(
        data.baseline_moduli, _db(request), bridge_id, _cache(request)
    )


@router.get(
    "/v1/bridges/{bridge_id}/delta-moduli",
    responses=_ERRORS,
    summary="|M_healthy − M_batch| of the newest batch over frequency and position (read)",
    tags=["figures"],
)
async def get_delta_moduli(
    bridge_id: BridgeId,
    request: Request,
    _p: Annotated[Principal, Depends(auth.require_read)],
    batch_size: Annotated[int, Depends(computed_batch_size)],
) -> dict[str, Any]:
    """Fig. 9: ``delta_moduli[f][x]`` = C of Eq. 10 for the newest ``batch_size`` processed
    events, ``positions_m`` from the bridge start [m], and ``profile`` = S of Eq. 11."""
    return await anyio.to_thread.run_sync(
        data.delta_moduli, _db(request), bridge_id, batch_size, _cache(request)
    )


@router.get(
    "/v1/dashboard/bridges",
    responses=_ERRORS,
    summary="Every bridge's status with its newest event's times (read)",
    tags=["bridges"],
)
async def get_bridge_summaries(
    request: Request, _p: Annotated[Principal, Depends(auth.require_read)]
) -> dict[str, Any]:
    """``GET /v1/bridges`` documents plus ``last_event`` {sequence, recorded_at, received_at}
    and ``driving_indicator``."""
    return await anyio.to_thread.run_sync(data.bridge_summaries, _db(request))


@router.get(
    "/v1/dashboard/alarms",
    responses=_ERRORS,
    summary="Every alarm in its current state, with the feed cursor (read)",
    tags=["alarms"],
)
async def get_alarm_list(
    request: Request,
    _p: Annotated[Principal, Depends(auth.require_read)],
    bridge_id: Annotated[
        str | None, Query(max_length=64, pattern=BRIDGE_ID_PATTERN, description="Only this bridge.")
    ] = None,
) -> dict[str, Any]:
    """``alarms`` (oldest first) and ``cursor``: follow ``/v1/alarms/stream?after=cursor``."""
    return await anyio.to_thread.run_sync(data.alarm_list, _db(request), bridge_id)


def mount_dashboard(app: FastAPI, settings: Settings) -> None:
    """Add the dashboard to an app built by :func:`service.app.create_app`.

    Parameters
    ----------
    app : FastAPI
        The service application.
    settings : Settings
        Its configuration (unused for now; kept so the dashboard can grow options).
    """
    del settings
    app.state.dashboard_cache = data.FigureCache()
    app.include_router(router)
    # The login form is a plain route, not an API operation: deliberately public (see above).
    app.router.routes.append(Route(LOGIN_PATH, login_form, methods=["GET"], name="login_form"))
    app.router.routes.append(Route(LOGIN_PATH, login, methods=["POST"], name="login"))

    async def _to_login(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, LoginRequiredError)
        if "text/html" in request.headers.get("accept", ""):
            target = f"{LOGIN_PATH}?next={quote(exc.next_url, safe='/')}"
            return RedirectResponse(target, status_code=303)
        return error_response(UnauthorizedError(exc.detail), instance=request.url.path)

    app.add_exception_handler(LoginRequiredError, _to_login)
