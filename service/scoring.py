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
    :class:`service.schemas.AnswerKey`)."""
    try:
        AnswerKey.model_validate(data)
    except ValidationError as exc:
        first = exc.errors(include_input=False)[0]
        field = field_path(first["loc"])
        message = "expected a JSON object" if first["type"] == "model_type" else first["msg"]
        raise AnswerError(f"field '{field}': {message}", field=field) from None
    return dict(data)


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
