"""Engine and session factories.

SQLite (the default, one file under the data directory) runs in WAL mode with
``synchronous=FULL``; every *write* transaction starts with ``BEGIN IMMEDIATE`` so two writers
never interleave, while reads use a second engine with deferred transactions (WAL lets them run
beside a writer). PostgreSQL uses one engine for both.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError
from sqlalchemy.orm import Session, sessionmaker

#: the database URLs scourwatch works with: (backend, driver) as SQLAlchemy names them
SUPPORTED_DATABASES = {
    ("sqlite", "pysqlite"): "sqlite:///PATH",
    ("postgresql", "psycopg"): "postgresql+psycopg://USER[:PASSWORD]@HOST[:PORT]/DATABASE",
}


class UnsupportedDatabaseError(ValueError):
    """A database URL that is malformed or names a database or driver scourwatch does not use."""


#: SQLite databases that live only as long as their connection: nothing would be kept
_SQLITE_IN_MEMORY = (None, "", ":memory:")


def check_database_url(url: str) -> None:
    """Refuse a URL that is not one of :data:`SUPPORTED_DATABASES` (without connecting).

    Refused, besides other schemes and drivers: a URL SQLAlchemy cannot parse (e.g. a port that
    is not a number, an unclosed ``[`` of an IPv6 host), a port outside 1-65535, and in-memory
    SQLite (``sqlite://``, ``sqlite:///``, ``sqlite:///:memory:``, ``mode=memory``), which
    would keep nothing once the command ends, and any other query argument of an SQLite URL.
    The messages never repeat the URL, which may hold a password.

    Raises
    ------
    UnsupportedDatabaseError
        Saying what is wrong and naming the supported forms.
    """
    supported = " or ".join(SUPPORTED_DATABASES.values())
    try:
        parsed = make_url(url)
    except ArgumentError:  # neither message echoes the URL: it may still hold a password
        raise UnsupportedDatabaseError(f"malformed database URL; use {supported}") from None
    except ValueError:  # e.g. int() of a port that is not a number, an unclosed [ of a host
        raise UnsupportedDatabaseError(
            "malformed database URL: its host or port cannot be read (a port is a number, an "
            f"IPv6 host goes in [brackets]); use {supported}"
        ) from None
    try:
        key = (parsed.get_backend_name(), parsed.get_driver_name())
    except NoSuchModuleError:  # the driver name looks up the dialect
        key = (parsed.get_backend_name(), "")
    if key not in SUPPORTED_DATABASES:
        raise UnsupportedDatabaseError(
            f"database URL scheme {parsed.drivername!r} is not supported; use {supported}"
        )
    if parsed.port is not None and not 1 <= parsed.port <= 65535:
        raise UnsupportedDatabaseError(
            f"malformed database URL: port {parsed.port} is not in 1-65535; use {supported}"
        )
    if key[0] == "sqlite" and (
        parsed.database in _SQLITE_IN_MEMORY or parsed.query.get("mode") == "memory"
    ):
        raise UnsupportedDatabaseError(
            "an in-memory SQLite database keeps nothing once the command ends: give the "
            "database file's path, sqlite:///PATH (e.g. sqlite:///data/scourwatch.db)"
        )
    if key[0] == "sqlite" and parsed.query:
        # ?timeout=abc had stopped every command with a traceback from create_engine; and the
        # connection settings (timeout, WAL, synchronous) are scourwatch's own, not the URL's
        raise UnsupportedDatabaseError(
            f"an SQLite URL takes no query arguments (here {', '.join(sorted(parsed.query))}): "
            "scourwatch sets the connection's own; give sqlite:///PATH"
        )


def is_sqlite(url: str) -> bool:
    """Whether ``url`` names an SQLite database."""
    return make_url(url).get_backend_name() == "sqlite"


#: how long a PostgreSQL connection attempt may take, unless the URL sets connect_timeout [s]
CONNECT_TIMEOUT_S = 10

#: how long a connection retries switching a new SQLite file to WAL [s]
_WAL_SWITCH_TIMEOUT_S = 60.0


def _use_wal(cursor: Any) -> None:
    """Put the database in WAL mode (it stays so: the mode is kept in the file).

    Switching needs the file to itself, and SQLite answers "database is locked" at once,
    without its busy handler, while another connection on the new file is switching or
    writing: several `db upgrade` runs at once on a new file had failed so. A file already in
    WAL mode is left alone; otherwise the switch is retried for up to a minute, like the busy
    timeout."""
    deadline = time.monotonic() + _WAL_SWITCH_TIMEOUT_S
    while True:
        try:
            (mode,) = cursor.execute("PRAGMA journal_mode").fetchone()
            if str(mode).lower() != "wal":
                cursor.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def _sqlite_engine(url: str, *, begin: str) -> Engine:
    engine = create_engine(url, connect_args={"timeout": 60.0, "check_same_thread": False})

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # let SQLAlchemy's "begin" event emit BEGIN itself
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        _use_wal(cursor)
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA busy_timeout=60000")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql(begin)

    return engine


def make_engine(url: str, *, write: bool = True) -> Engine:
    """Create an SQLAlchemy engine for ``url`` with scourwatch's connection settings.

    Parameters
    ----------
    url : str
        ``sqlite:///path`` or ``postgresql+psycopg://user@host/db``.
    write : bool
        SQLite only: ``BEGIN IMMEDIATE`` (writer) or ``BEGIN`` (reader) transactions.
    """
    if is_sqlite(url):
        return _sqlite_engine(url, begin="BEGIN IMMEDIATE" if write else "BEGIN")
    # a server that accepts the connection and never answers had held every command for 133 s
    # (libpq's default is to wait for ever); the URL's own ?connect_timeout= wins
    connect_args = (
        {} if "connect_timeout" in make_url(url).query else {"connect_timeout": CONNECT_TIMEOUT_S}
    )
    return create_engine(
        url, pool_pre_ping=True, pool_size=10, max_overflow=20, connect_args=connect_args
    )


@dataclass
class Database:
    """The engines and session factories of one database URL."""

    url: str
    write_engine: Engine
    read_engine: Engine
    write_sessions: sessionmaker[Session]
    read_sessions: sessionmaker[Session]

    @property
    def is_sqlite(self) -> bool:
        """Whether this is an SQLite database."""
        return is_sqlite(self.url)

    @property
    def is_postgresql(self) -> bool:
        """Whether this is a PostgreSQL database."""
        return self.write_engine.dialect.name == "postgresql"

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A write transaction (``BEGIN IMMEDIATE`` on SQLite), committed on success."""
        with self.write_sessions.begin() as session:
            yield session

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A read transaction; closed (rolled back) at the end, its objects stay usable."""
        with self.read_sessions() as session:
            yield session

    def dispose(self) -> None:
        """Close every pooled connection."""
        self.write_engine.dispose()
        if self.read_engine is not self.write_engine:
            self.read_engine.dispose()


def open_database(url: str) -> Database:
    """Open ``url`` (no schema changes; see :mod:`storage.migrate`)."""
    write_engine = make_engine(url, write=True)
    read_engine = make_engine(url, write=False) if is_sqlite(url) else write_engine
    return Database(
        url=url,
        write_engine=write_engine,
        read_engine=read_engine,
        write_sessions=sessionmaker(write_engine, expire_on_commit=False),
        read_sessions=sessionmaker(read_engine, expire_on_commit=False),
    )
