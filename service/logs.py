"""The server's log formats: human text (default) or JSON, one object per line.

A JSON line carries ``timestamp`` (ISO 8601 UTC, milliseconds, ``Z``), ``level``, ``logger``,
``message`` and the record's structured fields, passed by the code as ``extra={...}``:
``bridge_id``, ``sequence``, ``request_id``, ``method``, ``path``, ``status``,
``duration_s``, … An exception adds only ``exc_type`` (no stack traces in logs: they can carry
request data). ``logging_config`` is a :func:`logging.config.dictConfig` dictionary for
uvicorn's ``log_config``, so every worker process logs the same way.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from typing import Any, Literal

LogFormat = Literal["text", "json"]
LOG_FORMATS: tuple[LogFormat, ...] = ("text", "json")

#: attributes every LogRecord has; anything else on a record came from ``extra=``
_RECORD_ATTRS = frozenset(
    logging.LogRecord("x", logging.INFO, "x", 0, "x", None, None).__dict__
) | {"message", "asctime", "color_message", "taskName"}


def record_fields(record: logging.LogRecord) -> dict[str, Any]:
    """The structured fields of a record (what was passed as ``extra``), in insertion order."""
    return {k: v for k, v in record.__dict__.items() if k not in _RECORD_ATTRS}


class JsonFormatter(logging.Formatter):
    """One JSON object per record: timestamp, level, logger, message, then the fields."""

    def format(self, record: logging.LogRecord) -> str:
        """The record as one line of JSON."""
        stamp = dt.datetime.fromtimestamp(record.created, tz=dt.UTC)
        doc: dict[str, Any] = {
            "timestamp": stamp.strftime("%Y-%m-%dT%H:%M:%S.") + f"{stamp.microsecond // 1000:03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage().rstrip(),
        }
        for key, value in record_fields(record).items():
            doc.setdefault(key, value)
        if record.exc_info and record.exc_info[0] is not None:
            doc["exc_type"] = record.exc_info[0].__name__
        return json.dumps(doc, default=str, ensure_ascii=False, separators=(",", ":"))


class TextFormatter(logging.Formatter):
    """``2026-01-01 06:00:00,123 INFO scourwatch.ingest: bulk ingested bridge_id=b1 …``."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        """The usual line, the structured fields appended as ``key=value``."""
        saved = record.exc_info, record.exc_text
        record.exc_info, record.exc_text = None, None  # no stack traces
        try:
            line = super().format(record).rstrip()
        finally:
            record.exc_info, record.exc_text = saved
        fields = record_fields(record)
        if fields:
            line += " " + " ".join(f"{k}={v}" for k, v in fields.items())
        if record.exc_info and record.exc_info[0] is not None:
            line += f" exc_type={record.exc_info[0].__name__}"
        return line


def logging_config(log_format: LogFormat = "text", level: str = "warning") -> dict[str, Any]:
    """A dictConfig for uvicorn and the service's ``scourwatch.*`` loggers (on stderr).

    Parameters
    ----------
    log_format : {"text", "json"}
        Human text or one JSON object per line.
    level : str
        Level of every logger (``debug``, ``info``, ``warning``, ``error``, ``critical``);
        ``info`` adds one line per HTTP request and per processing transaction.
    """
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format must be one of {LOG_FORMATS}, not {log_format!r}")
    formatter = "json" if log_format == "json" else "text"
    level_name = level.upper()
    logger = {"handlers": ["stderr"], "level": level_name, "propagate": False}
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {
            "json": {"()": "service.logs.JsonFormatter"},
            "text": {"()": "service.logs.TextFormatter"},
        },
        "handlers": {
            "stderr": {
                "class": "logging.StreamHandler",
                "formatter": formatter,
                "stream": "ext://sys.stderr",
            }
        },
        "loggers": {
            "scourwatch": logger,
            "uvicorn": logger,
            "uvicorn.error": {"level": level_name, "propagate": True},
            "uvicorn.access": logger,
        },
    }
