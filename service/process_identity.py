"""Who holds a processing lease, and whether that process is gone.

A processing lease (``bridge_processing.lease_owner``) expires after ``lease_s``; until then
other workers leave the bridge alone. A worker that was killed (``kill -9``, OOM, a container
restart) cannot give its lease back, so without more its bridges would wait for the expiry.
The owner string therefore names the process that holds the lease —
``HOST|PID|START|TOKEN``, ``START`` being the process's start time in clock ticks since boot
(``/proc/PID/stat``, field 22) — and a worker **on the same host** may take a lease at once
when that process no longer exists, or when its PID now belongs to a process that started at
another time (the PID was reused, e.g. PID 1 of a restarted container). A holder on another
host, or one that cannot be checked, is waited for until its lease expires.

The lease is an optimisation, not the guarantee (``service/processing.py``): taking it from a
process that is in fact alive (two hosts sharing a hostname) costs duplicated work that the
processing commit's check discards, never a wrong result.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

_SEP = "|"
_HOST_CHARS = 40


def _host() -> str:
    return socket.gethostname().replace(_SEP, "_")[:_HOST_CHARS]


def process_start_ticks(pid: int) -> str | None:
    """Start time of process ``pid`` in clock ticks since boot, or ``None`` when there is no
    such process or the platform has no ``/proc``."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # the command name (field 2) is in parentheses and may hold spaces and parentheses
    fields = stat[stat.rindex(")") + 2 :].split()
    return fields[19]  # field 22 of the whole line


def lease_owner(token: str) -> str:
    """The lease owner string of this process: ``HOST|PID|START|TOKEN`` (at most 80 chars)."""
    pid = os.getpid()
    start = process_start_ticks(pid) or "-"
    return _SEP.join((_host(), str(pid), start, token[:16]))


def _pid_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def owner_is_gone(owner: str | None) -> bool:
    """Whether the process named by a lease owner string certainly no longer runs.

    ``False`` whenever that cannot be known: another host, an owner written by an older
    release (no host or PID in it), a process that still runs."""
    if not owner:
        return False
    parts = owner.split(_SEP)
    if len(parts) != 4 or parts[0] != _host() or not parts[1].isdigit():
        return False
    pid, start = int(parts[1]), parts[2]
    if pid == os.getpid():
        # this very process (another worker in it) or an earlier one with the same PID
        return start != "-" and start != process_start_ticks(pid)
    now = process_start_ticks(pid) if start != "-" else None
    if now is not None:
        return now != start
    return not _pid_exists(pid)
