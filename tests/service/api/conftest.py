"""Fixtures of the HTTP API tests: an in-process app (httpx.ASGITransport) on SQLite and
PostgreSQL, tokens of every role, synthetic but valid wire events."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from typing import Any

import httpx
import pytest
from api_support import BRIDGE, Api, make_event  # noqa: F401  (re-exported for fixtures)

from service.app import create_app
from service.auth import new_token
from service.config import Settings
from storage import migrate, repository


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def settings(database_url: str) -> Settings:
    migrate.upgrade(database_url)
    return Settings(database_url=database_url, background_processing=False, gap_timeout_s=3600)


def _tokens(db_url: str) -> dict[str, str]:
    from storage.db import open_database

    db = open_database(db_url)
    tokens = {}
    try:
        with db.write() as session:
            for role in ("ingest", "read", "admin"):
                tokens[role] = new_token()
                repository.add_token(session=session, token=tokens[role], role=role, name=role)
    finally:
        db.dispose()
    return tokens


@pytest.fixture
async def api_factory(
    settings: Settings,
) -> AsyncIterator[Callable[..., Any]]:
    """Build an :class:`Api` (``with_tokens=False``: the open loopback mode, which answers
    only a loopback ``Host``: ``base_url="http://127.0.0.1:8000"``)."""
    from contextlib import AsyncExitStack

    async with AsyncExitStack() as stack:

        async def make(
            *,
            with_tokens: bool = True,
            client_host: str = "127.0.0.1",
            base_url: str = "http://testserver",
            **overrides: Any,
        ) -> Api:
            s = settings.model_copy(update=overrides)
            tokens = _tokens(s.resolved_database_url()) if with_tokens else {}
            app = create_app(s)
            await stack.enter_async_context(app.router.lifespan_context(app))
            transport = httpx.ASGITransport(app=app, client=(client_host, 50000))
            client = await stack.enter_async_context(
                httpx.AsyncClient(transport=transport, base_url=base_url)
            )
            return Api(app=app, client=client, tokens=tokens)

        yield make


@pytest.fixture
async def api(api_factory: Callable[..., Any]) -> Api:
    """An app with tokens of every role and the bridge ``b1`` registered."""
    a: Api = await api_factory()
    r = await a.client.put("/v1/bridges/b1", json=BRIDGE, headers=a.auth())
    assert r.status_code == 201, r.text
    return a
