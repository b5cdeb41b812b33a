"""Checks of the commands' output paths, made before any work is done.

A command that writes a file (``analyze --plot``, ``report OUT``) checks first that the file's
directory exists and is writable, so that a typo costs a message, not a whole analysis and a
traceback.
"""

from __future__ import annotations

import os
from pathlib import Path


def output_file_problem(path: Path) -> str | None:
    """What prevents writing the file ``path``, or ``None`` when nothing seems to.

    The directory is not created: a missing one is more often a typo than a wish.
    """
    if path.is_dir():
        return f"{path} is a directory; give a file name"
    parent = path.parent
    if not parent.exists():
        return f"the directory {parent} does not exist (create it first)"
    if not parent.is_dir():
        return f"{parent} is not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"the directory {parent} is not writable"
    if path.exists() and not os.access(path, os.W_OK):
        return f"{path} exists and is not writable"
    return None


def creatable_file_problem(path: Path) -> str | None:
    """What prevents creating (or opening for writing) the file ``path``, its missing
    directories included, or ``None`` when nothing seems to.

    For the commands that do create directories (``db upgrade`` and an upgrading ``serve`` make
    the SQLite file's): a directory on the way that is a file, or the nearest existing one not
    writable, is named before anything is created.
    """
    try:
        if path.is_dir():
            return f"{path} is a directory; give a file name"
        ancestor = path.parent
        while not ancestor.exists() and not ancestor.is_symlink() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if not ancestor.is_dir():
            return f"{ancestor} is not a directory"
        if not os.access(ancestor, os.W_OK | os.X_OK):
            return f"the directory {ancestor} is not writable"
        if path.exists() and not os.access(path, os.W_OK):
            return f"{path} exists and is not writable"
    except OSError as exc:  # e.g. a directory on the way that may not be searched
        return f"cannot use {path}: {exc.strerror or exc}"
    return None
