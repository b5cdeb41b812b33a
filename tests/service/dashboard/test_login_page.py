"""The login page's hint: the command it shows for making a token works as shown."""

from __future__ import annotations

import html
import re
import shlex

import httpx
import pytest
from typer.testing import CliRunner

from scourwatch.cli import build_app
from service.app import create_app
from service.config import Settings
from storage import migrate


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.mark.anyio
async def test_the_token_command_on_the_login_page_works(sqlite_url: str) -> None:
    """It said ``token create --role read NAME``, which fails (the name is ``--name NAME``)."""
    migrate.upgrade(sqlite_url)
    app = create_app(Settings(database_url=sqlite_url, background_processing=False))
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50000))
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as c:
            page = await c.get("/login")
    assert page.status_code == 200
    [shown] = re.findall(r"<code>(scourwatch token create [^<]*)</code>", page.text)
    args = shlex.split(html.unescape(shown).replace("NAME", "alice"))[1:]
    result = CliRunner().invoke(build_app(), [*args, "--db", sqlite_url])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip().startswith("sw_")
    listed = CliRunner().invoke(build_app(), ["token", "list", "--db", sqlite_url])
    assert "\tread\tactive\talice" in listed.stdout
