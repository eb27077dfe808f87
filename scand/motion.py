"""Time-optimal motion of the rotary table: a double integrator with bounded speed and acceleration.

The table angle ``x`` obeys ``x'' = a`` with ``|x'| ≤ v_max`` and ``|a| ≤ a_max``. Every function
here is unit-agnostic: pass positions, velocities, accelerations and times in one consistent
system (deg, deg/s, deg/s², s at the interfaces; rad, rad/s, rad/s², s inside the code).
Positions are *unwrapped* (the table turns without limit): ``x1 - x0`` is the rotation to perform,
not an angle modulo a turn; use :func:`periodic_delta` first if the goal is an angle modulo 360°.

Every motion used here is a **three-phase profile** with a cruise velocity ``vc``
(``|vc| ≤ v_max``)::

    phase 1: constant acceleration ±a_max from v0 to vc   (t1 = |vc − v0| / a_max)
    phase 2: cruise at vc                                  (tc ≥ 0)
    phase 3: constant acceleration ±a_max from vc to v1   (t3 = |v1 − vc| / a_max)

For a fixed duration ``T`` its displacement ``X(vc)`` is continuous and non-decreasing in ``vc``
(``dX/dvc = tc ≥ 0``), so the displacements reachable in exactly ``T`` with end speed ``v1`` form
the interval ``[X_lo(T), X_hi(T)]`` spanned by the slowest and fastest ``vc``. ``X_hi`` is convex in
``T`` (its slope is the peak speed, which grows with ``T``) and ``X_lo`` is concave, which gives
the structure every function below relies on (derivation in ``docs/cost.md``):

* the minimum time ``T_min`` has a closed form (bang–bang, or bang–coast–bang at ±v_max);
* the feasible durations are ``[T_min, ∞)`` minus **at most one blocked open interval**
  ``(T_a, T_b)``. It exists only when ``v0`` and ``v1`` are non-zero and of one sign: a table that
  has to cover a short distance forwards cannot take "a bit longer" once it can no longer slow down
  enough; it must stop, reverse and come back, which takes at least ``T_b``.

Feasibility tests use a relative tolerance :data:`RTOL` of the problem's natural scales, so that
a step of eqs. 34–35 at exactly ``|α| = α_max`` or ``|ω| = ω_max`` is feasible despite round-off.
A profile built for a duration accepted only thanks to that tolerance ends within that tolerance
of the goal.

All functions except :func:`profile` accept numpy arrays (broadcast together) as well as scalars:
they return a ``float`` when every input is a scalar and an ``ndarray`` otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "RTOL",
    "Profile",
    "blocked_interval",
    "delay_for",
    "feasible_duration",
    "min_time",
    "periodic_delta",
    "profile",
]

RTOL = 1e-9
"""Relative tolerance of the feasibility tests: of |x0| + |x1| + (v_max + |v0| + |v1|)·(T +
(|v0| + |v1|)/a_max) for positions, of |v0| + |v1| + a_max·T for speed changes."""

SNAP_RTOL = 1e-12
"""Relative tolerance (same scale) under which x1 − x0 counts as equal to the displacement of a
single constant-acceleration phase from v0 to v1; it only absorbs round-off at the
discontinuities of min_time (e.g. an eq. 34–35 step at exactly |α| = α_max)."""

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------- input checks


def _array(name: str, value: ArrayLike) -> FloatArray:
    """``value`` as a float array; ValueError naming ``name`` if it is not finite numbers."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or an array of numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (got NaN or infinity)")
    return arr


def _positive(name: str, value: ArrayLike) -> FloatArray:
    arr = _array(name, value)
    if np.any(arr <= 0.0):
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return arr


def _non_negative(name: str, value: ArrayLike) -> FloatArray:
    arr = _array(name, value)
    if np.any(arr < 0.0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return arr


def _speed(name: str, value: ArrayLike, v_max: FloatArray, v_max_name: str) -> FloatArray:
    """A velocity inside ``[-v_max, v_max]`` (tolerance RTOL), clipped onto it."""
    arr = _array(name, value)
    if np.any(np.abs(arr) > v_max * (1.0 + RTOL)):
        raise ValueError(
            f"|{name}| must be <= {v_max_name}, got {name}={value!r}, {v_max_name}={v_max}"
        )
    return np.clip(arr, -v_max, v_max)


def _out(arr: FloatArray | np.bool_, scalar: bool) -> float | bool | NDArray:
    """Return ``arr`` as a Python scalar when every input was a scalar."""
    if scalar:
        return np.asarray(arr).item()
    return np.asarray(arr)


def _all_scalar(*values: ArrayLike) -> bool:
    return all(np.ndim(v) == 0 for v in values)


# --------------------------------------------------------------------------- core maths
# Everything below works on broadcast float arrays that are already validated, with
# D = x1 − x0, |v0|, |v1| ≤ V, V > 0, A > 0.


def _d_direct(v0: FloatArray, v1: FloatArray, A: FloatArray) -> FloatArray:
    """Displacement of the single constant-acceleration phase from v0 to v1 (time |v1−v0|/A)."""
    return (v0 + v1) * np.abs(v1 - v0) / (2.0 * A)


def _x_hi(
    T: FloatArray, v0: FloatArray, v1: FloatArray, V: FloatArray, A: FloatArray
) -> FloatArray:
    """Largest displacement reachable in exactly T ending at v1 (peak min(V, (AT+v0+v1)/2))."""
    vc = np.minimum(V, 0.5 * (A * T + v0 + v1))
    tc = np.maximum(T - (2.0 * vc - v0 - v1) / A, 0.0)
    return (2.0 * vc * vc - v0 * v0 - v1 * v1) / (2.0 * A) + vc * tc


def _x_lo(
    T: FloatArray, v0: FloatArray, v1: FloatArray, V: FloatArray, A: FloatArray
) -> FloatArray:
    """Smallest displacement reachable in exactly T ending at v1 (mirror image of :func:`_x_hi`)."""
    return -_x_hi(T, -v0, -v1, V, A)


def _x_tol(
    x0: FloatArray,
    x1: FloatArray,
    v0: FloatArray,
    v1: FloatArray,
    V: FloatArray,
    A: FloatArray,
    T: ArrayLike = 0.0,
    rtol: float = RTOL,
) -> FloatArray:
    """Position tolerance: ``rtol`` times the size of the terms whose round-off reaches D − X.

    That scale is |x0| + |x1| + (v_max + |v0| + |v1|)·(T + (|v0| + |v1|)/a_max); it vanishes with
    the speeds and the duration, so a tiny move from rest is never "feasible in no time".
    """
    speeds = np.abs(v0) + np.abs(v1)
    return rtol * (np.abs(x0) + np.abs(x1) + (V + speeds) * (np.asarray(T) + speeds / A))


def _rise_time(
    D: FloatArray, v0: FloatArray, v1: FloatArray, V: FloatArray, A: FloatArray
) -> FloatArray:
    """Time at which X_hi(T) climbs back to D on its rising branch (peak speed ≥ 0).

    Peak speed vc with tc = 0: vc² = A·D + (v0² + v1²)/2 and T = (2·vc − v0 − v1)/A; when that
    vc exceeds V the profile cruises at V: T = D/V + ((V − v0)² + (V − v1)²)/(2·A·V).
    """
    r = np.sqrt(np.maximum(A * D + 0.5 * (v0 * v0 + v1 * v1), 0.0))
    unsaturated = (2.0 * r - v0 - v1) / A
    saturated = D / V + ((V - v0) ** 2 + (V - v1) ** 2) / (2.0 * A * V)
    return np.where(r <= V, unsaturated, saturated)


def _dip_start(D: FloatArray, v0: FloatArray, v1: FloatArray, A: FloatArray) -> FloatArray:
    """Time at which X_hi(T) falls below D on its falling branch (peak −√(A·D+(v0²+v1²)/2))."""
    r = np.sqrt(np.maximum(A * D + 0.5 * (v0 * v0 + v1 * v1), 0.0))
    return (-2.0 * r - v0 - v1) / A


def _timing(
    D: FloatArray, v0: FloatArray, v1: FloatArray, V: FloatArray, A: FloatArray, xtol: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(T_min, T_a, T_b)``: minimum time and blocked open interval (NaN where there is none).

    H = {T : X_hi(T) < D} and L = {T : X_lo(T) > D} are intervals (X_hi convex, X_lo concave);
    the infeasible durations ≥ |v1−v0|/A are H ∪ L. When D > D_direct, H = [T0, T_min) and L is the
    blocked interval; when D < D_direct the roles swap; when D = D_direct (within xtol) T_min = T0
    and at most one of them is a "dip" after T0.
    """
    t0 = np.abs(v1 - v0) / A
    d_dir = _d_direct(v0, v1, A)
    above = d_dir + xtol < D
    below = d_dir - xtol > D
    rise_h = _rise_time(D, v0, v1, V, A)
    rise_l = _rise_time(-D, -v0, -v1, V, A)
    t_min = np.where(above, rise_h, np.where(below, rise_l, t0))

    sq = 0.5 * (v0 * v0 + v1 * v1)
    h_dip = (np.maximum(v0, v1) < 0.0) & (A * D + sq > 0.0) & ~above
    l_dip = (np.minimum(v0, v1) > 0.0) & (sq - A * D > 0.0) & ~below
    h_a = np.maximum(t0, _dip_start(D, v0, v1, A))
    l_a = np.maximum(t0, _dip_start(-D, -v0, -v1, A))
    gap_a = np.where(h_dip, h_a, np.where(l_dip, l_a, np.nan))
    gap_b = np.where(h_dip, rise_h, np.where(l_dip, rise_l, np.nan))
    empty = ~(gap_b > gap_a)
    gap_a = np.where(empty, np.nan, gap_a)
    gap_b = np.where(empty, np.nan, gap_b)
    return t_min, gap_a, gap_b


def _feasible(
    D: FloatArray,
    v0: FloatArray,
    v1: FloatArray,
    V: FloatArray,
    A: FloatArray,
    T: FloatArray,
    xtol: FloatArray,
) -> NDArray[np.bool_]:
    """Whether some admissible motion takes exactly T (X_lo(T) ≤ D ≤ X_hi(T), A·T ≥ |v1 − v0|)."""
    vtol = RTOL * (np.abs(v0) + np.abs(v1) + A * T)
    speed_ok = np.abs(v1 - v0) - vtol <= A * T
    return speed_ok & (_x_hi(T, v0, v1, V, A) >= D - xtol) & (_x_lo(T, v0, v1, V, A) <= D + xtol)


def _rising_root(
    D: FloatArray, v0: FloatArray, v1: FloatArray, A: FloatArray, T: FloatArray
) -> FloatArray:
    """Cruise speed vc ≥ max(v0, v1) of the three-phase profile of duration T and displacement D.

    X(vc) = −vc²/A + vc·(T + (v0+v1)/A) − (v0²+v1²)/(2A) = D, i.e. vc² − B·vc + c = 0 with
    B = A·T + v0 + v1, c = (v0²+v1²)/2 + A·D; the root with tc = (B − 2vc)/A ≥ 0 is the smaller one,
    computed without cancellation.
    """
    B = A * T + v0 + v1
    c = 0.5 * (v0 * v0 + v1 * v1) + A * D
    disc = B * B - 4.0 * c
    s = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        stable = 2.0 * c / (B + s)
    root = np.where(B > 0.0, stable, 0.5 * (B - s))
    # disc < 0: D is beyond X_hi(T) by round-off (or the tolerance): take the fastest profile
    return np.where(disc > 0.0, np.minimum(root, 0.5 * B), 0.5 * B)


def _cruise_speed(
    D: FloatArray, v0: FloatArray, v1: FloatArray, V: FloatArray, A: FloatArray, T: FloatArray
) -> FloatArray:
    """Cruise speed vc of the three-phase profile of exactly duration T (T must be feasible).

    X(vc) is non-decreasing, piecewise quadratic with breakpoints at min(v0,v1) and max(v0,v1);
    between them it is linear: X = D_direct + vc·(T − |v1−v0|/A).
    """
    lo = np.minimum(v0, v1)
    hi = np.maximum(v0, v1)
    tcm = np.maximum(T - (hi - lo) / A, 0.0)
    d_dir = _d_direct(v0, v1, A)
    up = d_dir + hi * tcm < D
    down = d_dir + lo * tcm > D
    vc_up = np.clip(_rising_root(D, v0, v1, A, T), hi, V)
    vc_down = np.clip(-_rising_root(-D, -v0, -v1, A, T), -V, lo)
    with np.errstate(divide="ignore", invalid="ignore"):
        vc_mid = np.where(tcm > 0.0, np.clip((D - d_dir) / tcm, lo, hi), hi)
    return np.where(up, vc_up, np.where(down, vc_down, vc_mid))


# --------------------------------------------------------------------------- public API


def _problem(
    names: Sequence[str],
    x0: ArrayLike,
    v0: ArrayLike,
    x1: ArrayLike,
    v1: ArrayLike,
    v_max: ArrayLike,
    a_max: ArrayLike,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Validate and broadcast ``(x0, v0, x1, v1, V, A)``; ``names``: the caller's argument names."""
    n_x0, n_v0, n_x1, n_v1, n_vm, n_am = names
    V = _positive(n_vm, v_max)
    A = _positive(n_am, a_max)
    xa = _array(n_x0, x0)
    xb = _array(n_x1, x1)
    va = _speed(n_v0, v0, V, n_vm)
    vb = _speed(n_v1, v1, V, n_vm)
    xa, va, xb, vb, V, A = np.broadcast_arrays(xa, va, xb, vb, V, A)
    return xa, va, xb, vb, V, A


_NAMES = ("x0", "v0", "x1", "v1", "v_max", "a_max")


def min_time(
    x0: ArrayLike, v0: ArrayLike, x1: ArrayLike, v1: ArrayLike, v_max: ArrayLike, a_max: ArrayLike
) -> float | FloatArray:
    """Minimum time (s) to go from (x0, v0) to (x1, v1) with |v| ≤ v_max and |a| ≤ a_max.

    Closed form. With D = x1 − x0 and D_direct = (v0 + v1)·|v1 − v0|/(2·a_max) (one constant
    acceleration from v0 to v1): if D > D_direct the profile accelerates to a peak speed
    vp = √(a_max·D + (v0² + v1²)/2) and decelerates to v1 (T = (2·vp − v0 − v1)/a_max), or, when
    vp > v_max, cruises at v_max (T = D/v_max + ((v_max−v0)² + (v_max−v1)²)/(2·a_max·v_max));
    D < D_direct is the mirror image; D = D_direct gives T = |v1 − v0|/a_max. This covers
    overshooting and coming back (e.g. v0 = v1 = −5, D > 0) and zero distance with different speeds.

    Raises ValueError, naming the argument, for non-finite inputs, v_max ≤ 0, a_max ≤ 0, or
    |v0|, |v1| > v_max·(1 + RTOL). Scalars in → float out; arrays broadcast → ndarray out.
    """
    xa, va, xb, vb, V, A = _problem(_NAMES, x0, v0, x1, v1, v_max, a_max)
    D = xb - xa
    t_min, _, _ = _timing(D, va, vb, V, A, _x_tol(xa, xb, va, vb, V, A, rtol=SNAP_RTOL))
    return _out(t_min, _all_scalar(x0, v0, x1, v1, v_max, a_max))


def blocked_interval(
    x0: ArrayLike, v0: ArrayLike, x1: ArrayLike, v1: ArrayLike, v_max: ArrayLike, a_max: ArrayLike
) -> tuple[float | FloatArray, float | FloatArray]:
    """The open interval ``(T_a, T_b)`` (s) of durations > min_time that are *not* feasible.

    Returns ``(nan, nan)`` where there is none. Durations T with ``min_time ≤ T ≤ T_a`` or
    ``T ≥ T_b`` are feasible. A blocked interval needs v0 and v1 of one sign (both non-zero); e.g.
    rest-to-rest motions never have one. Same validation and broadcasting as :func:`min_time`.
    """
    xa, va, xb, vb, V, A = _problem(_NAMES, x0, v0, x1, v1, v_max, a_max)
    _, gap_a, gap_b = _timing(xb - xa, va, vb, V, A, _x_tol(xa, xb, va, vb, V, A, rtol=SNAP_RTOL))
    scalar = _all_scalar(x0, v0, x1, v1, v_max, a_max)
    return _out(gap_a, scalar), _out(gap_b, scalar)


def feasible_duration(
    x0: ArrayLike,
    v0: ArrayLike,
    x1: ArrayLike,
    v1: ArrayLike,
    v_max: ArrayLike,
    a_max: ArrayLike,
    T: ArrayLike,
) -> bool | NDArray[np.bool_]:
    """Whether a motion within |v| ≤ v_max, |a| ≤ a_max takes (x0, v0) to (x1, v1) in exactly T (s).

    True iff a_max·T ≥ |v1 − v0| and X_lo(T) ≤ x1 − x0 ≤ X_hi(T), where X_hi/X_lo are the largest
    and smallest displacements reachable in T ending at v1 (tolerance RTOL). Equivalent to
    ``T ≥ min_time`` and T outside :func:`blocked_interval`. ValueError (naming the argument) on bad
    input, including T < 0.
    """
    xa, va, xb, vb, V, A = _problem(_NAMES, x0, v0, x1, v1, v_max, a_max)
    TT = _non_negative("T", T)
    xa, va, xb, vb, V, A, TT = np.broadcast_arrays(xa, va, xb, vb, V, A, TT)
    ok = _feasible(xb - xa, va, vb, V, A, TT, _x_tol(xa, xb, va, vb, V, A, TT))
    return _out(ok, _all_scalar(x0, v0, x1, v1, v_max, a_max, T))


def delay_for(
    theta_prev: ArrayLike,
    omega_prev: ArrayLike,
    theta_next: ArrayLike,
    omega_next: ArrayLike,
    dt: ArrayLike,
    omega_max: ArrayLike,
    alpha_max: ArrayLike,
) -> float | FloatArray:
    """Smallest delay d ≥ 0 (s) such that the table can go from one state to the next in dt + d.

    0 when a motion of exactly ``dt`` exists, which includes every eq. 34–35 step
    (ω_next = ω_prev + α·dt, θ_next = θ_prev + ω_prev·dt + α·dt²/2) with |α| ≤ α_max, |ω| ≤ ω_max;
    otherwise ``min_time − dt`` when dt is too short, or ``T_b − dt`` when dt falls inside the
    blocked interval ``(T_a, T_b)``. The motion itself is ``profile(..., duration=dt + d)``.
    Angles are unwrapped (θ_next − θ_prev is the rotation). For step 0 of a plan (the table goes
    from the initial state to step 0's state during the delay alone), pass ``dt=0``.
    ValueError (naming the argument) on bad input, including dt < 0.
    """
    names = ("theta_prev", "omega_prev", "theta_next", "omega_next", "omega_max", "alpha_max")
    xa, va, xb, vb, V, A = _problem(
        names, theta_prev, omega_prev, theta_next, omega_next, omega_max, alpha_max
    )
    T = _non_negative("dt", dt)
    xa, va, xb, vb, V, A, T = np.broadcast_arrays(xa, va, xb, vb, V, A, T)
    D = xb - xa
    ok = _feasible(D, va, vb, V, A, T, _x_tol(xa, xb, va, vb, V, A, T))
    t_min, gap_a, gap_b = _timing(D, va, vb, V, A, _x_tol(xa, xb, va, vb, V, A, rtol=SNAP_RTOL))
    in_gap = (gap_a < T) & (gap_b > T)
    d = np.where(ok, 0.0, np.where(t_min > T, t_min - T, np.where(in_gap, gap_b - T, 0.0)))
    d = np.maximum(d, 0.0)
    return _out(
        d, _all_scalar(theta_prev, omega_prev, theta_next, omega_next, dt, omega_max, alpha_max)
    )


def periodic_delta(
    theta_to: ArrayLike, theta_from: ArrayLike, period: float = 360.0
) -> float | FloatArray:
    """Signed shortest angular difference ``theta_to − theta_from`` modulo ``period``.

    The result r satisfies r ≡ theta_to − theta_from (mod period) and −period/2 ≤ r ≤ period/2
    (an exact half turn gives −period/2 up to round-off). Units are those of the inputs (default
    period 360 for degrees; pass 2π for radians). Vectorised.
    """
    p = float(_positive("period", period))
    a = _array("theta_to", theta_to)
    b = _array("theta_from", theta_from)
    r = np.mod(a - b + 0.5 * p, p) - 0.5 * p
    return _out(r, _all_scalar(theta_to, theta_from))


@dataclass(frozen=True)
class Profile:
    """Piecewise-constant-acceleration motion starting at position ``x0`` with velocity ``v0``.

    ``phases`` is a tuple of ``(duration, acceleration)`` pairs (durations > 0), in the units of
    the call that built it (s and deg/s² or rad/s²).
    """

    x0: float
    v0: float
    phases: tuple[tuple[float, float], ...]

    @property
    def total_time(self) -> float:
        """Duration of the motion (s)."""
        return float(sum(duration for duration, _ in self.phases))

    def _knots(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Start time, position, velocity and acceleration of each phase, plus a final a = 0 one."""
        durations = np.array([d for d, _ in self.phases], dtype=float)
        accels = np.array([a for _, a in self.phases] + [0.0], dtype=float)
        starts = np.concatenate(([0.0], np.cumsum(durations)))
        v = np.empty(len(starts))
        x = np.empty(len(starts))
        v[0], x[0] = self.v0, self.x0
        for i, (d, a) in enumerate(zip(durations, accels[:-1], strict=True)):
            v[i + 1] = v[i] + a * d
            x[i + 1] = x[i] + v[i] * d + 0.5 * a * d * d
        return starts, x, v, accels

    def sample(
        self, t: ArrayLike
    ) -> tuple[float | FloatArray, float | FloatArray, float | FloatArray]:
        """Position, velocity and acceleration at time(s) ``t`` ≥ 0 (s) from the start.

        The acceleration is right-continuous (at a phase boundary it is the next phase's). After
        ``total_time`` the motion continues at the final velocity with zero acceleration.
        """
        tt = _non_negative("t", t)
        starts, x, v, accels = self._knots()
        k = np.searchsorted(starts, tt, side="right") - 1
        tau = tt - starts[k]
        a = accels[k]
        pos = x[k] + v[k] * tau + 0.5 * a * tau * tau
        vel = v[k] + a * tau
        scalar = np.ndim(t) == 0
        return _out(pos, scalar), _out(vel, scalar), _out(a, scalar)

    def end_state(self) -> tuple[float, float]:
        """Position and velocity at ``total_time``."""
        _, x, v, _ = self._knots()
        return float(x[-1]), float(v[-1])


def profile(
    x0: float,
    v0: float,
    x1: float,
    v1: float,
    v_max: float,
    a_max: float,
    duration: float | None = None,
) -> Profile:
    """Three-phase motion from (x0, v0) to (x1, v1) in ``min_time`` or in exactly ``duration`` (s).

    The profile accelerates at ±a_max from v0 to a cruise speed vc (|vc| ≤ v_max), cruises, and
    accelerates at ±a_max from vc to v1. For a given duration T, vc is found in closed form: the
    displacement X(vc) is non-decreasing and piecewise quadratic in vc (breakpoints min/max(v0, v1),
    linear between them), so one quadratic or linear equation is solved.

    Not every duration ≥ min_time is feasible when v0 and v1 are non-zero and of one sign (see
    :func:`blocked_interval`); such a ``duration`` raises ValueError, as do a negative duration and
    every bad input of :func:`min_time`. Scalars only.
    """
    for name, value in (
        ("x0", x0),
        ("v0", v0),
        ("x1", x1),
        ("v1", v1),
        ("v_max", v_max),
        ("a_max", a_max),
        ("duration", duration),
    ):
        if value is not None and np.ndim(value) != 0:
            raise ValueError(f"{name} must be a scalar, got an array")
    xa, va, xb, vb, V, A = _problem(_NAMES, x0, v0, x1, v1, v_max, a_max)
    D = xb - xa
    t_min, gap_a, gap_b = _timing(D, va, vb, V, A, _x_tol(xa, xb, va, vb, V, A, rtol=SNAP_RTOL))
    if duration is None:
        T = t_min
    else:
        T = _non_negative("duration", duration)
        if not _feasible(D, va, vb, V, A, T, _x_tol(xa, xb, va, vb, V, A, T)):
            gap = (
                ""
                if np.isnan(gap_a)
                else f"; durations in ({float(gap_a)!r}, {float(gap_b)!r}) are blocked"
            )
            raise ValueError(
                f"duration={float(T)!r} is not feasible: the minimum time is {float(t_min)!r}{gap}"
            )
    vc = float(_cruise_speed(D, va, vb, V, A, T))
    v_start, v_end, acc, total = float(va), float(vb), float(A), float(T)
    t1 = abs(vc - v_start) / acc
    t3 = abs(v_end - vc) / acc
    tc = max(total - t1 - t3, 0.0)
    candidates = (
        (t1, float(np.copysign(acc, vc - v_start))),
        (tc, 0.0),
        (t3, float(np.copysign(acc, v_end - vc))),
    )
    phases = tuple((d, a) for d, a in candidates if d > 0.0)
    return Profile(x0=float(xa), v0=v_start, phases=phases)
