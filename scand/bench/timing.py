"""Small timing helpers shared by the benchmarks (medians over repeats, one pinned core)."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any


def pin_to_one_core(cpu: int | None = None) -> int | None:
    """Pin this process to one CPU (the given one, else the first allowed); returns it.

    Returns None where the platform has no affinity call.
    """
    if not hasattr(os, "sched_setaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    chosen = allowed[0] if cpu is None else cpu
    os.sched_setaffinity(0, {chosen})
    return chosen


def median_time(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> float:
    """Median wall time (s) of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def per_call_times(fn: Callable[[], Any], calls: int, warmup: int = 100) -> list[float]:
    """Wall time (s) of each of ``calls`` calls of ``fn()`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = []
    clock = time.perf_counter
    for _ in range(calls):
        t0 = clock()
        fn()
        out.append(clock() - t0)
    return out


def machine_line() -> str:
    """One line naming the interpreter and CPU count, for the benchmark header."""
    return (
        f"python {platform.python_version()}, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, numpy {__import__('numpy').__version__}"
    )


def write_json(path: str | None, figures: dict[str, Any]) -> None:
    """Write ``figures`` as indented JSON to ``path`` when a path is given."""
    if path:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(figures, f, indent=2)
            f.write("\n")
