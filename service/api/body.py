"""Reading request bodies with a size limit (also for chunked bodies) and a media-type check."""

from __future__ import annotations

from fastapi import Request

from service.errors import PayloadTooLargeError, UnsupportedMediaTypeError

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


async def json_body(request: Request) -> None:
    """Dependency of the routes whose body is JSON: 415 for any other (or no) Content-Type.

    Declare it after the route's auth dependency, so that 401/403 come first; FastAPI calls it
    before it validates the body, so a JSON body sent as ``text/plain`` is a 415, not a 422.
    """
    require_media_type(request, JSON_TYPES)


async def optional_json_body(request: Request) -> None:
    """Like :func:`json_body` for routes whose body is optional: a request without a body needs
    no Content-Type; one with a body must declare it as JSON."""
    if await request.body():
        require_media_type(request, JSON_TYPES)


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
