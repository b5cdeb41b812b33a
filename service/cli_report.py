"""``scourwatch report DATASET_DIR|--url URL --bridge B OUT.pdf|OUT.html``: a static report."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, NoReturn

import typer


def report(
    args: Annotated[
        list[str],
        typer.Argument(
            help="DATASET_DIR OUT (offline analysis of a dataset) or, with --url, just OUT; "
            "OUT ends in .pdf or .html.",
            metavar="[DATASET_DIR] OUT",
            show_default=False,
        ),
    ],
    url: Annotated[
        str | None, typer.Option("--url", help="Read a running service instead of a dataset.")
    ] = None,
    bridge: Annotated[
        str | None, typer.Option("--bridge", help="Bridge id (required with --url).")
    ] = None,
    token: Annotated[
        str | None,
        typer.Option(
            "--token",
            help="Bearer token (read role) for --url; default $SCOURWATCH_TOKEN.",
            show_default=False,
        ),
    ] = None,
    batch_sizes: Annotated[
        str | None,
        typer.Option(
            "--batch-sizes", help="Dataset mode: moving-batch sizes, e.g. 20,50,100,200 \\[events]."
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON object describing the report.")
    ] = False,
) -> None:
    """Write a report with the dashboard's figures (Figs. 13, 14, 15 and 9 of the paper)."""
    from service.cli_paths import output_file_problem
    from service.dataset import DatasetError, DatasetReadError
    from service.detection.errors import DetectionInputError
    from service.report import (
        ReportError,
        report_data_from_api,
        report_data_from_dataset,
        write_report,
    )

    def fail(message: str) -> NoReturn:
        typer.echo(f"error: {message}", err=True)
        raise typer.Exit(2)

    if url is None:
        if len(args) != 2:
            fail("give DATASET_DIR and OUT.pdf|OUT.html, or --url URL --bridge B OUT")
        dataset, out = Path(args[0]), Path(args[1])
        if not (dataset / "manifest.json").is_file():
            fail(f"{dataset} is not a dataset directory (no manifest.json)")
    else:
        if len(args) != 1:
            fail("with --url give only OUT.pdf|OUT.html (the data come from the service)")
        if not bridge:
            fail("--bridge is required with --url")
        if batch_sizes is not None:
            fail(
                "--batch-sizes is for a dataset only: with --url the figures are the bridge's "
                "own batch sizes"
            )
        from service.cli_server import ReplayError, check_service_url

        try:
            check_service_url(url)
        except ReplayError as exc:
            fail(str(exc))
        out = Path(args[0])
    if out.suffix.lower() not in (".pdf", ".html", ".htm"):
        fail(f"OUT must end in .pdf or .html, not {out.name!r}")
    problem = output_file_problem(out)
    if problem is not None:
        fail(f"cannot write {out}: {problem}")
    sizes: tuple[int, ...] | None = None
    if batch_sizes is not None:
        try:
            sizes = tuple(int(s) for s in batch_sizes.split(",") if s.strip())
        except ValueError:
            fail(f"--batch-sizes must be integers separated by commas, not {batch_sizes!r}")
        if not sizes or min(sizes) < 1:
            fail("--batch-sizes needs at least one size >= 1")
        repeated = sorted({b for b in sizes if sizes.count(b) > 1})
        if repeated:
            fail(
                f"--batch-sizes must be distinct, not {batch_sizes!r} "
                f"({', '.join(map(str, repeated))} repeated)"
            )
    try:
        if url is not None:
            assert bridge is not None
            data = report_data_from_api(
                url, bridge, token=token or os.environ.get("SCOURWATCH_TOKEN")
            )
        else:
            from service.dataset import read_manifest
            from service.progress import progress_bar

            manifest = read_manifest(dataset)
            first = str(manifest.get("description", "")).split(" ", 1)[0]
            total = int(first) if first.isascii() and first.isdigit() else None  # not '²'
            with progress_bar("analysing events", quiet=quiet, total=total, transient=True) as bar:
                data = report_data_from_dataset(dataset, batch_sizes=sizes, progress=bar.advance)
    except ReportError as exc:
        fail(str(exc))
    except DatasetReadError as exc:  # "cannot read FILE: reason"
        fail(str(exc))
    except DatasetError as exc:
        fail(f"bad dataset: {exc}")
    except DetectionInputError as exc:
        if exc.field == "batch_sizes":  # a setting, not an event
            fail(f"--batch-sizes: {exc}")
        fail(f"unusable event (field '{exc.field}'): {exc}")
    except OSError as exc:  # reading, not writing: nothing is written yet
        where = exc.filename if exc.filename is not None else (url or dataset)
        fail(f"cannot read {where}: {exc.strerror or exc}")
    if not quiet:
        typer.echo("drawing the figures…", err=True)
    try:
        fmt = write_report(data, out)
    except ReportError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"cannot write {out}: {exc.strerror or exc}")
    first_alarm = data.first_alarm()
    if json_out:
        typer.echo(
            json.dumps(
                {
                    "out": str(out),
                    "format": fmt,
                    "bridge_id": data.bridge_id,
                    "events_processed": data.events_processed,
                    "verdict": data.verdict(),
                    "first_alarm": first_alarm,
                    "alarms": len(data.alarms),
                    "figures": {
                        "si": True,
                        "location": True,
                        "baseline": data.baseline is not None,
                        "delta": data.delta is not None,
                    },
                }
            )
        )
    elif not quiet:
        typer.echo(f"{out}: {fmt.upper()} report of {data.bridge_id}. {data.verdict()}")


def register(app: typer.Typer) -> None:
    """Add the ``report`` command to a Typer app."""
    app.command("report")(report)
