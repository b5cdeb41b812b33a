"""Alembic migrations shipped inside the package (storage/alembic.ini, storage/migrations)."""

from __future__ import annotations

from importlib.resources import files

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.script.revision import RevisionError
from alembic.util import CommandError

from storage.db import make_engine


class SchemaOutOfDateError(RuntimeError):
    """The database schema is not at the migrations' head revision."""


class SchemaTooNewError(SchemaOutOfDateError):
    """The database schema is at a revision this release does not know (a newer release
    migrated it): no migration of this release applies to it."""


def alembic_config(url: str) -> Config:
    """The Alembic configuration of the installed package, pointed at ``url``."""
    config = Config(str(files("storage") / "alembic.ini"))
    config.set_main_option("script_location", str(files("storage") / "migrations"))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def head_revision() -> str:
    """The newest migration revision."""
    heads = ScriptDirectory.from_config(alembic_config("sqlite://")).get_heads()
    return str(heads[0])


def known_revisions() -> list[str]:
    """Every migration revision, oldest first."""
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    return [str(r.revision) for r in reversed(list(script.walk_revisions()))]


def is_known_revision(revision: str) -> bool:
    """Whether ``revision`` names a revision of these migrations (``head``, ``base``, an id or
    a unique prefix of one, or a relative step such as ``+1`` or ``head-1``), checked without
    any database."""
    if revision in ("head", "heads", "base"):
        return True
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    relative = revision.lstrip("+-")
    if relative.isdigit() and revision[:1] in "+-":
        return True
    for sep in ("+", "-"):
        anchor, found, step = revision.rpartition(sep)
        if found and anchor and step.isdigit():
            revision = anchor
            break
    if revision in ("head", "heads", "base"):
        return True
    try:
        return bool(script.get_revisions(revision))
    except (RevisionError, CommandError):  # unknown, or a prefix of several
        return False


def current_revision(url: str) -> str | None:
    """The revision the database at ``url`` is at (``None``: no schema)."""
    engine = make_engine(url, write=False)
    try:
        with engine.connect() as conn:
            rev = MigrationContext.configure(conn).get_current_revision()
            conn.rollback()
            return rev
    finally:
        engine.dispose()


def upgrade(url: str, revision: str = "head") -> None:
    """Migrate the database at ``url`` up to ``revision``."""
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str) -> None:
    """Migrate the database at ``url`` down to ``revision``."""
    command.downgrade(alembic_config(url), revision)


def too_new_message(current: str | None) -> str | None:
    """What to do about a schema at ``current``, a revision this release does not know (else
    None)."""
    if current is None or current in known_revisions():
        return None
    head = head_revision()
    return (
        f"database schema is at revision {current}, newer than this release knows (its newest "
        f"is {head}): a newer scourwatch migrated it; run that release, or downgrade the "
        f"database to {head} with it (`scourwatch db downgrade {head}`) first"
    )


def ensure_current(url: str, *, auto_upgrade: bool) -> None:
    """Upgrade (``auto_upgrade``) or refuse an out-of-date schema with a clear message.

    Raises
    ------
    SchemaTooNewError
        For a revision this release does not know (never touched, also with
        ``auto_upgrade``).
    SchemaOutOfDateError
        For an older revision without ``auto_upgrade``.
    """
    current = current_revision(url)
    head = head_revision()
    if current == head:
        return
    too_new = too_new_message(current)
    if too_new is not None:
        raise SchemaTooNewError(too_new)
    if auto_upgrade:
        upgrade(url)
        return
    raise SchemaOutOfDateError(
        f"database schema is at revision {current or 'none (empty database)'}, "
        f"the service needs {head}: run `scourwatch db upgrade --db URL` "
        "or start with SCOURWATCH_AUTO_UPGRADE=true"
    )
