"""Errors of the simulator: one small hierarchy."""

from __future__ import annotations


class SimulatorError(Exception):
    """Base class of every error the simulator raises on purpose."""


class ScenarioError(SimulatorError, ValueError):
    """A scenario or model parameter is unusable; ``field`` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class GeometryError(SimulatorError, ValueError):
    """A vehicle position falls outside the modelled track or structure."""


class DeliveryError(SimulatorError):
    """The receiving service refused an event for good (4xx other than a retryable one)."""

    def __init__(self, message: str, *, status_code: int | None = None) -> None:
        super().__init__(message)
        self.status_code = status_code
