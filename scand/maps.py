"""Configuration maps (paper sections 3.3–3.6, eqs. 7–11 and 33) and their shared cache.

A map has one row per table angle and one column per toolpath location (time step). Rows
cover ``[-π, π)`` in ``n_angles`` equal steps (eq. 7, 0-based): row i is the angle
``-π + i·2π/n``. The table turns without limit, so the map is periodic in the rows.

The value of cell (i, j) is eq. 33 extended by section 3.6::

    f(θ_i, T_L[j]) = f_joints(q) · obstacle(q, θ_i) · singularity(q)      if in range
                   = 0                                                      otherwise

with ``q = IK6(T_R(θ_i)·T_L[j]·T_T⁻¹)`` in the cell's arm configuration, "in range" eq. 32
(a solution exists inside the joint limits). The binary map M_B (eq. 8, ``valid``) is "in
range and touching no obstacle": section 3.6 makes contact as forbidden as an unreachable
cell, so M_B is where ``f > 0``. ``f_joints`` is eqs. 9–10
(:func:`value_joints`), ``obstacle`` the clearance factor (:mod:`scand.obstacles`, over the
body capsules of :mod:`scand.body` and every obstacle, the table disc included), and
``singularity`` the factor of :mod:`scand.singularity`. The grayscale map M_G (eq. 11) is f.

:class:`MapCache` is what the planners share: it holds the growing path and computes columns
lazily, each cell once.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scand.body import capsule_lengths, workpiece_fixed_points
from scand.cell import Cell
from scand.kinematics import flange_targets, ik, ik_table
from scand.obstacles import Bodies
from scand.singularity import elbow_phi

__all__ = [
    "ColumnBlock",
    "MapCache",
    "MapValues",
    "PointValue",
    "ReleasedColumnError",
    "angle_to_row",
    "evaluate",
    "grid_angles",
    "row_to_angle",
    "value_joints",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- eq. 7


def _check_n(n_angles: int) -> int:
    n = int(n_angles)
    if n != n_angles or n < 1:
        raise ValueError(f"n_angles must be a positive integer, got {n_angles!r}")
    return n


def angle_to_row(theta_rad: ArrayLike, n_angles: int) -> IntArray | int:
    """Eq. 7's c2d: the row of the grid angle nearest to ``theta_rad`` (any angle, any number
    of turns), ``round((θ + π)·n/2π) mod n``; halves round up. Scalar in, int out."""
    n = _check_n(n_angles)
    th = np.asarray(theta_rad, dtype=float)
    if not np.all(np.isfinite(th)):
        raise ValueError("angle_to_row: angles must be finite")
    turns = (th + math.pi) / TWO_PI
    rows = np.floor((turns - np.floor(turns)) * n + 0.5).astype(np.intp) % n
    return int(rows) if rows.ndim == 0 else rows


def row_to_angle(i: ArrayLike, n_angles: int) -> FloatArray | float:
    """Eq. 7's d2c: the angle (rad, in ``[-π, π)``) of row ``i`` (taken mod n)."""
    n = _check_n(n_angles)
    idx = np.asarray(i)
    if not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"row_to_angle: rows must be integers, got dtype {idx.dtype}")
    out = -math.pi + (idx % n) * (TWO_PI / n)
    return float(out) if out.ndim == 0 else out


def grid_angles(n_angles: int) -> FloatArray:
    """The angles (rad) of all rows, ``(n_angles,)``."""
    return np.asarray(row_to_angle(np.arange(_check_n(n_angles)), n_angles), dtype=float)


# --------------------------------------------------------------------------- eqs. 9–10


def value_joints(q: ArrayLike, limits: ArrayLike, exponents: ArrayLike) -> FloatArray:
    """Eqs. 9–10: ``Π_i sin(π(q_i - lo_i)/(hi_i - lo_i))^p_i``, 0 where a joint is outside.

    ``q`` rad ``(..., 6)``, ``limits`` rad ``(6, 2)`` (``[lo, hi]``), ``exponents`` ``(6,)``.
    """
    q_ = np.asarray(q, dtype=float)
    lim = np.asarray(limits, dtype=float)
    p = np.asarray(exponents, dtype=float)
    if q_.ndim == 0 or q_.shape[-1] != 6:
        raise ValueError(f"q must have shape (..., 6) (rad), got {q_.shape}")
    if lim.shape != (6, 2):
        raise ValueError(f"limits must have shape (6, 2) (rad), got {lim.shape}")
    if p.shape != (6,):
        raise ValueError(f"exponents must have shape (6,), got {p.shape}")
    lo, hi = lim[:, 0], lim[:, 1]
    scale = math.pi / (hi - lo)
    flat = q_.reshape(-1, 6)
    qt = np.ascontiguousarray(flat.T)
    out = _joint_terms(qt, scale[:, None], (lo * scale)[:, None], p[:, None])
    inside = np.all((flat >= lo) & (flat <= hi), axis=1)
    return np.where(inside, out, 0.0).reshape(q_.shape[:-1])


def _joint_terms(qt: FloatArray, scale: FloatArray, shift: FloatArray,
                 p: FloatArray) -> FloatArray:
    """Eqs. 9–10 for joints ``qt`` ``(6, K)`` inside their limits: ``Π sin(q·s - lo·s)^p``
    with ``s = π/(hi - lo)`` (one formula for the maps and :func:`value_joints`, so that both
    give the same bits)."""
    sj = qt * scale
    sj -= shift
    np.sin(sj, out=sj)
    np.maximum(sj, 0.0, out=sj)
    np.power(sj, p, out=sj)
    return np.prod(sj, axis=0)


class MapValues(NamedTuple):
    """Values of a grid (or of pairs) of table angles × locations.

    ``f``: eq. 33 with the factors; ``f_joints``: eqs. 9–10; ``obstacle``, ``singularity``:
    the factors; ``valid``: the binary map M_B — the arm reaches the location inside its
    joint limits (eq. 8 / 32) *and* touches no obstacle (section 3.6: contact is forbidden,
    like an unreachable cell); ``q``: joint coordinates (rad, ``(..., 6)``); ``in_range``:
    eq. 32 alone. Where not in range every value and q are 0; where in range but in contact
    ``f = 0`` and ``valid`` is false, the other values are kept. So ``f > 0`` exactly where
    valid (except on a joint limit itself, where ``f_joints = 0``).
    """

    f: FloatArray
    f_joints: FloatArray
    obstacle: FloatArray
    singularity: FloatArray
    valid: BoolArray
    q: FloatArray
    in_range: BoolArray


class PointValue(NamedTuple):
    """The value at one continuous table angle: ``f``, ``f_joints``, ``q`` (rad, (6,)) and
    ``valid`` (in range and no contact); see :class:`MapValues`."""

    f: float
    f_joints: float
    q: FloatArray
    valid: bool


def _flange_targets_checked(M: ArrayLike) -> FloatArray:
    M_ = np.asarray(M, dtype=float)
    if M_.ndim != 3 or M_.shape[1:] != (4, 4):
        raise ValueError(f"flange targets M must have shape (n, 4, 4), got {M_.shape}")
    return M_


_Caps = tuple[tuple[int, ...], tuple[int, ...], FloatArray, FloatArray]


class _Kernel(NamedTuple):
    """Constants of one cell for :func:`_factors`, computed once."""

    base: _Caps  # every capsule, against base-frame obstacles (points 0..6)
    moving: _Caps  # capsules that move relative to W, against W obstacles (points 0..4)
    fixed: _Caps  # W-fixed capsules (points 4..6 renumbered 0..2), once per location
    jscale: FloatArray  # (6, 1): π / (hi - lo)
    jshift: FloatArray  # (6, 1): lo·π / (hi - lo)
    p_all: FloatArray  # (6, 1): the exponents
    amat: FloatArray  # (8, 6): sin of these rows of q gives s1, s2, s23, s5, sβ, c1, c2, c23
    aoff: FloatArray  # (8, 1)
    lin: FloatArray  # (9, 8): reach r, height z of points 1..3 and the singularity's x
    lin0: FloatArray  # (9, 1)


@lru_cache(maxsize=8)
def _kernel(cell: Cell) -> _Kernel:
    arm = cell.arm
    caps = cell.clearance.capsules
    lengths = capsule_lengths(arm, cell.clearance.probe_length_mm, caps)
    every = list(range(len(caps)))
    fixed = [i for i in every if caps.a[i] >= 4 and caps.b[i] >= 4]
    moving = [i for i in every if i not in fixed]

    def pick(ids: list[int], shift: int = 0) -> _Caps:
        return (tuple(caps.a[i] - shift for i in ids), tuple(caps.b[i] - shift for i in ids),
                caps.radius[ids], lengths[ids])

    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    scale = math.pi / (hi - lo)
    p = cell.exponents
    off = arm.offsets
    # DH angles θ1, θ2, θ2+θ3, θ5, θ3-φ and (+π/2: their cosines) θ1, θ2, θ2+θ3.
    amat = np.zeros((8, 6))
    for row, cols in enumerate(((0,), (1,), (1, 2), (4,), (2,), (0,), (1,), (1, 2))):
        amat[row, list(cols)] = 1.0
    half_pi = 0.5 * math.pi
    aoff = np.array([off[0], off[1], off[1] + off[2], off[4], off[2] - elbow_phi(arm),
                     off[0] + half_pi, off[1] + half_pi, off[1] + off[2] + half_pi])
    # Rows of sin(amat·q + aoff): 0 s1, 1 s2, 2 s23, 3 s5, 4 sβ, 5 c1, 6 c2, 7 c23.
    a1, d1, a2, a3, d4 = arm.a[0], arm.d[0], arm.a[1], arm.a[2], arm.d[3]
    sp = cell.singularity
    lin = np.zeros((9, 8))
    lin0 = np.zeros(9)
    lin0[0:3] = a1  # reach along x1 of the shoulder, elbow, frame 3
    lin[1, 6] = lin[2, 6] = a2
    lin[2, 7] = a3
    lin0[3:6] = d1  # their heights
    lin[4, 1] = lin[5, 1] = -a2
    lin[5, 2] = -a3
    lin[6, 3] = 1.0 / sp.sin_wrist  # singularity x (before |.|): wrist, elbow, shoulder
    lin[7, 4] = 1.0 / sp.sin_elbow
    lin[8, 6], lin[8, 7], lin[8, 2] = a2 / sp.shoulder_mm, a3 / sp.shoulder_mm, d4 / sp.shoulder_mm
    lin0[8] = a1 / sp.shoulder_mm
    return _Kernel(
        pick(every), pick(moving), pick(fixed, 4),
        scale[:, None], (lo * scale)[:, None],
        p[:, None],
        amat, aoff[:, None], lin, lin0[:, None],
    )


def _location_terms(cell: Cell, M: FloatArray, fold: bool) -> tuple[FloatArray, FloatArray | None]:
    """Per location: the W-fixed points (wrist, flange, probe end) as ``(3 coords, 3 points,
    n)`` in W (mm), and (unless ``fold``: then the cells test them themselves, cheaper for
    pairs, where each location has one cell) the smallest clearance of the W-fixed capsules
    from the W-frame obstacles (``(n,)``, mm; ``band_mm`` when none is nearer). Grids never
    fold, so that a cell's value does not depend on how the columns were batched."""
    cl = cell.clearance
    wfix = np.ascontiguousarray(
        np.transpose(workpiece_fixed_points(cell.arm, M, cl.probe_length_mm), (2, 1, 0)))
    if fold:
        return wfix, None
    a, b, r, L = _kernel(cell).fixed
    if not a or "workpiece" not in cell.scene.frames or M.shape[0] == 0:
        return wfix, np.full(M.shape[0], cl.band_mm)
    wclear = cell.scene.min_clearance({"workpiece": Bodies(wfix, a, b, r, L)}, cl.band_mm)
    return wfix, wclear


def _factors(
    cell: Cell, theta: FloatArray, q: FloatArray, wfix: FloatArray, wclear: FloatArray | None
) -> FloatArray:
    """Rows f_joints, obstacle, singularity ``(3, K)`` of K in-range cells: table angle
    ``theta`` (K,), joints ``q`` (K, 6), W-fixed points ``wfix`` (3, 3, K or 1) (W, mm) and
    their clearance from the W obstacles (K or 1; ``None``: test the W-fixed capsules here,
    per cell)."""
    kn = _kernel(cell)
    K = theta.shape[0]
    qt = np.ascontiguousarray(q.T)  # (6, K)
    f_joints = _joint_terms(qt, kn.jscale, kn.jshift, kn.p_all)  # q inside the limits
    T = kn.amat @ qt
    T += kn.aoff
    np.sin(T, out=T)
    L = kn.lin @ T
    L += kn.lin0
    # Singularity (module scand.singularity): x = |sin θ5|/sin(wrist), |sin β|/sin(elbow),
    # ρ/shoulder_mm; term = floor + (1 - floor)·smoothstep(x); the product of the three.
    x = np.abs(L[6:9])
    np.minimum(x, 1.0, out=x)
    tm = (3.0 - 2.0 * x) * x
    tm *= x
    floor = cell.singularity.floor
    tm *= 1.0 - floor
    tm += floor
    sing = np.prod(tm, axis=0)
    # Body points.
    cl = cell.clearance
    scene = cell.scene
    ct, st = np.cos(theta), np.sin(theta)
    ox, _, oz = cell.table.offset
    bodies: dict[str, Bodies] = {}
    PB = np.empty((3, 7, K))
    PB[:, 0] = 0.0
    np.multiply(L[0:3], T[5], out=PB[0, 1:4])  # reach · c1
    np.multiply(L[0:3], T[0], out=PB[1, 1:4])  # reach · s1
    PB[2, 1:4] = L[3:6]
    if "base" in scene.frames:
        _turn_into(PB, wfix, ct, st, ox, oz)
        bodies["base"] = Bodies(PB, *kn.base)
    if "workpiece" in scene.frames and scene.groups_in_base:
        # W obstacles all on the table axis: test them in B (Scene.axial).
        if "base" not in scene.frames:
            _turn_into(PB, wfix, ct, st, ox, oz)
        if wclear is not None:  # the W-fixed capsules were tested once per location
            bodies["workpiece@base"] = Bodies(PB[:, :5], *kn.moving)
        else:
            bodies["workpiece@base"] = Bodies(PB, *kn.base)
    elif "workpiece" in scene.frames:
        PW = np.empty((3, 5 if wclear is not None else 7, K))
        dx = PB[0, :4] - ox
        dy = PB[1, :4]
        np.multiply(dx, ct, out=PW[0, :4])
        PW[0, :4] += dy * st
        np.multiply(dy, ct, out=PW[1, :4])
        PW[1, :4] -= dx * st
        np.subtract(PB[2, :4], oz, out=PW[2, :4])
        if wclear is not None:
            PW[:, 4] = wfix[:, 0]
            bodies["workpiece"] = Bodies(PW, *kn.moving)
        else:
            PW[:, 4:] = wfix
            bodies["workpiece"] = Bodies(PW, *kn.base)
    clear = scene.min_clearance(bodies, cl.band_mm)
    if wclear is not None:
        np.minimum(clear, wclear, out=clear)
    res = np.empty((3, K))
    res[0], res[2] = f_joints, sing
    # Obstacle factor (scand.obstacles.clearance_factor): smoothstep(clear / band).
    t = np.multiply(clear, 1.0 / cl.band_mm, out=clear)
    np.maximum(t, 0.0, out=t)
    np.minimum(t, 1.0, out=t)
    np.multiply(3.0 - 2.0 * t, t, out=res[1])
    res[1] *= t
    return res


def _turn_into(PB: FloatArray, wfix: FloatArray, ct: FloatArray, st: FloatArray, ox: float,
               oz: float) -> None:
    """Points 4..6 of ``PB`` (B) from the W-fixed points ``wfix`` (W) at the cells' angles."""
    wx, wy = wfix[0], wfix[1]
    np.multiply(wx, ct, out=PB[0, 4:])
    PB[0, 4:] -= wy * st
    PB[0, 4:] += ox
    np.multiply(wx, st, out=PB[1, 4:])
    PB[1, 4:] += wy * ct
    np.add(wfix[2], oz, out=PB[2, 4:])


#: Valid cells are evaluated in chunks of this many so that the temporaries stay in cache.
FACTOR_CHUNK = 8192


def _fill(cell: Cell, theta: FloatArray, q: FloatArray, valid: BoolArray,
          wfix: FloatArray, wclear: FloatArray | None, n: int | None) -> MapValues:
    """Factors of every valid cell of flat arrays ``q`` ``(S, 6)`` (0 where not valid) and
    ``valid`` ``(S,)`` with per-location terms: cell s is angle ``theta[s // n]`` and location
    ``s % n`` of a grid, or (``n`` None) angle ``theta[s]`` and location s."""
    size = valid.shape[0]
    idx = np.flatnonzero(valid)
    out = np.zeros((4, size))  # f, f_joints, obstacle, singularity
    for start in range(0, idx.size, FACTOR_CHUNK):
        ids = idx[start:start + FACTOR_CHUNK]
        if n == 1:  # one location: its terms broadcast
            part = _factors(cell, theta[ids], q[ids], wfix, wclear)
        else:
            rows, cols = (ids, ids) if n is None else np.divmod(ids, n)
            part = _factors(cell, theta[rows], q[ids], wfix[:, :, cols],
                            None if wclear is None else wclear[cols])
        out[1:, ids] = part
    np.multiply(out[1], out[2], out=out[0])
    out[0] *= out[3]
    return MapValues(out[0], out[1], out[2], out[3], valid & (out[2] > 0.0), q, valid)


def evaluate(cell: Cell, theta: ArrayLike, M: ArrayLike) -> MapValues:
    """Values of the grid ``theta`` (rad, ``(m,)``) × flange targets ``M`` (``(n, 4, 4)``,
    :func:`~scand.kinematics.flange_targets` of the locations): every field ``(m, n)``, q
    ``(m, n, 6)``. One batched IK pass (:func:`~scand.kinematics.ik_table`); the factors are
    computed only where in range."""
    th = np.asarray(theta, dtype=float)
    if th.ndim != 1:
        raise ValueError(f"theta must be a 1-D array of table angles (rad), got {th.shape}")
    if not np.all(np.isfinite(th)):
        raise ValueError("theta must be finite")
    M_ = _flange_targets_checked(M)
    m, n = th.shape[0], M_.shape[0]
    v = _grid(cell, th, M_)
    return MapValues(*(a.reshape(m, n) for a in v[:5]), v.q.reshape(m, n, 6),
                     v.in_range.reshape(m, n))


def _grid(cell: Cell, theta: FloatArray, M: FloatArray) -> MapValues:
    """:func:`evaluate` without its checks, every field flat (``m·n`` cells, row-major)."""
    q, valid = ik_table(cell.arm, cell.table, theta, M, cell.configuration)
    wfix, wclear = _location_terms(cell, M, fold=False)  # batch-independent bits
    S = theta.shape[0] * M.shape[0]
    return _fill(cell, theta, q.reshape(S, 6), valid.reshape(S), wfix, wclear, M.shape[0])


def evaluate_pairs(cell: Cell, theta: ArrayLike, M: ArrayLike) -> MapValues:
    """Values at pairs: table angle ``theta[k]`` (rad, ``(K,)``, any real angle) with flange
    target ``M[k]`` (``(K, 4, 4)``); every field ``(K,)``, q ``(K, 6)``. Exact IK at each
    continuous angle (no grid)."""
    th = np.asarray(theta, dtype=float)
    M_ = _flange_targets_checked(M)
    if th.ndim != 1 or th.shape[0] != M_.shape[0]:
        raise ValueError(
            f"theta must be 1-D with one angle per flange target: got {th.shape} and {M_.shape}"
        )
    if not np.all(np.isfinite(th)):
        raise ValueError("theta must be finite")
    q, valid = ik(cell.arm, cell.table.transform(th) @ M_, cell.configuration)
    wfix, wclear = _location_terms(cell, M_, fold=True)
    return _fill(cell, th, np.ascontiguousarray(q), valid, wfix, wclear, None)


# --------------------------------------------------------------------------- the cache


_MEMO_SIZE = 16  # value_at answers remembered per map


class ColumnBlock(NamedTuple):
    """Computed columns ``j0 ..`` of a map (copies): f ``(n_angles, k)``, valid (bool) and,
    when the map stores them, q ``(n_angles, k, 6)`` float32 rad."""

    j0: int
    f: FloatArray
    valid: BoolArray
    q: NDArray[np.float32] | None


class ReleasedColumnError(IndexError):
    """A column (location) that :meth:`MapCache.release_before` has dropped was asked for."""


class MapCache:
    """Lazily computed configuration map of a growing path, shared by the planners.

    ``T_L`` (``(n, 4, 4)``, W, mm) are the first locations; :meth:`extend` appends more.
    Columns are absolute location indices (``seq``) and never renumbered. A column is
    computed the first time any method needs it, together with every other missing column of
    that request (one batched pass); no cell is computed twice. ``cells_computed`` counts the
    grid cells computed so far (``n_angles`` per column; the continuous-angle queries
    :meth:`value_at` and :meth:`values_at` are not grid cells and do not count).

    Storage per column: f (float64), valid (bool) and, when ``store_q`` (default), the grid's
    joint values as float32 (24 B per cell: 8.6 kB a column at 1°; float32 rounds joint
    angles to within 5e-7 rad). :meth:`release_before` drops the columns a running daemon no
    longer needs, so memory stays bounded in a long session. Arrays returned are read-only
    views that stay valid (computed values never change).
    """

    def __init__(self, cell: Cell, T_L: ArrayLike | None = None, *, store_q: bool = True) -> None:
        self.cell = cell
        self.n_angles = cell.n_angles
        self.angles = grid_angles(self.n_angles)
        self.angles.setflags(write=False)
        self.store_q = store_q
        self.cells_computed = 0
        self._base = 0  # absolute index of slot 0
        self._first = 0  # first retained column
        self._n = 0  # number of locations so far
        self._alloc(64)
        self._memo: dict[tuple[float, int], PointValue] = {}  # value_at's last answers
        if T_L is not None:
            self.extend(T_L)

    # ------------------------------------------------------------------ storage

    def _alloc(self, capacity: int) -> None:
        """New buffers of ``capacity`` column slots holding the retained columns (never in
        place, so views handed out before keep their data), slot 0 at the first retained
        column.

        Poses and the ``done`` flags are sized for every location; the values (f, valid, q:
        rows (angles) × column slots) only up to the last computed column (they grow in
        :meth:`_grow_values` as columns are computed): a path known far ahead costs its poses,
        not its grid, and no buffer of hundreds of MB is ever touched row by row."""
        live = slice(self._first - self._base, self._n - self._base)
        old = getattr(self, "_M", None)
        M = np.empty((capacity, 4, 4))
        T_L = np.empty((capacity, 4, 4))
        done = np.zeros(capacity, dtype=bool)  # only `done` needs zeros
        c = 0  # value slots to carry over: up to the last computed retained column
        if old is not None:
            k = live.stop - live.start
            M[:k], T_L[:k], done[:k] = self._M[live], self._T_L[live], self._done[live]
            computed = np.flatnonzero(done[:k])
            c = int(computed[-1]) + 1 if computed.size else 0
        self._new_values(max(64, c), carry=(live.start, c) if old is not None else None)
        self._M, self._T_L, self._done = M, T_L, done
        self._base = self._first

    def _new_values(self, capacity: int, carry: tuple[int, int] | None) -> None:
        """Value buffers of ``capacity`` slots; ``carry = (from_slot, count)`` copies
        ``count`` old slots from ``from_slot`` on to slot 0."""
        m = self.n_angles
        f = np.empty((m, capacity))
        valid = np.empty((m, capacity), dtype=bool)
        q = np.empty((m, capacity, 6), dtype=np.float32) if self.store_q else None
        if carry is not None and carry[1] > 0:
            src = slice(carry[0], carry[0] + carry[1])
            f[:, :carry[1]], valid[:, :carry[1]] = self._f[:, src], self._valid[:, src]
            if q is not None:
                q[:, :carry[1]] = self._q[:, src]
        self._f, self._valid, self._q = f, valid, q

    def _grow_values(self, stop: int) -> None:
        """Make the value buffers cover slots ``[0, stop)`` (doubling; never in place)."""
        vcap = self._f.shape[1]
        if stop <= vcap:
            return
        computed = np.flatnonzero(self._done[:vcap])
        c = int(computed[-1]) + 1 if computed.size else 0
        self._new_values(max(stop, 2 * vcap), carry=(0, c))

    def __len__(self) -> int:
        """Locations appended so far (:attr:`n_locations`)."""
        return self._n

    @property
    def n_locations(self) -> int:
        """Locations appended so far (the map's width, released columns included)."""
        return self._n

    @property
    def first_retained(self) -> int:
        """The first column not released."""
        return self._first

    def extend(self, T_L_new: ArrayLike) -> None:
        """Append locations ``(4, 4)`` or ``(k, 4, 4)`` (W, mm) to the path."""
        T = np.asarray(T_L_new, dtype=float)
        if T.shape == (4, 4):
            T = T[None]
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"locations must have shape (4, 4) or (k, 4, 4), got {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("locations must be finite (NaN or infinity found)")
        k = T.shape[0]
        live = self._n - self._first
        cap = self._M.shape[0]
        if self._n - self._base + k > cap:
            self._alloc(max(64, 2 * (live + k)) if live + k > cap // 2 else cap)
        s = self._n - self._base
        self._T_L[s:s + k] = T
        self._M[s:s + k] = flange_targets(self.cell.arm, T)
        self._n += k

    def reserve(self, n: int) -> None:
        """Make room for ``n`` locations in all (released ones included) at once: a big batch
        is coming, one allocation instead of a copy at every doubling."""
        need = n - self._base
        if need > self._M.shape[0]:
            self._alloc(need)

    def release_before(self, j: int) -> None:
        """Drop every column before ``j`` (clipped to the path's length); asking for one of
        them later raises :class:`ReleasedColumnError`."""
        j = min(int(j), self._n)
        if j <= self._first:
            return
        self._first = j
        cap = self._M.shape[0]
        released = self._first - self._base
        # compact once half of either buffer is released: the poses (sized for every known
        # location) or the values (sized to the computed columns: a path known far ahead
        # would otherwise keep every released column's values)
        if released > cap // 2 or released > max(64, self._f.shape[1] // 2):
            self._alloc(cap)

    def _slots(self, j0: int, j1: int) -> slice:
        if not (isinstance(j0, int | np.integer) and isinstance(j1, int | np.integer)):
            raise TypeError(f"column indices must be integers, got {j0!r}, {j1!r}")
        if not 0 <= j0 <= j1 <= self._n:
            raise IndexError(f"columns [{j0}, {j1}) outside the path's [0, {self._n})")
        if j0 < self._first and j1 > j0:
            raise ReleasedColumnError(
                f"column {j0} was released (columns before {self._first} are no longer kept)"
            )
        return slice(int(j0) - self._base, int(j1) - self._base)

    def _ensure(self, s: slice) -> None:
        """Compute the columns of slots ``s`` not computed yet, in one batched pass."""
        missing = np.flatnonzero(~self._done[s]) + s.start
        if missing.size == 0:
            return
        self._grow_values(int(missing[-1]) + 1)
        values = _grid(self.cell, self.angles, self._M[missing])
        shape = (self.n_angles, missing.size)
        where: slice | IntArray = missing
        if missing.size == missing[-1] - missing[0] + 1:  # contiguous: plain slices
            where = slice(int(missing[0]), int(missing[-1]) + 1)
        self._f[:, where] = values.f.reshape(shape)
        self._valid[:, where] = values.valid.reshape(shape)
        if self._q is not None:
            self._q[:, where] = values.q.reshape((*shape, 6))
        self._done[where] = True
        self.cells_computed += values.f.size

    # ------------------------------------------------------------------ computing ahead

    def first_missing(self, j0: int, j1: int) -> int:
        """The first column in ``[j0, j1)`` not computed yet (``j1`` when all are)."""
        s = self._slots(max(int(j0), self._first), max(int(j1), self._first))
        missing = np.flatnonzero(~self._done[s])
        return int(missing[0]) + s.start + self._base if missing.size else int(j1)

    def prefetch(self, j0: int, j1: int) -> int:
        """Compute the columns ``j0 .. j1-1`` not computed yet (one batched pass), so later
        queries find them ready; the number computed."""
        s = self._slots(j0, j1)
        before = self.cells_computed
        self._ensure(s)
        return (self.cells_computed - before) // self.n_angles

    def computed_block(self, j0: int, j1: int) -> ColumnBlock:
        """Copies of the computed columns ``j0 .. j1-1`` (all must be computed), for
        :meth:`adopt` into another map of the same cell and locations."""
        s = self._slots(j0, j1)
        if not self._done[s].all():
            raise ValueError(f"columns [{j0}, {j1}) are not all computed")
        return ColumnBlock(int(j0), self._f[:, s].copy(), self._valid[:, s].copy(),
                           None if self._q is None else self._q[:, s].copy())

    def adopt(self, block: ColumnBlock) -> int:
        """Take columns computed by another map of the same cell and locations (a
        :meth:`computed_block`) instead of computing them: those not computed here yet and
        not released; the number taken."""
        j0 = max(block.j0, self._first)
        j1 = min(block.j0 + block.f.shape[1], self._n)
        if j1 <= j0 or (self._q is not None and block.q is None):  # no q there: compute here
            return 0
        s = self._slots(j0, j1)
        take = np.flatnonzero(~self._done[s])
        if take.size == 0:
            return 0
        src = take + (s.start + self._base - block.j0)
        dst = take + s.start
        self._grow_values(int(dst[-1]) + 1)
        self._f[:, dst] = block.f[:, src]
        self._valid[:, dst] = block.valid[:, src]
        if self._q is not None and block.q is not None:
            self._q[:, dst] = block.q[:, src]
        self._done[dst] = True
        return int(take.size)

    @staticmethod
    def _view(a: NDArray) -> NDArray:
        v = a.view()
        v.setflags(write=False)
        return v

    # ------------------------------------------------------------------ queries

    def columns(self, j0: int, j1: int) -> FloatArray:
        """f of columns ``j0 .. j1-1``: ``(n_angles, j1 - j0)`` (read-only)."""
        s = self._slots(j0, j1)
        self._ensure(s)
        return self._view(self._f[:, s])

    def column(self, j: int) -> FloatArray:
        """f of column ``j``: ``(n_angles,)`` (read-only)."""
        self._check_one(j)
        return self.columns(j, j + 1)[:, 0]

    def valid_columns(self, j0: int, j1: int) -> BoolArray:
        """M_B (eq. 8: in range, no contact) of columns ``j0 .. j1-1``: ``(n_angles, j1 - j0)``
        bool (read-only)."""
        s = self._slots(j0, j1)
        self._ensure(s)
        return self._view(self._valid[:, s])

    def q_columns(self, j0: int, j1: int) -> NDArray[np.float32]:
        """Grid joint values of columns ``j0 .. j1-1``: ``(n_angles, j1 - j0, 6)`` float32
        rad (0 where not in range; read-only). Needs ``store_q``."""
        if self._q is None:
            raise ValueError("this MapCache does not store q (store_q=False); use value_at")
        s = self._slots(j0, j1)
        self._ensure(s)
        return self._view(self._q[:, s])

    def q_at(self, row: int, j: int) -> FloatArray:
        """Joint values (rad, ``(6,)`` float64) at grid row ``row`` (mod n_angles) of column
        ``j``; zeros where not in range. From the float32 store, or exact when ``store_q`` is
        off."""
        self._check_one(j)
        r = int(row) % self.n_angles
        if self._q is None:
            return self.value_at(float(self.angles[r]), j).q
        s = self._slots(j, j + 1)
        self._ensure(s)
        return self._q[r, s.start].astype(float)

    def location(self, j: int) -> FloatArray:
        """Location ``T_L[j]`` (``(4, 4)``, W, mm; a copy)."""
        self._check_one(j)
        return self._T_L[self._slots(j, j + 1).start].copy()

    def locations(self, j0: int, j1: int) -> FloatArray:
        """Locations ``T_L[j0:j1]`` (``(j1 - j0, 4, 4)``, W, mm; a copy)."""
        return self._T_L[self._slots(j0, j1)].copy()

    def value_at(self, theta_rad: float, j: int) -> PointValue:
        """Exact value at a continuous table angle (rad, any real) for location ``j``: IK at
        that angle, not the grid's nearest row. The planners' output uses it.

        The last few answers are remembered (a step's angle is asked about by the planner,
        by the answer's check and by the arm's target, each an IK of its own otherwise);
        a remembered ``q`` is returned as a read-only array."""
        self._check_one(j)
        key = (float(theta_rad), int(j))
        if j < self._first:
            raise ReleasedColumnError(
                f"column {j} was released (columns before {self._first} are no longer kept)")
        hit = self._memo.get(key)
        if hit is not None:
            return hit
        v = self.values_at(np.array([key[0]]), np.array([j]))
        q = v.q[0].copy()
        q.setflags(write=False)
        out = PointValue(float(v.f[0]), float(v.f_joints[0]), q, bool(v.valid[0]))
        if len(self._memo) >= _MEMO_SIZE:
            del self._memo[next(iter(self._memo))]  # the oldest
        self._memo[key] = out
        return out

    def values_at(self, theta_rad: ArrayLike, j: ArrayLike) -> MapValues:
        """Exact values at pairs (``theta_rad[k]``, location ``j[k]``), each ``(K,)``."""
        th = np.asarray(theta_rad, dtype=float)
        cols = np.asarray(j)
        if th.ndim != 1 or cols.shape != th.shape:
            raise ValueError(f"theta and j must be 1-D of equal length, got {th.shape}, "
                             f"{cols.shape}")
        if not np.issubdtype(cols.dtype, np.integer):
            raise TypeError(f"column indices must be integers, got dtype {cols.dtype}")
        if cols.size:
            lo, hi = int(cols.min()), int(cols.max())
            if lo < 0 or hi >= self._n:
                raise IndexError(f"column {lo if lo < 0 else hi} outside the path's [0, {self._n})")
            if lo < self._first:
                raise ReleasedColumnError(
                    f"column {lo} was released (columns before {self._first} are no longer kept)"
                )
        return evaluate_pairs(self.cell, th, self._M[cols - self._base])

    def grayscale(self) -> FloatArray:
        """The grayscale map M_G (eq. 11) of every retained column: ``(n_angles, n)`` with
        n the retained columns (all of them unless some were released)."""
        return self.columns(self._first, self._n)

    def binary(self) -> BoolArray:
        """The binary map M_B (eq. 8: in range, no contact) of every retained column:
        ``(n_angles, n)`` bool."""
        return self.valid_columns(self._first, self._n)

    def _check_one(self, j: int) -> None:
        if not isinstance(j, int | np.integer):
            raise TypeError(f"column index must be an integer, got {j!r}")
        if not 0 <= j < self._n:
            raise IndexError(f"column {j} outside the path's [0, {self._n})")
