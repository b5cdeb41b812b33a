"""Progress bars of the long commands, always on stderr (stdout stays for results and
``--json``), and silent with ``--quiet``."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


class Bar:
    """A progress bar that may be off; ``update``/``advance`` are then no-ops."""

    def __init__(self, progress: Any = None, task: Any = None) -> None:
        self._progress = progress
        self._task = task

    def update(self, completed: int, total: int | None = None) -> None:
        """Set the count done (and the total when known)."""
        if self._progress is not None:
            self._progress.update(self._task, completed=completed, total=total)

    def advance(self, n: int = 1) -> None:
        """Add ``n`` to the count done."""
        if self._progress is not None:
            self._progress.advance(self._task, n)


@contextmanager
def progress_bar(
    description: str, *, quiet: bool, total: int | None = None, transient: bool = False
) -> Iterator[Bar]:
    """A rich progress bar on stderr (bar, done/total, elapsed, remaining), or none if quiet.

    Parameters
    ----------
    description : str
        What is being counted (``"replaying"``, ``"events"``).
    quiet : bool
        No bar at all: nothing is written.
    total : int, optional
        The count when known in advance; ``Bar.update`` may set it later.
    transient : bool
        Remove the bar from the terminal when done.
    """
    if quiet:
        yield Bar()
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=transient,
    ) as progress:
        yield Bar(progress, progress.add_task(description, total=total))
