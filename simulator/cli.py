"""Command line of the simulator: ``modes``, ``simulate`` and ``play``.

The composition root (``scourwatch/cli.py``) copies the commands of ``app`` into ``scourwatch``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import json
import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from simulator.errors import DeliveryError, ScenarioError, WorkerDiedError

app = typer.Typer(help="The external party of a blind test: simulated train crossings.")


def directory(value: str | Path) -> Path:
    """Parser of a directory argument or option: refuses an empty or blank value, which the
    shell gives for an unset variable (``--answer-dir "$ANSWERS"``) and which ``Path`` takes
    for the current directory (the answer key had been written there)."""
    if isinstance(value, Path):
        return value
    if not value.strip():
        raise typer.BadParameter("is empty: give a directory (new or empty)")
    return Path(value)


Model = Annotated[
    str | None, typer.Option("--model", help="carriage (10-DOF, Table 3) or quarter-car (Table 1).")
]
Events = Annotated[int | None, typer.Option("--events", help="Number of crossings.")]
Seed = Annotated[int | None, typer.Option("--seed", help="Master seed of the dataset.")]
Onset = Annotated[
    int | None, typer.Option("--onset", help="First scoured event (1-based); omit for none.")
]
PierM = Annotated[
    float | None, typer.Option("--pier-m", help="Scoured pier, metres from the bridge start. \\[m]")
]
Severity = Annotated[
    float | None, typer.Option("--severity", help="Foundation stiffness loss, 0.3 = 30 %. \\[-]")
]
SampleRate = Annotated[
    float | None, typer.Option("--sample-rate-hz", help="Output sampling rate. \\[Hz]")
]
Spans = Annotated[int | None, typer.Option("--spans", help="Number of equal spans.")]
SpanLength = Annotated[float | None, typer.Option("--span-length-m", help="Span length. \\[m]")]
Noise = Annotated[float | None, typer.Option("--noise", help="Noise level E_p of Eq. 7. \\[-]")]
Approach = Annotated[
    float | None,
    typer.Option(
        "--approach-m", help="Recorded approach before the bridge; default: seeded. \\[m]"
    ),
]
Exit = Annotated[
    float | None,
    typer.Option("--exit-m", help="Recorded exit after the bridge; default: seeded. \\[m]"),
]
Baseline = Annotated[
    int | None, typer.Option("--baseline-events", help="Events declared healthy in the manifest.")
]
Jitter = Annotated[
    float | None,
    typer.Option("--jitter-s", help="Per-event trigger jitter of the recording start, ±. \\[s]"),
]
BridgeId = Annotated[str | None, typer.Option("--bridge-id", help="Bridge identifier.")]
Track = Annotated[
    bool | None,
    typer.Option("--track/--no-track", help="Model the track (default: with the carriage only)."),
]
Condense = Annotated[
    bool | None,
    typer.Option(
        "--condense-idle-track/--full-track",
        help="Track on the bridge follows the deck rigidly away from the train (faster).",
    ),
]
Preset = Annotated[
    str | None,
    typer.Option("--scenario", help="Preset: paper-blind-test (§5.2); options override it."),
]
Workers = Annotated[
    int | None, typer.Option("--workers", help="Worker processes (default: every core).")
]
Quiet = Annotated[
    bool, typer.Option("--quiet", help="No progress bar (on stderr) and no closing summary.")
]
Overwrite = Annotated[
    bool,
    typer.Option(
        "--overwrite",
        help="Replace the dataset and answer key in non-empty directories (refused otherwise).",
    ),
]

#: the command-line option of each scenario field, named in error messages
OPTION_OF_FIELD = {
    "model": "--model",
    "n_events": "--events",
    "seed": "--seed",
    "onset_sequence": "--onset",
    "scour_pier_m": "--pier-m",
    "severity": "--severity",
    "sample_rate_hz": "--sample-rate-hz",
    "spans_m": "--spans/--span-length-m",
    "noise_level": "--noise",
    "approach_m": "--approach-m",
    "exit_m": "--exit-m",
    "baseline_events": "--baseline-events",
    "trigger_jitter_s": "--jitter-s",
    "bridge_id": "--bridge-id",
    "with_track": "--track/--no-track",
    "condense_idle_track": "--condense-idle-track",
    "workers": "--workers",
    "n_modes": "--n-modes",
    "rate_events_per_s": "--rate",
    "pier_mass_kg": "--pier-mass-kg",
    "pier_stiffness_n_m": "--pier-stiffness-n-m",
    "foundation_stiffness_n_m": "--foundation-stiffness-n-m",
}


def _fail(exc: Exception | str) -> typer.Exit:
    if isinstance(exc, ScenarioError) and exc.field in OPTION_OF_FIELD:
        message = f"{exc.field} ({OPTION_OF_FIELD[exc.field]}){str(exc)[len(exc.field) :]}"
    else:
        message = str(exc)
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def build_scenario(
    *,
    preset: str | None = None,
    model: str | None = None,
    events: int | None = None,
    seed: int | None = None,
    onset: int | None = None,
    pier_m: float | None = None,
    severity: float | None = None,
    sample_rate_hz: float | None = None,
    spans: int | None = None,
    span_length_m: float | None = None,
    noise: float | None = None,
    approach_m: float | None = None,
    exit_m: float | None = None,
    baseline_events: int | None = None,
    jitter_s: float | None = None,
    bridge_id: str | None = None,
    track: bool | None = None,
    condense: bool | None = None,
) -> Any:
    """A :class:`~simulator.scenario.Scenario` from a preset plus explicit overrides."""
    from simulator.scenario import PRESETS, Scenario

    if preset is not None:
        if preset not in PRESETS:
            raise ScenarioError("scenario", f"unknown preset {preset!r}; choose {sorted(PRESETS)}")
        base = PRESETS[preset]()
    else:
        base = Scenario()
    changes: dict[str, Any] = {}
    pairs = {
        "model": model,
        "n_events": events,
        "seed": seed,
        "scour_pier_m": pier_m,
        "severity": severity,
        "sample_rate_hz": sample_rate_hz,
        "noise_level": noise,
        "approach_m": approach_m,
        "exit_m": exit_m,
        "baseline_events": baseline_events,
        "trigger_jitter_s": jitter_s,
        "bridge_id": bridge_id,
        "with_track": track,
        "condense_idle_track": condense,
    }
    changes.update({k: v for k, v in pairs.items() if v is not None})
    if onset is not None:
        changes["onset_sequence"] = onset
    if spans is not None or span_length_m is not None:
        n = spans if spans is not None else len(base.spans_m)
        length = span_length_m if span_length_m is not None else base.spans_m[0]
        changes["spans_m"] = equal_spans(n, length)
    sc = dataclasses.replace(base, **changes)
    if sc.onset_sequence is None and (pier_m is not None or severity is not None):
        raise ScenarioError(
            "onset_sequence",
            "--pier-m and --severity describe a scour, but no --onset says from which event: "
            "every crossing would be over the healthy bridge; give --onset K",
        )
    return sc


def equal_spans(n: int, length_m: float) -> tuple[float, ...]:
    """``n`` spans of ``length_m``; a count no bridge model can have is refused before the tuple
    is built (``--spans 10**30`` overflowed, 10**8 built an 800 MB tuple to refuse)."""
    from simulator.bridge import MAX_BRIDGE_ELEMENTS

    if int(n) > MAX_BRIDGE_ELEMENTS:
        raise ScenarioError(
            "spans_m",
            f"{n} spans: at most {MAX_BRIDGE_ELEMENTS} (a bridge model has at most "
            f"{MAX_BRIDGE_ELEMENTS} beam elements, at least one per span)",
        )
    return (float(length_m),) * int(n)


@app.command()
def modes(
    spans: Annotated[int, typer.Option("--spans", help="Number of equal spans.")] = 8,
    span_length_m: Annotated[float, typer.Option("--span-length-m", help="\\[m]")] = 20.0,
    n_modes: Annotated[int, typer.Option("--n-modes", min=1, help="How many modes.")] = 10,
    pier_mass_kg: Annotated[float, typer.Option("--pier-mass-kg", help="\\[kg]")] = 42e3,
    pier_stiffness_n_m: Annotated[
        float, typer.Option("--pier-stiffness-n-m", help="\\[N/m]")
    ] = 12.5e9,
    foundation_stiffness_n_m: Annotated[
        float, typer.Option("--foundation-stiffness-n-m", help="\\[N/m]")
    ] = 344e6,
    scour_pier_m: Annotated[
        float | None, typer.Option("--pier-m", help="Scoured pier position. \\[m]")
    ] = None,
    severity_given: Annotated[
        float | None, typer.Option("--severity", help="Stiffness loss. \\[-]")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Natural frequencies of the bare bridge (the §2 model, no track), in Hz."""
    from simulator.bridge import BridgeParams, natural_frequencies_hz

    if scour_pier_m is None and severity_given not in (None, 0):
        raise _fail(
            f"severity (--severity): {severity_given:g} needs --pier-m, the pier whose foundation "
            "loses stiffness (without it the frequencies are the healthy bridge's)"
        )
    if scour_pier_m is not None and severity_given is None:
        raise _fail(
            f"scour_pier_m (--pier-m): {scour_pier_m:g} m needs --severity, the share of the "
            "foundation stiffness lost (e.g. 0.3; without it the frequencies would be the "
            "healthy bridge's)"
        )
    severity = 0.0 if severity_given is None else severity_given
    try:
        params = BridgeParams(
            spans_m=equal_spans(spans, span_length_m),
            pier_mass_kg=pier_mass_kg,
            pier_stiffness_n_m=pier_stiffness_n_m,
            foundation_stiffness_n_m=foundation_stiffness_n_m,
        )
        freqs = natural_frequencies_hz(
            params, n_modes=n_modes, scour_pier_m=scour_pier_m, severity=severity
        )
    except ScenarioError as exc:
        raise _fail(exc) from exc
    if len(freqs) < n_modes:
        raise _fail(
            f"--n-modes {n_modes}: this bridge model has only {len(freqs)} modes "
            "(one per degree of freedom)"
        )
    if as_json:
        typer.echo(
            json.dumps(
                {
                    "spans_m": list(params.spans_m),
                    "scour_pier_m": scour_pier_m,
                    "severity": severity,
                    "frequencies_hz": [round(float(f), 4) for f in freqs],
                }
            )
        )
        return
    for i, f in enumerate(freqs, start=1):
        typer.echo(f"mode {i:2d}: {f:8.3f} Hz")


def _scenario_options(arguments: dict[str, Any]) -> dict[str, Any]:
    """The scenario options among a command's arguments (its ``locals()`` on entry)."""
    names = inspect.signature(build_scenario).parameters
    return {k: v for k, v in arguments.items() if k in names}


def _progress_bar(quiet: bool) -> Any:
    """A rich progress bar on stderr (stdout stays for results), or None with --quiet."""
    if quiet:
        return None
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=False,
    )


_OUT_OF_MEMORY = (
    "out of memory while simulating: give fewer --workers or a lower --sample-rate-hz "
    "(every integration step of a crossing is held in memory)"
)


class OutputDirError(Exception):
    """An output directory of ``simulate`` is unusable (missing parent, not empty, read-only)."""


def _within(path: Path, parent: Path) -> bool:
    return path == parent or parent in path.parents


def prepare_output_dirs(out_dir: Path, answer_dir: Path, *, overwrite: bool) -> list[Path]:
    """Check and create the dataset and answer directories before anything is simulated.

    Each must be a directory or not exist yet; an existing one must be empty unless
    ``overwrite`` (its dataset or answer key is then replaced); both must be writable. The
    dataset directory may not hold an answer key, nor the answer directory a dataset, even
    with ``overwrite`` (the directories swapped by mistake would each end up with both).

    Returns
    -------
    The directories created (to remove if the run fails).

    Raises
    ------
    OutputDirError
        Saying what to change; nothing was created or changed.
    """
    from simulator.dataset import misplaced_files

    out, ans = out_dir.resolve(), answer_dir.resolve()
    if _within(ans, out):
        raise OutputDirError("--answer-dir must not be the dataset directory or inside it")
    for label, path in (("OUT_DIR", out_dir), ("--answer-dir", answer_dir)):
        if path.exists() and not path.is_dir():
            raise OutputDirError(f"{label} {path} exists and is not a directory")
    mixed = misplaced_files(out_dir, answer_dir)
    if mixed is not None:
        which, why = mixed
        label, path = ("OUT_DIR", out_dir) if which == "out_dir" else ("--answer-dir", answer_dir)
        raise OutputDirError(f"{label} {path} {why} (refused even with --overwrite)")
    for label, path in (("OUT_DIR", out_dir), ("--answer-dir", answer_dir)):
        if path.is_dir() and not overwrite:
            entries = sorted(p.name for p in path.iterdir())
            if entries:
                shown = ", ".join(entries[:4]) + (", …" if len(entries) > 4 else "")
                raise OutputDirError(
                    f"{label} {path} is not empty ({shown}); pass --overwrite to replace the "
                    "dataset and answer key there, or choose a new directory"
                )
    created: list[Path] = []
    try:
        for label, path in (("OUT_DIR", out_dir), ("--answer-dir", answer_dir)):
            if not path.is_dir():
                missing = [p for p in (path, *path.parents) if not p.exists()]
                created.extend(reversed(missing))  # its parents too, the outermost first
                try:
                    path.mkdir(parents=True)
                except OSError as exc:
                    raise OutputDirError(
                        f"cannot create {label} {path}: {exc.strerror or exc}"
                    ) from None
            if not os.access(path, os.W_OK | os.X_OK):
                raise OutputDirError(f"{label} {path} is not writable")
    except OutputDirError:
        _remove_empty(created)  # leave nothing behind
        raise
    return created


def _remove_empty(directories: list[Path]) -> None:
    """Remove the directories a refused or failed run created (the deepest first; a directory
    something was written into stays)."""
    for path in reversed(directories):
        with contextlib.suppress(OSError):
            path.rmdir()


@app.command()
def simulate(
    out_dir: Annotated[
        Path,
        typer.Argument(
            help="Dataset directory (manifest + events).", metavar="OUT_DIR", parser=directory
        ),
    ],
    answer_dir: Annotated[
        Path, typer.Option("--answer-dir", help="Where answer.json goes.", parser=directory)
    ],
    preset: Preset = None,
    model: Model = None,
    events: Events = None,
    seed: Seed = None,
    onset: Onset = None,
    pier_m: PierM = None,
    severity: Severity = None,
    sample_rate_hz: SampleRate = None,
    spans: Spans = None,
    span_length_m: SpanLength = None,
    noise: Noise = None,
    approach_m: Approach = None,
    exit_m: Exit = None,
    baseline_events: Baseline = None,
    jitter_s: Jitter = None,
    bridge_id: BridgeId = None,
    track: Track = None,
    condense: Condense = None,
    workers: Workers = None,
    overwrite: Overwrite = False,
    quiet: Quiet = False,
) -> None:
    """Write a scour-events/1 dataset to OUT_DIR and its answer key to --answer-dir.

    Both directories must be new or empty unless --overwrite is given.
    """
    from simulator.dataset import check_setup, onset_beyond_note, write_dataset

    options = _scenario_options(locals())
    created: list[Path] = []
    try:
        sc = build_scenario(**options)
        check_setup(sc, workers=workers)
        created = prepare_output_dirs(out_dir, answer_dir, overwrite=overwrite)
        progress = _progress_bar(quiet)
        # SIGTERM (a service manager, `timeout`, `docker stop`) cleans up as Ctrl-C does: it
        # had left a .partial file and the new directories, and the same command was then
        # refused (OUT_DIR not empty)
        with _sigterm_as_terminated():
            if progress is None:
                write_dataset(sc, out_dir, answer_dir, workers=workers)
            else:
                with progress:
                    task = progress.add_task("simulating", total=sc.n_events)
                    write_dataset(
                        sc,
                        out_dir,
                        answer_dir,
                        workers=workers,
                        progress=lambda done, total: progress.update(task, completed=done),
                    )
    except BaseException as exc:
        _remove_empty(created)  # a failed run leaves no new, empty directory either
        if isinstance(exc, ScenarioError | OutputDirError):
            raise _fail(exc) from exc
        if isinstance(exc, WorkerDiedError):
            raise _fail(
                f"{exc}: no dataset written; run again, with fewer --workers if memory is short"
            ) from None
        if isinstance(exc, OSError):
            raise _fail(f"cannot write the dataset: {exc}") from exc
        if isinstance(exc, MemoryError):
            raise _fail(_OUT_OF_MEMORY) from None
        if isinstance(exc, KeyboardInterrupt | _TerminatedError):
            what, code = (
                ("terminated", 143) if isinstance(exc, _TerminatedError) else ("interrupted", 130)
            )
            typer.echo(
                f"{what}: no dataset written; {out_dir} and {answer_dir} hold what they "
                "held before",
                err=True,
            )
            raise typer.Exit(code=code) from None
        raise
    if not quiet:
        if sc.onset_sequence is not None and sc.severity > 0 and not sc.scour_in_dataset:
            typer.echo(f"note: {onset_beyond_note(sc)} (the answer key says so)", err=True)
        typer.echo(f"wrote {sc.n_events} events to {out_dir} (answer key in {answer_dir})")


class _TerminatedError(BaseException):
    """SIGTERM (``docker stop``, a service manager) while ``play`` runs."""


@contextmanager
def _sigterm_as_terminated() -> Iterator[None]:
    """Turn SIGTERM into :class:`_TerminatedError` in the main thread, so that ``play`` says how far
    it got (as on Ctrl-C) instead of dying without a word; the previous handler is restored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminated(signum: int, frame: object) -> None:
        raise _TerminatedError

    previous = signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _posted(report: Any, n_events: int | None) -> str:
    """``3 of 40 events posted (through b1-000003)``: how far ``play`` got."""
    of = "" if n_events is None else f" of {n_events}"
    through = f" (through {report.last_event_id})" if report.last_event_id else ""
    return f"{report.sent}{of} events posted{through}"


@app.command()
def play(
    url: Annotated[str, typer.Option("--url", help="Base URL of the monitoring service.")],
    token: Annotated[str, typer.Option("--token", help="Ingest token (Bearer).")],
    rate: Annotated[
        float | None, typer.Option("--rate", help="At most this many events per second. \\[1/s]")
    ] = None,
    admin_token: Annotated[
        str | None,
        typer.Option(
            "--admin-token",
            help="If given, register the bridge first (PUT) unless it is registered already: a "
            "registered bridge is kept as it is, and how it differs from the scenario is said "
            "on stderr.",
        ),
    ] = None,
    replace_registration: Annotated[
        bool,
        typer.Option(
            "--replace-registration",
            help="With --admin-token: overwrite a registered bridge's registration with the "
            "scenario's (engine settings back to their defaults); the service refuses that "
            "(409) once processing has started.",
        ),
    ] = False,
    preset: Preset = None,
    model: Model = None,
    events: Events = None,
    seed: Seed = None,
    onset: Onset = None,
    pier_m: PierM = None,
    severity: Severity = None,
    sample_rate_hz: SampleRate = None,
    spans: Spans = None,
    span_length_m: SpanLength = None,
    noise: Noise = None,
    approach_m: Approach = None,
    exit_m: Exit = None,
    baseline_events: Baseline = None,
    jitter_s: Jitter = None,
    bridge_id: BridgeId = None,
    track: Track = None,
    condense: Condense = None,
    workers: Workers = None,
    quiet: Quiet = False,
) -> None:
    """Simulate crossings and post each one to the service as it is recorded."""
    from simulator.dataset import onset_beyond_note
    from simulator.player import PlayReport
    from simulator.player import play as run_play

    options = _scenario_options(locals())
    for flag, value in (("--token", token), ("--admin-token", admin_token)):
        # an empty or blank token had been simulated for, then failed as "LocalProtocolError:
        # Illegal header value" on the first post
        if value is not None and (not value.strip() or value != value.strip()):
            raise _fail(
                f"{flag} is empty or has blanks around it: give the token "
                "`scourwatch token create` printed"
            )
    if replace_registration and not admin_token:
        raise _fail("--replace-registration needs --admin-token (registering needs an admin)")

    def warn(message: str) -> None:
        typer.echo(f"warning: {message}", err=True)

    report = PlayReport()  # filled as events go out: how far it got, if it stops early
    n_events: int | None = None
    try:
        with _sigterm_as_terminated():
            sc = build_scenario(**options)
            n_events = sc.n_events
            if not quiet and sc.onset_sequence is not None and sc.severity > 0:
                if not sc.scour_in_dataset:
                    typer.echo(f"note: {onset_beyond_note(sc)}", err=True)
            progress = _progress_bar(quiet)
            with progress if progress is not None else contextlib.nullcontext():
                on_event = None
                if progress is not None:
                    task = progress.add_task("posting", total=sc.n_events)
                    on_event = lambda event, status: progress.advance(task)  # noqa: E731
                run_play(
                    sc,
                    url=url,
                    token=token,
                    rate_events_per_s=rate,
                    workers=workers,
                    admin_token=admin_token,
                    replace_registration=replace_registration,
                    warn=warn,
                    on_event=on_event,
                    report=report,
                )
    except ScenarioError as exc:
        raise _fail(exc) from exc
    except MemoryError:
        raise _fail(f"{_OUT_OF_MEMORY} ({_posted(report, n_events)})") from None
    except WorkerDiedError as exc:
        raise _fail(
            f"{exc} ({_posted(report, n_events)}); the same command again resumes, with fewer "
            "--workers if memory is short"
        ) from None
    except DeliveryError as exc:
        if report.sent:
            raise _fail(f"{exc} ({_posted(report, n_events)})") from exc
        raise _fail(exc) from exc
    except (KeyboardInterrupt, _TerminatedError) as exc:
        what, code = (
            ("terminated", 143) if isinstance(exc, _TerminatedError) else ("interrupted", 130)
        )
        typer.echo(
            f"{what}: {_posted(report, n_events)}; the same command again resumes: the "
            "service answers the events it already has as duplicates",
            err=True,
        )
        raise typer.Exit(code=code) from None
    if not quiet:
        typer.echo(
            f"posted {report.sent} events ({report.created} new, {report.duplicates} duplicates, "
            f"{report.retries} retries)"
        )
