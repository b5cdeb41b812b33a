"""Alembic migrations shipped inside the package (storage/alembic.ini, storage/migrations)."""

from __future__ import annotations

import json
import re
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


def _step(revision: str) -> tuple[str, int]:
    """``revision`` as an anchor (``head``, ``base``, an id or prefix; empty: the database's
    revision) and a step along the line: ``head-1`` is ``("head", -1)``, ``+2`` ``("", 2)``."""
    step = re.fullmatch(r"(.*?)([+-])(\d+)", revision)
    if step is None:
        return revision, 0
    anchor, sign, count = step.groups()
    return anchor, int(count) * (1 if sign == "+" else -1)


def is_known_revision(revision: str) -> bool:
    """Whether ``revision`` names a revision of these migrations (``head``, ``base``, an id or
    a unique prefix of one, or a relative step such as ``+1`` or ``head-1``), checked without
    any database (whether a step stays within the line is :func:`absolute_revision`'s).

    An empty or blank ``revision`` names none: ``--revision ""`` (an unset variable) had been
    taken for the database's own revision, and the command did nothing with exit 0."""
    if not revision.strip():
        return False
    anchor, _ = _step(revision)
    if anchor in ("", "head", "heads", "base"):
        return True
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    try:
        return bool(script.get_revisions(anchor))
    except (RevisionError, CommandError):  # unknown, or a prefix of several
        return False


def absolute_revision(revision: str, current: str | None) -> str:
    """The revision id, or ``base``, that ``revision`` names with the database at ``current``
    (None: no schema yet): ``head``, ``base``, an id or a unique prefix of one, or a step from
    one of them or from ``current`` (``head-1``, ``0002+1``, ``+1``, ``-1``). The migrations are
    one line, so a step is a move along it.

    Raises
    ------
    ValueError
        With a message, for an unknown, empty or blank revision or a step beyond ``base`` or
        the newest.
    """
    known = known_revisions()  # oldest first
    if not revision.strip():
        raise ValueError(
            f"the revision is empty; give one of {', '.join(known)}, head or base (or a step "
            "such as head-1)"
        )

    def index(name: str) -> int:  # base is -1
        if name in ("head", "heads"):
            return len(known) - 1
        if name == "base":
            return -1
        matches = [i for i, r in enumerate(known) if r.startswith(name)] if name else []
        if len(matches) != 1:
            raise ValueError(
                f"unknown revision {revision!r}; the known revisions are {', '.join(known)} "
                "(or head, base)"
            )
        return matches[0]

    anchor, delta = _step(revision)
    if anchor:
        start = index(anchor)
    else:
        start = -1 if current is None else index(current)
    target = start + delta
    if not -1 <= target < len(known):
        where = f"the database is at {current or 'base'}; " if not anchor else ""
        raise ValueError(
            f"revision {revision!r} steps beyond {'base' if target < 0 else 'the newest'}: "
            f"{where}the revisions are base, {', '.join(known)}"
        )
    return "base" if target == -1 else known[target]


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


class DataLossError(RuntimeError):
    """A downgrade would delete stored data, and was not told to (``discard_data``)."""

    def __init__(self, losses: list[str]) -> None:
        super().__init__("; ".join(losses))
        self.losses = losses


def reverted_revisions(url: str, revision: str) -> list[str]:
    """The revisions a downgrade of the database at ``url`` to ``revision`` would revert,
    newest first (alembic's own plan; empty when there is nothing to revert)."""
    current = current_revision(url)
    if current is None:
        return []
    script = ScriptDirectory.from_config(alembic_config(url))
    # the same plan ``command.downgrade`` follows (it resolves base, ids, -N, head-N)
    steps = script._downgrade_revs(revision, current)
    return [str(step.revision.revision) for step in steps]


def downgrade_losses(url: str, revision: str) -> list[str]:
    """What a downgrade to ``revision`` would delete, one phrase per kind of row (empty: it
    deletes nothing stored)."""
    reverted = reverted_revisions(url, revision)
    if not reverted:
        return []
    losses: list[str] = []
    engine = make_engine(url, write=False)
    try:
        with engine.connect() as conn:
            if "0001" in reverted:  # drops every table
                counts = {
                    label: int(conn.exec_driver_sql(f"SELECT count(*) FROM {table}").scalar() or 0)
                    for table, label in (
                        ("bridges", "bridges"),
                        ("events", "events"),
                        ("alarms", "alarms"),
                        ("api_tokens", "API tokens"),
                    )
                }
                held = [f"{n} {label}" for label, n in counts.items() if n]
                if held:
                    losses.append("every table, with " + ", ".join(held))
            elif "0002" in reverted:  # drops bridges.bridge_start_m
                ids = [
                    str(r[0])
                    for r in conn.exec_driver_sql(
                        "SELECT id FROM bridges WHERE bridge_start_m IS NOT NULL ORDER BY id"
                    )
                ]
                if ids:
                    losses.append(
                        f"the given bridge_start_m of {_bridges(ids)}: their "
                        "baselines and results were computed with it, and once a baseline is "
                        "established a bridge cannot be registered with it again"
                    )
            if "0003" in reverted and "0001" not in reverted:
                # removes engine_config.out_of_range_speeds, which the older engine cannot run
                rows = [
                    (
                        str(bridge_id),
                        _json(config).get("out_of_range_speeds"),
                        processed >= baseline,
                    )
                    for bridge_id, config, processed, baseline in conn.exec_driver_sql(
                        "SELECT b.id, b.engine_config, p.processed_through_sequence - ("
                        "SELECT count(*) FROM lost_sequences l WHERE l.bridge_id = b.id AND "
                        "l.sequence <= p.processed_through_sequence), b.baseline_events "
                        "FROM bridges b JOIN bridge_processing p ON p.bridge_id = b.id"
                    )
                ]
                ids = sorted(
                    b for b, setting, past in rows if past and setting in (None, "exclude")
                )
                if ids:
                    losses.append(
                        f"the out_of_range_speeds 'exclude' of {_bridges(ids)} with results "
                        "past their baseline: the older engine takes every train in and cannot "
                        "continue those results"
                    )
                # a bridge still collecting its baseline keeps no setting at 0002, and an
                # upgrade gives it the default "exclude": an explicit "include" would be lost
                ids = sorted(b for b, setting, past in rows if not past and setting == "include")
                if ids:
                    losses.append(
                        f"the out_of_range_speeds 'include' registered for {_bridges(ids)} still "
                        "collecting their baseline: revision 0002 cannot hold it, and an upgrade "
                        "back gives them the default 'exclude'"
                    )
            conn.rollback()
    finally:
        engine.dispose()
    return losses


def _bridges(ids: list[str]) -> str:
    """``N bridge(s) (a, b, … and M more)``: the first five ids named."""
    more = f" and {len(ids) - 5} more" if len(ids) > 5 else ""
    return f"{len(ids)} bridge(s) ({', '.join(ids[:5])}{more})"


def _json(value: object) -> dict[str, object]:
    """A JSON column's value as read by a raw query (text on SQLite, decoded on PostgreSQL)."""
    if isinstance(value, str | bytes):
        value = json.loads(value)
    return dict(value) if isinstance(value, dict) else {}


def downgrade(url: str, revision: str, *, discard_data: bool = False) -> None:
    """Migrate the database at ``url`` down to ``revision``.

    Raises
    ------
    DataLossError
        When the downgrade would delete stored data (:func:`downgrade_losses`) and
        ``discard_data`` is false; nothing is changed then.
    """
    if not discard_data:
        losses = downgrade_losses(url, revision)
        if losses:
            raise DataLossError(losses)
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
        "(or start the service with --upgrade or SCOURWATCH_AUTO_UPGRADE=true)"
    )
