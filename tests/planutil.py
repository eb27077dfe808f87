"""Hand-made maps and plan checks shared by the planner tests.

A plain module, not a test file: pytest's default ("prepend") import mode puts ``tests/`` on
``sys.path``, so the test files import it as ``from planutil import ...``. Maps that only
look alike stay in their files (the ``gap_map`` of the local-maxima and the ray-shooting tests
are two different maps; test_planning.py's ``band_map`` takes a step count first).
"""

from __future__ import annotations

import numpy as np
import pytest

from scand.cell import Cell
from scand.planning.gridmaps import GridMaps
from scand.planning.runner import Plan

ROWS_DEG = -180.0 + np.arange(360.0)  # the rows of a 1° map


# --------------------------------------------------------------------------- hand-made maps


def angle_gap(a: np.ndarray, b: np.ndarray | float) -> np.ndarray:
    """|a − b| on the circle (deg)."""
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


def band_map(centre_deg: np.ndarray, half_width_deg: float = 20.0, n_angles: int = 360
             ) -> np.ndarray:
    """f of a map whose free band (f > 0, peaked at its centre) follows ``centre_deg[k]``,
    one column per entry of ``centre_deg``."""
    angles = -180.0 + np.arange(n_angles) * (360.0 / n_angles)
    d = (angles[:, None] - np.asarray(centre_deg, dtype=float)[None, :] + 180.0) % 360.0 - 180.0
    return np.clip(1.0 - (d / half_width_deg) ** 2, 0.0, 1.0)


def wrap_map(n: int = 260, start_deg: float = 150.0, speed_deg: float = 0.8) -> GridMaps:
    """A free band ±70° around a ridge moving ``speed_deg`` per step from ``start_deg``
    (Fig. 12): the table follows it across ±180°."""
    centre = start_deg + speed_deg * np.arange(n)
    d = angle_gap(ROWS_DEG[:, None], centre[None, :])
    f = np.where(d < 70.0, np.maximum(0.5 + 0.5 * np.cos(np.pi * d / 70.0), 1e-3), 0.0)
    return GridMaps(f)


def jump_map(n: int = 120, period: int = 40) -> GridMaps:
    """A free band of ±10° that jumps by 180° every ``period`` steps: no free path exists."""
    centre = np.where((np.arange(n) // period) % 2 == 0, 0.0, 180.0)
    d = angle_gap(ROWS_DEG[:, None], centre[None, :])
    return GridMaps(np.where(d <= 10.0, 1.0 - 0.05 * d, 0.0))


# --------------------------------------------------------------------------- plan checks


def check_plan(cell: Cell, plan: Plan, maps: GridMaps) -> None:
    """Dynamics (eqs. 34–35 to 1e-9 on non-delayed steps), limits, and every step reachable
    wherever its column has a reachable angle; delayed steps carry α = 0 before them."""
    theta, omega, alpha = plan.array("theta"), plan.array("omega"), plan.array("alpha")
    delay = plan.array("delay")
    dt = cell.dt
    assert np.all(np.abs(alpha) <= cell.alpha_max * (1 + 1e-9))
    assert np.all(np.abs(omega) <= cell.omega_max * (1 + 1e-9))
    for k in range(len(theta) - 1):
        if delay[k + 1] > 0.0:
            assert alpha[k] == 0.0
            continue
        assert omega[k + 1] == pytest.approx(omega[k] + alpha[k] * dt, abs=1e-9)
        assert theta[k + 1] == pytest.approx(
            theta[k] + omega[k] * dt + 0.5 * alpha[k] * dt * dt, abs=1e-9)
    for k, step in enumerate(plan.steps):
        if maps.valid_columns(k, k + 1).any():
            assert step.reachable, f"step {k}"
            assert maps.value_at(step.theta, k).valid, f"step {k}"
