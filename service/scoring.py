"""Score alarm decisions against an answer key (``answer.json`` of the simulator, contract 2).

``score(alarms, answer, *, bridge_start_m_estimate)`` returns

``detected``
    some alarm was raised at or after the onset (False for a healthy answer);
``delay_events``
    ``raised_at_sequence - onset_sequence`` of the first alarm at or after the onset;
``location_error_m``
    ``|location_m - pier_position_m|`` of that alarm [m];
``false_alarms_before_onset``
    alarms raised before the onset (every alarm when there is no onset);
``bridge_start_error_m``
    estimate minus the true ``bridge_start_m`` [m] (when both are known).

The callers add :func:`coverage`: ``answer_events``, ``events_analysed`` and ``complete``
(false while fewer events than the key describes are analysed, e.g. the service still
processing, or a dataset cut short: the score is provisional). A key that contradicts itself
(:func:`check_answer`), the bridge (:func:`check_answer_fits`) or the events' speeds
(:func:`check_answer_speed`: another dataset's key of the same bridge) is refused.

``alarms`` are the raised alarms, as mappings (the ``--json`` shape: ``raised_at_sequence``,
``location_m``, …) or objects with those attributes (``AlarmChange``); ``answer`` an answer key
checked by :func:`validate_answer` (``POST …/score`` checks it with the same model).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import ValidationError

from service.errors import field_path
from service.schemas import AnswerKey


class AnswerError(ValueError):
    """An answer key that is not a valid ``scour-events-answer/1``; ``field`` names the first
    bad field (``body`` when it is not a JSON object)."""

    def __init__(self, message: str, *, field: str) -> None:
        super().__init__(message)
        self.field = field


def validate_answer(data: Any) -> dict[str, Any]:
    """``data`` (a decoded ``answer.json``) if it is a valid answer key, else
    :class:`AnswerError` naming the first bad field (strict JSON types, see
    :class:`service.schemas.AnswerKey`, then :func:`check_answer`)."""
    try:
        AnswerKey.model_validate(data)
    except ValidationError as exc:
        first = exc.errors(include_input=False)[0]
        field = field_path(first["loc"])
        message = "expected a JSON object" if first["type"] == "model_type" else first["msg"]
        raise AnswerError(f"field '{field}': {message}", field=field) from None
    check_answer(data)
    return dict(data)


def _refuse(field: str, message: str) -> AnswerError:
    return AnswerError(f"field '{field}': {message}", field=field)


def check_answer(answer: Mapping[str, Any]) -> None:
    """:class:`AnswerError` unless the key agrees with itself as the simulator writes it.

    The events are sequences 1, 2, … in order; a scoured key (``onset_sequence`` set) names a
    pier and a severity above 0, and an onset among its events; a healthy key (onset null)
    names neither; ``events[].scoured`` is true exactly from the onset on.
    """
    events = answer["events"]
    onset, pier, severity = (
        answer["onset_sequence"],
        answer["pier_position_m"],
        answer["severity"],
    )
    if onset is None:
        if pier is not None:
            raise _refuse(
                "pier_position_m",
                f"{pier:g} m, but onset_sequence is null (no event is scoured): a healthy key "
                "names no pier",
            )
        if severity != 0:
            raise _refuse(
                "severity",
                f"{severity:g}, but onset_sequence is null (no event is scoured): a healthy key "
                "has severity 0",
            )
    else:
        if pier is None:
            raise _refuse(
                "pier_position_m", f"null, but onset_sequence {onset} says a pier is scoured"
            )
        if severity == 0:
            raise _refuse(
                "severity", f"0, but onset_sequence {onset} says a pier is scoured (loss > 0)"
            )
        if onset > len(events):
            raise _refuse(
                "onset_sequence",
                f"{onset}, after the key's last event ({len(events)}): a scour onset after "
                "the last event is written as null",
            )
    for i, ev in enumerate(events):
        if ev["sequence"] != i + 1:
            raise _refuse(
                f"events[{i}].sequence",
                f"{ev['sequence']}: the key's events are sequences 1, 2, … in order, so "
                f"events[{i}] is sequence {i + 1}",
            )
        expected = onset is not None and ev["sequence"] >= onset
        if ev["scoured"] != expected:
            raise _refuse(
                f"events[{i}].scoured",
                f"{str(ev['scoured']).lower()} for event {ev['sequence']}, but onset_sequence "
                f"{onset if onset is not None else 'null'} makes it {str(expected).lower()}",
            )


#: how far the key's bridge length and pier may be from the analysed bridge's [m]
GEOMETRY_TOLERANCE_M = 1e-6


def check_answer_fits(
    answer: Mapping[str, Any],
    *,
    length_m: float,
    pier_positions_m: Iterable[float],
    baseline_events: int | None = None,
) -> None:
    """:class:`AnswerError` unless the key describes a bridge of this length, scoured (if at
    all) at one of its piers and after its ``baseline_events`` healthy events: a key for another
    bridge, or one whose scour would lie inside the healthy baseline, is refused, not scored."""
    onset = answer.get("onset_sequence")
    if baseline_events is not None and onset is not None and int(onset) <= int(baseline_events):
        raise _refuse(
            "onset_sequence",
            f"{int(onset)}, but the first {int(baseline_events)} events are the healthy "
            "baseline: a scour from inside it cannot be scored (the simulator refuses such a "
            "key too)",
        )
    key_length = float(answer["bridge_length_m"])
    if abs(key_length - float(length_m)) > GEOMETRY_TOLERANCE_M:
        raise _refuse(
            "bridge_length_m",
            f"{key_length:g} m, but the bridge analysed is {float(length_m):g} m long: "
            "this is another bridge's answer key",
        )
    pier = answer["pier_position_m"]
    piers = [float(p) for p in pier_positions_m]
    if pier is not None and not any(abs(float(pier) - p) <= GEOMETRY_TOLERANCE_M for p in piers):
        listed = ", ".join(f"{p:g}" for p in piers) or "none"
        raise _refuse(
            "pier_position_m",
            f"{float(pier):g} m is not a pier of the bridge analysed (piers at {listed} m "
            "from its start)",
        )


#: how far, relative, the key's speed of an event may be from the event's own ``speed_m_s``
#: (the simulator writes the same rounded value into both)
SPEED_TOLERANCE_REL = 1e-9


def check_answer_speed(answer: Mapping[str, Any], *, sequence: int, speed_m_s: float) -> None:
    """:class:`AnswerError` unless the key's entry for event ``sequence`` has this event's
    ``speed_m_s`` [m/s] (within :data:`SPEED_TOLERANCE_REL`): a key of the same bridge and
    length but of another dataset (other trains) is refused, not scored. An event beyond the
    key's is left to :func:`coverage`."""
    events = answer["events"]
    if not 1 <= sequence <= len(events):
        return
    key_speed = float(events[sequence - 1]["speed_m_s"])
    speed = float(speed_m_s)
    if abs(key_speed - speed) > SPEED_TOLERANCE_REL * max(abs(key_speed), abs(speed)):
        raise _refuse(
            f"events[{sequence - 1}].speed_m_s",
            f"{key_speed!r} m/s for event {sequence}, but the dataset's event {sequence} ran "
            f"at {speed!r} m/s: this answer key describes other trains (another dataset's key)",
        )


def check_answer_covers_stored(answer: Mapping[str, Any], *, stored_through: int) -> None:
    """:class:`AnswerError` when events are stored beyond those the key describes (a
    service's events, processed or not: it is not their key)."""
    n_key = len(answer["events"])
    if stored_through > n_key:
        raise _refuse(
            "events",
            f"the key describes events 1 to {n_key}, but events are stored up to sequence "
            f"{stored_through}: this is not their answer key",
        )


def coverage(answer: Mapping[str, Any], *, events_analysed: int) -> dict[str, Any]:
    """``answer_events`` (how many events the key describes), ``events_analysed`` and
    ``complete`` (every one of them analysed: the score is final); :class:`AnswerError` when
    more events were analysed than the key describes (it is not this dataset's key)."""
    n_key = len(answer["events"])
    if events_analysed > n_key:
        raise _refuse(
            "events",
            f"the key describes events 1 to {n_key}, but {events_analysed} events were "
            "analysed: this is not their answer key",
        )
    return {
        "answer_events": n_key,
        "events_analysed": int(events_analysed),
        "complete": events_analysed == n_key,
    }


def _get(alarm: Any, key: str) -> Any:
    if isinstance(alarm, Mapping):
        return alarm.get(key)
    return getattr(alarm, key, None)


def score(
    alarms: Iterable[Any], answer: Mapping[str, Any], *, bridge_start_m_estimate: float | None
) -> dict[str, Any]:
    """Detection, delay, location error and false alarms (module notes)."""
    raised = [a for a in alarms if _get(a, "kind") in (None, "raised")]
    raised.sort(
        key=lambda a: (
            int(_get(a, "raised_at_sequence")),
            str(_get(a, "chart")),
            int(_get(a, "batch_size") or 0),
        )
    )
    onset = answer.get("onset_sequence")
    pier = answer.get("pier_position_m")
    out: dict[str, Any] = {
        "detected": False,
        "delay_events": None,
        "location_error_m": None,
        "false_alarms_before_onset": 0,
        "bridge_start_error_m": None,
    }
    true_start = answer.get("bridge_start_m")
    if bridge_start_m_estimate is not None and true_start is not None:
        out["bridge_start_error_m"] = float(bridge_start_m_estimate) - float(true_start)
    if onset is None:
        out["false_alarms_before_onset"] = len(raised)
        return out
    before = [a for a in raised if int(_get(a, "raised_at_sequence")) < int(onset)]
    after = [a for a in raised if int(_get(a, "raised_at_sequence")) >= int(onset)]
    out["false_alarms_before_onset"] = len(before)
    if after:
        first = after[0]
        out["detected"] = True
        out["delay_events"] = int(_get(first, "raised_at_sequence")) - int(onset)
        loc = _get(first, "location_m")
        if pier is not None and loc is not None:
            out["location_error_m"] = abs(float(loc) - float(pier))
    return out
