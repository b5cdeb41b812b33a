"""Run every ``benchmarks/bench_*.py`` module and write BENCHMARKS.md.

Each module exposes ``run() -> str``: a Markdown section (starting with a ``## `` heading) with
median figures and, always, a baseline measured in the same run, because this machine is noisy
and ratios are what count.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import os
import pkgutil
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _mem_gib() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return int(line.split()[1]) / 1024**2
    except OSError:
        pass
    return float("nan")


def machine_section(argv: list[str]) -> str:
    """The header: machine, software and the command that produced the file."""
    return "\n".join(
        [
            "# Benchmarks",
            "",
            f"- Written: {dt.datetime.now(dt.UTC).strftime('%Y-%m-%dT%H:%M:%SZ')}",
            "- Command: `make bench` (`python -m benchmarks.run " + " ".join(argv) + "`)",
            f"- Machine: {_cpu_model()}, {os.cpu_count()} logical cores, {_mem_gib():.1f} GiB",
            f"- Software: Python {platform.python_version()}, NumPy {np.__version__}, "
            f"SciPy {scipy.__version__}, {platform.system()} {platform.release()}",
            "- Figures are medians over repeated runs; each section measures its own baseline "
            "in the same run, so read the ratios.",
            "",
        ]
    )


def discover(only: list[str] | None) -> list[str]:
    here = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    if only:
        names = [n for n in names if any(o in n for o in only)]
    return names


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--output", type=Path, default=Path("BENCHMARKS.md"))
    parser.add_argument("--only", nargs="*", help="run only modules whose name contains these")
    args = parser.parse_args(argv)
    sections = [machine_section(argv)]
    for name in discover(args.only):
        module = importlib.import_module(f"benchmarks.{name}")
        start = time.perf_counter()
        print(f"bench: {name} ...", flush=True)
        sections.append(module.run().rstrip() + "\n")
        print(f"bench: {name} done in {time.perf_counter() - start:.1f} s", flush=True)
    args.output.write_text("\n".join(sections))
    print(f"bench: wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
