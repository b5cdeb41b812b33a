"""The engine on synthetic records: determinism, snapshots, chunking, input errors, bridge ends."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from service.detection.bridge_ends import estimate_bridge_ends
from service.detection.errors import DetectionInputError, DetectionStateError
from service.detection.indicator import location_from_scores, location_rows
from service.detection.pipeline import (
    BridgeGeometry,
    Engine,
    EngineConfig,
    EventInput,
    EventResult,
    engine_provenance,
)
from service.detection.wavelet import MorletFilterBank, frequency_grid_hz

GEOMETRY = BridgeGeometry(spans_m=(20.0,) * 6, pier_positions_m=(20.0, 40.0, 60.0, 80.0, 100.0))
SMALL = EngineConfig(
    baseline_events=30,
    batch_sizes=(5, 10),
    f_step_hz=0.5,
    position_step_m=2.0,
    calibration_stream_events=300,
    calibration_replicates=2,
    seed=7,
)


def _events(
    make_event: Callable[..., EventInput], n: int, *, scour_from: int | None = None
) -> list[EventInput]:
    rng = np.random.default_rng(11)
    return [
        make_event(k, rng, scour=0.4 if scour_from is not None and k >= scour_from else 0.0)
        for k in range(1, n + 1)
    ]


def _key(r: EventResult) -> tuple[object, ...]:
    return (r.sequence, r.points, r.alarm_changes, r.baseline is not None)


def test_results_are_identical_across_snapshots_and_chunking(
    make_event: Callable[..., EventInput],
) -> None:
    events = _events(make_event, 60, scour_from=45)
    straight = Engine(GEOMETRY, SMALL)
    ref = [straight.process(e) for e in events]
    assert ref[29].baseline is not None and all(r.baseline is None for r in ref[30:])
    assert ref[40].points, "points after the baseline"
    for cut_points in ([10, 30, 31, 50], [29], [45, 46, 47]):
        eng = Engine(GEOMETRY, SMALL)
        out: list[EventResult] = []
        start = 0
        for cut in [*cut_points, len(events)]:
            for e in events[start:cut]:
                out.append(eng.process(e))
            eng = Engine.restore(eng.snapshot())
            start = cut
        assert [_key(r) for r in out] == [_key(r) for r in ref]
        assert eng.next_sequence == 61
    base = ref[29].baseline
    assert base is not None
    assert base.mean_moduli.shape == (base.frequencies_hz.size, base.positions_m.size)
    assert set(base.limits) == {
        (b, i, c) for b in (5, 10) for i in ("paper", "improved") for c in ("moving", "ewma")
    }
    assert base.provenance["engine_version"] == Engine.ENGINE_VERSION


def test_inputs_are_not_mutated(make_event: Callable[..., EventInput]) -> None:
    ev = _events(make_event, 1)[0]
    before = ev.accel_m_s2.copy()
    Engine(GEOMETRY, SMALL).process(ev)
    np.testing.assert_array_equal(ev.accel_m_s2, before)


def test_bad_inputs_name_the_field(make_event: Callable[..., EventInput]) -> None:
    eng = Engine(GEOMETRY, SMALL)
    ev = _events(make_event, 2)
    with pytest.raises(DetectionInputError) as err:
        eng.process(ev[1])
    assert err.value.field == "sequence"
    bad = EventInput(1, 400.0, 29.0, np.array([0.0, np.nan] * 100))
    with pytest.raises(DetectionInputError) as err:
        eng.process(bad)
    assert err.value.field == "accel_m_s2"
    with pytest.raises(DetectionInputError) as err:
        eng.process(EventInput(1, 30.0, 29.0, np.zeros(400)))
    assert err.value.field == "sample_rate_hz"
    with pytest.raises(DetectionInputError) as err:
        eng.process(EventInput(1, 400.0, -3.0, np.zeros(400)))
    assert err.value.field == "speed_m_s"
    assert eng.next_sequence == 1
    with pytest.raises(DetectionInputError) as err:
        Engine(GEOMETRY, EngineConfig(indicator="magic"))
    assert err.value.field == "indicator"


def test_too_short_record_after_the_baseline_is_refused(
    make_event: Callable[..., EventInput],
) -> None:
    eng = Engine(GEOMETRY, SMALL)
    for e in _events(make_event, 30):
        eng.process(e)
    short = EventInput(31, 400.0, 29.0, np.zeros(400))  # 1 s: 29 m, the bridge is ~90-210 m
    with pytest.raises(DetectionInputError) as err:
        eng.process(short)
    assert err.value.field == "accel_m_s2"


def test_restore_rejects_garbage() -> None:
    with pytest.raises(DetectionStateError):
        Engine.restore(b"not a snapshot")


def test_provenance_is_json_like() -> None:
    prov = engine_provenance(EngineConfig())
    assert prov["wavelet"] == "cmor1.0-1.5" and prov["batch_sizes"] == [20, 50, 100, 200]


@pytest.mark.parametrize("approach_m", [70.0, 95.5, 131.0])
def test_bridge_ends_of_a_box_signature(
    approach_m: float, make_event: Callable[..., EventInput]
) -> None:
    """A synthetic bridge (4 Hz mode + span crossing) on a weak random profile: ends within 1.5 m.

    With the profile response as strong as the bridge's (``profile_gain=3``) the box fit errs
    by several metres; the simulated datasets show the same (docs/results.md).
    """
    rng = np.random.default_rng(2)
    freqs = frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.5)
    bank = MorletFilterBank(freqs)
    evs = [make_event(k, rng, approach_m=approach_m, profile_gain=0.3) for k in range(1, 21)]
    length = min((e.accel_m_s2.size - 1) / e.sample_rate_hz * e.speed_m_s for e in evs)
    grid = np.arange(0.0, length, 0.25)
    mean = np.mean(
        [
            bank.moduli_at(
                e.accel_m_s2, sample_rate_hz=e.sample_rate_hz, times_s=grid / e.speed_m_s
            )
            for e in evs
        ],
        axis=0,
    )
    ends = estimate_bridge_ends(
        mean,
        positions_m=grid,
        frequencies_hz=freqs,
        length_m=120.0,
        mean_speed_m_s=29.2,
        f_b=1.0,
        f_c=1.5,
    )
    assert abs(ends.start_m - approach_m) < 1.5
    assert abs(ends.end_m - (approach_m + 120.0)) < 1.5


def test_a_given_bridge_start_is_used_and_survives_snapshots(
    make_event: Callable[..., EventInput],
) -> None:
    """With ``bridge_start_m`` known (e.g. from the trigger position) nothing is estimated."""
    geometry = BridgeGeometry(
        spans_m=GEOMETRY.spans_m, pier_positions_m=GEOMETRY.pier_positions_m, bridge_start_m=90.0
    )
    events = _events(make_event, 40, scour_from=36)
    engine = Engine(geometry, SMALL)
    results = [engine.process(ev) for ev in events[:30]]
    assert engine.bridge_ends_m == (90.0, 210.0)
    baseline = results[-1].baseline
    assert baseline is not None and baseline.bridge_start_m == 90.0
    assert baseline.provenance["bridge_ends_method"] == "given"
    restored = Engine.restore(engine.snapshot())
    assert restored.geometry.bridge_start_m == 90.0
    assert [_key(restored.process(ev)) for ev in events[30:]] == [
        _key(engine.process(ev)) for ev in events[30:]
    ]
    estimated = Engine(GEOMETRY, SMALL)
    last = [estimated.process(ev) for ev in events[:30]][-1]
    assert last.baseline is not None
    assert last.baseline.provenance["bridge_ends_method"] == "estimated"


@pytest.mark.parametrize("start_m", [-1.0, float("nan"), 500.0])
def test_a_bad_given_bridge_start_names_the_field(
    make_event: Callable[..., EventInput], start_m: float
) -> None:
    geometry = BridgeGeometry(
        spans_m=GEOMETRY.spans_m, pier_positions_m=GEOMETRY.pier_positions_m, bridge_start_m=start_m
    )
    with pytest.raises(DetectionInputError) as err:
        engine = Engine(geometry, SMALL)
        for ev in _events(make_event, 30):  # 500 m lies beyond the 270 m records
            engine.process(ev)
    assert err.value.field == "bridge_start_m"


def test_improved_scores_give_the_improved_profile_of_each_point(
    make_event: Callable[..., EventInput],
) -> None:
    """The z map is the one the S.I. comes from: max_x mean_f min(z², 100) is the improved
    point's S.I. and its location follows from the same map (indicator.location_from_scores);
    none before the baseline; a batch size the engine does not keep is refused by name."""
    events = _events(make_event, 45, scour_from=36)
    engine = Engine(GEOMETRY, SMALL)
    assert engine.improved_scores(5) is None
    for ev in events[:29]:
        engine.process(ev)
    assert engine.improved_scores(10) is None
    for ev in events[29:]:
        res = engine.process(ev)
    rows = location_rows(
        engine.frequencies_hz,
        f_b=1.0,
        f_c=1.5,
        speed_m_s=float(np.mean([e.speed_m_s for e in events[:30]])),
    )
    for b in (5, 10):
        z = engine.improved_scores(b)
        assert z is not None and z.shape == (engine.frequencies_hz.size, 61)
        t = np.mean(np.minimum(z * z, 100.0), axis=0)
        pt = next(
            p
            for p in res.points
            if p.batch_size == b and p.indicator == "improved" and p.chart == "moving"
        )
        assert t.max() == pytest.approx(pt.si, rel=1e-12)
        assert location_from_scores(z, engine.positions_m, rows) == pt.location_m
    with pytest.raises(DetectionInputError) as err:
        engine.improved_scores(7)
    assert err.value.field == "batch_size"


def test_a_bad_location_footprint_names_the_field() -> None:
    with pytest.raises(DetectionInputError) as err:
        Engine(GEOMETRY, dataclasses.replace(SMALL, location_footprint_m=0.0))
    assert err.value.field == "location_footprint_m"


def test_an_open_alarm_is_located_at_the_median_of_its_out_of_control_batches(
    make_event: Callable[..., EventInput],
) -> None:
    """``Engine.open_alarms()``: every chart out of control now, at the median location of its
    batches above the limit since the raise (what a clearing would report, what the service
    stores on the open alarm)."""
    rng = np.random.default_rng(11)
    events = [make_event(k, rng, scour=1.0 if k >= 45 else 0.0) for k in range(1, 101)]
    eng = Engine(GEOMETRY, SMALL)
    raised: dict[tuple[int, str], int] = {}
    above: dict[tuple[int, str], list[float]] = {}
    for e in events:
        r = eng.process(e)
        for c in r.alarm_changes:
            key = (c.batch_size, c.chart)
            if c.kind == "raised":
                raised[key] = c.raised_at_sequence
                above[key] = []
            else:
                raised.pop(key)
        for p in r.points:
            key = (p.batch_size, p.chart)
            if p.indicator == SMALL.indicator and key in raised and p.limit is not None:
                if p.si > p.limit:
                    above[key].append(p.location_m)
    opened = eng.open_alarms()
    assert opened, "the synthetic scour raises alarms that stay open"
    assert {(a.batch_size, a.chart) for a in opened} == set(raised)
    for a in opened:
        key = (a.batch_size, a.chart)
        assert a.raised_at_sequence == raised[key]
        assert a.indicator == SMALL.indicator
        assert a.location_m == pytest.approx(float(np.median(above[key])))
        assert a.nearest_pier_m == min(
            GEOMETRY.pier_positions_m, key=lambda q: abs(q - a.location_m)
        )
    assert Engine.restore(eng.snapshot()).open_alarms() == opened


def test_a_record_longer_than_the_engine_takes_is_refused() -> None:
    """At most MAX_RECORD_POINTS points of the fine grid per record: with record_step_m
    0.01 m that is 2621.43 m, so 35,000 samples at 400 Hz and 30 m/s (2624.92 m) are refused
    naming the record, and 34,950 (2621.18 m) are taken."""
    from service.detection.pipeline import MAX_RECORD_POINTS, maximum_record_length_m

    config = dataclasses.replace(SMALL, record_step_m=0.01)
    assert MAX_RECORD_POINTS == 2**18
    assert maximum_record_length_m(config) == pytest.approx(2621.43)
    eng = Engine(GEOMETRY, config)
    with pytest.raises(DetectionInputError, match=r"more than the 2621\.43 m") as err:
        eng.process(EventInput(1, 400.0, 30.0, np.zeros(35_000)))
    assert err.value.field == "accel_m_s2" and eng.next_sequence == 1
    eng.process(EventInput(1, 400.0, 30.0, np.zeros(34_950)))
    assert eng.next_sequence == 2


@pytest.mark.parametrize("speed_m_s", [1e-3, 1e-300])
def test_a_baseline_record_shorter_than_a_grid_step_is_a_baseline_error(
    make_event: Callable[..., EventInput], speed_m_s: float
) -> None:
    """A near-zero speed makes a record that covers less than one step of the fine grid: the
    baseline then cannot be formed, and says why (the box fit had raised IndexError on a grid
    of one point)."""
    from service.detection.errors import BaselineError

    events = _events(make_event, SMALL.baseline_events)
    events[4] = dataclasses.replace(events[4], speed_m_s=speed_m_s)
    eng = Engine(GEOMETRY, SMALL)
    with pytest.raises(BaselineError, match=r"records cover 0\.0 m, too short") as err:
        for e in events:
            eng.process(e)
    assert err.value.field == "accel_m_s2"


def test_the_baseline_sums_hold_only_what_every_record_covers(
    make_event: Callable[..., EventInput],
) -> None:
    """The fine-grid sums of the baseline stop where the shortest record so far stops (only
    that part enters the bridge-end estimate), and equal the moduli of each record summed
    there directly."""
    rng = np.random.default_rng(3)
    events = [make_event(k, rng, exit_m=exit_m) for k, exit_m in enumerate((90.0, 40.0, 70.0), 1)]
    eng = Engine(GEOMETRY, SMALL)
    for e in events:
        eng.process(e)
    step = SMALL.record_step_m
    lengths = [(e.accel_m_s2.size - 1) / e.sample_rate_hz * e.speed_m_s for e in events]
    n = int(np.floor(min(lengths) / step)) + 1
    assert eng._fine_sum.shape[1] == n and np.all(eng._fine_count == 3)
    bank = MorletFilterBank(frequency_grid_hz(f_min_hz=0.5, f_max_hz=15.0, f_step_hz=0.5))
    grid = step * np.arange(n)
    direct = sum(
        bank.moduli_at(e.accel_m_s2, sample_rate_hz=e.sample_rate_hz, times_s=grid / e.speed_m_s)
        for e in events
    )
    np.testing.assert_allclose(eng._fine_sum, direct, rtol=1e-12, atol=0)


def test_a_sample_beyond_the_acceleration_limit_is_refused(
    make_event: Callable[..., EventInput],
) -> None:
    """A sample of 1e37 m/s², within float32, had been taken in: the CWT overflowed and every
    later S.I. was NaN, which never exceeds a limit (the charts went silent). Beyond
    MAX_ABS_ACCEL_M_S2 a record is refused, naming the sample, with nothing changed; at the
    limit it is taken, and the moving S.I. bears no trace of it once it has left every batch."""
    from service.detection.pipeline import MAX_ABS_ACCEL_M_S2

    assert MAX_ABS_ACCEL_M_S2 == 1e5
    events = _events(make_event, 60)
    base = Engine(GEOMETRY, SMALL)
    for e in events[:30]:
        base.process(e)
    snap = base.snapshot()
    lo, hi = base.speed_range_m_s or (0.0, 0.0)
    later = [e for e in events[30:] if lo <= e.speed_m_s <= hi][:20]
    loud = later[2].accel_m_s2.copy()
    loud[7] = 1e37
    eng = Engine.restore(snap)
    for e in later[:2]:
        eng.process(dataclasses.replace(e, sequence=eng.next_sequence))
    with pytest.raises(DetectionInputError, match=r"accel_m_s2\[7\] is 1e\+37 m/s²") as err:
        eng.process(dataclasses.replace(later[2], sequence=eng.next_sequence, accel_m_s2=loud))
    assert err.value.field == "accel_m_s2" and eng.next_sequence == 33

    def final_si(x_loud: np.ndarray) -> list[float]:
        e2 = Engine.restore(snap)
        for i, e in enumerate(later):
            x = x_loud if i == 2 else e.accel_m_s2
            r = e2.process(dataclasses.replace(e, sequence=31 + i, accel_m_s2=x))
        return [p.si for p in r.points if p.chart == "moving"]  # EWMA remembers on purpose

    x = later[2].accel_m_s2
    quiet = final_si(x)
    assert quiet and np.all(np.isfinite(quiet))
    assert final_si(x * (MAX_ABS_ACCEL_M_S2 / np.max(np.abs(x)))) == quiet


def test_a_damaged_snapshot_is_a_state_error(make_event: Callable[..., EventInput]) -> None:
    """Only a snapshot that was no archive at all was a DetectionStateError: a flipped byte
    (BadZipFile), a missing key (KeyError) or an unknown setting (TypeError) escaped as
    themselves."""
    import io
    import json
    import zipfile

    eng = Engine(GEOMETRY, SMALL)
    for e in _events(make_event, 5):
        eng.process(e)
    good = eng.snapshot()
    Engine.restore(good)  # intact: restores

    def rewritten(change: Callable[[dict[str, Any]], None]) -> bytes:
        out = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(good)) as src, zipfile.ZipFile(out, "w") as dst:
            for item in src.infolist():
                data = src.read(item)
                if item.filename == "meta.npy":
                    arr = np.load(io.BytesIO(data), allow_pickle=False)
                    meta = json.loads(bytes(arr).decode("utf-8"))
                    change(meta)
                    buf = io.BytesIO()
                    np.save(buf, np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
                    data = buf.getvalue()
                dst.writestr(item, data)
        return out.getvalue()

    flipped = bytearray(good)
    flipped[len(flipped) // 2] ^= 0xFF
    for damaged in (
        bytes(flipped),
        rewritten(lambda m: m.pop("geometry")),
        rewritten(lambda m: m["config"].update(no_such_setting=1)),
    ):
        with pytest.raises(DetectionStateError):
            Engine.restore(damaged)


@pytest.mark.parametrize("sample_rate_hz", [1.0000001e6, 1e15, 1e300])
def test_a_sample_rate_beyond_the_engines_is_refused(sample_rate_hz: float) -> None:
    """1e15 Hz over 16 samples covers no track, so nothing else refused it, and the
    decimation asked for 7 PiB (MemoryError); 1e300 Hz raised ValueError."""
    eng = Engine(GEOMETRY, SMALL)
    with pytest.raises(DetectionInputError, match="above the engine's 1e\\+06 Hz") as err:
        eng.process(EventInput(1, sample_rate_hz, 29.0, np.zeros(16)))
    assert err.value.field == "sample_rate_hz" and eng.next_sequence == 1


def test_the_service_cannot_be_set_to_accept_rates_the_engine_refuses() -> None:
    from pydantic import ValidationError

    from service.config import Settings

    assert Settings(max_sample_rate_hz=1e6).max_sample_rate_hz == 1e6
    with pytest.raises(ValidationError, match="max_sample_rate_hz"):
        Settings(max_sample_rate_hz=2e6)
