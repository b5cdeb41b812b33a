"""Query parameters checked against the bridge they are about (422 naming the parameter)."""

from __future__ import annotations

from typing import Annotated, Literal

import anyio.to_thread
from fastapi import Path, Query, Request
from pydantic import BeforeValidator

from service.errors import InvalidContentError, NotFoundError
from service.processing import engine_inputs
from service.schemas import BRIDGE_ID_PATTERN
from storage import repository
from storage.db import Database


def _decimal_digits(value: object) -> object:
    """A path or query integer as written: decimal digits only. Pydantic's lax mode also takes
    ``1.0``, `` 1`` or ``1_000``, so ``POST /v1/alarms/1.0/resolve`` had acted on alarm 1."""
    if isinstance(value, str) and not (value.isascii() and value.isdigit()):
        raise ValueError("expected a whole number in decimal digits")
    return value


#: an integer in a path or query string: digits only (then its range, as declared)
Digits = BeforeValidator(_decimal_digits)

#: the control charts of every batch size (``service.detection.pipeline.CHARTS``)
Chart = Literal["moving", "ewma"]

_BridgeId = Annotated[
    str, Path(min_length=1, max_length=64, pattern=BRIDGE_ID_PATTERN, description="Bridge id.")
]


def computed_batch_sizes(db: Database, bridge_id: str) -> list[int]:
    """The batch sizes the engine computes for a stored bridge (its defaults if not set).

    Raises
    ------
    NotFoundError
        Unknown bridge.
    """
    with db.read() as session:
        bridge = repository.get_bridge(session=session, bridge_id=bridge_id)
        if bridge is None:
            raise NotFoundError(f"unknown bridge '{bridge_id}'")
        _, config = engine_inputs(bridge)
        return [int(b) for b in config.batch_sizes]


async def computed_batch_size(
    bridge_id: _BridgeId,
    request: Request,
    batch_size: Annotated[
        int | None,
        Digits,
        Query(
            ge=1,
            le=100_000,
            description="Batch size, one of those the bridge computes; default the largest. "
            "[events]",
        ),
    ] = None,
) -> int:
    """Dependency: the ``batch_size`` query parameter, which must be one the bridge computes
    (404 for an unknown bridge, 422 naming ``batch_size`` otherwise)."""
    sizes = await anyio.to_thread.run_sync(computed_batch_sizes, request.app.state.db, bridge_id)
    if batch_size is None:
        return max(sizes)
    if batch_size not in sizes:
        raise InvalidContentError(
            f"batch_size {batch_size} is not computed for this bridge (one of {sizes})",
            errors=[{"field": "batch_size", "message": f"one of {sizes}"}],
        )
    return batch_size
