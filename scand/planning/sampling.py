"""Reading a configuration map at continuous table angles.

Rows of a map are the angles ``row_to_angle(i) = −π + i·res`` (eq. 7), periodic. Between two
rows a planner reads the map by linear interpolation; a continuous angle counts as reachable
only where both neighbouring rows are (so the free set is a union of closed intervals between
reachable rows); exactly at a row, that row alone decides. The exact answer at the chosen
angle comes from ``Maps.value_at``; this is the planners' fast, vectorised approximation for
looking ahead.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Row coordinates this close to an integer (in rows) are that row exactly.
ROW_SNAP = 1e-9


def fractional_row(theta: ArrayLike, n_angles: int) -> FloatArray:
    """Continuous row coordinate of angles ``theta`` (rad), in ``[0, n_angles)``."""
    x = np.mod((np.asarray(theta, dtype=float) + math.pi) * (n_angles / (2.0 * math.pi)), n_angles)
    # An angle computed as a row's angle lands on that row, not 1e-13 before it.
    snapped = np.round(x)
    x = np.where(np.abs(x - snapped) < ROW_SNAP, snapped, x)
    return np.where(x >= n_angles, x - n_angles, x)


def sample_columns(
    f: FloatArray, valid: BoolArray, theta: ArrayLike, cols: ArrayLike | None = None
) -> tuple[FloatArray, BoolArray]:
    """Interpolated ``f`` and reachability at angles ``theta`` in map columns.

    ``f``, ``valid``: ``(n_angles, m)`` map columns. ``theta`` (rad) has a last axis of length
    ``m`` matching the columns (``theta[..., j]`` is read in column j), unless ``cols`` (int
    array broadcasting with ``theta``) picks the column of each angle. Returns ``(f, ok)`` of
    ``theta``'s shape; ``f`` is 0 where not ok.
    """
    n_angles, m = f.shape
    th = np.asarray(theta, dtype=float)
    c = np.broadcast_to(np.arange(m) if cols is None else np.asarray(cols), th.shape)
    x = fractional_row(th, n_angles)
    i0 = np.floor(x).astype(np.intp)
    w = x - i0
    i0 %= n_angles
    i1 = (i0 + 1) % n_angles
    ok = valid[i0, c] & (valid[i1, c] | (w == 0.0))
    val = (1.0 - w) * f[i0, c] + w * f[i1, c]
    return np.where(ok, val, 0.0), ok


def nearest_valid_angle(valid_col: BoolArray, theta: float) -> float | None:
    """The reachable row angle (rad, unwrapped near ``theta``) closest to ``theta``.

    ``valid_col`` is one binary map column ``(n_angles,)``. Ties go to the positive side.
    Returns None when no row of the column is reachable.
    """
    n = valid_col.shape[0]
    rows = np.flatnonzero(valid_col)
    if rows.size == 0:
        return None
    res = 2.0 * math.pi / n
    row_angles = -math.pi + rows * res
    delta = (row_angles - theta + math.pi) % (2.0 * math.pi) - math.pi
    best = int(np.argmin(np.abs(delta) - 1e-12 * (delta > 0)))
    return theta + float(delta[best])
