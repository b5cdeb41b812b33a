"""``recorded_at`` of a dataset's events: a real RFC 3339 date-time, not decreasing with
``sequence`` (compared as times), the same rule as the service's ``WireEvent``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from service.dataset import DatasetError, check_event, iter_events


def _event(sequence: int, recorded_at: str) -> dict[str, Any]:
    return {
        "event_id": f"b1-{sequence:06d}",
        "sequence": sequence,
        "recorded_at": recorded_at,
        "sample_rate_hz": 400.0,
        "speed_m_s": 30.0,
        "accel_m_s2": [0.0, 0.1],
    }


@pytest.mark.parametrize(
    "recorded_at",
    [
        "2026-02-30T00:00:00Z",
        "2026-01-01T25:61:99Z",
        "2026-01-01T06:00:60Z",
        "2026-01-01 06:00",
        "\uff12026-01-01T06:00:00Z",  # a fullwidth 2
    ],
)
def test_unreal_recorded_at_is_refused(recorded_at: str) -> None:
    with pytest.raises(DatasetError) as info:
        check_event(_event(1, recorded_at), file="events.jsonl", line=1, expected_sequence=1)
    assert info.value.field == "recorded_at"


def _write(tmp_path: Path, times: list[str]) -> Path:
    lines = [json.dumps(_event(i + 1, t)) for i, t in enumerate(times)]
    (tmp_path / "events.jsonl").write_text("\n".join(lines) + "\n")
    return tmp_path


def test_order_is_compared_as_times(tmp_path: Path) -> None:
    """ "06:00:00.5Z" is after "06:00:00Z" although it sorts before it as a string."""
    times = ["2026-01-01T06:00:00Z", "2026-01-01T06:00:00.5Z", "2026-01-01T06:00:00.5Z"]
    assert [e["recorded_at"] for e in iter_events(_write(tmp_path, times))] == times


def test_a_decreasing_time_is_refused(tmp_path: Path) -> None:
    times = ["2026-01-01T06:00:01Z", "2026-01-01T06:00:00.9Z"]
    with pytest.raises(DatasetError) as info:
        list(iter_events(_write(tmp_path, times)))
    assert (info.value.field, info.value.line) == ("recorded_at", 2)


def test_a_repeated_event_id_is_refused(tmp_path: Path) -> None:
    """``event_id`` is unique (wire-format.md): the service would refuse the second one with
    409 and declare its sequence lost, so the reader refuses it, naming the line and the id."""
    events = [_event(i, f"2026-01-01T06:00:0{i}Z") for i in (1, 2, 3, 4)]
    events[2]["event_id"] = events[1]["event_id"]
    (tmp_path / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    with pytest.raises(DatasetError) as info:
        list(iter_events(tmp_path))
    assert (info.value.field, info.value.line) == ("event_id", 3)
    assert "'b1-000002'" in str(info.value) and "line 2" in str(info.value)


def test_both_event_files_are_refused(tmp_path: Path) -> None:
    """A directory holding events.jsonl.gz and events.jsonl is ambiguous: the .gz was used
    without a word, whatever the plain file held."""
    import gzip

    d = _write(tmp_path, ["2026-01-01T06:00:00Z", "2026-01-01T06:00:01Z"])  # events.jsonl
    assert len(list(iter_events(d))) == 2
    (d / "events.jsonl.gz").write_bytes(gzip.compress((d / "events.jsonl").read_bytes()))
    with pytest.raises(DatasetError, match=r"both events\.jsonl\.gz and events\.jsonl exist"):
        list(iter_events(d))


@pytest.mark.parametrize(
    ("field", "value"),
    [("recorded_at", "2026-01-01T06:00:00Z\n"), ("event_id", "b1-000001\n")],
)
def test_a_final_newline_is_refused_as_the_service_refuses_it(field: str, value: str) -> None:
    """``re.match`` with ``$`` also matches before a final newline: the reader took
    ``"…Z\\n"`` and ``"b1-000001\\n"``, which the service's WireEvent refuses (a 422 in the
    middle of a replay); now both refuse them."""
    from pydantic import ValidationError

    from service.schemas import WireEvent

    event = {**_event(1, "2026-01-01T06:00:00Z"), field: value}
    with pytest.raises(DatasetError) as info:
        check_event(event, file="events.jsonl", line=1, expected_sequence=1)
    assert info.value.field == field
    with pytest.raises(ValidationError):
        WireEvent.model_validate(event)
    WireEvent.model_validate(_event(1, "2026-01-01T06:00:00Z"))  # without it: valid


def test_a_repeated_key_in_an_event_line_is_refused(tmp_path: Path) -> None:
    """A line holding ``speed_m_s`` twice was read with the last value, and ``replay`` stored
    it, where the service refuses the same event posted directly (400: which value counts
    would be a guess)."""
    lines = [json.dumps(_event(i, f"2026-01-01T06:00:0{i}Z")) for i in (1, 2, 3)]
    lines[1] = lines[1].replace('"speed_m_s": 30.0', '"speed_m_s": 30.0, "speed_m_s": 31.0')
    (tmp_path / "events.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as info:
        list(iter_events(tmp_path))
    assert (info.value.field, info.value.line) == ("speed_m_s", 2)
    assert "appears twice" in str(info.value)
