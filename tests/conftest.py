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
# start inherit it). The control-limit calibration solves some 2000 systems of 151 unknowns, too
# small for a second OpenBLAS thread to pay: measured on 2 cores, ``scourwatch analyze`` of 24
# events takes 10 s either way on an idle machine but twice the CPU time (17 s against 9 s, the
# second thread spins), and 43 s against 8 s on a busy machine (other jobs), as every core is
# under ``pytest -n auto``. The output is the same bytes either way, and so are simulated events.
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


# --------------------------------------------------------------- scheduling under pytest-xdist
# ``make test`` runs ``pytest -n auto --dist loadgroup --no-loadscope-reorder``: every test is a
# unit of work on its own except those given an ``xdist_group`` below, and the units are handed
# out in collection order, which is rearranged here so that the longest chains start first.

_SEEDED = "tests/service/detection/test_seeded_simulations.py"

#: the seeded simulations' session fixtures, in the order their groups start: the blind test's
#: first 1000 events, which the healthy run and the variant reuse (their simulation waits for it
#: on the cache's lock), the quarter car's datasets, then those only run when cached (the other
#: lines, the §5.3 grid). Each fixture's tests form one group, so that it is computed once; a
#: fixture of that file not listed here gets its own group after these, and the tests that use
#: none (they read the blind test) join the blind test's.
_SEEDED_CHAINS = (
    "blind",
    "healthy",
    "variant",
    "quarter_car",
    "line_start_errors",
    "grid_points",
    "second_grid_points",
    "held_out_grid_points",
)

#: test files whose module-scoped fixtures simulate a dataset or start a server: each stays on
#: one worker, so that its fixtures are built once
_ONE_WORKER_FILES = (
    "tests/service/dashboard/test_browser.py",
    "tests/service/api/test_live_ops.py",
    "tests/service/api/test_replay_registration.py",
    "tests/service/test_analyze_cli.py",
    "tests/service/test_cli_output.py",
    "tests/service/test_report.py",
)


def _path(item: pytest.Item) -> str:
    return item.nodeid.split("::", 1)[0]


def _seeded_chain(item: pytest.Item) -> str:
    """The first fixture of the seeded file's own that ``item`` uses, in ``_SEEDED_CHAINS``
    order, else alphabetically; ``blind`` when it uses none."""
    own = vars(getattr(item, "module", None) or object())
    uses = [name for name in getattr(item, "fixturenames", ()) if name in own]
    ranked = sorted(uses, key=lambda n: (_chain_rank(n), n))
    return ranked[0] if ranked else "blind"


def _chain_rank(fixture: str) -> int:
    return _SEEDED_CHAINS.index(fixture) if fixture in _SEEDED_CHAINS else len(_SEEDED_CHAINS)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    slow_files = {_path(item) for item in items if item.get_closest_marker("slow")}

    def rank(item: pytest.Item) -> tuple[int, int]:
        """The seeded chains in their order, then files with slow tests, then the rest; the
        sort is stable, so every file keeps its own order."""
        path = _path(item)
        if path == _SEEDED:
            return (0, _chain_rank(_seeded_chain(item)))
        return (1 if path in slow_files else 2, 0)

    items.sort(key=rank)
    for item in items:
        path = _path(item)
        if path == _SEEDED:
            item.add_marker(pytest.mark.xdist_group(f"seeded-{_seeded_chain(item)}"))
        elif path in _ONE_WORKER_FILES:
            item.add_marker(pytest.mark.xdist_group(path))
