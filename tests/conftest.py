"""Shared fixtures: real SQLite and real PostgreSQL databases, one fresh database per test.

PostgreSQL is reached at ``SCOURWATCH_TEST_POSTGRES_URL`` (default
``postgresql+psycopg://postgres@127.0.0.1:5432/test``). When it is unreachable the
PostgreSQL half of the suite fails under ``CI=true`` and is skipped loudly elsewhere.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest

# One BLAS thread per process, set before anything imports numpy (the subprocesses the tests
# start inherit it). Measured on 2 cores: ``scourwatch analyze`` of 24 events takes 10 s with one
# OpenBLAS thread and 26 s with two, 8 s against 43 s when the cores are busy (the control-limit
# calibration solves some 2000 systems of 151 unknowns, too small for threads to pay); the
# output is the same bytes either way, and so are simulated events. Under ``pytest -n`` every
# xdist worker is one process, and one thread each keeps them from oversubscribing the cores.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

DEFAULT_POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
_unreachable: list[str] = []


def _postgres_url() -> str:
    return os.environ.get("SCOURWATCH_TEST_POSTGRES_URL", DEFAULT_POSTGRES_URL)


def _libpq_dsn(sqlalchemy_url: str) -> str:
    """``postgresql+psycopg://…`` -> ``postgresql://…`` for psycopg itself."""
    scheme, rest = sqlalchemy_url.split("://", 1)
    return "postgresql://" + rest if scheme.startswith("postgresql") else sqlalchemy_url


def _with_database(sqlalchemy_url: str, database: str) -> str:
    base, _, _ = sqlalchemy_url.rpartition("/")
    return f"{base}/{database}"


@pytest.fixture(scope="session")
def postgres_server_url() -> str:
    """The SQLAlchemy URL of the PostgreSQL test server, or fail (CI) / skip loudly."""
    url = _postgres_url()
    try:
        with psycopg.connect(_libpq_dsn(url), connect_timeout=5) as conn:
            conn.execute("SELECT 1")
    except psycopg.Error as exc:
        message = f"PostgreSQL unreachable at {url}: {exc}".strip()
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message + " (CI=true: the PostgreSQL half of the suite must run)")
        _unreachable.append(message)
        pytest.skip(message + " -- set SCOURWATCH_TEST_POSTGRES_URL or start PostgreSQL")
    return url


@pytest.fixture
def postgres_url(postgres_server_url: str) -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test, dropped afterwards."""
    name = f"sw_test_{uuid.uuid4().hex[:16]}"
    admin_dsn = _libpq_dsn(postgres_server_url)
    with psycopg.connect(admin_dsn, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield _with_database(postgres_server_url, name)
    finally:
        with psycopg.connect(admin_dsn, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    """A fresh SQLite database file for one test."""
    return f"sqlite:///{tmp_path / 'scourwatch.db'}"


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def database_url(request: pytest.FixtureRequest) -> str:
    """Every storage and service test runs once on SQLite and once on PostgreSQL."""
    if request.param == "sqlite":
        return str(request.getfixturevalue("sqlite_url"))
    return str(request.getfixturevalue("postgres_url"))


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if _unreachable:
        terminalreporter.section("PostgreSQL NOT TESTED", sep="!", red=True, bold=True)
        terminalreporter.line(_unreachable[0], red=True)
