"""The one configuration object of the service (pydantic-settings, env prefix ``SCOURWATCH_``).

Nothing is created at import time: build ``Settings()`` (reads the environment) and pass it to
``service.app.create_app(settings)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.detection.limits import MAX_SAMPLE_RATE_HZ

ENV_PREFIX = "SCOURWATCH_"
#: the upper bound of every count and size setting: a 32-bit signed integer (the database's
#: INTEGER on PostgreSQL; 2⁶³ overflowed SQLite's binding and stopped processing for good)
MAX_COUNT = 2**31 - 1
#: the longest duration setting, a year: far past any useful lease, poll or gap timeout, and
#: far inside what ``datetime.timedelta`` holds (``SCOURWATCH_LEASE_S=1e12`` had overflowed it
#: in every processing pass) [s]
MAX_DURATION_S = 365 * 24 * 3600.0
#: a positive, finite number of the setting's unit (``inf`` or ``nan`` is no limit or duration)
_Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
#: a positive, finite duration of at most :data:`MAX_DURATION_S` [s]
_Duration = Annotated[float, Field(gt=0, le=MAX_DURATION_S, allow_inf_nan=False)]


class Settings(BaseSettings):
    """Service configuration; every field can be set as ``SCOURWATCH_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    data_dir: Path = Field(
        default=Path("data"),
        description="Directory of the default SQLite database and other state.",
    )
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL (sqlite:///… or postgresql+psycopg://…); "
        "default: sqlite under data_dir.",
    )
    auto_upgrade: bool = Field(
        default=False, description="Apply pending migrations at start instead of refusing to start."
    )
    max_event_bytes: int = Field(
        default=16 * 1024 * 1024,
        gt=0,
        le=MAX_COUNT,
        description="Body size limit of one event POST. [bytes]",
    )
    max_bulk_bytes: int = Field(
        default=128 * 1024 * 1024,
        gt=0,
        le=MAX_COUNT,
        description="Body size limit of a bulk POST. [bytes]",
    )
    max_other_bytes: int = Field(
        default=1024 * 1024,
        gt=0,
        le=MAX_COUNT,
        description="Body size limit of every other request. [bytes]",
    )
    max_bulk_events: int = Field(
        default=500, gt=0, le=MAX_COUNT, description="Most events in one bulk POST."
    )
    max_samples: int = Field(
        default=4_000_000, gt=0, le=MAX_COUNT, description="Most samples in one event's accel_m_s2."
    )
    min_speed_m_s: _Positive = Field(
        default=1.0,
        description="Lowest plausible train speed (a train at walking pace; below it a record "
        "of any accepted length covers too little track to hold a bridge). [m/s]",
    )
    max_speed_m_s: _Positive = Field(
        default=150.0, description="Highest plausible train speed. [m/s]"
    )
    max_sample_rate_hz: _Positive = Field(
        default=100_000.0,
        le=MAX_SAMPLE_RATE_HZ,
        description="Highest accepted sampling rate (at most the engine's 1 MHz). [Hz]",
    )
    gap_timeout_s: _Duration = Field(
        default=300.0,
        description="How long a missing sequence holds later events back before it is "
        "declared lost. [s]",
    )
    max_sequence_gap: int = Field(
        default=10_000,
        gt=0,
        le=MAX_COUNT,
        description="Largest jump of an event's sequence past the highest one stored for its "
        "bridge (past 0 for a bridge without events); a larger one is refused (422). [sequences]",
    )
    checkpoint_every_events: int = Field(
        default=100, gt=0, le=MAX_COUNT, description="Engine snapshot interval. [events]"
    )
    process_chunk_events: int = Field(
        default=25,
        gt=0,
        le=MAX_COUNT,
        description="Events processed per database transaction (at most).",
    )
    sweep_interval_s: _Duration = Field(
        default=1.0,
        description="How often the processor looks for work from other workers. [s]",
    )
    lease_s: _Duration = Field(
        default=30.0,
        description="Processing lease of a worker on a bridge (optimisation). [s]",
    )
    long_poll_max_s: _Duration = Field(default=60.0, description="Longest alarm long-poll. [s]")
    background_processing: bool = Field(
        default=True,
        description="Process stored events in this process (off: it stores and serves only; "
        "another `serve` with it on, sharing the database, does the processing).",
    )
    log_format: Literal["text", "json"] = Field(
        default="text",
        description="Server log format: human text, or JSON with one object per line "
        "(`scourwatch serve --log-format`).",
    )

    @field_validator("max_speed_m_s")
    @classmethod
    def _above_min_speed(cls, value: float, info: ValidationInfo) -> float:
        low = info.data.get("min_speed_m_s")
        if low is not None and not value > low:
            raise ValueError(
                f"must be above the lowest speed, {ENV_PREFIX}MIN_SPEED_M_S = {low:g} m/s "
                "(every event would be refused): raise this or lower that"
            )
        return value

    def resolved_database_url(self) -> str:
        """The database URL, defaulting to ``sqlite:///<data_dir>/scourwatch.db``."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'scourwatch.db').resolve()}"


class SettingsError(ValueError):
    """A ``SCOURWATCH_*`` environment variable the service cannot use; ``variable`` names it."""

    def __init__(self, message: str, *, variable: str) -> None:
        super().__init__(message)
        self.variable = variable


def settings_from_environment() -> Settings:
    """``Settings()``, or :class:`SettingsError` naming the first bad variable and its value
    (for a message that says what to fix, instead of pydantic's traceback)."""
    try:
        return Settings()
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        name = str(first["loc"][0]) if first["loc"] else ""
        variable = ENV_PREFIX + name.upper()
        given = first.get("input")
        shown = f"={given!r}" if isinstance(given, str) else ""
        raise SettingsError(
            f"environment variable {variable}{shown}: {first['msg']} (set a valid value, or "
            "unset it for the default; docs/operations.md lists them)",
            variable=variable,
        ) from None
