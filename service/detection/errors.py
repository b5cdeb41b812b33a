"""Errors of the detection core: a small hierarchy, no HTTP knowledge."""

from __future__ import annotations


class DetectionError(Exception):
    """Base class of every error raised by :mod:`service.detection`."""


class DetectionInputError(DetectionError, ValueError):
    """An event (or a configuration) the engine cannot use.

    Parameters
    ----------
    message : str
        What is wrong and how to fix it.
    field : str
        The name of the offending field (``accel_m_s2``, ``speed_m_s``, ``sequence`` …).
    """

    def __init__(self, message: str, *, field: str) -> None:
        super().__init__(message)
        self.field = field


class BaselineError(DetectionInputError):
    """The baseline cannot be formed from its events with the bridge's registration (e.g. the
    records are too short to place the bridge ends in): no single event's fault.

    ``field`` names what the problem is about (``accel_m_s2``, ``bridge_start_m`` …).
    """


class DetectionStateError(DetectionError):
    """A snapshot cannot be restored (corrupt, or written by an incompatible engine)."""
