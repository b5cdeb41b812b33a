"""The ack/resolve body: who acted is a name, never a run of blanks (the bug hunt stored
``resolved_by: "   "``; ``""`` already fell back to the token's name)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.schemas import AlarmAction


@pytest.mark.parametrize("blank", ["", "   ", "\t\n", "\u3000"])
def test_a_blank_by_means_none_given(blank: str) -> None:
    assert AlarmAction.model_validate({"by": blank}).by is None


def test_a_name_loses_its_surrounding_blanks_only() -> None:
    assert AlarmAction.model_validate({"by": "  M. Diver \n"}).by == "M. Diver"
    with pytest.raises(ValidationError):
        AlarmAction.model_validate({"by": "x" * 201})
