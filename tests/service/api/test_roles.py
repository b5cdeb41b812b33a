"""Role matrix over every route: 401 without a token, 403 with a wrong role, and a failure for
any route that lacks an auth dependency (unless it is deliberately public)."""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import pytest
from api_support import BRIDGE, Api
from fastapi.routing import APIRoute

from service.api.health import PUBLIC_PATHS
from service.auth import Authorizer
from storage import repository

pytestmark = pytest.mark.anyio

ROLES = ("ingest", "read", "admin")


def _authorizers(route: APIRoute) -> list[Authorizer]:
    found = []
    stack = list(route.dependant.dependencies)
    while stack:
        dep = stack.pop()
        if isinstance(dep.call, Authorizer):
            found.append(dep.call)
        stack.extend(dep.dependencies)
    return found


def _walk(routes: list[Any]) -> list[APIRoute]:
    out: list[APIRoute] = []
    for route in routes:
        if isinstance(route, APIRoute):
            out.append(route)
        elif hasattr(route, "original_router"):  # FastAPI's included-router wrapper
            out.extend(_walk(route.original_router.routes))
    return out


def _routes(api: Api) -> list[tuple[str, str, APIRoute]]:
    out = []
    for route in _walk(list(api.app.routes)):
        for method in sorted(route.methods - {"HEAD", "OPTIONS"}):
            out.append((method, route.path, route))
    # nothing escapes the walk: every documented operation is in it
    documented = {(m.upper(), p) for p, ops in api.app.openapi()["paths"].items() for m in ops}
    assert documented <= {(m, p) for m, p, _ in out}
    return out


def _concrete(path: str) -> str:
    if path.endswith("/stream"):
        return path + "?close_after_s=0.2"
    path = re.sub(r"\{event_id\}", "b1-000001", path)
    return re.sub(r"\{alarm_id\}", "1", re.sub(r"\{bridge_id\}", "b1", path))


async def test_every_route_has_an_auth_dependency_or_is_public(api: Api) -> None:
    routes = _routes(api)
    assert len(routes) >= 12
    missing = [f"{m} {p}" for m, p, r in routes if p not in PUBLIC_PATHS and not _authorizers(r)]
    assert missing == [], f"routes without an auth dependency: {missing}"


async def test_role_matrix(api: Api) -> None:
    checked = 0
    for method, path, route in _routes(api):
        if path in PUBLIC_PATHS:
            continue
        [authz] = _authorizers(route)
        url = _concrete(path)
        kwargs: dict[str, Any] = {}
        if method in ("PUT", "POST"):
            kwargs["content"] = b"{}"
            kwargs["headers"] = {"Content-Type": "application/json"}
        r = await api.client.request(method, url, **kwargs)
        assert r.status_code == 401, (method, path, r.status_code)
        assert r.headers["content-type"].startswith("application/problem+json")
        assert "bearer" in r.headers.get("www-authenticate", "").lower()
        bad = await api.client.request(
            method,
            url,
            headers={**kwargs.get("headers", {}), "Authorization": "Bearer nope"},
            content=kwargs.get("content"),
        )
        assert bad.status_code == 401, (method, path)
        for role in ROLES:
            headers = {**kwargs.get("headers", {}), **api.auth(role)}
            r = await api.client.request(
                method, url, headers=headers, content=kwargs.get("content")
            )
            if role in authz.roles:
                assert r.status_code not in (401, 403), (method, path, role, r.text)
            else:
                assert r.status_code == 403, (method, path, role, r.status_code)
                assert "role" in r.json()["detail"]
            checked += 1
    assert checked >= 36


#: bodies FastAPI cannot parse, refused before any dependency runs: a syntax error, and nesting
#: too deep for the JSON parser (its RecursionError becomes FastAPI's own 400)
UNPARSABLE = (b"{bad", b"[" * 100_000)


async def test_an_unparsable_body_is_authenticated_first(api: Api) -> None:
    """401 and 403 come before the 400 of a body that is not JSON, on every route that takes
    one (the routes with a model body had answered an anonymous caller 400)."""
    paths = api.app.openapi()["paths"]

    def takes_json(method: str, path: str) -> bool:
        content = paths.get(path, {}).get(method.lower(), {}).get("requestBody", {})
        return "application/json" in content.get("content", {})

    checked = 0
    for method, path, route in _routes(api):
        if path in PUBLIC_PATHS or not takes_json(method, path):
            continue
        [authz] = _authorizers(route)
        url = _concrete(path)
        for content in UNPARSABLE:
            json_type = {"Content-Type": "application/json"}
            r = await api.client.request(method, url, headers=json_type, content=content)
            assert r.status_code == 401, (method, path, content[:4], r.text)
            for role in ROLES:
                r = await api.client.request(
                    method, url, headers={**json_type, **api.auth(role)}, content=content
                )
                expected = 400 if role in authz.roles else 403
                assert r.status_code == expected, (method, path, role, content[:4], r.text)
                assert r.headers["content-type"].startswith("application/problem+json")
                checked += 1
    assert checked >= 30


async def test_expected_roles(api: Api) -> None:
    expected = {
        ("PUT", "/v1/bridges/{bridge_id}"): {"admin"},
        ("POST", "/v1/bridges/{bridge_id}/events"): {"admin", "ingest"},
        ("POST", "/v1/bridges/{bridge_id}/events:bulk"): {"admin", "ingest"},
        ("GET", "/v1/bridges"): {"admin", "read"},
        ("GET", "/v1/bridges/{bridge_id}/indicator"): {"admin", "read"},
        ("GET", "/v1/bridges/{bridge_id}/events/{event_id}"): {"admin", "read"},
        ("GET", "/v1/alarms"): {"admin", "read"},
        ("POST", "/v1/alarms/{alarm_id}/ack"): {"admin"},
        ("POST", "/v1/alarms/{alarm_id}/resolve"): {"admin"},
        ("GET", "/metrics"): {"admin", "read"},
    }
    table = {(m, p): set(_authorizers(r)[0].roles) for m, p, r in _routes(api) if _authorizers(r)}
    for key, roles in expected.items():
        assert table[key] == roles, key


async def test_public_probes_need_no_token(api: Api) -> None:
    assert (await api.client.get("/healthz")).status_code == 200
    assert (await api.client.get("/readyz")).json()["status"] == "ok"
    assert (await api.client.get("/openapi.json")).status_code == 200


LOCAL = "http://127.0.0.1:8000"


async def test_open_loopback_mode_without_tokens(api_factory: Callable[..., Any]) -> None:
    local: Api = await api_factory(with_tokens=False, base_url=LOCAL)
    assert (await local.client.get("/v1/bridges")).status_code == 200
    assert (await local.client.put("/v1/bridges/b1", json=BRIDGE)).status_code == 201
    for host in ("localhost:8000", "[::1]:8000", "127.0.0.1"):
        assert (await local.client.get("/v1/bridges", headers={"Host": host})).status_code == 200
    remote: Api = await api_factory(with_tokens=False, client_host="10.1.2.3")
    r = await remote.client.get("/v1/bridges")
    assert r.status_code == 401


async def test_revoking_every_token_closes_the_service(api_factory: Callable[..., Any]) -> None:
    """Revoking the last live token had put the service into open loopback mode: every local
    client, without a token, was admin again."""
    a: Api = await api_factory(base_url=LOCAL)
    with a.db.write() as session:
        for row in repository.list_tokens(session=session):
            repository.revoke_token(session=session, token_id=row.id)
    r = await a.client.put("/v1/bridges/b1", json=BRIDGE)
    assert r.status_code == 401, r.text
    assert (await a.client.get("/v1/bridges")).status_code == 401
    assert (await a.client.get("/v1/bridges", headers=a.auth())).status_code == 401
    page = await a.client.get("/login")
    assert "no token exists yet" not in page.text.lower() and page.status_code == 200


async def test_open_mode_answers_no_other_host(api_factory: Callable[..., Any]) -> None:
    """DNS rebinding: a page of evil.example, its name pointed at 127.0.0.1, reads and writes
    through the visitor's browser with its own Host."""
    a: Api = await api_factory(with_tokens=False, base_url=LOCAL)
    for method, path in (("GET", "/v1/bridges"), ("PUT", "/v1/bridges/b1"), ("GET", "/")):
        r = await a.client.request(method, path, json=BRIDGE, headers={"Host": "evil.example:8000"})
        assert r.status_code == 403, (method, path, r.text)
        if path.startswith("/v1"):
            assert r.headers["content-type"] == "application/problem+json"
            assert r.json()["errors"][0]["field"] == "Host"
    assert (await a.client.get("/v1/bridges")).json()["bridges"] == []


async def test_open_mode_refuses_cross_site_writes(api_factory: Callable[..., Any]) -> None:
    """A form on another site posting to the open-mode service (CSRF) had resolved alarms:
    'resolved_by: loopback'. The browser's own headers give it away."""
    a: Api = await api_factory(with_tokens=False, base_url=LOCAL)
    cross = (
        ({"Origin": "http://127.0.0.2:18203"}, "Origin"),
        ({"Origin": "null"}, "Origin"),
        ({"Origin": "http://127.0.0.1:9999"}, "Origin"),
        ({"Sec-Fetch-Site": "cross-site", "Origin": "http://127.0.0.1:8000"}, "Sec-Fetch-Site"),
        ({"Sec-Fetch-Site": "same-site"}, "Sec-Fetch-Site"),
    )
    for headers, field in cross:
        r = await a.client.put("/v1/bridges/b1", json=BRIDGE, headers=headers)
        assert r.status_code == 403 and r.json()["errors"][0]["field"] == field, (headers, r.text)
    assert (await a.client.get("/v1/bridges")).json()["bridges"] == []
    # the dashboard's own page (same origin), and a client that is no browser, may
    same = {"Origin": LOCAL, "Sec-Fetch-Site": "same-origin"}
    assert (await a.client.put("/v1/bridges/b1", json=BRIDGE, headers=same)).status_code == 201
    assert (await a.client.put("/v1/bridges/b2", json=BRIDGE)).status_code == 201
    # reading is no write: a cross-site GET cannot see the answer (no CORS)
    r = await a.client.get("/v1/bridges", headers={"Sec-Fetch-Site": "cross-site"})
    assert r.status_code == 200


async def test_tokens_are_stored_hashed(api: Api) -> None:
    from sqlalchemy import text

    with api.db.read() as session:
        stored = {row[0] for row in session.execute(text("SELECT token_hash FROM api_tokens"))}
    assert not set(api.tokens.values()) & stored
    assert len(stored) == 3
