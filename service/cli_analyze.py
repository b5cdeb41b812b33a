"""``scourwatch analyze DATASET_DIR``: the whole detection pipeline offline."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from service.cli_paths import output_file_problem
from service.dataset import DatasetError, DatasetReadError, read_manifest
from service.detection.errors import DetectionInputError
from service.progress import progress_bar
from service.scoring import AnswerError

#: what ``--plot`` can write (matplotlib picks the format by the suffix)
PLOT_SUFFIXES = (".png", ".svg", ".pdf")


def _summary(result: dict[str, Any]) -> str:
    method = result.get("bridge_ends_method", "estimated")
    estimator = (result.get("provenance") or {}).get("bridge_ends_estimator")
    if method == "estimated" and estimator:
        method = f"estimated: {estimator}"
    interval = result.get("bridge_start_interval_m")
    if interval:
        method += f"; start's 90 % interval {interval[0]:.2f} to {interval[1]:.2f} m"
    lines = [
        f"events: {result['events']}",
        f"bridge: {result['bridge_start_m']:.2f} m to {result['bridge_end_m']:.2f} m "
        f"from the recording start ({method})"
        if result["bridge_start_m"] is not None
        else "bridge: start given, baseline incomplete"
        if method == "given"
        else "bridge: not estimated (baseline incomplete)",
        f"indicator driving the alarms: {result['indicator']}",
    ]
    if not result["series"]:
        lines.append("S.I.: none yet (no moving batch is complete after the baseline)")
    if not result["alarms"]:
        lines.append("alarms: none")
    for a in result["alarms"]:
        pier = (
            f", nearest pier {a['nearest_pier_m']:.1f} m" if a["nearest_pier_m"] is not None else ""
        )
        cleared = f", cleared at {a['cleared_at_sequence']}" if a["cleared_at_sequence"] else ""
        lines.append(
            f"alarm: batch {a['batch_size']} {a['chart']} raised at event {a['raised_at_sequence']}"
            f" (S.I. {a['si']:.3g} > {a['limit']:.3g}), "
            f"location {a['location_m']:.1f} m{pier}{cleared}"
        )
    if "score" in result:
        lines.append("score: " + json.dumps(result["score"]))
    return "\n".join(lines)


def analyze(
    dataset_dir: Annotated[Path, typer.Argument(help="A scour-events/1 dataset directory.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    answer_dir: Annotated[
        Path | None,
        typer.Option("--answer-dir", help="Answer directory (answer.json) to score against."),
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option("--plot", help="Write a PNG of the S.I. series (.svg and .pdf work too)."),
    ] = None,
    quiet: Annotated[
        bool, typer.Option("--quiet", help="No progress bar (it goes to stderr otherwise).")
    ] = False,
    indicator: Annotated[
        str | None,
        typer.Option("--indicator", help="Indicator driving the alarms: improved or paper."),
    ] = None,
) -> None:
    """Run the scour detection pipeline over a dataset directory (bridge ends, S.I., alarms)."""
    from service.analysis import (
        analyze_dataset,
        config_from_manifest,
        geometry_from_manifest,
        plot_analysis,
        read_answer,
    )
    from service.detection.errors import BaselineError
    from service.detection.pipeline import validate_config, validate_resources

    if plot is not None:
        # before the analysis, which may take minutes
        problem = output_file_problem(plot)
        if problem is None and plot.suffix.lower() not in PLOT_SUFFIXES:
            problem = f"the file must end in {', '.join(PLOT_SUFFIXES)}"
        if problem is not None:
            typer.echo(f"error: --plot {plot}: {problem}", err=True)
            raise typer.Exit(2)
    try:
        manifest = read_manifest(dataset_dir)
        overrides: dict[str, Any] = {}
        if indicator is not None:
            if indicator not in ("improved", "paper"):
                typer.echo("error: --indicator must be 'improved' or 'paper'", err=True)
                raise typer.Exit(2)
            overrides["indicator"] = indicator
        config = config_from_manifest(manifest, **overrides)
        try:  # the manifest's settings, named as such before any event is read
            validate_config(config)
            validate_resources(geometry_from_manifest(manifest), config)
        except DetectionInputError as exc:
            geometry_fields = ("length_m", "spans_m", "pier_positions_m")
            where = f"bridge.{exc.field}" if exc.field in geometry_fields else exc.field
            typer.echo(
                f"error: bad dataset: {dataset_dir / 'manifest.json'}, field '{where}': {exc}",
                err=True,
            )
            raise typer.Exit(2) from exc
        if answer_dir is not None and not (answer_dir / "answer.json").is_file():
            typer.echo(f"error: {answer_dir / 'answer.json'}: answer file is missing", err=True)
            raise typer.Exit(2)
        if answer_dir is not None:
            # a bad answer key, or another bridge's, is named before the analysis
            read_answer(answer_dir, manifest=manifest)
        with progress_bar("events", quiet=quiet, transient=True) as bar:
            result = analyze_dataset(
                dataset_dir, answer_dir=answer_dir, config=config, progress=bar.advance
            )
    except DatasetReadError as exc:  # "cannot read FILE: reason"
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    except DatasetError as exc:
        typer.echo(f"error: bad dataset: {exc}", err=True)
        raise typer.Exit(2) from exc
    except AnswerError as exc:
        typer.echo(f"error: bad answer key: {exc}", err=True)
        raise typer.Exit(2) from exc
    except DetectionInputError as exc:
        if exc.field == "bridge_start_m":
            # the manifest's known bridge start, refused when the baseline is complete
            typer.echo(
                f"error: bad dataset: {dataset_dir / 'manifest.json'}, "
                f"field 'bridge.bridge_start_m': {exc}",
                err=True,
            )
        elif isinstance(exc, BaselineError):
            typer.echo(f"error: {exc} (field '{exc.field}')", err=True)
        else:
            typer.echo(f"error: unusable event (field '{exc.field}'): {exc}", err=True)
        raise typer.Exit(2) from exc
    if plot is not None:
        onset = None
        if answer_dir is not None:
            onset = read_answer(answer_dir).get("onset_sequence")
        try:
            plot_analysis(result, plot, onset_sequence=onset)
        except OSError as exc:
            typer.echo(f"error: --plot {plot}: cannot write it ({exc.strerror or exc})", err=True)
            raise typer.Exit(2) from exc
    if json_out:
        typer.echo(json.dumps(result))
    else:
        typer.echo(_summary(result))


def register(app: typer.Typer) -> None:
    """Add the ``analyze`` command to a Typer app."""
    app.command("analyze")(analyze)
