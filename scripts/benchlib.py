"""What every ``scripts/bench_*.py`` prints beside its figures: the machine's load average.

Wall-clock figures and their ratios mean little when other processes share the cores;
``print_load()`` prints the 1, 5 and 15 minute load averages and the core count now and,
when the script exits, again.
"""

from __future__ import annotations

import atexit
import os


def load_text() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} / {five:.2f} / {fifteen:.2f} (1 / 5 / 15 min) on {os.cpu_count()} cores"


def print_load(name: str) -> None:
    """Print the load average now and at exit, prefixed with ``name``."""
    print(f"{name}: at start, {load_text()}", flush=True)
    atexit.register(lambda: print(f"{name}: at end, {load_text()}", flush=True))
