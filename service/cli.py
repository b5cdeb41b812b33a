"""The service side's commands (``analyze``, ``serve``, ``replay``, ``token``, ``db``).

Each command module exposes ``register(app)``; this module only collects them, so a command
exists exactly when its module does.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(add_completion=False)

for _module_name in ("service.cli_analyze", "service.cli_server", "service.cli_report"):
    try:
        _module = importlib.import_module(_module_name)
    except ModuleNotFoundError as _exc:
        if _exc.name != _module_name:
            raise
    else:
        _module.register(app)
