"""SQLite on a disk that really fills up (a size-limited tmpfs), not a simulated error.

Needs permission to mount a tmpfs (root in the CI container); skipped where that is refused.
"""

from __future__ import annotations

import sqlite3
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from api_support import Api, make_event

pytestmark = pytest.mark.anyio


def _mount(path: Path, size: str, *, remount: bool = False) -> bool:
    opts = f"remount,size={size}" if remount else f"size={size}"
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, check=False
    )
    return r.returncode == 0


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 3 MiB file system, grown to 64 MiB by ``_mount(..., remount=True)``."""
    disk = tmp_path / "disk"
    disk.mkdir()
    try:
        mounted = _mount(disk, "3m")
    except FileNotFoundError:
        mounted = False
    if not mounted:
        pytest.skip("cannot mount a size-limited tmpfs here (needs root or CAP_SYS_ADMIN)")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


@pytest.fixture
def database_url(small_disk: Path) -> str:
    """Overrides the suite's: SQLite on the small disk only."""
    return f"sqlite:///{small_disk / 'scourwatch.db'}"


def _without_lease(state: list[Any]) -> list[Any]:
    """``Api.stored_state()`` with the lease columns of bridge_processing (its second table:
    bridge_id, processed_through_sequence, baseline_sequence, lease_owner, lease_until, …)
    blanked."""
    return [
        [(*r[:3], None, None, *r[5:]) for r in rows] if i == 1 else rows
        for i, rows in enumerate(state)
    ]


def _integrity(db_file: Path) -> str:
    con = sqlite3.connect(f"file:{db_file}?mode=ro", uri=True)
    try:
        return str(con.execute("PRAGMA integrity_check").fetchone()[0])
    finally:
        con.close()


async def test_a_full_disk_is_a_503_loses_nothing_and_ingest_resumes_when_space_returns(
    api: Api, small_disk: Path
) -> None:
    """Events are posted one by one until the disk is full. Every event answered 201 stays
    stored and readable; the first that does not fit gets a 503 ``database-unavailable``
    problem with Retry-After (not a 500), and so does processing's write; the database file
    passes SQLite's integrity check; once the file system is grown, the client's retry of that
    same event is stored and processing catches up over every event."""
    headers = api.auth("ingest")
    stored = 0
    refused: Any = None
    for seq in range(1, 400):
        r = await api.client.post("/v1/bridges/b1/events", json=make_event(seq), headers=headers)
        if r.status_code != 201:
            refused = (seq, r)
            break
        stored = seq
    assert refused is not None, "the 3 MiB disk never filled"
    seq, r = refused
    assert stored >= 10, stored  # the baseline fitted: processing has work to do
    assert r.status_code == 503, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["type"].endswith("/database-unavailable")
    assert int(r.headers["retry-after"]) > 0
    status = await api.status("b1")
    assert (status["events_stored"], status["max_sequence"]) == (stored, stored)
    # a bulk post is refused as a whole, and leaves nothing half-stored
    bulk = [make_event(s) for s in range(seq, seq + 3)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=bulk, headers=headers)
    assert r.status_code == 503, r.text
    assert (await api.status("b1"))["events_stored"] == stored
    # processing cannot write its results either: it fails, and nothing stored changes but,
    # depending on how full the last page is, its lease (a worker's claim on the bridge, which
    # it takes in a small transaction of its own and then cannot release on the full disk)
    before = api.stored_state()
    with pytest.raises(Exception, match="full"):
        api.process()
    assert _without_lease(api.stored_state()) == _without_lease(before)
    assert _integrity(small_disk / "scourwatch.db") == "ok"

    assert _mount(small_disk, "64m", remount=True)
    r = await api.client.post("/v1/bridges/b1/events", json=make_event(seq), headers=headers)
    assert r.status_code == 201, r.text
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=bulk[1:], headers=headers)
    assert r.status_code == 200 and r.json()["stored"] == 2, r.text
    api.process()
    status = await api.status("b1")
    assert status["events_stored"] == seq + 2
    assert status["processed_through_sequence"] == seq + 2
    r = await api.client.get(f"/v1/bridges/b1/events/b1-{stored:06d}", headers=api.auth("read"))
    assert r.status_code == 200, r.text
    assert _integrity(small_disk / "scourwatch.db") == "ok"
