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
IntArray = NDArray[np.intp]

#: Row coordinates this close to an integer (in rows) are that row exactly.
ROW_SNAP = 1e-9


#: Beyond this many rows from 0, :func:`_wrap_rows` leaves the reduction to ``np.mod``.
_EXACT_ROWS = 2.0**52


def _wrap_rows(y: FloatArray, n: float, bounds: tuple[float, float] | None = None) -> None:
    """``y := np.mod(y, n)`` in place, bit for bit (``n`` > 0), at a fraction of its cost.

    With ``q = ⌊fl(y/n)⌋`` (the true quotient's floor, or one more where the division rounds
    up to an integer) ``y − q·n`` is exact and is ``np.mod``'s answer, or that answer − n
    (then adding n rounds like ``np.mod`` does). Where every ``y`` has the same q, q is one
    scalar. Non-finite or huge values go to ``np.mod`` itself. ``bounds``: ``(lo, hi)`` with
    ``lo ≤ y ≤ hi`` everywhere, when the caller knows them (else ``y``'s own min and max)."""
    if y.size == 0:
        return
    lo, hi = (float(y.min()), float(y.max())) if bounds is None else bounds
    if not (math.isfinite(lo) and math.isfinite(hi)) or max(-lo, hi) >= _EXACT_ROWS:
        np.mod(y, n, out=y)
        return
    q = math.floor(lo / n)
    if q == math.floor(hi / n):
        if q:
            y -= q * n
        if lo - q * n < 0.0:
            np.add(y, n, out=y, where=y < 0.0)
        return
    t = y / n
    np.floor(t, out=t)
    t *= n
    y -= t
    np.add(y, n, out=y, where=y < 0.0)


def split_rows(theta: ArrayLike, n_angles: int, within: tuple[float, float] | None = None
               ) -> tuple[IntArray, FloatArray]:
    """The row below each angle and the weight of the row above it: ``(i0, w)``, i0 in
    ``[0, n_angles)`` (int), w in ``[0, 1)``, of ``theta``'s shape (``theta`` in rad).

    Exactly the reading of :func:`sample_columns`: ``x = fractional_row(theta)``, ``i0 = ⌊x⌋``,
    ``w = x − i0`` — 0 where the angle is on a row (within :data:`ROW_SNAP` rows of it).
    ``within``: ``(lo, hi)`` (rad) with ``lo ≤ theta ≤ hi``, where the caller knows such
    bounds (it saves two passes; the result is the same)."""
    th = np.asarray(theta, dtype=float)
    y = np.add(th.reshape(-1) if th.ndim == 0 else th, math.pi)
    scale = n_angles / (2.0 * math.pi)
    y *= scale
    bounds = None
    if within is not None:  # the same operations on the bounds bound the results (monotone)
        bounds = ((within[0] + math.pi) * scale, (within[1] + math.pi) * scale)
    _wrap_rows(y, float(n_angles), bounds)
    i0f = np.floor(y)
    w = np.subtract(y, i0f, out=y)  # exact: the fractional part
    i0 = i0f.astype(np.intp)
    if w.size and (float(w.min()) < ROW_SNAP or 1.0 - float(w.max()) < ROW_SNAP):
        up = np.subtract(1.0, w) < ROW_SNAP  # 1 − w is exact where w ≥ ½
        snap = w < ROW_SNAP
        snap |= up
        i0 += up
        np.subtract(i0, n_angles, out=i0, where=i0 >= n_angles)
        w[snap] = 0.0
    if th.ndim == 0:
        return i0.reshape(()), w.reshape(())
    return i0, w


def fractional_row(theta: ArrayLike, n_angles: int) -> FloatArray:
    """Continuous row coordinate of angles ``theta`` (rad), in ``[0, n_angles)``.

    ``(θ + π)·n/(2π)`` modulo n; an angle within :data:`ROW_SNAP` rows of a row is that row
    exactly (an angle computed as a row's angle lands on that row, not 1e-13 before it)."""
    i0, w = split_rows(theta, n_angles)
    return i0 + w  # exact: w is the fractional part of the row coordinate


def row_coordinate(theta: float, n_angles: int) -> float:
    """:func:`fractional_row` of one angle (rad) in plain Python floats (same bits, no numpy
    call: for a per-step scalar check)."""
    x = ((theta + math.pi) * (n_angles / (2.0 * math.pi))) % n_angles
    r = round(x)
    if abs(x - r) < ROW_SNAP:
        x = float(r)
    return x - n_angles if x >= n_angles else x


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
    i0, w = split_rows(th, n_angles)
    i1 = i0 + 1
    i1[i1 == n_angles] = 0
    ok = valid[i0, c] & (valid[i1, c] | (w == 0.0))
    val = (1.0 - w) * f[i0, c] + w * f[i1, c]
    return np.where(ok, val, 0.0), ok


class PackedColumns:
    """Map columns ``base … end − 1`` laid out to be read at continuous angles cheaply: a
    sliding window that a planner fills as its lookahead moves along the path.

    Each column is one contiguous row of ``n_angles + 1`` values (the last repeats row 0, so
    the row above the last is row 0 without a modulo), so a read is a flat ``take`` instead of
    a two-dimensional fancy index. Its reachability is a code per row: 0 unreachable, 1
    reachable, 2 reachable and so is the next row (an angle strictly between rows i and i+1
    is reachable where the code of i is 2, one on row i where it is ≥ 1). Also kept: each
    column's largest f. A map column never changes once computed, so columns are packed once.
    """

    def __init__(self, n_angles: int, capacity: int = 256) -> None:
        if n_angles < 2 or capacity < 1:
            raise ValueError(f"PackedColumns: need n_angles ≥ 2 and capacity ≥ 1, got "
                             f"{n_angles}, {capacity}")
        self.n_angles = n_angles
        self.base = 0  # first column held
        self.end = 0  # one past the last column held
        self._slot0 = 0  # buffer row of column `base`
        self._alloc(capacity, 0)

    def _alloc(self, capacity: int, keep: int) -> None:
        """(Re)allocate for ``capacity`` columns, keeping the ``keep`` held ones (moved to
        the front)."""
        width = self.n_angles + 1
        f = np.empty((capacity, width))
        code = np.zeros((capacity, width), dtype=np.int8)
        top = np.empty(capacity)
        if keep:
            rows = slice(self._slot0, self._slot0 + keep)
            f[:keep], code[:keep], top[:keep] = self._f[rows], self._code[rows], self._top[rows]
        self._f, self._code, self._top = f, code, top
        self._f_flat, self._code_flat = f.reshape(-1), code.reshape(-1)
        self._slot0 = 0

    @property
    def capacity(self) -> int:
        """Columns the buffer holds before it grows."""
        return int(self._f.shape[0])

    def clear(self, base: int = 0) -> None:
        """Hold no column; the next :meth:`append` starts at column ``base``."""
        self.base = self.end = int(base)
        self._slot0 = 0

    def release_before(self, j: int) -> None:
        """Forget the columns before ``j`` (their rows are reused)."""
        j = min(int(j), self.end)
        if j > self.base:
            self._slot0 += j - self.base
            self.base = j

    def append(self, f_cols: FloatArray, valid_cols: BoolArray) -> None:
        """Add map columns ``end … end + m − 1``: ``f_cols``, ``valid_cols`` ``(n_angles, m)``."""
        n, m = f_cols.shape
        if n != self.n_angles or valid_cols.shape != f_cols.shape:
            raise ValueError(f"PackedColumns: expected ({self.n_angles}, m) columns, got "
                             f"{f_cols.shape} and {valid_cols.shape}")
        if m == 0:
            return
        keep = self.end - self.base
        if self._slot0 + keep + m > self.capacity:
            if keep + m > self.capacity:
                self._alloc(max(2 * self.capacity, keep + m), keep)
            else:  # move the held columns to the front
                rows = slice(self._slot0, self._slot0 + keep)
                for a in (self._f, self._code, self._top):
                    a[:keep] = a[rows].copy()
                self._slot0 = 0
        rows = slice(self._slot0 + keep, self._slot0 + keep + m)
        f = self._f[rows]
        f[:, :n] = f_cols.T
        f[:, n] = f_cols[0]
        v = valid_cols.T
        code = self._code[rows]
        code[:, :n] = v
        code[:, :n - 1] += v[:, :-1] & v[:, 1:]
        code[:, n - 1] += v[:, n - 1] & v[:, 0]
        code[:, n] = code[:, 0]
        self._top[rows] = f_cols.max(axis=0)
        self.end += m

    def _slot(self, j0: int, j1: int) -> int:
        if not self.base <= j0 <= j1 <= self.end:
            raise IndexError(f"PackedColumns: columns [{j0}, {j1}) outside the held "
                             f"[{self.base}, {self.end})")
        return self._slot0 + j0 - self.base

    def top(self, j0: int, j1: int) -> FloatArray:
        """The largest f of each of columns ``j0 … j1 − 1`` (a read-only view)."""
        s = self._slot(j0, j1)
        out = self._top[s:s + j1 - j0]
        out.flags.writeable = False
        return out

    def code(self, j: int) -> NDArray[np.int8]:
        """The reachability codes of column ``j``, ``(n_angles + 1,)`` (see the class; the
        last one repeats row 0's), a read-only view."""
        s = self._slot(j, j + 1)
        out = self._code[s]
        out.flags.writeable = False
        return out

    def sample(self, theta: FloatArray, j0: int, within: tuple[float, float] | None = None
               ) -> tuple[FloatArray, BoolArray]:
        """Interpolated f and reachability at angles ``theta`` (rad, ``(..., m)``; the last
        axis is read in columns ``j0 … j0 + m − 1``), as :func:`sample_columns` reads them;
        ``within``: bounds of ``theta`` where known (see :func:`split_rows`).

        Returns ``(f, ok)`` of ``theta``'s shape. Where ok, f is :func:`sample_columns`'s, bit
        for bit; where not ok it is left interpolated (not set to 0)."""
        val, code, w = self.read(theta, j0, within)
        return val, code > (w > 0.0)

    def read(self, theta: FloatArray, j0: int, within: tuple[float, float] | None = None
             ) -> tuple[FloatArray, NDArray[np.int8], FloatArray]:
        """:meth:`sample`'s parts: ``(f, code, w)``, the code of the row below each angle and
        the weight of the row above (reachable: ``code > (w > 0)``; all are where the codes are
        all 2)."""
        m = theta.shape[-1]
        width = self.n_angles + 1
        s = self._slot(j0, j0 + m)
        i0, w = split_rows(theta, self.n_angles, within)
        i0 += np.arange(s * width, (s + m) * width, width)
        f0 = self._f_flat.take(i0, mode="clip")
        code = self._code_flat.take(i0, mode="clip")
        i0 += 1
        f1 = self._f_flat.take(i0, mode="clip")
        val = np.subtract(1.0, w)
        val *= f0
        f1 *= w
        val += f1
        return val, code, w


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
