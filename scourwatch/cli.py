"""The ``scourwatch`` console script: one program, the commands of both sides.

Each side owns a ``typer.Typer`` named ``app`` in its ``cli`` module (``simulator.cli`` and
``service.cli``); this module copies their commands onto one top-level app, so ``scourwatch
--help`` lists exactly the sub-commands that exist.
"""

from __future__ import annotations

import importlib

import typer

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
