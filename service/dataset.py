"""Read a ``scour-events/1`` dataset directory (see ``docs/wire-format.md``).

``read_manifest(dir)`` and ``iter_events(dir)`` check every field they use and raise
:class:`DatasetError` naming the file, the line and the field, so a user knows what to fix.
"""

from __future__ import annotations

import datetime as dt
import gzip
import json
import math
import re
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from service.config import Settings
from service.detection.limits import MAX_ABS_ACCEL_M_S2
from service.jsonkeys import duplicate_key
from service.schemas import (
    MAX_BASELINE_EVENTS,
    MAX_NAME_CHARS,
    MAX_SPANS,
    check_name,
    geometry_problems,
    recorded_at_datetime,
)

FORMAT = "scour-events/1"
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_EVENT_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:-]*$")
_EVENT_KEYS = {"event_id", "sequence", "recorded_at", "sample_rate_hz", "speed_m_s", "accel_m_s2"}

# The service's own event limits (service.config.Settings defaults, checked by
# service.api.ingest.prepare): the reader refuses what they refuse, in the same words, so that
# ``replay`` does not post an event the service answers with 422 (the bridge would then wait
# for its sequence) and ``analyze`` does not feed the engine one it cannot handle. What
# depends on the bridge's engine settings (least sampling rate, record length) is the
# engine's to check.
_DEFAULTS = Settings.model_fields
#: lowest and highest plausible train speed [m/s]
MIN_SPEED_M_S = float(_DEFAULTS["min_speed_m_s"].default)
MAX_SPEED_M_S = float(_DEFAULTS["max_speed_m_s"].default)
#: highest accepted sampling rate [Hz]
MAX_SAMPLE_RATE_HZ = float(_DEFAULTS["max_sample_rate_hz"].default)
#: most samples in one event's accel_m_s2
MAX_SAMPLES = int(_DEFAULTS["max_samples"].default)


class DatasetError(ValueError):
    """A dataset that cannot be read.

    ``file``, ``line`` (1-based or None) and ``field`` say where.
    """

    def __init__(
        self, message: str, *, file: str, line: int | None = None, field: str | None = None
    ) -> None:
        where = (
            file
            + (f", line {line}" if line is not None else "")
            + (f", field '{field}'" if field else "")
        )
        super().__init__(f"{where}: {message}")
        self.file = file
        self.line = line
        self.field = field
        self.reason = message


class DatasetReadError(DatasetError):
    """A dataset file that exists but cannot be read (no permission, an I/O error): its text
    is ``cannot read FILE: reason``; ``reason`` is the system's."""

    def __init__(self, reason: str, *, file: str, line: int | None = None) -> None:
        super().__init__(reason, file=file, line=line)
        at = f" (at line {line})" if line is not None else ""
        ValueError.__init__(self, f"cannot read {file}{at}: {reason}")


def _os_reason(exc: OSError) -> str:
    """The system's reason of an OSError, without its errno and file name."""
    return exc.strerror or str(exc) or type(exc).__name__


def _is_number(value: object) -> bool:
    """A finite JSON number (not a boolean). An integer beyond the float range (JSON allows
    ``1`` followed by 400 zeros) is not finite: it has no float value."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, int) and not isinstance(value, bool):
        try:
            float(value)
        except OverflowError:
            return False
        return True
    return False


def _refuse_repeated_key(text: bytes, *, file: str, line: int | None = None) -> None:
    """The service's rule for every JSON body (400): an object holding a key twice is refused,
    as which value counts would be a guess (``json`` keeps the last; a replay had stored it)."""
    path = duplicate_key(text)
    if path is not None:
        raise DatasetError(
            f"the key '{path}' appears twice in one object (which value counts would be a "
            "guess: the service refuses such an event)",
            file=file,
            line=line,
            field=path,
        )


def read_manifest(dataset_dir: str | Path) -> dict[str, Any]:
    """The manifest as a dict, checked against the ``scour-events/1`` rules.

    Raises
    ------
    DatasetError
        Missing directory or file, invalid JSON, or a missing / ill-typed field.
    """
    d = Path(dataset_dir)
    path = d / "manifest.json"
    name = str(path)
    if not d.exists():
        raise DatasetError("dataset directory does not exist", file=str(d))
    if not d.is_dir():
        raise DatasetError(
            "is not a directory (a dataset is a directory holding manifest.json and "
            "events.jsonl.gz or events.jsonl)",
            file=str(d),
        )
    if not path.exists():
        raise DatasetError("manifest.json is missing", file=name)
    if not path.is_file():
        raise DatasetError("is not a file (manifest.json must be a JSON file)", file=name)
    try:
        text = path.read_bytes()
    except OSError as exc:  # no permission, an I/O error
        raise DatasetReadError(_os_reason(exc), file=name) from None
    try:
        manifest = json.loads(text.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"not valid JSON ({exc})", file=name) from exc
    _refuse_repeated_key(text, file=name)
    if not isinstance(manifest, dict):
        raise DatasetError("the manifest must be a JSON object", file=name)
    if manifest.get("format") != FORMAT:
        raise DatasetError(
            f"must be {FORMAT!r}, got {manifest.get('format')!r}", file=name, field="format"
        )
    allowed = {"format", "bridge", "baseline_events", "description"}
    extra = set(manifest) - allowed
    if extra:
        raise DatasetError(f"unknown field(s) {sorted(extra)}", file=name, field=sorted(extra)[0])
    bridge = manifest.get("bridge")
    if not isinstance(bridge, dict):
        raise DatasetError("must be an object", file=name, field="bridge")
    bid = bridge.get("id")
    if not isinstance(bid, str) or not _ID_RE.fullmatch(bid) or len(bid) > 64:
        raise DatasetError(
            "must match [A-Za-z0-9][A-Za-z0-9._-]* (≤ 64 chars)", file=name, field="bridge.id"
        )
    bname = bridge.get("name")
    if not isinstance(bname, str) or not bname or len(bname) > MAX_NAME_CHARS or "\x00" in bname:
        raise DatasetError(
            f"must be a string of 1-{MAX_NAME_CHARS} characters without NUL (the name the "
            "service registers)",
            file=name,
            field="bridge.name",
        )
    try:
        check_name(bname)
    except ValueError as exc:
        raise DatasetError(
            f"{exc} (the service refuses it)", file=name, field="bridge.name"
        ) from None
    spans = bridge.get("spans_m")
    if not isinstance(spans, list) or not spans or not all(_is_number(s) and s > 0 for s in spans):
        raise DatasetError(
            "must be a non-empty list of finite positive numbers [m]",
            file=name,
            field="bridge.spans_m",
        )
    if len(spans) > MAX_SPANS:
        raise DatasetError(
            f"{len(spans)} spans; scour-events/1 allows at most {MAX_SPANS} (the most the "
            "service registers)",
            file=name,
            field="bridge.spans_m",
        )
    piers = bridge.get("pier_positions_m")
    if not isinstance(piers, list) or not all(_is_number(p) and p > 0 for p in piers):
        raise DatasetError(
            "must be a list of finite positive numbers [m]",
            file=name,
            field="bridge.pier_positions_m",
        )
    if "length_m" in bridge and not (_is_number(bridge["length_m"]) and bridge["length_m"] > 0):
        raise DatasetError(
            "must be a finite positive number [m]", file=name, field="bridge.length_m"
        )
    problems = geometry_problems(
        spans_m=[float(x) for x in spans],
        pier_positions_m=[float(x) for x in piers],
        length_m=None if bridge.get("length_m") is None else float(bridge["length_m"]),
    )
    if problems:
        field, message = problems[0]
        raise DatasetError(message, file=name, field=f"bridge.{field}")
    start = bridge.get("bridge_start_m")
    if start is not None and not (_is_number(start) and start >= 0):
        raise DatasetError(
            "must be a finite number >= 0 (metres from the recording start to the bridge "
            "start) or null (estimate it)",
            file=name,
            field="bridge.bridge_start_m",
        )
    extra_b = set(bridge) - {
        "id",
        "name",
        "length_m",
        "spans_m",
        "pier_positions_m",
        "bridge_start_m",
    }
    if extra_b:
        raise DatasetError(
            f"unknown field(s) {sorted(extra_b)}", file=name, field=f"bridge.{sorted(extra_b)[0]}"
        )
    if "description" in manifest and not isinstance(manifest["description"], str):
        raise DatasetError("must be a string (free text)", file=name, field="description")
    nb = manifest.get("baseline_events")
    if not isinstance(nb, int) or isinstance(nb, bool) or nb < 1:
        raise DatasetError("must be a positive integer", file=name, field="baseline_events")
    if nb > MAX_BASELINE_EVENTS:
        raise DatasetError(
            f"{nb} baseline events; scour-events/1 allows at most {MAX_BASELINE_EVENTS}",
            file=name,
            field="baseline_events",
        )
    return manifest


def _open_events(d: Path) -> tuple[IO[str], str]:
    gz = d / "events.jsonl.gz"
    plain = d / "events.jsonl"
    if gz.is_file() and plain.is_file():
        # e.g. one unpacked beside the other and then edited: which is the dataset is not ours
        # to guess
        raise DatasetError(
            "both events.jsonl.gz and events.jsonl exist; keep the one that is the dataset",
            file=str(plain),
        )
    for path, opener in ((gz, gzip.open), (plain, open)):
        if path.is_file():
            try:
                return opener(path, "rt", encoding="utf-8"), str(path)
            except OSError as exc:  # no permission, an I/O error
                raise DatasetReadError(_os_reason(exc), file=str(path)) from None
    for path in (gz, plain):
        if path.exists():
            raise DatasetError(
                "is not a file (the events must be a JSON Lines file)", file=str(path)
            )
    raise DatasetError(
        "neither events.jsonl.gz nor events.jsonl exists", file=str(d / "events.jsonl.gz")
    )


def accel_limit_message(sample_m_s2: float) -> str:
    """The refusal of a sample beyond :data:`MAX_ABS_ACCEL_M_S2` [m/s²] (ingest and the
    dataset check, in the same words)."""
    return (
        f"sample of {sample_m_s2:g} m/s² beyond ±{MAX_ABS_ACCEL_M_S2:g} m/s² (about 10,000 g): "
        "a sensor fault, which the engine refuses"
    )


def limit_problems(
    *,
    sample_rate_hz: float,
    speed_m_s: float,
    n_samples: int,
    max_sample_rate_hz: float,
    min_speed_m_s: float,
    max_speed_m_s: float,
    max_samples: int,
) -> list[tuple[str, str]]:
    """``(field, message)`` for each of the service's event limits an event breaks: its
    sampling rate [Hz], speed [m/s] and number of samples. The service's ingest
    (``service.api.ingest.prepare``, with its configured limits) and the dataset check (with
    the service's defaults, the ``MAX_``/``MIN_`` constants here) both refuse by it, in the
    same words."""
    problems: list[tuple[str, str]] = []
    if sample_rate_hz > max_sample_rate_hz:
        problems.append(
            (
                "sample_rate_hz",
                f"{sample_rate_hz:g} Hz is above the limit {max_sample_rate_hz:g} Hz",
            )
        )
    if speed_m_s > max_speed_m_s:
        problems.append(
            ("speed_m_s", f"{speed_m_s:g} m/s is implausible (limit {max_speed_m_s:g} m/s)")
        )
    elif speed_m_s < min_speed_m_s:
        problems.append(
            (
                "speed_m_s",
                f"{speed_m_s:g} m/s is implausible (lowest accepted {min_speed_m_s:g} m/s)",
            )
        )
    if n_samples > max_samples:
        problems.append(("accel_m_s2", f"{n_samples} samples; at most {max_samples} are accepted"))
    return problems


def check_event(
    event: object, *, file: str, line: int | None, expected_sequence: int | None
) -> dict[str, Any]:
    """Check one wire event (the same rules as the JSON Schema); return it."""
    if not isinstance(event, dict):
        raise DatasetError("an event must be a JSON object", file=file, line=line)
    missing = _EVENT_KEYS - set(event)
    if missing:
        raise DatasetError(
            "required field is missing", file=file, line=line, field=sorted(missing)[0]
        )
    extra = set(event) - _EVENT_KEYS
    if extra:
        raise DatasetError("unknown field", file=file, line=line, field=sorted(extra)[0])
    eid = event["event_id"]
    if not isinstance(eid, str) or not _EVENT_ID_RE.fullmatch(eid) or len(eid) > 128:
        raise DatasetError(
            "must match [A-Za-z0-9][A-Za-z0-9._:-]* (≤ 128 chars)",
            file=file,
            line=line,
            field="event_id",
        )
    seq = event["sequence"]
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 1:
        raise DatasetError("must be a positive integer", file=file, line=line, field="sequence")
    if expected_sequence is not None and seq != expected_sequence:
        raise DatasetError(
            f"expected {expected_sequence} (1-based, no gaps), got {seq}",
            file=file,
            line=line,
            field="sequence",
        )
    if not isinstance(event["recorded_at"], str) or len(event["recorded_at"]) > 40:
        raise DatasetError(
            "must be an RFC 3339 UTC date-time string ending in Z",
            file=file,
            line=line,
            field="recorded_at",
        )
    try:
        recorded_at_datetime(event["recorded_at"])
    except ValueError as exc:
        raise DatasetError(str(exc), file=file, line=line, field="recorded_at") from None
    for key, unit in (("sample_rate_hz", "Hz"), ("speed_m_s", "m/s")):
        if not (_is_number(event[key]) and event[key] > 0):
            raise DatasetError(
                f"must be a finite positive number [{unit}]", file=file, line=line, field=key
            )
    acc = event["accel_m_s2"]
    if not isinstance(acc, list) or not acc:
        raise DatasetError(
            "must be a non-empty list of numbers [m/s²]", file=file, line=line, field="accel_m_s2"
        )
    for field, message in limit_problems(
        sample_rate_hz=float(event["sample_rate_hz"]),
        speed_m_s=float(event["speed_m_s"]),
        n_samples=len(acc),
        max_sample_rate_hz=MAX_SAMPLE_RATE_HZ,
        min_speed_m_s=MIN_SPEED_M_S,
        max_speed_m_s=MAX_SPEED_M_S,
        max_samples=MAX_SAMPLES,
    ):
        raise DatasetError(message, file=file, line=line, field=field)
    if not all(_is_number(a) for a in acc):
        i = next(i for i, a in enumerate(acc) if not _is_number(a))
        raise DatasetError(
            "must contain only finite numbers [m/s²]",
            file=file,
            line=line,
            field=f"accel_m_s2[{i}]",
        )
    if max(map(abs, acc)) > MAX_ABS_ACCEL_M_S2:
        i = next(i for i, a in enumerate(acc) if abs(a) > MAX_ABS_ACCEL_M_S2)
        raise DatasetError(
            accel_limit_message(acc[i]), file=file, line=line, field=f"accel_m_s2[{i}]"
        )
    return event


def iter_events(dataset_dir: str | Path) -> Iterator[dict[str, Any]]:
    """The events of ``events.jsonl.gz`` (or ``events.jsonl``), in order, each checked:
    ``sequence`` 1, 2, 3… without gaps, ``recorded_at`` not decreasing, ``event_id`` unique.

    Raises
    ------
    DatasetError
        Naming the file, the line and the field.
    """
    d = Path(dataset_dir)
    fh, name = _open_events(d)
    expected = 1
    last_time: dt.datetime | None = None
    #: event_id -> the line that holds it (ids are unique in a dataset, as on the wire)
    seen_ids: dict[str, int] = {}
    with fh:
        lineno = 0
        while True:
            try:
                text = fh.readline()
            except (gzip.BadGzipFile, zlib.error, EOFError, UnicodeDecodeError) as exc:
                # the content: not gzip, corrupt or cut short, not UTF-8
                raise DatasetError(f"cannot read ({exc})", file=name, line=lineno + 1) from exc
            except OSError as exc:  # the file: no permission, an I/O error
                raise DatasetReadError(_os_reason(exc), file=name, line=lineno + 1) from None
            if not text:
                break
            lineno += 1
            if not text.strip():
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as exc:
                raise DatasetError(f"not valid JSON ({exc.msg})", file=name, line=lineno) from exc
            _refuse_repeated_key(text.encode("utf-8"), file=name, line=lineno)
            ev = check_event(obj, file=name, line=lineno, expected_sequence=expected)
            first = seen_ids.setdefault(ev["event_id"], lineno)
            if first != lineno:
                raise DatasetError(
                    f"{ev['event_id']!r} repeats the event_id of line {first} "
                    "(event ids are unique)",
                    file=name,
                    line=lineno,
                    field="event_id",
                )
            # as times, not strings ("…:00.5Z" sorts before "…:00Z")
            recorded = recorded_at_datetime(ev["recorded_at"])
            if last_time is not None and recorded < last_time:
                raise DatasetError(
                    "must not decrease with sequence", file=name, line=lineno, field="recorded_at"
                )
            last_time = recorded
            expected += 1
            yield ev
    if expected == 1:
        raise DatasetError("holds no events", file=name)
