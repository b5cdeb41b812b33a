"""Bearer-token authentication with the roles ``ingest``, ``read`` and ``admin``.

Tokens are stored as SHA-256 hashes (:mod:`storage.repository`). ``admin`` may do everything;
``read`` may read; ``ingest`` may only post events. When no token exists at all the service is
in *open loopback* mode: requests from 127.0.0.1/::1 act as admin, others get 401 (and
``scourwatch serve`` refuses to bind a non-loopback address).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass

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
                if repository.count_tokens(session=session) == 0:
                    host = request.client.host if request.client else ""
                    if host in LOOPBACK_HOSTS:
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
