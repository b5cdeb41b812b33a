"""Ingest refuses what the engine would refuse: the sampling rate and the record length are
checked with the engine's own requirements (service.detection), so an event accepted with 201 is
never lost to the engine later for its rate or its length."""

from __future__ import annotations

from typing import Any

import pytest
from api_support import BRIDGE, Api, make_event

pytestmark = pytest.mark.anyio

PROBLEM = "application/problem+json"


async def _refused(api: Api, bridge_id: str, event: dict[str, Any], field: str) -> str:
    before = api.stored_state()
    r = await api.client.post(
        f"/v1/bridges/{bridge_id}/events", json=event, headers=api.auth("ingest")
    )
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    errors = r.json()["errors"]
    assert [e["field"] for e in errors] == [field], errors
    assert api.stored_state() == before
    message: str = errors[0]["message"]
    return message


@pytest.mark.parametrize(
    ("engine_settings", "minimum_hz"),
    [({}, "63.5"), ({"f_max_hz": 10.0}, "42.4"), ({"wavelet": "cmor2-1"}, "65.5")],
)
async def test_sample_rates_below_the_engines_minimum_are_refused(
    api: Api, engine_settings: dict[str, Any], minimum_hz: str
) -> None:
    r = await api.client.put(
        "/v1/bridges/r", json={**BRIDGE, **engine_settings}, headers=api.auth()
    )
    assert r.status_code == 201, r.text
    # above 2 x f_max_hz, which is all the ingest checked, but below what the engine needs
    for rate in (31.0, 2.0 * 15.0 + 1.0, float(minimum_hz) - 0.2):
        message = await _refused(
            api, "r", make_event(1, sample_rate_hz=rate, bridge_id="r"), "sample_rate_hz"
        )
        assert f"at least {minimum_hz} Hz" in message, message
    # the minimum as stated is accepted, and the engine takes it
    ok = make_event(1, sample_rate_hz=float(minimum_hz), bridge_id="r")
    r = await api.client.post("/v1/bridges/r/events", json=ok, headers=api.auth("ingest"))
    assert r.status_code == 201, r.text
    api.process("r")
    status = await api.status("r")
    assert status["processed_through_sequence"] == 1 and status["lost_sequences"] == []


def _cut(event: dict[str, Any], n: int) -> dict[str, Any]:
    return {**event, "accel_m_s2": event["accel_m_s2"][:n]}


def _least_samples(message: str) -> int:
    return int(message.rsplit("at least ", 1)[1].split()[0])


async def _stored_and_processed(api: Api, bridge_id: str, n_samples: int) -> dict[str, Any]:
    """Events 1 … 11 cut to ``n_samples`` are all stored and processed, none lost; the
    bridge's status after."""
    events = [_cut(make_event(i, bridge_id=bridge_id), n_samples) for i in range(1, 12)]
    r = await api.client.post(
        f"/v1/bridges/{bridge_id}/events:bulk", json=events, headers=api.auth("ingest")
    )
    assert r.status_code == 200 and r.json()["stored"] == 11, r.text
    api.process(bridge_id)
    status = await api.status(bridge_id)
    assert status["last_error"] is None and status["lost_sequences"] == []
    assert status["processed_through_sequence"] == 11
    return status


async def test_records_too_short_for_the_bridge_ends_are_refused(api: Api) -> None:
    # 1600 samples at 400 Hz and 30 m/s: the bridge's 120 m / 30 m/s x 400 Hz, all the ingest
    # checked, but only 119.75 m of record: the engine cannot place the bridge in it
    message = await _refused(api, "b1", _cut(make_event(1), 1600), "accel_m_s2")
    assert "cover 119.75 m" in message and "needs 138.99 m" in message, message
    least = _least_samples(message)
    await _refused(api, "b1", _cut(make_event(1), least - 1), "accel_m_s2")
    # records of exactly the stated minimum are stored and make a baseline
    status = await _stored_and_processed(api, "b1", least)
    assert status["baseline_state"] == "established"


async def test_a_given_bridge_start_needs_records_that_reach_the_bridge_end(api: Api) -> None:
    """Given at 5 m, the bridge ends 125 m from the recording start: every record must reach
    that (it used to be the bridge's 120 m only, and a baseline record between the two halted
    processing when the baseline was formed), the least stated count is accepted."""
    r = await api.client.put(
        "/v1/bridges/g", json={**BRIDGE, "bridge_start_m": 5.0}, headers=api.auth()
    )
    assert r.status_code == 201, r.text
    message = await _refused(api, "g", _cut(make_event(1, bridge_id="g"), 1600), "accel_m_s2")
    assert "needs 125.00 m" in message and "given at 5 m" in message, message
    least = _least_samples(message)
    await _refused(api, "g", _cut(make_event(1, bridge_id="g"), least - 1), "accel_m_s2")
    # after the baseline's sequences: the engine's own test (the record's length)
    later = await _refused(api, "g", _cut(make_event(11, bridge_id="g"), 1600), "accel_m_s2")
    assert "the bridge ends 125.00 m" in later and "bridge_start_m 5 m" in later, later
    await _stored_and_processed(api, "g", least)


async def test_a_baseline_that_cannot_be_formed_halts_with_the_reason(api: Api) -> None:
    """Each record is long enough at its own speed, but the shortest (the slowest train) is too
    short for the edge zones at the baseline's mean speed: no event is to blame."""
    slow = make_event(1, speed_m_s=20.0)
    least = _least_samples(await _refused(api, "b1", _cut(slow, 100), "accel_m_s2"))
    events = [_cut(slow, least)] + [make_event(i, speed_m_s=60.0) for i in range(2, 12)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["stored"] == 11, r.text
    result = api.process("b1")
    assert result.halted is not None
    assert "sequence 10" in result.halted and "baseline cannot be formed" in result.halted
    status = await api.status("b1")
    assert status["last_error"] == result.halted
    assert status["processed_through_sequence"] == 9 and status["lost_sequences"] == []
    assert status["baseline_state"] == "collecting"
    # a known start (allowed while the baseline is collecting) resumes it
    r = await api.client.put(
        "/v1/bridges/b1", json={**BRIDGE, "bridge_start_m": 10.0}, headers=api.auth()
    )
    assert r.status_code == 200 and r.json()["last_error"] is None, r.text
    api.process("b1")
    status = await api.status("b1")
    assert status["processed_through_sequence"] == 11 and status["lost_sequences"] == []
    assert status["baseline_state"] == "established"


@pytest.mark.parametrize("bridge_start_m", [None, 60.0])
async def test_after_the_baseline_records_must_reach_its_bridge_end(
    api: Api, bridge_start_m: float | None
) -> None:
    """Once the baseline is established the engine refuses a record that stops short of its
    bridge end; ingest refuses it too (422 stating the least number of samples) instead of
    storing it with 201 and losing it at processing."""
    r = await api.client.put(
        "/v1/bridges/e", json={**BRIDGE, "bridge_start_m": bridge_start_m}, headers=api.auth()
    )
    assert r.status_code == 201, r.text
    baseline = [make_event(i, bridge_id="e") for i in range(1, 11)]
    r = await api.client.post(
        "/v1/bridges/e/events:bulk", json=baseline, headers=api.auth("ingest")
    )
    assert r.status_code == 200 and r.json()["stored"] == 10, r.text
    api.process("e")
    status = await api.status("e")
    assert status["baseline_state"] == "established", status
    end_m = status["bridge_ends"]["bridge_end_m"]
    assert 170.0 < end_m < 190.0, end_m  # the synthetic bridge spans 60-180 m
    # 1900 samples at 400 Hz and 30 m/s are 142.4 m: more than the 138.99 m the engine needs
    # to estimate the ends, less than the established bridge end
    message = await _refused(api, "e", _cut(make_event(11, bridge_id="e"), 1900), "accel_m_s2")
    assert f"the bridge ends {end_m:.2f} m" in message and "sequence 10" in message, message
    least = _least_samples(message)
    assert (least - 1) / 400.0 * 30.0 >= end_m > (least - 2) / 400.0 * 30.0
    await _refused(api, "e", _cut(make_event(11, bridge_id="e"), least - 1), "accel_m_s2")
    # in a bulk request the short one is refused alone; the stated minimum is processed
    bulk = [_cut(make_event(11, bridge_id="e"), least), _cut(make_event(12, bridge_id="e"), 1900)]
    r = await api.client.post("/v1/bridges/e/events:bulk", json=bulk, headers=api.auth("ingest"))
    assert r.status_code == 200, r.text
    assert [x["status"] for x in r.json()["results"]] == [201, 422], r.text
    api.process("e")
    status = await api.status("e")
    assert status["processed_through_sequence"] == 11 and status["lost_sequences"] == []
    assert status["last_error"] is None


async def test_a_stored_event_a_later_check_would_refuse_is_still_a_duplicate(api: Api) -> None:
    """Event 11 is stored with the baseline (long enough to estimate the ends) but stops short
    of the bridge end established after: the engine loses it. A retry of it (a resumed replay)
    is still the 200 duplicate the docs promise, not a 422 from today's length check, and a
    short event for its sequence is a 409 (taken), checked before the length."""
    r = await api.client.put("/v1/bridges/e", json=BRIDGE, headers=api.auth())
    assert r.status_code == 201, r.text
    events = [make_event(i, bridge_id="e") for i in range(1, 11)]
    events.append(_cut(make_event(11, bridge_id="e"), 1900))
    r = await api.client.post("/v1/bridges/e/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["stored"] == 11, r.text
    api.process("e")
    status = await api.status("e")
    assert status["baseline_state"] == "established", status
    assert [lost["sequence"] for lost in status["lost_sequences"]] == [11], status
    # today 1900 samples are refused for a new sequence (the check that event 11 now fails)
    await _refused(api, "e", _cut(make_event(12, bridge_id="e"), 1900), "accel_m_s2")
    before = api.stored_state()
    r = await api.client.post("/v1/bridges/e/events", json=events[-1], headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["status"] == "duplicate", r.text
    r = await api.client.post("/v1/bridges/e/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200, r.text
    assert [x["status"] for x in r.json()["results"]] == [200] * 11, r.text
    other = {**_cut(make_event(11, bridge_id="e", seed=3), 1900), "event_id": "e-other"}
    r = await api.client.post("/v1/bridges/e/events", json=other, headers=api.auth("ingest"))
    assert r.status_code == 409 and r.json()["errors"][0]["field"] == "sequence", r.text
    assert api.stored_state() == before


@pytest.mark.timeout(60)
@pytest.mark.parametrize("speed_m_s", [1e-20, 1e-300, 5e-324])
async def test_a_record_no_count_of_samples_could_make_long_enough_is_refused_at_once(
    api_factory: Any, speed_m_s: float
) -> None:
    """With the speed floor lowered to nothing, the least sample count of a near-zero speed is
    beyond any float: ingest says so at once (it had searched by ones for ever, or raised into
    a 500), for the baseline's coverage and for a given bridge end alike."""
    api: Api = await api_factory(min_speed_m_s=5e-324)
    for bridge_id, start_m in (("b1", None), ("g", 60.0)):
        r = await api.client.put(
            f"/v1/bridges/{bridge_id}",
            json={**BRIDGE, "bridge_start_m": start_m},
            headers=api.auth(),
        )
        assert r.status_code == 201, r.text
    baseline = int(BRIDGE["baseline_events"])  # type: ignore[call-overload]
    for bridge_id, sequence in (("b1", 1), ("g", 1), ("g", baseline + 1)):
        event = {**make_event(sequence, bridge_id=bridge_id), "speed_m_s": speed_m_s}
        message = await _refused(api, bridge_id, event, "accel_m_s2")
        assert "more samples than any record holds" in message, message


async def test_a_start_the_stored_records_do_not_reach_past_is_refused(api: Api) -> None:
    """Records of 165 m (enough for an estimated start) are stored while the baseline
    collects; re-registering with a start of 60 m (bridge end 180 m) would halt the baseline,
    so it is a 409 naming a stored event, and the registration stays as it was; 40 m (end
    160 m) is accepted."""
    events = [_cut(make_event(i), 2200) for i in range(1, 6)]
    r = await api.client.post("/v1/bridges/b1/events:bulk", json=events, headers=api.auth("ingest"))
    assert r.status_code == 200 and r.json()["stored"] == 5, r.text
    before = api.stored_state()
    r = await api.client.put(
        "/v1/bridges/b1", json={**BRIDGE, "bridge_start_m": 60.0}, headers=api.auth()
    )
    assert r.status_code == 409, r.text
    assert "b1-000001" in r.text and "180" in r.text, r.text
    assert api.stored_state() == before
    r = await api.client.put(
        "/v1/bridges/b1", json={**BRIDGE, "bridge_start_m": 40.0}, headers=api.auth()
    )
    assert r.status_code == 200, r.text


def _long_event(sequence: int, n_samples: int, *, bridge_id: str) -> dict[str, Any]:
    """``make_event`` continued with noise to ``n_samples`` (400 Hz, 30 m/s)."""
    import numpy as np

    event = make_event(sequence, bridge_id=bridge_id)
    rng = np.random.default_rng(sequence)
    tail = 0.05 * rng.standard_normal(n_samples - len(event["accel_m_s2"]))
    return {**event, "accel_m_s2": event["accel_m_s2"] + [float(a) for a in tail]}


async def test_records_longer_than_the_engine_takes_are_refused(api: Api) -> None:
    """The engine keeps a baseline record's moduli on its fine grid (record_step_m) and takes
    at most MAX_RECORD_POINTS points of it; ingest refuses a longer record with the engine's
    own test (one event of 4 M samples at 150 m/s had asked the engine for some 30 GB). With
    record_step_m 0.01 m the limit is 2621.43 m: 35,000 samples at 400 Hz and 30 m/s cover
    2624.92 m and are refused, on a new bridge and after a re-registration alike; 34,950
    (2621.18 m) are stored."""
    options = {**BRIDGE["engine_options"], "record_step_m": 0.01}  # type: ignore[dict-item]
    r = await api.client.put(
        "/v1/bridges/fine", json={**BRIDGE, "engine_options": options}, headers=api.auth()
    )
    assert r.status_code == 201, r.text
    message = await _refused(api, "fine", _long_event(1, 35_000, bridge_id="fine"), "accel_m_s2")
    assert message == (
        "35000 samples at 400 Hz and 30 m/s cover 2624.92 m of track; the engine takes records "
        "of at most 2621.43 m (262144 points of its record_step_m 0.01 m): record less of the "
        "approach and exit"
    )
    ok = _long_event(1, 34_950, bridge_id="fine")
    r = await api.client.post("/v1/bridges/fine/events", json=ok, headers=api.auth("ingest"))
    assert r.status_code == 201, r.text
    # the default record_step_m 0.25 m takes 65.5 km: the same records are stored
    r = await api.client.post(
        "/v1/bridges/b1/events",
        json=_long_event(1, 35_000, bridge_id="b1"),
        headers=api.auth("ingest"),
    )
    assert r.status_code == 201, r.text
    # a re-registration whose engine would refuse the stored record is itself refused
    before = api.stored_state()
    r = await api.client.put(
        "/v1/bridges/b1", json={**BRIDGE, "engine_options": options}, headers=api.auth()
    )
    assert r.status_code == 409, r.text
    assert "b1-000001" in r.text and "2621.43 m" in r.text, r.text
    assert api.stored_state() == before
