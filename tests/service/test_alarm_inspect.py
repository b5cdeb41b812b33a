"""An alarm's ``inspect`` annotation names the nearest pier first, then its neighbours: the
location is measured to name the scoured pier or one next to it (docs/results.md §6)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from service.processing import _inspect


def _bridge(piers: list[float]) -> Any:
    return SimpleNamespace(pier_positions_m=piers)


def test_a_middle_pier_and_both_neighbours() -> None:
    assert _inspect(_bridge([20.0, 40.0, 60.0, 80.0, 100.0]), 60.0) == {
        "inspect": "the pier at 60 m first, then its neighbours at 40 m and 80 m (the location "
        "names the scoured pier or one next to it)"
    }


def test_an_end_pier_has_one_neighbour_and_order_does_not_matter() -> None:
    text = _inspect(_bridge([100.0, 20.0, 60.0, 40.0, 80.0]), 20.0)["inspect"]
    assert text.startswith("the pier at 20 m first, then its neighbour at 40 m (")


def test_one_pier_or_none() -> None:
    assert _inspect(_bridge([35.5]), 35.5) == {"inspect": "the pier at 35.5 m first"}
    assert _inspect(_bridge([]), None) == {}
    assert _inspect(_bridge([20.0, 40.0]), None) == {}
