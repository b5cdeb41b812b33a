"""Reading request bodies with a size limit (also for chunked bodies), a media-type check and
the refusal of duplicate object keys."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

import anyio.to_thread
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException
from starlette.responses import Response

from service.auth import Authorizer
from service.errors import (
    BadRequestError,
    InvalidContentError,
    PayloadTooLargeError,
    UnsupportedMediaTypeError,
)
from service.jsonkeys import duplicate_key

JSON_TYPES = ("application/json",)
NDJSON_TYPES = ("application/x-ndjson", "application/ndjson", "application/jsonl")


def media_type(request: Request) -> str:
    """The request's media type, lower-case, without parameters."""
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def require_media_type(request: Request, allowed: tuple[str, ...]) -> str:
    """The media type if allowed, else 415 naming what is accepted."""
    mt = media_type(request)
    if mt in allowed or (mt.endswith("+json") and "application/json" in allowed):
        return mt
    raise UnsupportedMediaTypeError(
        f"Content-Type '{mt or '(none)'}' is not accepted; use {' or '.join(allowed)}",
        errors=[{"field": "Content-Type", "message": f"expected {' or '.join(allowed)}"}],
    )


def duplicate_key_error(path: str) -> BadRequestError:
    """The 400 of a JSON body with a duplicate key (which value counts would be a guess)."""
    return BadRequestError(
        f"the body is not acceptable JSON: the key '{path}' appears twice in one object",
        errors=[{"field": path, "message": "duplicate key"}],
    )


def refuse_duplicate_keys(body: bytes) -> None:
    """400 naming the first duplicated key of the JSON text ``body``, if any."""
    path = duplicate_key(body)
    if path is not None:
        raise duplicate_key_error(path)


def repeated_query_parameter_error(name: str, count: int) -> BadRequestError:
    """The 400 of a query parameter given more than once (which value counts would be a guess:
    ``?limit=5&limit=500`` had been answered with the last)."""
    return BadRequestError(
        f"the query parameter '{name}' is given {count} times; give it once",
        errors=[{"field": name, "message": "given more than once"}],
    )


def repeated_query_parameter(request: Request, declared: frozenset[str]) -> tuple[str, int] | None:
    """The first of the ``declared`` query parameters that ``request`` gives more than once,
    and how often, or None (parameters the route does not declare are not looked at)."""
    counts: dict[str, int] = {}
    for name, _ in request.query_params.multi_items():
        if name in declared:
            counts[name] = counts.get(name, 0) + 1
    for name, count in counts.items():
        if count > 1:
            return name, count
    return None


def _unparsed_body(exc: Exception) -> bool:
    """Whether FastAPI refused the body while parsing it as JSON, before any dependency ran:
    a syntax error (``json_invalid``), or nesting or an integer too large to parse (its 400)."""
    if isinstance(exc, RequestValidationError):
        return any(e.get("type") == "json_invalid" for e in exc.errors())
    return isinstance(exc, HTTPException) and exc.status_code == 400


class AuthFirstRoute(APIRoute):
    """A route whose 401/403 come before anything about its body or query, and which refuses a
    query parameter it declares given twice (400, :func:`repeated_query_parameter_error`).

    FastAPI parses a JSON body before it runs the route's dependencies, so a body that is not
    JSON was answered 400 before the caller was authenticated; routes with a model body
    (``PUT /v1/bridges/{id}``, ``…/score``, ack, resolve) then told an anonymous caller about
    the body first. When parsing fails, this runs the route's :class:`Authorizer` first and
    lets its 401/403 win; an authorised caller still gets the 400."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        authorizers: list[Authorizer] = []
        # every query parameter the route or its dependencies declare takes one value
        names: set[str] = set()
        stack = [self.dependant]
        while stack:  # the route, its dependencies and theirs
            dep = stack.pop()
            if isinstance(dep.call, Authorizer):
                authorizers.append(dep.call)
            names.update(param.alias for param in dep.query_params)
            stack.extend(dep.dependencies)
        declared = frozenset(names)
        if not authorizers and not declared:
            return handler

        async def authenticated_first(request: Request) -> Response:
            repeated = repeated_query_parameter(request, declared)
            if repeated is not None:
                for authorize in authorizers:
                    await anyio.to_thread.run_sync(authorize, request)
                raise repeated_query_parameter_error(*repeated)
            try:
                return await handler(request)
            except (RequestValidationError, HTTPException) as exc:
                if _unparsed_body(exc):
                    for authorize in authorizers:
                        await anyio.to_thread.run_sync(authorize, request)
                raise

        return authenticated_first


async def json_body(request: Request) -> None:
    """Dependency of the routes whose body is JSON: 415 for any other (or no) Content-Type,
    400 for an object with a duplicate key.

    Declare it after the route's auth dependency, so that 401/403 come first; FastAPI calls it
    before it validates the body, so a JSON body sent as ``text/plain`` is a 415, not a 422.
    """
    require_media_type(request, JSON_TYPES)
    await anyio.to_thread.run_sync(refuse_duplicate_keys, await request.body())


async def optional_json_body(request: Request) -> None:
    """Like :func:`json_body` for routes whose body is optional: a request without a body needs
    no Content-Type; one with a body must declare it as JSON."""
    body = await request.body()
    if body:
        require_media_type(request, JSON_TYPES)
        await anyio.to_thread.run_sync(refuse_duplicate_keys, body)
        if body.strip(b" \t\n\r") == b"null":
            # FastAPI takes a JSON null for an optional body as no body at all: a body that
            # is there must be the object the route documents
            raise InvalidContentError(
                "the body is JSON null: send an object, or no body at all",
                errors=[{"field": "body", "message": "must be an object, not null"}],
            )


async def read_limited(request: Request, *, limit_bytes: int) -> bytes:
    """The whole body, or 413 as soon as it exceeds ``limit_bytes`` (Content-Length or not)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit_bytes:
        raise PayloadTooLargeError(
            f"body of {int(declared)} bytes is over the limit of {limit_bytes} bytes"
        )
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit_bytes:
            raise PayloadTooLargeError(f"body is over the limit of {limit_bytes} bytes")
        chunks.append(chunk)
    return b"".join(chunks)
