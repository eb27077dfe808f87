"""Benchmark child processes: a function of this package run in a fresh interpreter.

A benchmark puts load generators (publishers, a scan-path generator) in a child process so
that they do not share the measured process's interpreter lock and CPU. The child imports
this very package (its source tree first on ``PYTHONPATH``, whether or not it is installed)
and talks over its stdin and stdout pipes.
"""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

__all__ = ["start_child"]


async def start_child(module: str, function: str) -> asyncio.subprocess.Process:
    """Start ``python -c "from <module> import <function>; <function>()"`` with stdin and
    stdout piped (stderr inherited), this package importable in it."""
    import scand

    env = dict(os.environ)
    root = str(Path(scand.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return await asyncio.create_subprocess_exec(
        sys.executable, "-c", f"from {module} import {function}; {function}()",
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, env=env)
