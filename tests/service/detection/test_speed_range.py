"""Trains outside the baseline's speeds (``out_of_range_speeds``): left out of the batches as
if they had never run, or taken in (the engine of scourwatch-detection/1.1)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest
from test_engine_synthetic import GEOMETRY, SMALL

from service.detection.errors import DetectionInputError
from service.detection.pipeline import (
    Engine,
    EventInput,
    EventResult,
)

#: positions after the baseline (1-based, in the stream with them) of trains faster (45 m/s)
#: or slower (18 m/s) than any of the baseline's (29.2 ± 1.1 m/s)
FAST, SLOW = (34, 41, 42), (47,)


def _stream(make_event: Callable[..., EventInput], n: int) -> list[EventInput]:
    """``n`` events, those at FAST and SLOW outside the baseline's speeds."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(1, n + 1):
        speed = 45.0 if k in FAST else 18.0 if k in SLOW else 29.2
        out.append(make_event(k, rng, mean_speed_m_s=speed, scour=0.4 if k > 50 else 0.0))
    return out


def _renumbered(events: list[EventInput]) -> list[EventInput]:
    return [dataclasses.replace(e, sequence=i) for i, e in enumerate(events, start=1)]


def _values(results: list[EventResult], *, limits: bool = True) -> list[tuple[object, ...]]:
    """Every point and alarm change without its sequence numbers."""
    return [
        (p.batch_size, p.indicator, p.chart, p.si, p.location_m, p.limit if limits else None)
        for r in results
        for p in r.points
    ] + [
        (c.kind, c.batch_size, c.chart, c.si, c.location_m)
        for r in results
        for c in r.alarm_changes
    ]


def test_an_out_of_range_train_enters_no_batch_as_if_it_had_never_run(
    make_event: Callable[..., EventInput],
) -> None:
    events = _stream(make_event, 75)
    eng = Engine(GEOMETRY, SMALL)
    results = [eng.process(e) for e in events]
    lo, hi = eng.speed_range_m_s or (0.0, 0.0)
    assert 25.0 < lo < hi < 33.0
    outside = [r for r in results if r.excluded is not None]
    expected = [e.sequence for e in events[30:] if not lo <= e.speed_m_s <= hi]
    assert {*FAST, *SLOW} <= set(expected)  # and the odd healthy train beyond the baseline's
    assert [r.sequence for r in outside] == expected
    assert eng.events_excluded == len(expected)
    assert all(not r.points and not r.alarm_changes for r in outside)
    assert "faster than every baseline train" in str(results[FAST[0] - 1].excluded)
    assert "slower than every baseline train" in str(results[SLOW[0] - 1].excluded)
    assert all(r.points for r in results[29:] if r.excluded is None)
    # the same trains without the excluded ones give the same points, EWMA cadence included
    kept = _renumbered([e for e, r in zip(events, results, strict=True) if r.excluded is None])
    alone = Engine(GEOMETRY, SMALL)
    again = [alone.process(e) for e in kept]
    assert alone.events_excluded == 0
    assert _values(results) == _values(again)
    assert any(p.chart == "ewma" for r in results for p in r.points)


def test_include_takes_every_train_in(make_event: Callable[..., EventInput]) -> None:
    events = _stream(make_event, 50)
    eng = Engine(GEOMETRY, dataclasses.replace(SMALL, out_of_range_speeds="include"))
    results = [eng.process(e) for e in events]
    assert all(r.excluded is None for r in results)
    assert eng.events_excluded == 0
    assert all(r.points for r in results[29:])
    exclude = Engine(GEOMETRY, SMALL)
    other = [exclude.process(e) for e in events]
    # the same S.I. up to the first excluded train, different after it; the limits differ
    # throughout (the bootstrap streams only in-range trains under "exclude")
    first = next(r.sequence for r in other if r.excluded is not None) - 1
    assert first >= 30
    moving = [[p for p in r.points if p.chart == "moving"] for r in results[29:first]]
    assert _values(results[29:first], limits=False) == _values(other[29:first], limits=False)
    assert moving[0] and all(p.limit is not None for ps in moving for p in ps)
    assert _values(results[first + 1 :], limits=False) != _values(other[first + 1 :], limits=False)
    assert results[29].baseline is not None and other[29].baseline is not None
    assert results[29].baseline.limits != other[29].baseline.limits


def test_an_excluded_train_that_closes_the_calibration_window_still_sets_the_limits(
    make_event: Callable[..., EventInput],
) -> None:
    cfg = dataclasses.replace(SMALL, calibration_events=FAST[0] - 30)
    eng = Engine(GEOMETRY, cfg)
    results = [eng.process(e) for e in _stream(make_event, 40)]
    closing = results[FAST[0] - 1]
    assert closing.excluded is not None and closing.baseline is not None
    assert not closing.points and not closing.alarm_changes  # it changed no batch
    after = next(r for r in results[FAST[0] :] if r.excluded is None)
    assert after.points and all(p.limit is not None for p in after.points)
    assert closing.baseline.provenance["calibration"]["in_range_streams"] is True  # type: ignore[index]
    lo, hi = closing.baseline.provenance["baseline_speed_range_m_s"]  # type: ignore[misc]
    # exactly the range the engine excludes by: rounded to 4 decimals, a train 2e-5 m/s above
    # it was excluded although the status showed a range reaching past its speed
    assert (lo, hi) == eng.speed_range_m_s
    just_above = hi + 2e-5
    reason = eng.excluded_reason(just_above)
    assert reason is not None
    shown_speed, shown_hi = reason.split()[1], reason.split(" to ")[1].split()[0]
    assert float(shown_speed) > float(shown_hi), reason  # the message reads as it means


def test_snapshots_keep_the_speed_range_and_the_count(
    make_event: Callable[..., EventInput],
) -> None:
    events = _stream(make_event, 70)
    straight = Engine(GEOMETRY, SMALL)
    ref = [straight.process(e) for e in events]
    eng = Engine(GEOMETRY, SMALL)
    out = [eng.process(e) for e in events[: FAST[0]]]
    eng = Engine.restore(eng.snapshot())
    assert eng.events_excluded == 1 and eng.speed_range_m_s == straight.speed_range_m_s
    out += [eng.process(e) for e in events[FAST[0] :]]
    assert [(r.sequence, r.points, r.alarm_changes, r.excluded) for r in out] == [
        (r.sequence, r.points, r.alarm_changes, r.excluded) for r in ref
    ]
    assert eng.events_excluded == straight.events_excluded


@pytest.mark.parametrize("value", ["skip", "", None, 1])
def test_a_bad_policy_names_the_field(value: object) -> None:
    with pytest.raises(DetectionInputError) as err:
        Engine(GEOMETRY, dataclasses.replace(SMALL, out_of_range_speeds=value))  # type: ignore[arg-type]
    assert err.value.field == "out_of_range_speeds"
