"""The code base stays `ruff` clean (the rule set is in pyproject.toml)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean() -> None:
    ruff = shutil.which("ruff")
    cmd = [ruff] if ruff else [sys.executable, "-m", "ruff"]
    try:
        result = subprocess.run([*cmd, "check", "--quiet", "."], cwd=ROOT, capture_output=True,
                                text=True, timeout=120, check=False)
    except FileNotFoundError:  # pragma: no cover - ruff is in the test extra
        pytest.fail("ruff is not installed: install the project's test extra")
    assert result.returncode == 0, result.stdout + result.stderr
