"""The dataset reader applies the service's own event limits and reads huge JSON integers and
unreadable files as errors naming the file, the line and the field (never a traceback)."""

from __future__ import annotations

import gzip
import json
import os
import warnings
from pathlib import Path
from typing import Any

import pytest

from service.config import Settings
from service.dataset import (
    DatasetError,
    DatasetReadError,
    check_event,
    iter_events,
    read_manifest,
)

#: ``1`` followed by 400 zeros: valid JSON, an int Python cannot turn into a float
HUGE_INT = "1" + "0" * 400

MANIFEST: dict[str, Any] = {
    "format": "scour-events/1",
    "bridge": {
        "id": "b1",
        "name": "Six-span viaduct",
        "length_m": 120.0,
        "spans_m": [20.0] * 6,
        "pier_positions_m": [20.0, 40.0, 60.0, 80.0, 100.0],
    },
    "baseline_events": 10,
}


def _event(sequence: int = 1, **change: Any) -> dict[str, Any]:
    event = {
        "event_id": f"b1-{sequence:06d}",
        "sequence": sequence,
        "recorded_at": f"2026-01-01T06:00:{sequence:02d}Z",
        "sample_rate_hz": 400.0,
        "speed_m_s": 30.0,
        "accel_m_s2": [0.0, 0.1, -0.2],
    }
    event.update(change)
    return event


def _check(event: dict[str, Any]) -> DatasetError:
    with pytest.raises(DatasetError) as info:
        check_event(event, file="events.jsonl", line=7, expected_sequence=1)
    return info.value


def _dataset(tmp_path: Path, lines: list[str], manifest_text: str | None = None) -> Path:
    (tmp_path / "manifest.json").write_text(manifest_text or json.dumps(MANIFEST))
    (tmp_path / "events.jsonl").write_text("".join(line + "\n" for line in lines))
    return tmp_path


def _replace_number(event: dict[str, Any], field: str, text: str) -> str:
    """The event as a JSON line with ``field`` (or the second sample) written as ``text``."""
    marker = -123456.5
    if field == "accel_m_s2":
        event = {**event, "accel_m_s2": [0.0, marker, 0.1]}
    else:
        event = {**event, field: marker}
    line = json.dumps(event)
    assert line.count(repr(marker)) == 1
    return line.replace(repr(marker), text)


# -- 2. a JSON integer beyond the float range ------------------------------------------------


@pytest.mark.parametrize(
    ("field", "named"),
    [("accel_m_s2", "accel_m_s2[1]"), ("speed_m_s", "speed_m_s"), ("sample_rate_hz", None)],
)
def test_a_huge_integer_in_an_event_is_not_finite(
    tmp_path: Path, field: str, named: str | None
) -> None:
    """It was an OverflowError from math.isfinite (a traceback in analyze, a message without
    file, line or field in replay)."""
    named = named or field
    d = _dataset(tmp_path, [_replace_number(_event(), field, HUGE_INT)])
    with pytest.raises(DatasetError) as info:
        list(iter_events(d))
    err = info.value
    assert (err.file, err.line, err.field) == (str(d / "events.jsonl"), 1, named)
    assert "finite" in err.reason
    assert f"events.jsonl, line 1, field '{named}'" in str(err)


@pytest.mark.parametrize("field", ["spans_m", "pier_positions_m"])
def test_a_huge_integer_in_the_geometry_is_not_finite(tmp_path: Path, field: str) -> None:
    m = json.loads(json.dumps(MANIFEST))
    m["bridge"][field][0] = -123456.5
    text = json.dumps(m).replace("-123456.5", HUGE_INT)
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert info.value.field == f"bridge.{field}"
    assert "finite" in info.value.reason


def test_a_huge_integer_length_is_not_finite(tmp_path: Path) -> None:
    m = json.loads(json.dumps(MANIFEST))
    m["bridge"]["length_m"] = -123456.5
    (tmp_path / "manifest.json").write_text(json.dumps(m).replace("-123456.5", HUGE_INT))
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert info.value.field == "bridge.length_m"


def test_ordinary_integers_are_still_numbers() -> None:
    event = _event(sample_rate_hz=400, speed_m_s=30, accel_m_s2=[0, 1, -2])
    assert check_event(event, file="events.jsonl", line=1, expected_sequence=1) is event


# -- 3. the service's own limits --------------------------------------------------------------


def test_the_limits_are_the_service_defaults() -> None:
    """Read from service.config.Settings, not copied: the reader follows the service."""
    import service.dataset as ds

    s = Settings()
    assert ds.MIN_SPEED_M_S == Settings.model_fields["min_speed_m_s"].default == 1.0
    assert ds.MAX_SPEED_M_S == Settings.model_fields["max_speed_m_s"].default == 150.0
    assert ds.MAX_SAMPLE_RATE_HZ == Settings.model_fields["max_sample_rate_hz"].default
    assert ds.MAX_SAMPLES == Settings.model_fields["max_samples"].default == 4_000_000
    assert (s.min_speed_m_s, s.max_speed_m_s) == (1.0, 150.0)


@pytest.mark.parametrize(
    ("change", "field", "message"),
    [
        ({"speed_m_s": 1e-300}, "speed_m_s", "1e-300 m/s is implausible (lowest accepted 1 m/s)"),
        ({"speed_m_s": 0.5}, "speed_m_s", "0.5 m/s is implausible (lowest accepted 1 m/s)"),
        ({"speed_m_s": 1e300}, "speed_m_s", "1e+300 m/s is implausible (limit 150 m/s)"),
        ({"speed_m_s": 150.001}, "speed_m_s", "150.001 m/s is implausible (limit 150 m/s)"),
        ({"sample_rate_hz": 1e12}, "sample_rate_hz", "1e+12 Hz is above the limit 100000 Hz"),
        (
            {"accel_m_s2": [0.0, 0.1, 1e39, -1e39]},
            "accel_m_s2[2]",
            "sample of 1e+39 m/s² beyond ±100000 m/s² (about 10,000 g)",
        ),
        (
            {"accel_m_s2": [0.0, -3.5e38]},
            "accel_m_s2[1]",
            "sample of -3.5e+38 m/s² beyond ±100000 m/s²",
        ),
        (
            {"accel_m_s2": [0.0, 100_000.5]},
            "accel_m_s2[1]",
            "sample of 100000 m/s² beyond ±100000 m/s²",
        ),
    ],
)
def test_an_event_beyond_the_service_limits_is_refused(
    change: dict[str, Any], field: str, message: str
) -> None:
    """The service would answer 422 (``replay`` then leaves the bridge waiting for that
    sequence) and the engine crashed on them offline (IndexError, MemoryError, ValueError) or
    called a sample of 1e39 "non-finite"."""
    err = _check(_event(**change))
    assert (err.file, err.line, err.field) == ("events.jsonl", 7, field)
    assert message in err.reason
    assert f"events.jsonl, line 7, field '{field}'" in str(err)


@pytest.mark.parametrize(
    "change",
    [
        {"speed_m_s": 1.0},
        {"speed_m_s": 150.0},
        {"sample_rate_hz": 100_000.0},
        {"accel_m_s2": [1e5, -1e5, 0.0]},
    ],
)
def test_the_limits_themselves_are_accepted(change: dict[str, Any]) -> None:
    event = _event(**change)
    assert check_event(event, file="events.jsonl", line=1, expected_sequence=1) is event


def test_too_many_samples_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import service.dataset as ds

    monkeypatch.setattr(ds, "MAX_SAMPLES", 3)
    assert check_event(_event(), file="e", line=1, expected_sequence=1)
    err = _check(_event(accel_m_s2=[0.0] * 4))
    assert err.field == "accel_m_s2"
    assert "4 samples; at most 3 are accepted" in err.reason


def test_the_default_sample_limit_is_named() -> None:
    err = _check(_event(accel_m_s2=[0.0] * 4_000_001))
    assert err.field == "accel_m_s2"
    assert "4000001 samples; at most 4000000 are accepted" in err.reason


def test_a_non_finite_sample_is_named_by_its_index(tmp_path: Path) -> None:
    d = _dataset(tmp_path, [_replace_number(_event(), "accel_m_s2", "NaN")])
    with pytest.raises(DatasetError) as info:
        list(iter_events(d))
    assert info.value.field == "accel_m_s2[1]"
    assert "finite" in info.value.reason


def test_replay_refuses_such_an_event_before_posting(tmp_path: Path) -> None:
    """``replay`` reads and checks the whole dataset with this reader before it touches the
    service: the limits and the huge integer are named with file, line and field."""
    from service.cli_server import ReplayError
    from service.cli_server import iter_events as replay_events

    lines = [json.dumps(_event(1)), json.dumps(_event(2, speed_m_s=1e-300))]
    d = _dataset(tmp_path, lines)
    with pytest.raises(ReplayError, match=r"events\.jsonl, line 2, field 'speed_m_s'.*1 m/s"):
        list(replay_events(d))
    (d / "events.jsonl").write_text(_replace_number(_event(1), "accel_m_s2", HUGE_INT) + "\n")
    with pytest.raises(ReplayError, match=r"events\.jsonl, line 1, field 'accel_m_s2\[1\]'"):
        list(replay_events(d))


# -- 4. files that cannot be read ------------------------------------------------------------


def _proc_mem() -> Path:
    """A file that exists, is regular, and fails every read at offset 0 with EIO."""
    path = Path("/proc/self/mem")
    if not path.exists():
        pytest.skip("no /proc/self/mem on this system")
    return path


def test_an_unreadable_manifest_says_cannot_read(tmp_path: Path) -> None:
    """An OSError (EIO) reading manifest.json was a traceback."""
    (tmp_path / "manifest.json").symlink_to(_proc_mem())
    with pytest.raises(DatasetReadError) as info:
        read_manifest(tmp_path)
    name = str(tmp_path / "manifest.json")
    assert str(info.value) == f"cannot read {name}: Input/output error"
    assert info.value.file == name


@pytest.mark.parametrize("name", ["events.jsonl", "events.jsonl.gz"])
def test_unreadable_events_say_cannot_read(tmp_path: Path, name: str) -> None:
    (tmp_path / name).symlink_to(_proc_mem())
    with pytest.raises(DatasetReadError) as info:
        list(iter_events(tmp_path))
    assert str(info.value).startswith(f"cannot read {tmp_path / name}")
    assert str(info.value).endswith(": Input/output error")


def test_a_manifest_without_permission_says_cannot_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "manifest.json").write_text(json.dumps(MANIFEST))
    real = Path.read_bytes

    def denied(self: Path) -> bytes:
        if self.name == "manifest.json":
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", denied)
    with pytest.raises(DatasetReadError) as info:
        read_manifest(tmp_path)
    assert str(info.value) == f"cannot read {tmp_path / 'manifest.json'}: Permission denied"


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files of mode 000")
def test_events_without_permission_say_cannot_read(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_text(json.dumps(_event()) + "\n")
    path.chmod(0)
    try:
        with pytest.raises(DatasetReadError) as info:
            list(iter_events(tmp_path))
    finally:
        path.chmod(0o600)
    assert str(info.value) == f"cannot read {path}: Permission denied"


def test_events_without_permission_say_cannot_read_as_any_user(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.dataset as ds

    path = tmp_path / "events.jsonl"
    path.write_text(json.dumps(_event()) + "\n")

    def denied(file: Any, *args: Any, **kwargs: Any) -> Any:
        raise PermissionError(13, "Permission denied", str(file))

    monkeypatch.setattr(ds, "open", denied, raising=False)
    with pytest.raises(DatasetReadError) as info:
        list(iter_events(tmp_path))
    assert str(info.value) == f"cannot read {path}: Permission denied"


def test_a_corrupt_gzip_is_still_a_bad_dataset_not_a_read_failure(tmp_path: Path) -> None:
    """Content problems (not gzip, cut short) keep their message with the line; only the file
    failing to be read says "cannot read FILE"."""
    (tmp_path / "events.jsonl.gz").write_bytes(b"not gzip at all")
    with pytest.raises(DatasetError) as info:
        list(iter_events(tmp_path))
    assert not isinstance(info.value, DatasetReadError)
    assert info.value.line == 1
    whole = gzip.compress((json.dumps(_event()) + "\n").encode())
    (tmp_path / "events.jsonl.gz").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(DatasetError) as info:
        list(iter_events(tmp_path))
    assert not isinstance(info.value, DatasetReadError)


# -- minor: a file where the dataset directory should be --------------------------------------


def test_a_file_is_not_a_dataset_directory(tmp_path: Path) -> None:
    f = tmp_path / "a_file"
    f.write_text("x")
    with pytest.raises(DatasetError) as info:
        read_manifest(f)
    assert "is not a directory" in info.value.reason
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path / "missing")
    assert "does not exist" in info.value.reason


def test_a_directory_is_not_a_manifest(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").mkdir()
    with pytest.raises(DatasetError) as info:
        read_manifest(tmp_path)
    assert "is not a file" in info.value.reason


def test_reading_an_out_of_range_sample_warns_of_nothing() -> None:
    """``event_input`` casts to float32: an out-of-range sample leaked a RuntimeWarning
    (service/analysis.py); the reader refuses such a sample first, the cast stays quiet."""
    import numpy as np

    from service.analysis import event_input

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = event_input(
            {"sequence": 1, "sample_rate_hz": 400.0, "speed_m_s": 30.0, "accel_m_s2": [1e39]}
        )
    assert np.isinf(got.accel_m_s2[0])
