"""A blind-test scenario: everything the external party decides, in one frozen dataclass.

``Scenario`` is plain data (JSON-friendly scalars and tuples); :func:`paper_blind_test` is the
§5.2 preset. Derived, seeded quantities (approach and exit lengths, the rail profile, each event's
vehicle) are computed by :mod:`simulator.dataset` from ``seed`` through
``numpy.random.SeedSequence(seed).spawn``, so they do not depend on the number of workers, and
the healthy part of a dataset does not depend on the scour settings.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import re
from dataclasses import dataclass

import numpy as np

from simulator.bridge import BridgeParams, not_a_pier
from simulator.errors import ScenarioError
from simulator.population import KMH_TO_M_S, CarriagePopulation, QuarterCarPopulation
from simulator.track import TrackParams

MODELS = ("carriage", "quarter-car")
_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # the whole id (fullmatch)
#: most integration steps per second (``sample_rate_hz * substeps``), 50x the default. Every
#: step of a crossing is held in memory (measured: a 340 m record at 20 kHz, 234 000 steps,
#: raised the peak memory by 29 MB, 24 s wall), so the longest record the rail profile allows
#: (3.3 km at 48 km/h, 250 s) is 5 million steps, about 0.6 GB per worker; 1e9 Hz asked for
#: 74.5 GiB and raised MemoryError
MAX_STEP_RATE_HZ = 20_000.0
#: the least numerical damping a coupled crossing may be run with (the default): the wheels are
#: held on the rail at displacement level, which lets a period-2 (step-to-step) error grow
#: unless the scheme damps it. Measured (2 and 6 spans, no noise): -0.005 diverged for the
#: quarter car at 400 and 2000 Hz, -0.02 for the carriage on track at 1000-4000 Hz, -0.03 for
#: it at 2000 and 2500 Hz (bounded at 500-1500, 3000-8000); -0.04 and -0.05 stayed bounded in
#: every case tried (both models, 400-8000 Hz, a 100 Hz sweep over 1600-3000 Hz)
MAX_HHT_ALPHA = -0.05
#: largest noise level E_p (Eq. 7): noise ten times the signal's RMS. 1e308 overflowed the
#: samples to infinity, which cannot be written
MAX_NOISE_LEVEL = 10.0
#: the most spans and baseline events a scour-events/1 manifest may hold (docs/wire-format.md)
MAX_SPANS = 200
MAX_BASELINE_EVENTS = 100_000


@dataclass(frozen=True)
class Scenario:
    """What the external party simulates.

    Attributes
    ----------
    model : "carriage" (10-DOF, Table 3) or "quarter-car" (2-DOF, Table 1)
    n_events : number of crossings
    seed : master seed of the dataset
    spans_m : span lengths [m]
    onset_sequence : first scoured event (1-based); None: the bridge stays healthy
    scour_pier_m : position of the scoured pier from the bridge start [m]
    severity : fractional loss of that pier's foundation stiffness [-]
    sample_rate_hz : output sampling rate [Hz]
    noise_level : E_p of Eq. 7 [-]
    approach_m, exit_m : recorded track before / after the bridge [m]; None: drawn from the
        seed in ``approach_range_m`` / ``exit_range_m`` (unknown to the analyst)
    baseline_events : the first N events are declared healthy in the manifest (at most
        ``n_events``)
    trigger_jitter_s : each event's recording starts ``U(-j, j)`` seconds off nominal [s]
    with_track : model the track of Table 4; None: True for the carriage, False for the quarter
        car (the models of §5 and §2)
    substeps : integration steps per output sample (dt = 1 / (substeps sample_rate_hz))
    hht_alpha : HHT-alpha parameter of the integrator, in [-1/3, -0.05] (0, Newmark's average
        acceleration, diverges: ``MAX_HHT_ALPHA``)
    condense_idle_track : let the bridge's track follow the deck rigidly away from the vehicle
        (about 1.7x faster, bogie response within 0.2 % RMS; see docs/simulator.md)
    """

    model: str = "carriage"
    n_events: int = 400
    seed: int = 1
    spans_m: tuple[float, ...] = (20.0,) * 6
    onset_sequence: int | None = None
    scour_pier_m: float | None = None
    severity: float = 0.30
    sample_rate_hz: float = 400.0
    noise_level: float = 0.05
    approach_m: float | None = None
    exit_m: float | None = None
    approach_range_m: tuple[float, float] = (60.0, 140.0)
    exit_range_m: tuple[float, float] = (40.0, 80.0)
    baseline_events: int = 200
    trigger_jitter_s: float = 0.0
    bridge_id: str = "sim-bridge"
    bridge_name: str = "Simulated multi-span railway bridge"
    with_track: bool | None = None
    substeps: int = 1
    hht_alpha: float = -0.05
    condense_idle_track: bool = False
    flexural_rigidity_n_m2: float = 35e9 * 0.33
    deck_mass_kg_m: float = 9600.0
    pier_mass_kg: float = 42e3
    pier_stiffness_n_m: float = 12.5e9
    foundation_stiffness_n_m: float = 344e6
    damping_ratio: float = 0.03
    start_time: str = "2026-01-01T06:00:00Z"
    event_interval_s: float = 1800.0

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ScenarioError("model", f"must be one of {MODELS}, got {self.model!r}")
        for f in dataclasses.fields(self):  # inf or NaN would reach the data as Infinity/NaN
            val = getattr(self, f.name)
            values = val if isinstance(val, tuple) else (val,)
            if any(isinstance(v, float) and not math.isfinite(v) for v in values):
                raise ScenarioError(f.name, f"must be a finite number, not {val!r}")
        for name in ("n_events", "seed", "baseline_events", "substeps"):
            val = getattr(self, name)
            if not isinstance(val, int | np.integer) or isinstance(val, bool):
                raise ScenarioError(name, "must be an integer")
            object.__setattr__(self, name, int(val))
        if self.onset_sequence is not None:
            if not isinstance(self.onset_sequence, int | np.integer):
                raise ScenarioError("onset_sequence", "must be an integer or None")
            object.__setattr__(self, "onset_sequence", int(self.onset_sequence))
        if self.n_events < 1:
            raise ScenarioError("n_events", "must be >= 1")
        if self.seed < 0:
            raise ScenarioError("seed", "must be >= 0")
        if self.condense_idle_track and not self.track:
            raise ScenarioError(
                "condense_idle_track",
                "condenses the modelled track, and this scenario has none (with_track false, or "
                "the quarter car's default): drop it, or model the track",
            )
        object.__setattr__(self, "spans_m", tuple(float(s) for s in self.spans_m))
        if not self.spans_m or any(not s > 0 for s in self.spans_m):
            raise ScenarioError("spans_m", "needs at least one span, every span > 0 m")
        if len(self.spans_m) > MAX_SPANS:
            raise ScenarioError(
                "spans_m",
                f"{len(self.spans_m)} spans; a scour-events/1 dataset holds at most {MAX_SPANS} "
                "(`modes` takes more)",
            )
        try:  # the bridge model's own limits (spans of at least 1 m, the pier parameters)
            self.bridge_params()
        except ScenarioError as exc:
            if exc.field != "mass_kg_m":
                raise
            message = str(exc)[len(exc.field) + 2 :]
            raise ScenarioError("deck_mass_kg_m", message) from None
        if not 1 <= self.baseline_events <= MAX_BASELINE_EVENTS:
            raise ScenarioError(
                "baseline_events",
                f"must be 1-{MAX_BASELINE_EVENTS} (the scour-events/1 limit)",
            )
        if self.baseline_events > self.n_events:
            raise ScenarioError(
                "baseline_events",
                f"{self.baseline_events} healthy baseline events declared but only "
                f"{self.n_events} crossings simulated (n_events): give at most {self.n_events}",
            )
        if self.onset_sequence is not None:
            if self.onset_sequence <= self.baseline_events:
                raise ScenarioError(
                    "onset_sequence",
                    f"must be > baseline_events ({self.baseline_events}): the baseline is healthy",
                )
            if self.scour_pier_m is None:
                raise ScenarioError("scour_pier_m", "is required when onset_sequence is given")
        if self.scour_pier_m is not None:  # checked even when no event is scoured
            piers = self.bridge_params().pier_positions_m
            if not any(abs(self.scour_pier_m - p) < 1e-6 for p in piers):
                raise ScenarioError("scour_pier_m", not_a_pier(self.scour_pier_m, piers))
        if not 0 <= self.severity < 1:
            raise ScenarioError("severity", "must be in [0, 1)")
        if not self.sample_rate_hz > 0:
            raise ScenarioError("sample_rate_hz", "must be > 0 Hz")
        if not self.noise_level >= 0:
            raise ScenarioError("noise_level", "must be >= 0")
        if self.noise_level > MAX_NOISE_LEVEL:
            raise ScenarioError(
                "noise_level",
                f"must be at most {MAX_NOISE_LEVEL:g} (noise {MAX_NOISE_LEVEL:g} times the "
                f"signal's RMS), not {self.noise_level:g}",
            )
        for name in ("approach_m", "exit_m"):
            val = getattr(self, name)
            if val is not None and not val >= 10.0:
                raise ScenarioError(name, "must be >= 10 m (room for the vehicle to settle)")
        for name in ("approach_range_m", "exit_range_m"):
            lo, hi = getattr(self, name)
            if not 10.0 <= lo <= hi:
                raise ScenarioError(name, "needs 10 m <= low <= high")
        if not self.trigger_jitter_s >= 0:
            raise ScenarioError("trigger_jitter_s", "must be >= 0 s")
        if not _ID_RE.fullmatch(self.bridge_id) or len(self.bridge_id) > 64:
            raise ScenarioError(
                "bridge_id",
                "use [A-Za-z0-9._-], beginning with a letter or digit, at most 64 characters",
            )
        if self.substeps < 1:
            raise ScenarioError("substeps", "must be >= 1")
        if self.sample_rate_hz > MAX_STEP_RATE_HZ:
            raise ScenarioError(
                "sample_rate_hz",
                f"{self.sample_rate_hz:g} Hz is above the limit {MAX_STEP_RATE_HZ:g} Hz (every "
                "integration step of a crossing is held in memory)",
            )
        if self.sample_rate_hz * self.substeps > MAX_STEP_RATE_HZ:
            raise ScenarioError(
                "substeps",
                f"{self.substeps} substeps at {self.sample_rate_hz:g} Hz are "
                f"{self.sample_rate_hz * self.substeps:g} integration steps per second, above "
                f"the limit {MAX_STEP_RATE_HZ:g} (every step of a crossing is held in memory)",
            )
        self._check_integration_step()
        if not -1.0 / 3.0 <= self.hht_alpha <= MAX_HHT_ALPHA:
            raise ScenarioError(
                "hht_alpha",
                f"must be in [-1/3, {MAX_HHT_ALPHA:g}]: closer to 0 (0 is Newmark's average "
                "acceleration) the coupled run diverges (MAX_HHT_ALPHA)",
            )
        if not self.event_interval_s > 0:
            raise ScenarioError("event_interval_s", "must be > 0 s")
        try:
            np.datetime64(self.start_time.rstrip("Z"))
            # as the dataset writer reads it
            start = dt.datetime.fromisoformat(self.start_time.replace("Z", "+00:00"))
        except (AttributeError, TypeError, ValueError) as exc:
            raise ScenarioError(
                "start_time", "must be ISO-8601 UTC like 2026-01-01T06:00:00Z"
            ) from exc
        self._check_recording_times(start)

    def _check_recording_times(self, start: dt.datetime) -> None:
        """Refuse more events than fit before the year 10000 (``recorded_at`` of event ``k`` is
        ``start_time + (k - 1) event_interval_s``; 10**9 events overflowed the date mid-run)."""
        room_s = (dt.datetime.max - start.replace(tzinfo=None)).total_seconds()
        most = int(room_s // self.event_interval_s) + 1
        if self.n_events > most:
            raise ScenarioError(
                "n_events" if most > 1 else "event_interval_s",
                f"{self.n_events} events, one every {self.event_interval_s:g} s from "
                f"{self.start_time}, would be recorded after the year 9999: at most {most}",
            )

    def _check_integration_step(self) -> None:
        """Refuse an integration step too long for the model to mean anything.

        The fastest vehicle the population can draw must advance at most half the shortest
        length the model resolves per step ``dt = 1 / (substeps sample_rate_hz)``: half a
        sleeper spacing with the track (the sleeper-passing excitation, 48 Hz at 29 m/s, needs
        two steps per sleeper), half a beam element without. The defaults (400 Hz, one substep)
        advance 0.083 m at 120 km/h. A rate of 0.001 Hz was accepted and gave one-sample
        records of a vehicle that jumped the whole bridge in one step.
        """
        population = CarriagePopulation() if self.model == "carriage" else QuarterCarPopulation()
        v_max = population.speed_kmh.maximum * KMH_TO_M_S
        if self.track:
            half_m, what = 0.5 * TrackParams().sleeper_spacing_m, "half a sleeper spacing"
        else:
            half_m = 0.5 * BridgeParams(spans_m=self.spans_m).element_length_m
            what = "half a beam element"
        min_rate_hz = v_max / half_m / self.substeps
        advance_m = v_max / (self.sample_rate_hz * self.substeps)
        if self.sample_rate_hz < min_rate_hz:
            raise ScenarioError(
                "sample_rate_hz",
                f"{self.sample_rate_hz:g} Hz with {self.substeps} substep(s) lets the fastest "
                f"vehicle ({v_max:.1f} m/s) advance {advance_m:.3g} m "
                f"per integration step, more than {what} ({half_m:g} m): give at least "
                f"{math.ceil(min_rate_hz)} Hz, or more substeps",
            )

    @property
    def track(self) -> bool:
        """Whether the track of Table 4 is modelled."""
        return self.model == "carriage" if self.with_track is None else bool(self.with_track)

    @property
    def bridge_length_m(self) -> float:
        return float(sum(self.spans_m))

    def bridge_params(self) -> BridgeParams:
        """The bridge model of this scenario."""
        return BridgeParams(
            spans_m=self.spans_m,
            flexural_rigidity_n_m2=self.flexural_rigidity_n_m2,
            mass_kg_m=self.deck_mass_kg_m,
            pier_mass_kg=self.pier_mass_kg,
            pier_stiffness_n_m=self.pier_stiffness_n_m,
            foundation_stiffness_n_m=self.foundation_stiffness_n_m,
            damping_ratio=self.damping_ratio,
        )

    @property
    def scour_in_dataset(self) -> bool:
        """Whether at least one of the ``n_events`` crossings is over the scoured bridge (an
        onset after the last event leaves the whole dataset healthy)."""
        return (
            self.onset_sequence is not None
            and self.severity > 0
            and self.onset_sequence <= self.n_events
        )

    def is_scoured(self, sequence: int) -> bool:
        """Whether event ``sequence`` (1-based) crosses the scoured bridge."""
        return (
            self.onset_sequence is not None
            and self.severity > 0
            and sequence >= self.onset_sequence
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dict of every field."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def paper_blind_test() -> Scenario:
    """The §5.2 blind test: carriage with track on 6 x 20 m, 1755 events, the first 200 healthy,
    30 % foundation stiffness loss at the 40 m pier from event 906, 5 % noise, 400 Hz."""
    return Scenario(
        model="carriage",
        n_events=1755,
        seed=2019,
        spans_m=(20.0,) * 6,
        onset_sequence=906,
        scour_pier_m=40.0,
        severity=0.30,
        sample_rate_hz=400.0,
        noise_level=0.05,
        baseline_events=200,
        bridge_id="ntnu-blind",
        bridge_name="Six-span railway viaduct (blind test)",
        with_track=True,
    )


PRESETS = {"paper-blind-test": paper_blind_test}
