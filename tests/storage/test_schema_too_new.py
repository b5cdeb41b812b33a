"""A database migrated by a newer release (a revision this one does not know): every command
says so and what to do, nothing is touched, and ``serve --upgrade`` (the Docker image's
default) stops with that message instead of Alembic's traceback."""

from __future__ import annotations

import pytest
import sqlalchemy as sa
from typer.testing import CliRunner

from service.cli import app as cli_app
from storage import migrate
from storage.db import make_engine

NEWER = "0999"


def _newer(url: str) -> None:
    migrate.upgrade(url)
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE alembic_version SET version_num = :v"), {"v": NEWER})
    finally:
        engine.dispose()


def test_ensure_current_refuses_a_newer_schema_without_touching_it(database_url: str) -> None:
    _newer(database_url)
    for auto_upgrade in (False, True):
        with pytest.raises(migrate.SchemaTooNewError) as info:
            migrate.ensure_current(database_url, auto_upgrade=auto_upgrade)
        message = str(info.value)
        assert f"revision {NEWER}, newer than this release knows" in message, message
        assert "db upgrade" not in message  # upgrading cannot help
    assert migrate.current_revision(database_url) == NEWER


@pytest.mark.parametrize(
    "command",
    [
        ("serve", "--upgrade"),
        ("serve",),
        ("db", "upgrade"),
        ("db", "downgrade", "0001"),
        ("db", "current"),
        ("db", "check"),
    ],
)
def test_every_command_names_a_newer_schema(sqlite_url: str, command: tuple[str, ...]) -> None:
    _newer(sqlite_url)
    result = CliRunner().invoke(cli_app, [*command, "--db", sqlite_url])
    assert result.exit_code in (1, 2), result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert f"revision {NEWER}, newer than this release knows" in result.stderr, result.output
    assert "db upgrade" not in result.stderr
    assert migrate.current_revision(sqlite_url) == NEWER
