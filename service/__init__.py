"""The monitoring service: a pure detection core (``service.detection``) and thin shells
(HTTP API, processing, CLI) around it."""

__version__ = "0.1.0"
