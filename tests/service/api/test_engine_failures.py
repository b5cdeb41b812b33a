"""A bridge whose engine cannot be built or fails is halted with the reason in last_error
(the bridge status), processed no further, retried never in a tight loop; nothing stored is
touched."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from api_support import BRIDGE, Api
from sqlalchemy import text

from service.app import MAX_RETRY_DELAY_S, Scheduler
from service.detection.pipeline import Engine
from service.processing import PassResult
from storage import repository

pytestmark = pytest.mark.anyio


def _register_unchecked(api: Api, bridge_id: str, engine_config: dict[str, Any]) -> None:
    """A bridge row as an older release could store it: settings validate_config refuses."""
    with api.db.write() as session:
        repository.put_bridge(
            session=session,
            bridge_id=bridge_id,
            name="B3",
            length_m=120.0,
            spans_m=[20.0] * 6,
            pier_positions_m=[20.0, 40.0, 60.0, 80.0, 100.0],
            baseline_events=10,
            engine_config={"baseline_events": 10, **engine_config},
        )


def _events(api: Api, bridge_id: str) -> list[Any]:
    with api.db.read() as session:
        rows = session.execute(
            text("SELECT * FROM events WHERE bridge_id = :b ORDER BY sequence"), {"b": bridge_id}
        ).all()
    return [tuple(r) for r in rows]


@pytest.mark.parametrize(
    ("engine_config", "named"),
    [
        ({"wavelet": "haar", "batch_sizes": [5]}, "wavelet"),
        ({"speed_degree": -1}, "speed_degree"),
        ({"working_rate_factor": 0}, "working_rate_factor"),
        ({"no_such_setting": 1}, None),  # not even an EngineConfig
    ],
)
async def test_settings_the_engine_refuses_halt_with_the_reason(
    api_factory: Any, engine_config: dict[str, Any], named: str | None
) -> None:
    api: Api = await api_factory()
    _register_unchecked(api, "b3", engine_config)
    await api.post_events("b3", range(1, 4))
    stored = _events(api, "b3")
    result = api.process("b3")
    assert result.halted is not None and "sequence 1" in result.halted
    if named is not None:
        assert named in result.halted
    status = await api.status("b3")
    assert status["last_error"] == result.halted
    assert status["processed_through_sequence"] == 0 and status["lost_sequences"] == []
    assert _events(api, "b3") == stored
    # halted: another pass neither fails nor retries the engine
    again = api.process("b3")
    assert (again.processed, again.lost, again.halted) == (0, 0, None)

    # a registration the engine accepts clears last_error and processing resumes
    r = await api.client.put("/v1/bridges/b3", json=BRIDGE, headers=api.auth())
    assert r.status_code == 200, r.text
    assert r.json()["last_error"] is None
    api.process("b3")
    status = await api.status("b3")
    assert status["processed_through_sequence"] == 3 and status["last_error"] is None


async def test_an_engine_fault_on_an_event_halts_with_the_reason(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    await api.post_events("b1", range(1, 6))
    real = Engine.process

    def faulty(self: Engine, event: Any) -> Any:
        if event.sequence == 4:
            raise ZeroDivisionError("float division by zero")
        return real(self, event)

    monkeypatch.setattr(Engine, "process", faulty)
    result = api.process("b1")
    assert result.halted is not None
    assert "sequence 4" in result.halted and "ZeroDivisionError" in result.halted
    status = await api.status("b1")
    assert status["last_error"] == result.halted
    assert status["processed_through_sequence"] == 3 and status["lost_sequences"] == []


class _Failing:
    """A processor whose passes always fail (e.g. the database is down)."""

    def __init__(self) -> None:
        self.calls = 0

    def process_bridge(self, bridge_id: str) -> PassResult:
        self.calls += 1
        raise ConnectionError("database unreachable")

    def stop(self) -> None:
        """What ``Scheduler.stop`` asks of a processor (nothing runs here between passes)."""


def _scheduler(processor: Any, *, sweep_interval_s: float) -> Scheduler:
    """A scheduler of ``processor`` alone (no notifier, no metrics), enabled."""
    return Scheduler(
        processor,
        notifier=None,  # type: ignore[arg-type]
        metrics=None,  # type: ignore[arg-type]
        sweep_interval_s=sweep_interval_s,
        enabled=True,
    )


async def test_failing_passes_back_off() -> None:
    processor = _Failing()
    scheduler = _scheduler(processor, sweep_interval_s=0.01)
    assert [scheduler.retry_delay_s(n) for n in (1, 2, 3)] == [0.01, 0.02, 0.04]
    assert scheduler.retry_delay_s(100) == MAX_RETRY_DELAY_S
    # a sweep kicking every 10 ms for 0.6 s: without the back-off that is some 60 passes
    deadline = asyncio.get_running_loop().time() + 0.6
    while asyncio.get_running_loop().time() < deadline:
        scheduler.kick("b1")
        await asyncio.sleep(0.01)
    assert 3 <= processor.calls <= 8, processor.calls
    await scheduler.stop()


class _Unreachable:
    """A database that cannot be reached: every session fails."""

    def __init__(self) -> None:
        self.calls = 0

    def read(self) -> Any:
        self.calls += 1
        raise ConnectionError("database unreachable")


async def test_a_failing_sweep_backs_off() -> None:
    """During a database outage the sweep logged a failure every sweep interval (21 lines in
    a 25 s outage of a soak): it backs off like a failing bridge's passes."""
    processor = _Failing()
    db = _Unreachable()
    processor.db = db  # type: ignore[attr-defined]
    scheduler = _scheduler(processor, sweep_interval_s=0.01)
    scheduler.start()
    await asyncio.sleep(0.6)  # some 60 sweeps without the back-off
    await scheduler.stop()
    assert 3 <= db.calls <= 8, db.calls


async def test_stop_ends_a_back_off_wait_at_once() -> None:
    """Shutdown does not sit out a failing bridge's retry delay (up to a minute)."""
    processor = _Failing()
    scheduler = _scheduler(processor, sweep_interval_s=30.0)
    scheduler.kick("b1")
    while processor.calls == 0:
        await asyncio.sleep(0.01)
    start = asyncio.get_running_loop().time()
    await scheduler.stop()  # the pass failed: it is waiting 30 s to retry
    assert asyncio.get_running_loop().time() - start < 5.0
    assert processor.calls == 1
