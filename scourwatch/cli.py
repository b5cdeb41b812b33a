"""The ``scourwatch`` console script: one program, the commands of both sides.

Each side owns a ``typer.Typer`` named ``app`` in its ``cli`` module (``simulator.cli`` and
``service.cli``); this module copies their commands onto one top-level app, so ``scourwatch
--help`` lists exactly the sub-commands that exist.
"""

from __future__ import annotations

import importlib
import os

# One BLAS thread per process unless the user chose otherwise, set before either side imports
# numpy (uvicorn's worker processes inherit it). The engine's linear algebra (the control-limit
# calibration solves some 2000 systems of 151 unknowns) is too small for a second OpenBLAS
# thread to pay, and on a busy host the spinning threads starve the rest: measured on a 2-core
# host at a load of about 10, the event
# completing a baseline took 111.6 s with the default threads against 22.6 s with one, while
# the longest wait for the GIL fell from 4.97 s to 0.13 s (so a `serve --workers 2` worker no
# longer misses uvicorn's health check and gets killed). The results are the same bytes.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _var in BLAS_THREAD_VARIABLES:
    os.environ.setdefault(_var, "1")

import typer  # noqa: E402  (after the BLAS settings, as numpy may come with it)

_SIDES = ("simulator.cli", "service.cli")


def build_app() -> typer.Typer:
    """Build the top-level app from the commands each side has registered."""
    app = typer.Typer(
        name="scourwatch",
        help="Drive-by scour monitoring of railway bridges (simulator and monitoring service).",
        no_args_is_help=True,
        add_completion=False,
    )
    for module_name in _SIDES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue
            raise
        side: typer.Typer = module.app
        app.registered_commands.extend(side.registered_commands)
        app.registered_groups.extend(side.registered_groups)

    from scourwatch import demo

    demo.register(app)

    @app.callback()
    def _root() -> None:
        """Drive-by scour monitoring of railway bridges."""

    return app


def main() -> None:
    """Entry point of the console script."""
    build_app()()


if __name__ == "__main__":  # pragma: no cover
    main()
