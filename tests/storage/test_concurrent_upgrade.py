"""Several `db upgrade` runs at once on a new SQLite file: one migrates, the others wait for
its BEGIN IMMEDIATE transaction and find the schema current (storage/migrations/env.py).
Alembic's SQLite default, a commit per statement, had let a second run see revision 0002 and
fail on creating the table the first had just created (about 1 run in 11 with three
`db upgrade` processes)."""

from __future__ import annotations

import multiprocessing
import traceback
from pathlib import Path

import pytest

from storage import migrate

RUNS = 6
ROUNDS = 20


def _upgrade(
    url: str, barrier: multiprocessing.synchronize.Barrier, out: multiprocessing.Queue
) -> None:  # type: ignore[type-arg]
    try:
        barrier.wait(timeout=60)
        migrate.upgrade(url)
        out.put("ok")
    except Exception:  # reported to the test, which fails on it
        out.put(traceback.format_exc())


@pytest.mark.parametrize("round_", range(ROUNDS))
def test_upgrades_at_once_on_a_new_sqlite_file_all_succeed(tmp_path: Path, round_: int) -> None:
    url = f"sqlite:///{tmp_path / 'new.db'}"
    ctx = multiprocessing.get_context("fork")
    barrier = ctx.Barrier(RUNS)
    out = ctx.Queue()
    procs = [ctx.Process(target=_upgrade, args=(url, barrier, out)) for _ in range(RUNS)]
    for p in procs:
        p.start()
    results = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert results == ["ok"] * RUNS, "\n".join(r for r in results if r != "ok")
    assert migrate.current_revision(url) == migrate.head_revision()
