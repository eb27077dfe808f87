"""Obstacles of the cell and the clearance between them and the arm's capsules (section 3.6).

Shapes (all lengths mm, each in its own frame, ``"base"`` = B or ``"workpiece"`` = W):

- :class:`Sphere`: centre, radius.
- :class:`Box`: axis-aligned in its frame: centre and half edge lengths.
- :class:`Cylinder`: axis along its frame's z: centre of the base disc, radius, height (+z).

A workpiece-frame obstacle turns with the table: a point ``p_B`` of the arm is taken into W
with ``p_W = Rz(-θ)·(p_B - o)``, ``o = (-a_R, 0, -d_R)`` (the inverse of eq. 2) and compared
with the obstacle there. The table disc itself is a workpiece-frame cylinder
(:func:`table_disc`, ``r ≤ radius``, ``-thickness ≤ z ≤ 0``).

Distances (:func:`segment_distance`) are from a capsule's core segment to the obstacle solid:

- sphere: exact and signed, ``|p(t*) - c| - R`` (negative inside);
- box: exact, ``≥ 0`` (0 when the segment touches or enters the box). dist² along the
  segment is a convex piecewise quadratic in the segment parameter t; its derivative is a
  monotone piecewise-linear function whose kinks are the (at most six) slab crossings, so the
  minimiser is found exactly by bracketing the derivative's zero between sorted kinks and
  interpolating linearly;
- cylinder: ``≥ 0``, provably bounded, in ``[true - tol, true]`` (``tol`` =
  :data:`CYLINDER_TOL_MM` = 0.01 mm by default; it errs on the safe side). With dr(t) the
  radial and dz(t) the axial excess along the segment, ``dist² = dr² + dz² ≥ min dr² +
  min dz²``, both minima in closed form: a lower bound; the distance at the radial
  minimiser, at the slab point nearest to it and at the radial-contact point nearest to that
  is an upper bound, and the two coincide in the common cases (beside the cylinder within its
  height, over its disc, through it). Elsewhere ``h(t) = dist²`` is convex and C¹: the sign
  of h' brackets the minimiser (bisection alternating with the meeting point of the end
  tangents), the end tangents bound min h from below, the evaluated points from above, and it
  iterates until the bounds are within ``tol``.

The clearance of a capsule (segment, radius r) is ``segment_distance - r``: positive means no
contact, ``≤ 0`` contact. :func:`clearance_factor` maps it to ``[0, 1]``: 0 on contact, 1 from
``band`` on, ``smoothstep(c / band)`` between (C¹).

:class:`Scene` evaluates the smallest clearance of many bodies against all obstacles at once,
pruned in three stages. (1) An obstacle whose bounding box is farther than ``band + r_max``
from the bounding box of all the bodies' points is skipped. (2) Every remaining obstacle's
exact point distance is computed at the capsules' end points only (shared by neighbouring
capsules); distance being 1-Lipschitz, a segment of length L whose end points are ``d0``,
``d1`` away is at least ``(d0 + d1 - L)/2`` and at most ``min(d0, d1)`` away, which settles
every pair beyond the band or in contact; for cylinders also ``sqrt(min dr² + min dz²)``
with the radial excess bounded the same way and the axial one exact from the ends. (3) Only
the pairs left get the exact (or bounded) segment distance. Cells far from every obstacle
therefore cost a few vector operations.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scand import config as _config

__all__ = [
    "CYLINDER_TOL_MM",
    "Bodies",
    "Box",
    "Cylinder",
    "Frame",
    "Obstacle",
    "Scene",
    "Sphere",
    "capsule_clearance",
    "clearance_factor",
    "from_config",
    "point_distance",
    "segment_distance",
    "smoothstep",
    "table_disc",
    "to_frame",
]

FloatArray = NDArray[np.float64]
Frame = Literal["base", "workpiece"]

#: Error bound (mm) of the segment–cylinder distance: the result lies in [true − tol, true].
CYLINDER_TOL_MM = 0.01

_CYL_MAX_ITER = 60  # bisection steps of the cylinder search (converges in far fewer)
_FRAMES = ("base", "workpiece")


def _vec3(name: str, value: ArrayLike) -> FloatArray:
    v = np.array(value, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected 3 finite numbers (mm), got {value!r}")
    v.setflags(write=False)
    return v


def _positive(name: str, value: float) -> float:
    x = float(value)
    if not (math.isfinite(x) and x > 0.0):
        raise ValueError(f"{name}: must be a finite number > 0 (mm), got {value!r}")
    return x


def _frame(value: str) -> Frame:
    if value not in _FRAMES:
        raise ValueError(f"obstacle frame must be 'base' or 'workpiece', got {value!r}")
    return value  # type: ignore[return-value]


@dataclass(frozen=True, eq=False)
class Sphere:
    """A sphere: ``center`` (mm, in ``frame``) and ``radius`` (mm)."""

    center: FloatArray
    radius: float
    frame: Frame = "base"
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3("Sphere.center", self.center))
        object.__setattr__(self, "radius", _positive("Sphere.radius", self.radius))
        object.__setattr__(self, "frame", _frame(self.frame))


@dataclass(frozen=True, eq=False)
class Box:
    """A box axis-aligned in its ``frame``: ``center`` and ``half`` edge lengths (mm)."""

    center: FloatArray
    half: FloatArray
    frame: Frame = "base"
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3("Box.center", self.center))
        half = _vec3("Box.half", self.half)
        if np.any(half <= 0.0):
            raise ValueError(f"Box.half: half edge lengths must be > 0 mm, got {half.tolist()}")
        object.__setattr__(self, "half", half)
        object.__setattr__(self, "frame", _frame(self.frame))


@dataclass(frozen=True, eq=False)
class Cylinder:
    """A cylinder along its ``frame``'s z: ``center`` of the base disc, ``radius``, ``height``
    (extent along +z), all mm."""

    center: FloatArray
    radius: float
    height: float
    frame: Frame = "base"
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3("Cylinder.center", self.center))
        object.__setattr__(self, "radius", _positive("Cylinder.radius", self.radius))
        object.__setattr__(self, "height", _positive("Cylinder.height", self.height))
        object.__setattr__(self, "frame", _frame(self.frame))


Obstacle = Sphere | Box | Cylinder
"""One obstacle (maths form, mm)."""


def from_config(obstacle: _config.Obstacle) -> Obstacle:
    """The maths obstacle of a config obstacle (a box's ``size`` becomes half edge lengths)."""
    if isinstance(obstacle, _config.Box):
        return Box(np.asarray(obstacle.center, dtype=float),
                   0.5 * np.asarray(obstacle.size, dtype=float), obstacle.frame, obstacle.name)
    if isinstance(obstacle, _config.Cylinder):
        return Cylinder(np.asarray(obstacle.center, dtype=float), obstacle.radius,
                        obstacle.height, obstacle.frame, obstacle.name)
    if isinstance(obstacle, _config.Sphere):
        return Sphere(np.asarray(obstacle.center, dtype=float), obstacle.radius,
                      obstacle.frame, obstacle.name)
    raise TypeError(f"not a config obstacle: {obstacle!r}")


def table_disc(radius_mm: float, thickness_mm: float) -> Cylinder:
    """The table disc as an obstacle: a workpiece-frame cylinder ``r ≤ radius``,
    ``-thickness ≤ z ≤ 0`` (W's origin is on the axis at the table surface)."""
    return Cylinder(np.array([0.0, 0.0, -float(thickness_mm)]), radius_mm, thickness_mm,
                    "workpiece", "table")


# --------------------------------------------------------------------------- frames


def to_frame(points_B: ArrayLike, frame: Frame, offset: ArrayLike, theta: ArrayLike) -> FloatArray:
    """Points ``(..., 3)`` of B (mm) in ``frame``: unchanged for ``"base"``; for
    ``"workpiece"`` ``Rz(-θ)·(p - offset)`` with the table angle ``theta`` (rad, broadcasting
    against the points' batch shape) and ``offset`` the W origin in B (``Table.offset``)."""
    p = np.asarray(points_B, dtype=float)
    if frame == "base":
        return p
    th = np.asarray(theta, dtype=float)
    c, s = np.cos(th), np.sin(th)
    d = p - np.asarray(offset, dtype=float)
    x, y = d[..., 0], d[..., 1]
    return np.stack(np.broadcast_arrays(c * x + s * y, -s * x + c * y, d[..., 2]), axis=-1)


# --------------------------------------------------------------------------- distances


def _clip(x: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> FloatArray:
    """``np.clip`` without its Python overhead (the hot paths call it on small arrays)."""
    return np.minimum(np.maximum(x, lo), hi)


def smoothstep(x: ArrayLike) -> FloatArray:
    """``3x² - 2x³`` on ``x`` clipped to [0, 1]: 0 below 0, 1 above 1, C¹ everywhere."""
    t = _clip(np.asarray(x, dtype=float), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def clearance_factor(clearance_mm: ArrayLike, band_mm: float) -> FloatArray:
    """Obstacle factor of a clearance (mm): 0 for ``c ≤ 0`` (contact), 1 for ``c ≥ band``,
    ``smoothstep(c / band)`` between."""
    if not band_mm > 0.0:
        raise ValueError(f"band_mm must be > 0, got {band_mm!r}")
    return smoothstep(np.asarray(clearance_mm, dtype=float) / band_mm)


def _point_sphere(x: FloatArray, y: FloatArray, z: FloatArray,
                  c: Sequence[FloatArray], R: FloatArray) -> FloatArray:
    dx = x - c[0]
    dx *= dx
    dy = y - c[1]
    dx += dy * dy
    dz = z - c[2]
    dx += dz * dz
    np.sqrt(dx, out=dx)
    dx -= R
    return dx


def _point_box(x: FloatArray, y: FloatArray, z: FloatArray,
               c: Sequence[FloatArray], h: Sequence[FloatArray]) -> FloatArray:
    out = None
    for u, cu, hu in ((x, c[0], h[0]), (y, c[1], h[1]), (z, c[2], h[2])):
        e = np.abs(u - cu)
        e -= hu
        np.maximum(e, 0.0, out=e)
        e *= e
        if out is None:
            out = e
        else:
            out += e
    assert out is not None
    np.sqrt(out, out=out)
    return out


def _radial_excess(x: FloatArray, y: FloatArray, c: Sequence[FloatArray], R: FloatArray
                   ) -> FloatArray:
    """How far (≥ 0) the points lie outside radius ``R`` of the z axis through ``c``."""
    dr = x - c[0]
    dr *= dr
    dy = y - c[1]
    dr += dy * dy
    np.sqrt(dr, out=dr)
    dr -= R
    np.maximum(dr, 0.0, out=dr)
    return dr


def _point_cylinder(x: FloatArray, y: FloatArray, z: FloatArray,
                    c: Sequence[FloatArray], R: FloatArray, H: FloatArray) -> FloatArray:
    dr = _radial_excess(x, y, c, R)
    dr *= dr
    half = 0.5 * np.asarray(H)
    dz = np.abs(z - (c[2] + half))
    dz -= half
    np.maximum(dz, 0.0, out=dz)
    dz *= dz
    dr += dz
    np.sqrt(dr, out=dr)
    return dr


def _point_cylinder_parts(x: FloatArray, y: FloatArray, z: FloatArray, c: Sequence[FloatArray],
                          R: FloatArray, half: FloatArray
                          ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Point–cylinder distance with its radial excess dr (≥ 0) and the signed axial offset
    ζ from the cylinder's mid-height (``half`` = height / 2)."""
    dr = _radial_excess(x, y, c, R)
    zeta = z - (c[2] + half)
    dz = np.abs(zeta)
    dz -= half
    np.maximum(dz, 0.0, out=dz)
    dz *= dz
    d = dr * dr
    d += dz
    np.sqrt(d, out=d)
    return d, dr, zeta


def point_distance(obstacle: Obstacle, p: ArrayLike) -> FloatArray:
    """Distance (mm) from points ``p`` ``(..., 3)``, given in the obstacle's frame, to the
    obstacle: sphere signed (negative inside), box and cylinder ``≥ 0`` (0 inside)."""
    p_ = np.asarray(p, dtype=float)
    if p_.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {p_.shape}")
    flat = p_.reshape(-1, 3)
    x, y, z = flat[:, 0], flat[:, 1], flat[:, 2]
    if isinstance(obstacle, Sphere):
        d = _point_sphere(x, y, z, obstacle.center, np.float64(obstacle.radius))
    elif isinstance(obstacle, Box):
        d = _point_box(x, y, z, obstacle.center, obstacle.half)
    else:
        d = _point_cylinder(x, y, z, obstacle.center, np.float64(obstacle.radius),
                            np.float64(obstacle.height))
    return d.reshape(p_.shape[:-1])


def _seg_sphere(p0: FloatArray, v: FloatArray, c: FloatArray, R: FloatArray) -> FloatArray:
    """Signed segment–sphere distance; ``p0``, ``v``, ``c`` are ``(3, K)``, ``R`` ``(K,)``."""
    w = c - p0
    vv = np.einsum("ik,ik->k", v, v)
    t = np.einsum("ik,ik->k", w, v) / np.where(vv > 0.0, vv, 1.0)
    t = _clip(t, 0.0, 1.0)
    d = w - t * v
    return np.sqrt(np.einsum("ik,ik->k", d, d)) - R


def _seg_box(p0: FloatArray, v: FloatArray, c: FloatArray, h: FloatArray) -> FloatArray:
    """Exact segment–box distance (≥ 0); ``p0``, ``v``, ``c``, ``h`` are ``(3, K)``.

    ``D(t) = Σ_k e_k(t)·v_k`` (half the derivative of dist²) is continuous, nondecreasing and
    linear between the slab crossings; its zero in [0, 1] is the minimiser.
    """
    u0 = p0 - c
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(v != 0.0, 1.0 / np.where(v != 0.0, v, 1.0), 0.0)
        kinks = np.concatenate([(h - u0) * inv, (-h - u0) * inv], axis=0)  # (6, K)
    K = u0.shape[1]
    T = np.empty((8, K))
    T[0], T[1] = 0.0, 1.0
    T[2:] = _clip(kinks, 0.0, 1.0)
    T.sort(axis=0)
    u = u0[:, None, :] + T[None, :, :] * v[:, None, :]  # (3, 8, K)
    e = u - _clip(u, -h[:, None, :], h[:, None, :])
    D = np.einsum("ijk,ik->jk", e, v)  # (8, K)
    nonneg = D >= 0.0
    j = np.argmax(nonneg, axis=0)
    any_nonneg = nonneg[j, np.arange(K)]
    jm = np.maximum(j - 1, 0)
    cols = np.arange(K)
    t_lo, t_hi = T[jm, cols], T[j, cols]
    D_lo, D_hi = D[jm, cols], D[j, cols]
    span = D_hi - D_lo
    frac = np.where(span > 0.0, -D_lo / np.where(span > 0.0, span, 1.0), 0.0)
    t = np.where(j == 0, 0.0, t_lo + (t_hi - t_lo) * _clip(frac, 0.0, 1.0))
    t = np.where(any_nonneg, t, 1.0)
    ut = u0 + t * v
    et = ut - _clip(ut, -h, h)
    return np.sqrt(np.einsum("ik,ik->k", et, et))


def _cyl_h(p0: FloatArray, v: FloatArray, t: FloatArray, c: FloatArray, R: FloatArray,
           H: FloatArray) -> tuple[FloatArray, FloatArray]:
    """h = dist² from p0 + t·v to the cylinder and dh/dt (``(K,)`` each)."""
    x = p0[0] + t * v[0] - c[0]
    y = p0[1] + t * v[1] - c[1]
    z = p0[2] + t * v[2] - c[2]
    rho = np.sqrt(x * x + y * y)
    dr = np.maximum(rho - R, 0.0)
    above, below = z > H, z < 0.0
    dz = np.where(above, z - H, np.where(below, -z, 0.0))
    dr_dt = np.where(dr > 0.0, (x * v[0] + y * v[1]) / np.where(rho > 0.0, rho, 1.0), 0.0)
    dz_dt = np.where(above, v[2], np.where(below, -v[2], 0.0))
    return dr * dr + dz * dz, 2.0 * (dr * dr_dt + dz * dz_dt)


class _CylLow(NamedTuple):
    """Closed-form pieces of the segment–cylinder lower bound (see :func:`_cyl_bounds`)."""

    lower: FloatArray
    t_r: FloatArray  # the radial minimiser
    dr_min: FloatArray
    dz_min: FloatArray


def _cyl_lower(p0: FloatArray, v: FloatArray, c: FloatArray, R: FloatArray,
               H: FloatArray) -> _CylLow:
    """dist² = dr(t)² + dz(t)² ≥ min dr² + min dz²: both minima in closed form (the 2-D
    segment's distance from the axis; the z range against the slab)."""
    x0, y0 = p0[0] - c[0], p0[1] - c[1]
    A = v[0] * v[0] + v[1] * v[1]
    B = x0 * v[0] + y0 * v[1]
    t_r = _clip(-B / np.where(A > 0.0, A, 1.0), 0.0, 1.0)
    xr, yr = x0 + t_r * v[0], y0 + t_r * v[1]
    dr_min = np.sqrt(xr * xr + yr * yr)
    dr_min -= R
    np.maximum(dr_min, 0.0, out=dr_min)
    z0 = p0[2] - c[2]
    z1 = z0 + v[2]
    dz_min = np.maximum(np.minimum(z0, z1) - H, 0.0)
    dz_min += np.maximum(-np.maximum(z0, z1), 0.0)
    return _CylLow(np.sqrt(dr_min * dr_min + dz_min * dz_min), t_r, dr_min, dz_min)


def _cyl_upper(p0: FloatArray, v: FloatArray, c: FloatArray, R: FloatArray, H: FloatArray,
               low: _CylLow) -> FloatArray:
    """Distance at the radial minimiser, at the slab point nearest to it and at the point of
    the radial-contact interval nearest to that (≥ the true distance; equal to the lower bound
    where both minima are reached at one t)."""
    t_r = low.t_r
    z0 = p0[2] - c[2]
    z1 = z0 + v[2]
    still = v[2] == 0.0
    inv = 1.0 / np.where(still, 1.0, v[2])
    ta, tb = -z0 * inv, (H - z0) * inv
    a0 = np.where(still, 0.0, _clip(np.minimum(ta, tb), 0.0, 1.0))
    a1 = np.where(still, 1.0, _clip(np.maximum(ta, tb), 0.0, 1.0))
    dz0 = np.maximum(z0 - H, 0.0) + np.maximum(-z0, 0.0)
    dz1 = np.maximum(z1 - H, 0.0) + np.maximum(-z1, 0.0)
    t_z = np.where(low.dz_min > 0.0, np.where(dz0 <= dz1, 0.0, 1.0), _clip(t_r, a0, a1))
    # Radial-contact interval [u0, u1] (ρ ≤ R), around t_r, where dr_min = 0.
    x0, y0 = p0[0] - c[0], p0[1] - c[1]
    A = v[0] * v[0] + v[1] * v[1]
    B = x0 * v[0] + y0 * v[1]
    flat = A <= 0.0
    A_ = np.where(flat, 1.0, A)
    root = np.sqrt(np.maximum(B * B - A * (x0 * x0 + y0 * y0 - R * R), 0.0)) / A_
    u0 = np.where(flat, 0.0, _clip(-B / A_ - root, 0.0, 1.0))
    u1 = np.where(flat, 1.0, _clip(-B / A_ + root, 0.0, 1.0))
    t_rz = np.where(low.dr_min > 0.0, t_r, _clip(t_z, u0, u1))
    h = np.minimum(np.minimum(_cyl_h(p0, v, t_r, c, R, H)[0], _cyl_h(p0, v, t_z, c, R, H)[0]),
                   _cyl_h(p0, v, t_rz, c, R, H)[0])
    return np.sqrt(h)


def _seg_cylinder(p0: FloatArray, v: FloatArray, c: FloatArray, R: FloatArray,
                  H: FloatArray, tol: float, enough: FloatArray | None = None) -> FloatArray:
    """Segment–cylinder distance in ``[true - tol, true]``; arrays ``(3, K)`` / ``(K,)``.

    First closed-form bounds: dist² = dr(t)² + dz(t)² is at least min dr² + min dz²
    (:func:`_cyl_lower`) and at most the distance at a few candidate points
    (:func:`_cyl_upper`); they coincide in the common cases (beside the cylinder within its
    height, or over its disc). Where they differ by more than ``tol``: h(t) = dist² is convex
    and C¹, so the minimiser is bracketed by the sign of h' (bisection, alternating with the
    point where the end tangents meet); the tangents at the bracket's ends bound min h from
    below (convexity), the evaluated points from above; it iterates until
    ``sqrt(upper) - sqrt(lower) ≤ tol`` and returns the lower bound. Where ``enough`` is
    given and the closed-form lower bound reaches it, that bound is returned as it is (the
    caller needs no precision there).
    """
    low = _cyl_lower(p0, v, c, R, H)
    out = low.lower
    idx = np.arange(out.size) if enough is None else np.flatnonzero(out < enough)
    if idx.size == 0:
        return out
    sub = (p0[:, idx], v[:, idx], c[:, idx], R[idx], H[idx])
    upper = _cyl_upper(*sub, _CylLow(*(a[idx] for a in low)))
    lower = out[idx]
    need = np.flatnonzero(upper - lower > tol)
    if need.size:
        out = out.copy()
        found = _cyl_search(*(a[:, need] for a in sub[:3]), sub[3][need], sub[4][need],
                            upper[need] ** 2, tol)
        out[idx[need]] = np.maximum(found, lower[need])
    return out


def _cyl_search(p0: FloatArray, v: FloatArray, c: FloatArray, R: FloatArray, H: FloatArray,
                best: FloatArray, tol: float) -> FloatArray:
    """Bracketing search of :func:`_seg_cylinder`; ``best`` an upper bound of min h."""
    K = p0.shape[1]
    a, b = np.zeros(K), np.ones(K)
    ha, ga = _cyl_h(p0, v, a, c, R, H)
    hb, gb = _cyl_h(p0, v, b, c, R, H)
    best = np.minimum(best, np.minimum(ha, hb))
    low = np.where(ga >= 0.0, ha, np.where(gb <= 0.0, hb, 0.0))
    open_ = (ga < 0.0) & (gb > 0.0) & (best > 0.0)
    for it in range(_CYL_MAX_ITER):
        # Where the tangents at a and b meet (inside [a, b] since ga < 0 < gb).
        tx = _clip((hb - ha + ga * a - gb * b) / np.where(open_, ga - gb, 1.0), a, b)
        low = np.where(open_, np.maximum(ha + ga * (tx - a), 0.0), low)
        open_ &= np.sqrt(best) - np.sqrt(low) > tol
        if not open_.any():
            break
        t = 0.5 * (a + b) if it % 2 == 0 else tx
        ht, gt = _cyl_h(p0, v, t, c, R, H)
        best = np.where(open_, np.minimum(best, ht), best)
        go_right = open_ & (gt < 0.0)
        go_left = open_ & ~(gt < 0.0)
        a, ha, ga = np.where(go_right, t, a), np.where(go_right, ht, ha), np.where(go_right, gt, ga)
        b, hb, gb = np.where(go_left, t, b), np.where(go_left, ht, hb), np.where(go_left, gt, gb)
        hit = open_ & (ht <= 0.0)
        low = np.where(hit, 0.0, low)
        open_ &= ~hit
    # Any still open after _CYL_MAX_ITER halvings: the Lipschitz bound of the bracket.
    L = np.sqrt(np.einsum("ik,ik->k", v, v))
    fallback = np.maximum(np.sqrt(best) - L * (b - a), 0.0)
    return np.where(open_, fallback, np.sqrt(np.minimum(np.maximum(low, 0.0), best)))


def segment_distance(
    obstacle: Obstacle, p0: ArrayLike, p1: ArrayLike, tol: float = CYLINDER_TOL_MM
) -> FloatArray:
    """Distance (mm) from segments ``p0``–``p1`` (``(..., 3)``, in the obstacle's frame) to
    the obstacle. Sphere: exact, signed. Box: exact, ≥ 0. Cylinder: ≥ 0, in
    ``[true - tol, true]`` (see the module docstring)."""
    a = np.asarray(p0, dtype=float)
    b = np.asarray(p1, dtype=float)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"segment ends must have shape (..., 3), got {a.shape} and {b.shape}")
    a, b = np.broadcast_arrays(a, b)
    batch = a.shape[:-1]
    A = a.reshape(-1, 3).T
    V = b.reshape(-1, 3).T - A
    K = A.shape[1]
    c = np.broadcast_to(obstacle.center[:, None], (3, K))
    if isinstance(obstacle, Sphere):
        out = _seg_sphere(A, V, c, np.full(K, obstacle.radius))
    elif isinstance(obstacle, Box):
        out = _seg_box(A, V, c, np.broadcast_to(obstacle.half[:, None], (3, K)))
    else:
        out = _seg_cylinder(A, V, c, np.full(K, obstacle.radius), np.full(K, obstacle.height),
                            tol)
    return out.reshape(batch)


def capsule_clearance(
    obstacle: Obstacle, p0: ArrayLike, p1: ArrayLike, radius_mm: ArrayLike,
    tol: float = CYLINDER_TOL_MM,
) -> FloatArray:
    """Clearance (mm) of capsules (core ``p0``–``p1`` in the obstacle's frame, ``radius_mm``)
    from the obstacle: ``segment_distance - radius``; ``≤ 0`` is contact."""
    return segment_distance(obstacle, p0, p1, tol) - np.asarray(radius_mm, dtype=float)


# --------------------------------------------------------------------------- scene


@dataclass(frozen=True, eq=False)
class _Group:
    """Obstacles of one shape in one frame, as parameter arrays ``(k, ...)``, with their
    axis-aligned bounding boxes ``lo``, ``hi`` ``(k, 3)`` (mm, in the frame)."""

    shape: str
    frame: Frame
    center: FloatArray  # (k, 3)
    a: FloatArray  # (k, 3): box half sizes; (k, 1): sphere / cylinder radius
    height: FloatArray  # (k,): cylinder heights (unused otherwise)
    lo: FloatArray = field(init=False, repr=False)
    hi: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.shape == "box":
            lo, hi = self.center - self.a, self.center + self.a
        elif self.shape == "cylinder":
            r = np.concatenate([self.a, self.a, np.zeros_like(self.a)], axis=1)
            lo = self.center - r
            hi = self.center + r
            hi[:, 2] += self.height
        else:
            lo, hi = self.center - self.a, self.center + self.a
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def k(self) -> int:
        return self.center.shape[0]

    def subset(self, keep: NDArray[np.intp]) -> _Group:
        """The obstacles ``keep`` of this group."""
        return _Group(self.shape, self.frame, self.center[keep], self.a[keep], self.height[keep])


@dataclass(frozen=True, eq=False)
class Scene:
    """The obstacles grouped by (frame, shape) for batched, pruned clearance queries.

    ``tol`` is the cylinder error bound (mm, see the module docstring). ``offset`` is the W
    origin in B (``Table.offset``): when every workpiece-frame obstacle is a cylinder or a
    sphere on the table axis (the table disc, a centred fixture), turning the table leaves it
    where it is, so it can be tested in B directly (:attr:`axial`), without taking every
    point into W.
    """

    obstacles: tuple[Obstacle, ...]
    tol: float = CYLINDER_TOL_MM
    offset: FloatArray | None = None
    groups: tuple[_Group, ...] = field(init=False, repr=False)
    groups_in_base: tuple[_Group, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        groups = []
        for frame in _FRAMES:
            for shape, cls in (("box", Box), ("cylinder", Cylinder), ("sphere", Sphere)):
                members = [o for o in self.obstacles if isinstance(o, cls) and o.frame == frame]
                if not members:
                    continue
                center = np.array([o.center for o in members])
                if shape == "box":
                    a = np.array([o.half for o in members])  # type: ignore[union-attr]
                else:
                    a = np.array([[o.radius] for o in members])  # type: ignore[union-attr]
                height = np.array([getattr(o, "height", 0.0) for o in members])
                groups.append(_Group(shape, frame, center, a, height))
        object.__setattr__(self, "groups", tuple(groups))
        in_base: list[_Group] = []
        if self.offset is not None and self.axial:
            o = np.asarray(self.offset, dtype=float)
            in_base = [g if g.frame == "base" else
                       _Group(g.shape, g.frame, g.center + o, g.a, g.height) for g in groups]
        object.__setattr__(self, "groups_in_base", tuple(in_base))

    @property
    def frames(self) -> frozenset[str]:
        """The frames some obstacle is in."""
        return frozenset(g.frame for g in self.groups)

    @property
    def axial(self) -> bool:
        """Whether every workpiece-frame obstacle is a cylinder or sphere on the table axis."""
        return all(
            o.frame == "base" or (not isinstance(o, Box) and o.center[0] == 0.0
                                  and o.center[1] == 0.0)
            for o in self.obstacles
        )

    def min_clearance(self, bodies: Mapping[str, Bodies], band_mm: float,
                      prune: bool = True) -> FloatArray:
        """Smallest capsule clearance (mm) per body, clipped at ``band_mm`` from above.

        ``bodies[frame]`` gives the capsules to test against that frame's obstacles, with
        points in that frame (frames not given are skipped; every entry has the same N).
        Instead of ``"workpiece"``, the key ``"workpiece@base"`` gives them with points in B
        (only for a scene built with ``offset`` that is :attr:`axial`). Returns ``(N,)``:
        values ``≥ band_mm`` are reported as ``band_mm``; values ``≤ 0`` mean contact
        (there only the sign is exact). ``prune=False`` skips the point-distance stage (2 in
        the module docstring): every pair left by the box prune gets its segment distance,
        which is cheaper for a handful of capsules.
        """
        N = next(iter(bodies.values())).points.shape[2] if bodies else 0
        best = np.full(N, float(band_mm))
        if N == 0:
            return best
        in_base = "workpiece@base" in bodies
        if in_base and not self.groups_in_base:
            raise ValueError("'workpiece@base' needs a Scene with offset whose workpiece "
                             "obstacles are all on the table axis (Scene.axial)")
        boxes: dict[str, tuple[FloatArray, FloatArray, float]] = {}
        for grp in self.groups_in_base if in_base else self.groups:
            key = "workpiece@base" if in_base and grp.frame == "workpiece" else grp.frame
            body = bodies.get(key)
            if body is None or len(body.a) == 0:
                continue
            # Box prune: every capsule lies in the points' bounding box grown by the largest
            # radius; an obstacle whose own box is farther than the band from it is far.
            if key not in boxes:
                flat = body.points.reshape(3, -1)
                reach = float(band_mm) + float(body.radius.max())
                boxes[key] = (flat.min(axis=1), flat.max(axis=1), reach * reach)
            plo, phi, reach2 = boxes[key]
            gap = np.maximum(np.maximum(grp.lo - phi, plo - grp.hi), 0.0)
            near = np.einsum("ij,ij->i", gap, gap) < reach2
            if not near.all():
                if not near.any():
                    continue
                grp = grp.subset(np.flatnonzero(near))
            if prune:
                clear = self._group_clearance(grp, body, float(band_mm))
            else:
                clear = self._group_exact(grp, body, float(band_mm))
            np.minimum(best, clear, out=best)
        return best

    def _group_exact(self, grp: _Group, body: Bodies, band: float) -> FloatArray:
        """Every (obstacle, capsule, body) pair's clearance, no pruning; min per body."""
        P = body.points
        k, C, N = grp.k, len(body.a), P.shape[2]
        ko, co, no = _pair_indices(k, C, N)
        p0 = P[:, np.asarray(body.a)[co], no]
        v = P[:, np.asarray(body.b)[co], no] - p0
        cen = grp.center[ko].T
        r = body.radius[co]
        if grp.shape == "box":
            d = _seg_box(p0, v, cen, grp.a[ko].T)
        elif grp.shape == "cylinder":
            d = _seg_cylinder(p0, v, cen, grp.a[ko, 0], grp.height[ko], self.tol,
                              enough=band + r)
        else:
            d = _seg_sphere(p0, v, cen, grp.a[ko, 0])
        d -= r
        return np.minimum(d.reshape(k * C, N).min(axis=0), band)

    def _group_clearance(self, grp: _Group, body: Bodies, band: float) -> FloatArray:
        P = body.points
        x, y, z = P[0][None], P[1][None], P[2][None]  # (1, P, N)
        c = _split(grp.center)
        if grp.shape == "box":
            d = _point_box(x, y, z, c, _split(grp.a))
        elif grp.shape == "cylinder":
            half = 0.5 * grp.height[:, None, None]
            d, dr, zeta = _point_cylinder_parts(x, y, z, c, grp.a[:, 0, None, None], half)
        else:
            d = _point_sphere(x, y, z, c, grp.a[:, 0, None, None])
        # d: (k, P, N) point distances; bounds per (obstacle, capsule, body).
        C = len(body.a)
        ends = ((slice(None), slice(0, C)), (slice(None), slice(1, C + 1))) if body.chain else \
            ((slice(None), list(body.a)), (slice(None), list(body.b)))
        da, db = d[ends[0]], d[ends[1]]
        r = body.radius[:, None]
        if body.length is None:
            seg = P[:, list(body.b)] - P[:, list(body.a)]
            L = np.sqrt(np.einsum("icn,icn->cn", seg, seg))
        else:
            L = body.length[:, None]
        reach = band + r
        far = da + db - L >= 2.0 * reach
        if grp.shape == "cylinder" and not far.all():
            # Separable bound: dist² ≥ (min dr)² + (min dz)² along the segment; dr is
            # 1-Lipschitz (so min dr ≥ (dr_a + dr_b - L)/2) and min dz is exact from the ends.
            drl = dr[ends[0]] + dr[ends[1]]
            drl -= L
            np.maximum(drl, 0.0, out=drl)
            drl *= 0.5
            za, zb = zeta[ends[0]], zeta[ends[1]]
            dzl = np.maximum(np.minimum(za, zb) - half, 0.0)
            dzl += np.maximum(-np.maximum(za, zb) - half, 0.0)
            drl *= drl
            dzl *= dzl
            drl += dzl
            far |= drl >= reach * reach
        upper = np.minimum(da, db)
        upper -= r  # (k, C, N): ≥ the clearance
        todo = ~far & (upper > 0.0)
        if not todo.any():
            return np.minimum(upper, band).min(axis=(0, 1))
        ko, co, no = np.nonzero(todo)
        ia, ib = np.asarray(body.a)[co], np.asarray(body.b)[co]
        p0 = P[:, ia, no]  # (3, K)
        v = P[:, ib, no] - p0
        cen = grp.center[ko].T
        if grp.shape == "box":
            exact = _seg_box(p0, v, cen, grp.a[ko].T)
        elif grp.shape == "cylinder":
            exact = _seg_cylinder(p0, v, cen, grp.a[ko, 0], grp.height[ko], self.tol,
                                  enough=band + body.radius[co])
        else:
            exact = _seg_sphere(p0, v, cen, grp.a[ko, 0])
        rest = np.where(todo, band, np.minimum(upper, band)).min(axis=(0, 1))
        np.minimum.at(rest, no, exact - body.radius[co])
        return rest


class Bodies(NamedTuple):
    """Capsules of N bodies in one frame: ``points`` ``(3, P, N)`` (mm); capsule i joins
    points ``a[i]`` and ``b[i]`` with ``radius[i]`` (mm); ``length`` ``(C,)`` the capsules'
    lengths when they are the same for every body (``None``: computed); ``chain`` is true
    when ``a = 0..C-1`` and ``b = 1..C`` (a fast path)."""

    points: FloatArray
    a: tuple[int, ...]
    b: tuple[int, ...]
    radius: FloatArray
    length: FloatArray | None = None

    @property
    def chain(self) -> bool:
        C = len(self.a)
        return self.a == tuple(range(C)) and self.b == tuple(range(1, C + 1))


@lru_cache(maxsize=64)
def _pair_indices(k: int, C: int, N: int) -> tuple[NDArray[np.intp], ...]:
    """Flat (obstacle, capsule, body) indices of every pair, body fastest."""
    out = tuple(np.indices((k, C, N)).reshape(3, -1))
    for a in out:
        a.setflags(write=False)
    return out


def _split(c: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(k, 3)`` parameters as three ``(k, 1, 1)`` arrays (broadcasting over points, bodies)."""
    return c[:, 0, None, None], c[:, 1, None, None], c[:, 2, None, None]
