"""Errors of the simulator: one small hierarchy."""

from __future__ import annotations

from typing import Any


class SimulatorError(Exception):
    """Base class of every error the simulator raises on purpose."""


class ScenarioError(SimulatorError, ValueError):
    """A scenario or model parameter is unusable; ``field`` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message

    def __reduce__(self) -> tuple[type[ScenarioError], tuple[str, str]]:
        # raised in a worker process it must come back whole: by default an exception is
        # rebuilt from ``args`` (one string here), which failed and hung the pool for ever
        return (type(self), (self.field, self.message))


class WorkerDiedError(SimulatorError):
    """A worker process simulating events ended abruptly (killed by a signal, e.g. by the
    kernel when memory ran out); the events it held are lost, so nothing is written."""


class GeometryError(SimulatorError, ValueError):
    """A vehicle position falls outside the modelled track or structure."""


class DeliveryError(SimulatorError):
    """The receiving service refused an event for good (4xx other than a retryable one)."""

    def __init__(self, message: str, *, status_code: int | None = None) -> None:
        super().__init__(message)
        self.status_code = status_code

    def __reduce__(self) -> tuple[Any, ...]:
        return (_delivery_error, (str(self), self.status_code))


def _delivery_error(message: str, status_code: int | None) -> DeliveryError:
    return DeliveryError(message, status_code=status_code)
