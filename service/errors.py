"""Service errors and their one mapping to RFC 9457 problem details.

Every failure the API reports is a :class:`ServiceError` subclass with its HTTP status; the
handlers installed by :func:`install_handlers` render them (and FastAPI's own validation errors)
as ``application/problem+json`` bodies ``{"type", "title", "status", "detail", "instance",
"errors": [{"field", "message"}]}``. A database that cannot be used (unreachable, read-only,
full, locked past the busy timeout) is a 503 with ``Retry-After``; other unexpected exceptions
become a bare 500 without a trace.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from sqlalchemy.exc import DBAPIError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import JSONResponse
from starlette.routing import Match

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_BASE = "https://scourwatch.example/problems/"

logger = logging.getLogger("scourwatch.service")


class ServiceError(Exception):
    """Base of the service's error hierarchy; ``status`` is the HTTP status."""

    status = 500
    title = "Internal Server Error"
    slug = "internal"

    def __init__(
        self,
        detail: str,
        *,
        errors: Sequence[dict[str, str]] = (),
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        self.errors = list(errors)
        self.headers = headers or {}


class BadRequestError(ServiceError):
    """Malformed request (e.g. malformed JSON)."""

    status, title, slug = 400, "Bad Request", "bad-request"


class UnauthorizedError(ServiceError):
    """No or an unknown bearer token."""

    status, title, slug = 401, "Unauthorized", "unauthorized"

    def __init__(self, detail: str) -> None:
        super().__init__(detail, headers={"WWW-Authenticate": 'Bearer realm="scourwatch"'})


class ForbiddenError(ServiceError):
    """The token's role may not use this route."""

    status, title, slug = 403, "Forbidden", "forbidden"


class NotFoundError(ServiceError):
    """Unknown bridge, alarm or route."""

    status, title, slug = 404, "Not Found", "not-found"


class ConflictError(ServiceError):
    """The request contradicts what is stored (same event_id, other content; taken sequence)."""

    status, title, slug = 409, "Conflict", "conflict"


class PreconditionFailedError(ServiceError):
    """A conditional request's precondition does not hold (``If-None-Match: *`` on a resource
    that exists)."""

    status, title, slug = 412, "Precondition Failed", "precondition-failed"


class PayloadTooLargeError(ServiceError):
    """Body over the configured size limit."""

    status, title, slug = 413, "Content Too Large", "too-large"


class UnsupportedMediaTypeError(ServiceError):
    """Wrong ``Content-Type``."""

    status, title, slug = 415, "Unsupported Media Type", "media-type"


class InvalidContentError(ServiceError):
    """Well-formed but unacceptable content; ``errors`` names the fields."""

    status, title, slug = 422, "Unprocessable Content", "invalid"


class NotReadyError(ServiceError):
    """The service cannot serve yet (database unreachable or schema out of date)."""

    status, title, slug = 503, "Service Unavailable", "not-ready"


#: seconds a client should wait before retrying while the database is unavailable
DATABASE_RETRY_AFTER_S = 5

#: SQLSTATE of a write in a read-only transaction (e.g. a PostgreSQL hot standby)
_READ_ONLY_SQLSTATE = "25006"


def database_unavailable(exc: BaseException) -> bool:
    """Whether a database error means the database cannot be used now (worth a retry), not a
    fault of the request or of the service: a lost or refused connection, a read-only, full or
    locked database (SQLAlchemy's ``OperationalError``) or a read-only transaction."""
    if isinstance(exc, OperationalError):
        return True
    if isinstance(exc, DBAPIError):
        return getattr(exc.orig, "sqlstate", None) == _READ_ONLY_SQLSTATE
    return False


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app answers on the request's path, HEAD wherever GET is
    (RFC 9110 §9.3.2; the app answers HEAD as GET), in a fixed order."""
    order = ("GET", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")
    allowed = [
        method
        for method in order
        if any(
            route.matches({**request.scope, "method": method})[0] == Match.FULL
            for route in request.app.router.routes
        )
    ]
    if "GET" in allowed:
        allowed.insert(1, "HEAD")
    return allowed


def field_path(loc: Iterable[Any]) -> str:
    """``("body", "accel_m_s2", 17)`` -> ``"accel_m_s2[17]"``."""
    out = ""
    for part in loc:
        if part in ("body", "query", "path", "header") and out == "":
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "body"


def pydantic_errors(errors: Iterable[dict[str, Any]], *, prefix: str = "") -> list[dict[str, str]]:
    """Pydantic error dicts -> ``[{"field", "message"}]`` (never echoing huge inputs)."""
    out = []
    for err in errors:
        field = field_path(err.get("loc", ()))
        if prefix:
            field = prefix if field == "body" else f"{prefix}.{field}"
        out.append({"field": field, "message": str(err.get("msg", "invalid"))})
    return out


class ProblemResponse(JSONResponse):
    """A problem document. Its strings may quote the request (a field name, a key), and JSON
    lets a request carry a lone surrogate (``"\\udc00"``), which UTF-8 cannot encode: such a
    character is written back as the same ``\\uXXXX`` escape instead of failing into a 500."""

    media_type = PROBLEM_MEDIA_TYPE

    def render(self, content: Any) -> bytes:
        text = json.dumps(content, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
        return text.encode("utf-8", errors="backslashreplace")


def problem(
    *,
    status: int,
    title: str,
    detail: str,
    instance: str,
    slug: str,
    errors: Sequence[dict[str, str]] = (),
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """A problem-details response."""
    body: dict[str, Any] = {
        "type": PROBLEM_BASE + slug,
        "title": title,
        "status": status,
        "detail": detail,
        "instance": instance,
    }
    if errors:
        body["errors"] = list(errors)
    return ProblemResponse(body, status_code=status, headers=headers)


def error_response(exc: ServiceError, *, instance: str) -> JSONResponse:
    """The problem response of a service error."""
    return problem(
        status=exc.status,
        title=exc.title,
        detail=exc.detail,
        instance=instance,
        slug=exc.slug,
        errors=exc.errors,
        headers=exc.headers,
    )


_STATUS_SLUGS = {
    400: ("Bad Request", "bad-request"),
    401: ("Unauthorized", "unauthorized"),
    403: ("Forbidden", "forbidden"),
    404: ("Not Found", "not-found"),
    405: ("Method Not Allowed", "method-not-allowed"),
    406: ("Not Acceptable", "not-acceptable"),
    409: ("Conflict", "conflict"),
    412: ("Precondition Failed", "precondition-failed"),
    413: ("Content Too Large", "too-large"),
    415: ("Unsupported Media Type", "media-type"),
    422: ("Unprocessable Content", "invalid"),
}


def _log_failure(request: Request, what: str, error: str) -> None:
    """Log a failed request as ``<what> on <METHOD> <path>``, with the request id."""
    logger.error(
        "%s on %s %s",
        what,
        request.method,
        request.url.path,
        extra={
            "request_id": getattr(request.state, "request_id", None),
            "method": request.method,
            "path": request.url.path,
            "error": error,
        },
    )


#: FastAPI's 400 detail for a body its JSON parser raised on (other than a syntax error)
_FASTAPI_BODY_PARSE_ERROR = "There was an error parsing the body"


async def unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    """The bare 500 of an unexpected failure: its type is logged, no trace, no message that
    might carry data or secrets. The request middleware (``service.app``) calls it too, so the
    answer carries its X-Request-ID and is counted."""
    _log_failure(request, f"unexpected {type(exc).__name__}", type(exc).__name__)
    return problem(
        status=500,
        title="Internal Server Error",
        detail="unexpected server error; it has been logged",
        instance=request.url.path,
        slug="internal",
    )


def install_handlers(app: FastAPI) -> None:
    """Map every error to problem details, in one place."""

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc, instance=request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = pydantic_errors(exc.errors())
        json_invalid = any(e.get("type") == "json_invalid" for e in exc.errors())
        if json_invalid:
            return problem(
                status=400,
                title="Bad Request",
                detail="the body is not valid JSON",
                instance=request.url.path,
                slug="bad-request",
                errors=[{"field": "body", "message": "malformed JSON"}],
            )
        fields = ", ".join(sorted({e["field"] for e in errors}))
        return problem(
            status=422,
            title="Unprocessable Content",
            detail=f"invalid request: {fields}",
            instance=request.url.path,
            slug="invalid",
            errors=errors,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        title, slug = _STATUS_SLUGS.get(exc.status_code, ("Error", "error"))
        if exc.status_code == 400 and exc.detail == _FASTAPI_BODY_PARSE_ERROR:
            # JSON that the parser refuses beyond its syntax (an integer of more than 4300
            # digits, nesting deeper than the recursion limit): named as the body's fault
            return problem(
                status=400,
                title="Bad Request",
                detail="the body is not valid JSON, or beyond the parser's limits (an integer "
                "of more than 4300 digits, nesting deeper than about 1000 levels)",
                instance=request.url.path,
                slug="bad-request",
                errors=[{"field": "body", "message": "malformed JSON"}],
            )
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            # Starlette names the methods of the first route that matched the path only
            # (DELETE /v1/bridges/b1 had answered "Allow: PUT", not GET, HEAD and PUT)
            headers["Allow"] = ", ".join(allowed_methods(request))
        return problem(
            status=exc.status_code,
            title=title,
            detail=str(exc.detail),
            instance=request.url.path,
            slug=slug,
            headers=headers,
        )

    app.add_exception_handler(Exception, unexpected_error)

    @app.exception_handler(DBAPIError)
    async def _database_error(request: Request, exc: DBAPIError) -> JSONResponse:
        if not database_unavailable(exc):
            return await unexpected_error(request, exc)
        name = type(exc.orig).__name__
        _log_failure(request, f"database unavailable ({name})", name)
        return problem(
            status=503,
            title="Service Unavailable",
            detail=(
                "the database is unavailable (unreachable, read-only, full or busy); this "
                "request was not completed: retry it later (an event already stored is then "
                "answered as a duplicate, 200)"
            ),
            instance=request.url.path,
            slug="database-unavailable",
            headers={"Retry-After": str(DATABASE_RETRY_AFTER_S)},
        )
