"""The project's own promises: the console script, the import boundaries, the packaging files."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import psycopg
import pytest
import yaml
from typer.testing import CliRunner

from scourwatch.cli import BLAS_THREAD_VARIABLES, build_app

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def test_cli_help_lists_only_registered_commands() -> None:
    app = build_app()
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0, result.output
    registered = {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands}
    registered |= {g.name for g in app.registered_groups if g.name}
    listed = set(re.findall(r"^│ (\w[\w-]*)\s", result.output, flags=re.MULTILINE)) - {"--help"}
    assert listed == registered
    planned = {
        "simulate",
        "play",
        "modes",
        "analyze",
        "serve",
        "replay",
        "token",
        "db",
        "demo",
        "report",
    }
    assert registered <= planned


def test_import_boundaries_hold() -> None:
    """import-linter contracts of pyproject.toml: simulator and service never meet."""
    proc = subprocess.run(
        [str(BIN / "lint-imports"), "--no-cache"], cwd=ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "broken" not in proc.stdout.lower() or " 0 broken" in proc.stdout.lower()


def test_compose_file_is_well_formed() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"postgres", "service", "simulator"} <= set(services)
    assert "healthcheck" in services["postgres"]
    assert services["service"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert (ROOT / "docker" / "Dockerfile").is_file()


def test_postgres_fixture_gives_an_empty_database(postgres_url: str) -> None:
    dsn = "postgresql://" + postgres_url.split("://", 1)[1]
    with psycopg.connect(dsn) as conn:
        n = conn.execute(
            "SELECT count(*) FROM information_schema.tables WHERE table_schema = 'public'"
        ).fetchone()
    assert n is not None and n[0] == 0


@pytest.mark.parametrize("target", ["demo", "test", "bench", "lint"])
def test_makefile_has_target(target: str) -> None:
    assert re.search(rf"^{target}:", (ROOT / "Makefile").read_text(), flags=re.MULTILINE)


def test_the_tests_import_this_checkouts_packages() -> None:
    """``tests/simulator`` was a package named ``simulator``: in the tests it shadowed the
    project's ``simulator`` (its ``__init__`` was never run, and with a virtual environment
    installed from another checkout the submodules came from that checkout). Every project
    package must resolve to this checkout."""
    import importlib

    root = Path(__file__).resolve().parents[1]
    for name in ("simulator", "simulator.cli", "service", "service.detection", "storage"):
        module = importlib.import_module(name)
        assert Path(str(module.__file__)).resolve().is_relative_to(root / name.split(".")[0]), (
            name,
            module.__file__,
        )


_OPENBLAS_THREADS = """
import ctypes, glob, os, sys
import scourwatch.cli  # noqa: F401  (what the console script imports first)
import numpy

here = os.path.dirname(numpy.__file__)
libs = glob.glob(os.path.join(here, os.pardir, "numpy.libs", "*openblas*"))
get = None
for path in libs:
    lib = ctypes.CDLL(path)
    for name in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_",
                 "openblas_get_num_threads"):
        get = getattr(lib, name, None) or get
print(os.environ["OPENBLAS_NUM_THREADS"], get() if get is not None else "unknown")
"""


@pytest.mark.parametrize(("given", "expected"), [(None, "1"), ("2", "2")])
def test_the_console_script_runs_one_blas_thread_unless_told_otherwise(
    given: str | None, expected: str
) -> None:
    """``serve`` workers starved on a busy host with OpenBLAS's default threads (one per core):
    the console script sets one, before numpy is imported, and keeps a user's own choice."""
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARIABLES}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    out = subprocess.run(
        [sys.executable, "-c", _OPENBLAS_THREADS], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    variable, threads = out.stdout.split()
    assert variable == expected
    if threads == "unknown":
        pytest.skip("this numpy's OpenBLAS does not export its thread count")
    # OpenBLAS never runs more threads than cores: on one core "2" also reads back as 1
    assert threads == expected or (expected != "1" and int(threads) == (os.cpu_count() or 1))
