"""Bearer-token authentication with the roles ``ingest``, ``read`` and ``admin``.

Tokens are stored as SHA-256 hashes (:mod:`storage.repository`). ``admin`` may do everything;
``read`` may read; ``ingest`` may only post events. When no token was ever created (a revoked
one counts: revoking every token locks the service, it never opens it) the service is in *open
loopback* mode: requests from 127.0.0.1/::1 act as admin, others get 401 (and ``scourwatch
serve`` refuses to bind a non-loopback address). A browser on the same machine is a loopback
client too, so open mode also checks what a web page cannot forge: the ``Host`` must name the
loopback (a DNS-rebinding page's requests carry its own host name), and a request other than
GET/HEAD that a browser marks as coming from another origin (``Origin``, ``Sec-Fetch-Site``)
is refused (a cross-site form posting to the service: CSRF).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from urllib.parse import urlsplit

from fastapi import Request

from service.errors import ForbiddenError, UnauthorizedError
from storage import repository
from storage.db import Database

ROLES = ("ingest", "read", "admin")
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "::1", "localhost"})
#: HttpOnly cookie set by the dashboard's login form; browsers cannot send the header on page
#: loads or EventSource. Unsafe methods use it only with the dashboard's own header (a
#: cross-site form cannot set it: CSRF), and the cookie is SameSite=Strict.
TOKEN_COOKIE = "scourwatch_token"
DASHBOARD_HEADER = "x-scourwatch-dashboard"


def _authorization(request: Request) -> str:
    """The Authorization header, else ``Bearer <cookie>`` (see :data:`TOKEN_COOKIE`)."""
    header = request.headers.get("authorization", "")
    cookie = request.cookies.get(TOKEN_COOKIE, "")
    if header or not cookie:
        return header
    if request.method in ("GET", "HEAD") or request.headers.get(DASHBOARD_HEADER) == "1":
        return f"Bearer {cookie}"
    return ""


def _host_name(host: str) -> str:
    """The name in a ``Host`` header or an origin's authority, without the port."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    name = host.rsplit(":", 1)[0] if host.count(":") == 1 else host
    return name.removesuffix(".")  # "localhost." is the same name


def _open_mode_refusal(request: Request) -> tuple[str, str] | None:
    """``(header, why)`` when a loopback request must not act as admin in open mode."""
    host = request.headers.get("host", "")
    # no Host at all (HTTP/1.0) is no browser's request: a browser always names the host
    if host and _host_name(host) not in LOOPBACK_HOSTS:
        return "Host", (
            f"Host {host[:80]!r} is not a loopback name: without tokens the service answers only "
            "requests addressed to 127.0.0.1, [::1] or localhost"
        )
    if request.method in ("GET", "HEAD", "OPTIONS"):
        return None
    return cross_site_refusal(request)


def cross_site_refusal(request: Request) -> tuple[str, str] | None:
    """``(header, why)`` when a browser marks the request as sent by a page of another origin.

    ``Sec-Fetch-Site`` (which the browser sets and a page cannot) decides when present: only
    ``same-origin`` and ``none`` (typed or bookmarked) pass, which also holds behind a proxy
    that rewrites ``Host``; without it, an ``Origin`` must match the request's own scheme and
    ``Host``. A client that sends neither (curl, the CLI) is no web page and passes.
    """
    fetch_site = request.headers.get("sec-fetch-site", "")
    if fetch_site:
        if fetch_site in ("same-origin", "none"):
            return None
        return "Sec-Fetch-Site", f"a {fetch_site[:40]} request from a web page may not do this"
    origin = request.headers.get("origin", "")
    if origin:
        host = request.headers.get("host", "").strip().lower()
        parts = urlsplit(origin)
        # behind a TLS proxy the page is https:// while this request is http://
        schemes = {request.url.scheme, request.headers.get("x-forwarded-proto", "").lower()}
        if parts.scheme not in schemes or parts.netloc.lower() != host:
            return (
                "Origin",
                f"a request from a page of another origin ({origin[:80]!r}) may not do this",
            )
    return None


def new_token() -> str:
    """A fresh random bearer token (``sw_`` + 43 URL-safe characters, 256 bits)."""
    return "sw_" + secrets.token_urlsafe(32)


@dataclass(frozen=True)
class Principal:
    """Who is calling."""

    name: str
    role: str


class Authorizer:
    """FastAPI dependency: the caller must hold one of ``roles`` (admin always may).

    The role matrix test finds these instances in every route's dependencies.
    """

    def __init__(self, *roles: str) -> None:
        unknown = set(roles) - set(ROLES)
        if unknown:
            raise ValueError(f"unknown roles {sorted(unknown)}")
        self.roles = frozenset(roles) | {"admin"}

    def __call__(self, request: Request) -> Principal:
        db: Database = request.app.state.db
        header = _authorization(request)
        scheme, _, token = header.partition(" ")
        if not header:
            with db.read() as session:
                open_mode = repository.count_tokens(session=session, include_revoked=True) == 0
            client = request.client.host if request.client else ""
            if open_mode and client in LOOPBACK_HOSTS:
                refusal = _open_mode_refusal(request)
                if refusal is not None:
                    field, why = refusal
                    raise ForbiddenError(
                        f"open loopback mode (no token exists): {why}; or use a token "
                        "(`scourwatch token create`)",
                        errors=[{"field": field, "message": why}],
                    )
                return Principal(name="loopback", role="admin")
            raise UnauthorizedError("missing bearer token (Authorization: Bearer TOKEN)")
        if scheme.lower() != "bearer" or not token.strip():
            raise UnauthorizedError("the Authorization header must be 'Bearer TOKEN'")
        with db.read() as session:
            row = repository.find_token(session=session, token=token.strip())
            if row is None:
                raise UnauthorizedError("unknown or revoked token")
            principal = Principal(name=row.name, role=row.role)
        if principal.role not in self.roles:
            allowed = ", ".join(sorted(self.roles))
            raise ForbiddenError(
                f"role '{principal.role}' may not use this route (needs {allowed})"
            )
        return principal


require_admin = Authorizer("admin")
require_read = Authorizer("read")
require_ingest = Authorizer("ingest")
