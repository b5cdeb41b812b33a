"""A processing lease held by a process that no longer runs is taken at once (not after
``lease_s``); one held by a running process, by another host or by an owner string of an older
release is waited for (service/process_identity.py)."""

from __future__ import annotations

import datetime as dt
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from api_support import Api
from sqlalchemy import update

from service.process_identity import lease_owner, owner_is_gone, process_start_ticks
from service.processing import Processor, _LeaseKeeper
from storage import repository
from storage.models import BridgeProcessing

pytestmark = pytest.mark.anyio

_IDENTITY = (
    "from service.process_identity import lease_owner; print(lease_owner('other'), flush=True)"
)


def _dead_owner() -> str:
    """The lease owner string of a process that has exited."""
    out = subprocess.run(
        [sys.executable, "-c", _IDENTITY], capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


@pytest.fixture
def live_owner() -> Iterator[str]:
    """The lease owner string of a process that runs while the test does."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _IDENTITY + "; import time; time.sleep(120)"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    owner = proc.stdout.readline().strip()
    try:
        yield owner
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_owner_strings_name_this_process() -> None:
    mine = lease_owner("abc")
    host, pid, start, token = mine.split("|")
    assert host == socket.gethostname()[:40] and int(pid) == os.getpid() and token == "abc"
    assert len(mine) <= 80  # the column's width
    assert start == process_start_ticks(os.getpid())
    assert not owner_is_gone(mine)
    assert not owner_is_gone(lease_owner("another worker in this process"))


def test_a_process_that_exited_is_gone_a_running_one_is_not(live_owner: str) -> None:
    assert owner_is_gone(_dead_owner())
    assert not owner_is_gone(live_owner)


def test_a_reused_pid_is_told_apart_by_its_start_time() -> None:
    host, pid, start, token = lease_owner("x").split("|")
    earlier = "|".join((host, pid, str(int(start) - 1), token))  # same PID, another process
    assert owner_is_gone(earlier)


@pytest.mark.parametrize(
    "owner",
    [
        "another host|1|1|tok",  # cannot be checked from here (a space: no host's name)
        "0123456789ab",  # an owner string of an older release
        "",
        None,
    ],
)
def test_what_cannot_be_checked_is_not_gone(owner: str | None) -> None:
    assert not owner_is_gone(owner)


def _hold_lease(api: Api, owner: str) -> None:
    """Leave the bridge's lease held by ``owner`` for an hour, as a killed worker leaves it."""
    with api.db.write() as session:
        session.execute(
            update(BridgeProcessing)
            .where(BridgeProcessing.bridge_id == "b1")
            .values(lease_owner=owner, lease_until=repository.utcnow() + dt.timedelta(hours=1))
        )


async def test_the_lease_of_a_killed_worker_is_taken_at_once(api: Api) -> None:
    await api.post_events("b1", range(1, 6))
    dead = _dead_owner()
    _hold_lease(api, dead)
    result = api.process()
    assert result.processed == 5
    status = await api.status("b1")
    assert status["processed_through_sequence"] == 5
    with api.db.read() as session:
        proc = repository.get_processing(session=session, bridge_id="b1")
        assert proc is not None and proc.lease_owner is None  # given back after the pass


@pytest.mark.parametrize("holder", ["running", "other host", "older release"])
async def test_a_lease_that_may_be_alive_is_waited_for(
    api: Api, holder: str, live_owner: str
) -> None:
    owner = {
        "running": live_owner,
        "other host": "another host|1|1|tok",
        "older release": "0123456789ab",
    }
    await api.post_events("b1", range(1, 6))
    _hold_lease(api, owner[holder])
    result: Any = api.process()
    assert result.processed == 0
    assert (await api.status("b1"))["processed_through_sequence"] == 0
    with api.db.read() as session:
        proc = repository.get_processing(session=session, bridge_id="b1")
        assert proc is not None and proc.lease_owner == owner[holder]


async def test_an_expired_lease_is_taken_whoever_held_it(api: Api) -> None:
    await api.post_events("b1", range(1, 6))
    with api.db.write() as session:
        session.execute(
            update(BridgeProcessing)
            .where(BridgeProcessing.bridge_id == "b1")
            .values(
                lease_owner="another host|1|1|tok",
                lease_until=repository.utcnow() - dt.timedelta(seconds=1),
            )
        )
    assert api.process().processed == 5


def _take(api: Api, owner: str, seconds: float) -> bool:
    with api.db.write() as session:
        return repository.try_take_lease(
            session=session, bridge_id="b1", owner=owner, seconds=seconds
        )


async def test_a_computing_pass_keeps_its_lease_past_the_lease_time(api: Api) -> None:
    """The event completing a baseline can compute longer than a lease (minutes on a busy
    host): the keeper renews the lease meanwhile, so no other worker takes it and computes the
    same chunk again (a soak had seen every such chunk computed twice)."""
    assert _take(api, "worker A", 0.3)
    with _LeaseKeeper(api.db, "b1", owner="worker A", lease_s=0.3, max_hold_s=60.0) as keeper:
        time.sleep(1.2)  # four leases long
        assert not _take(api, "worker B", 0.3)
    assert keeper.renewals >= 2
    time.sleep(0.4)  # no longer renewed: it expires
    assert _take(api, "worker B", 0.3)


async def test_a_pass_that_commits_nothing_stops_renewing(api: Api) -> None:
    """A hung pass in a live process must not hold its bridge for ever."""
    assert _take(api, "worker A", 0.3)
    with _LeaseKeeper(api.db, "b1", owner="worker A", lease_s=0.3, max_hold_s=0.5):
        time.sleep(1.5)
        assert _take(api, "worker B", 0.3)


async def test_a_lease_someone_else_took_is_not_renewed(api: Api) -> None:
    assert _take(api, "worker A", 0.1)
    time.sleep(0.2)
    assert _take(api, "worker B", 60.0)  # A's had expired
    with _LeaseKeeper(api.db, "b1", owner="worker A", lease_s=0.3, max_hold_s=60.0) as keeper:
        time.sleep(0.5)
    assert keeper.renewals == 0
    with api.db.read() as session:
        proc = repository.get_processing(session=session, bridge_id="b1")
        assert proc is not None and proc.lease_owner == "worker B"


async def test_a_second_processor_waits_while_a_slow_pass_holds_the_bridge(api: Api) -> None:
    """Two processors, as two workers: while A's pass is busy after its first commit (here: a
    slow chunk report), longer than the lease, B finds the bridge taken instead of processing
    the rest of it itself."""
    await api.post_events("b1", range(1, 11))
    busy, release = threading.Event(), threading.Event()

    def slow_report(report: Any) -> None:
        busy.set()
        release.wait(timeout=30)

    a = Processor(api.db, chunk_events=5, lease_s=0.3, on_processed=slow_report)
    b = Processor(api.db, chunk_events=5, lease_s=0.3)
    results: list[Any] = []
    worker = threading.Thread(target=lambda: results.append(a.process_bridge("b1")))
    worker.start()
    try:
        assert busy.wait(timeout=60)
        time.sleep(1.0)  # A's lease, renewed at its commit, would have expired three times
        taken = b.process_bridge("b1")
    finally:
        release.set()
        worker.join(timeout=60)
    assert taken.processed == 0 and taken.backlog == -1  # the bridge is another's
    assert results and results[0].processed == 10
    assert (await api.status("b1"))["processed_through_sequence"] == 10
