"""``ray_shooting``: the ray-shooting heuristic (paper, section 4.4, Algorithm 2), improved.

At every step k the planner *shoots rays*: open-loop table motions from the current state over
the next L = min(p, n_known−1−k) steps (locations k+1 … k+L), built from the accelerations of
the set A of eq. 43. Each ray is priced like the path cost (eq. 42 per step, interface units)::

    C_ray = Σ_{m=1}^{L} (k_a·α[m−1]² + k_w·ω[m]² + 1 − f[m])  +  V_{k+L}(θ[L])

with f read from the map columns at the ray's continuous angles
(:func:`scand.planning.sampling.sample_columns`) and V a terminal cost (below). The first
acceleration of the cheapest ray is applied from k to k+1; at k+1 everything is shot again
(receding horizon). Where that ray's next step is out of range the planner falls back to
:func:`scand.planning.fallback.rotate_out_of_range` (Algorithm 1).

What differs from the paper (``docs/planners.md`` gives the reasons and the measurements):

* **Speed saturation.** A ray never exceeds ω_max: in the step where ``|ω|`` would pass ω_max
  its acceleration is cut so that ω lands on ±ω_max, and from there it cruises (α = 0). The
  answer (the first step's α) is cut the same way, so it always respects ω_max.
* **Forbidden area.** A ray that meets an unreachable angle stops there and costs its reached
  steps, plus ``C_obs``, plus each step it did not reach (the hit one included) at the most a
  step can cost (f = 0, |α| = α_max, |ω| = ω_max). The paper adds ``C_obs`` alone, which
  rewards hitting *early* (fewer steps summed); here reaching a step never costs more than
  not reaching it, so of two rays alike until the earlier hit, the one that hits later wins.
* **Ray shapes.** Each acceleration a of A gives the paper's ray (a held over all L steps)
  and, for each first segment m1 in :data:`FIRST_SEGMENTS`, a ray that holds a for m1 steps
  and then *coasts* (α = 0) or *brakes* to rest (rate ``max(|a|, a0)``).
* **Replayed plan.** The previous step's best ray, one step on, is shot again, alone and with
  small changes (a box or a doublet of a small acceleration over its first steps). This keeps
  the plan consistent from step to step and refines it a little at every step.
* **Terminal cost.** :class:`CostToGo`: a relaxed cost-to-go ``V`` of the known path beyond
  the ray (least Σ (1 − f) for a table that moves ≤ ω_max·Δt per step, nothing else priced),
  so that rays see which end angles lead to good columns beyond the lookahead. Its tables
  are built ahead, :attr:`CostToGo.per_step` columns a step, while the current one is used
  (double buffering): no step but a path's first computes a whole table.
* **Pruning, vectorised.** All rays form ``(n_rays, L)`` arrays. The replayed and the
  zero-acceleration rays are priced first; their cost bounds the rest. A ray whose lower
  bound (its α/ω cost plus, per step, 1 − the best f of that column) exceeds it is never
  sampled; the others are sampled chunk by chunk (8, 16, 32, … columns) and stop once their
  partial cost plus the bound of their remaining steps exceeds the best final cost; no ray
  step is sampled once no ray is live. Pruning never changes the cheapest ray. The map is
  read through :class:`~scand.planning.sampling.PackedColumns` (each column one contiguous
  row, read with flat takes), which the planner keeps from step to step, adding one column a
  step; the rays' shape-only parts are computed once per length. These change no bit of any
  price (the tests check them against the plain formulas).
* **Range check.** The next step is checked on the map, and exactly (``Maps.value_at``, an IK
  evaluation on a real map) only where a row next to it is unreachable.

Units: rad, rad/s, rad/s², s inside; options in interface units (deg/s²), costs in cost units.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.cost import Weights
from scand.planning.fallback import next_state, rotate_out_of_range
from scand.planning.interface import Maps, StepContext, StepResult, TableState
from scand.planning.sampling import PackedColumns, row_coordinate, split_rows

__all__ = [
    "DEFAULTS",
    "FIRST_SEGMENTS",
    "CostToGo",
    "RayCosts",
    "RayShooting",
    "RayShootingOptions",
    "Rays",
    "acceleration_set",
    "evaluate_rays",
    "max_step_cost",
    "perturbations",
    "ray_family",
    "replay_rays",
    "shoot_rays",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

PLANNER = "ray_shooting"

#: Default options (interface units), as in ``[planners.ray_shooting]`` of the default config.
DEFAULTS: Mapping[str, Any] = {"lookahead": 70, "a0": 0.5, "rho": 1.5, "c_obs": 1000.0}

#: Lengths (steps) of the first segment of the shaped rays; the paper's ray (the acceleration
#: held over the whole ray) is always shot as well. Lengths ≥ the ray's length are dropped.
FIRST_SEGMENTS: tuple[int, ...] = (3, 10, 30)

#: Ray shapes: the paper's (HOLD the acceleration), hold it for a first segment and then COAST
#: (α = 0) or BRAKE to rest, and REPLAY (the previous best ray, possibly changed).
HOLD, COAST, BRAKE, REPLAY = 0, 1, 2, 3

#: Changes tried on the replayed ray: the smallest non-zero accelerations of A (this many
#: magnitudes, both signs), as a box or a doublet over each of these first segments (steps).
CHANGE_MAGNITUDES = 4
CHANGE_SEGMENTS: tuple[int, ...] = (2, 5, 10)

#: The terminal cost-to-go (0: none): a table covers CTG_HORIZON + CTG_REFRESH columns
#: beyond the ray's end where it falls due, and falls due once it covers fewer than
#: CTG_HORIZON − CTG_REFRESH + 1 (every 2·CTG_REFRESH steps on a known path), or once the
#: growing path has passed its anchor by CTG_REFRESH columns (see :class:`CostToGo`). The
#: next table is built ahead over the CTG_REFRESH // 2 steps before, so the planner reads map
#: columns up to p + CTG_HORIZON + CTG_REFRESH + CTG_REFRESH // 2 steps ahead.
CTG_HORIZON = 150
CTG_REFRESH = 50

#: Columns read per chunk while pricing: 8, then 16, 32, … (the granularity of pruning).
FIRST_CHUNK = 8

#: A step stops pricing (and answers with its cheapest priced ray) this long before the
#: instant its answer is needed (``StepContext.answer_by``): at most STOP_MARGIN_S, and at
#: most STOP_MARGIN_SHARE of its whole budget. The margin covers the rest of the step (the
#: range check, which may run IK) and the answer's way to the loop's thread.
STOP_MARGIN_S = 1e-3
STOP_MARGIN_SHARE = 0.15

_RAD2DEG = 180.0 / math.pi


# --------------------------------------------------------------------------- options


def _option_error(name: str, message: str, value: object) -> ValueError:
    return ValueError(f"planner {PLANNER}: option {name!r} {message}, got {value!r}")


def _real(options: Mapping[str, Any], name: str) -> float:
    value = options[name]
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise _option_error(name, "must be a number", value)
    if not math.isfinite(value):
        raise _option_error(name, "must be finite", value)
    return float(value)


@dataclass(frozen=True)
class RayShootingOptions:
    """The validated ``[planners.ray_shooting]`` options."""

    lookahead: int
    """p: how many steps ahead each ray looks (steps, ≥ 1)."""
    a0: float
    """Smallest non-zero acceleration of the set A (deg/s², > 0, ≤ α_max)."""
    rho: float
    """Ratio of successive accelerations of A (dimensionless, > 1)."""
    c_obs: float
    """Penalty C_obs of a ray that meets the forbidden area (cost units, ≥ 0)."""

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any] | None, alpha_max_deg: float
                     ) -> RayShootingOptions:
        """Validate ``options`` (missing ones take :data:`DEFAULTS`); ``alpha_max_deg`` is the
        cell's α_max (deg/s²). Raises ValueError naming the planner and the option."""
        given = dict(options or {})
        unknown = sorted(set(given) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"planner {PLANNER}: unknown option(s) {', '.join(unknown)} "
                             f"(known: {', '.join(DEFAULTS)})")
        merged = {**DEFAULTS, **given}
        lookahead = merged["lookahead"]
        if isinstance(lookahead, bool) or not isinstance(lookahead, int | np.integer):
            raise _option_error("lookahead", "must be an integer number of steps", lookahead)
        if lookahead < 1:
            raise _option_error("lookahead", "must be ≥ 1", lookahead)
        a0 = _real(merged, "a0")
        if not 0.0 < a0 <= alpha_max_deg:
            raise _option_error("a0", f"must be > 0 and ≤ alpha_max ({alpha_max_deg:g} deg/s²)",
                                a0)
        rho = _real(merged, "rho")
        if rho <= 1.0:
            raise _option_error("rho", "must be > 1", rho)
        c_obs = _real(merged, "c_obs")
        if c_obs < 0.0:
            raise _option_error("c_obs", "must be ≥ 0", c_obs)
        return cls(int(lookahead), a0, rho, c_obs)


# --------------------------------------------------------------------------- eq. 43


def acceleration_set(a0: float, rho: float, alpha_max: float) -> FloatArray:
    """The acceleration set A of eq. 43, sorted: ``0, ±a0, ±ρ·a0, ±ρ²·a0, … , ±α_max``.

    Every ``ρ^i·a0`` below α_max is taken (one within a relative 1e-9 of α_max counts as
    α_max), then ±α_max itself: ``2·(⌈log(α_max/a0)/log ρ⌉ + 1) + 1`` values. Units are those
    of the inputs (deg/s² or rad/s²). With the defaults (a0 = 0.5 deg/s², ρ = 1.5,
    α_max = 20 deg/s²) A has 23 values: 0, ±0.5·1.5^i for i = 0 … 9 (up to ±19.22) and ±20.
    """
    if not (math.isfinite(a0) and math.isfinite(rho) and math.isfinite(alpha_max)):
        raise ValueError("acceleration_set: a0, rho and alpha_max must be finite")
    if not (0.0 < a0 <= alpha_max and rho > 1.0):
        raise ValueError(f"acceleration_set: need 0 < a0 ≤ alpha_max and rho > 1, got "
                         f"a0={a0!r}, rho={rho!r}, alpha_max={alpha_max!r}")
    mags: list[float] = []
    a = a0
    while a < alpha_max * (1.0 - 1e-9):
        mags.append(a)
        a *= rho
    mags.append(alpha_max)
    pos = np.array(mags)
    return np.concatenate((-pos[::-1], [0.0], pos))


def max_step_cost(weights: Weights, omega_max: float, alpha_max: float) -> float:
    """The most one step can cost (eq. 42 with f = 0, |α| = α_max, |ω| = ω_max; cost units).

    ``omega_max`` (rad/s) and ``alpha_max`` (rad/s²) are converted to deg for the weights.
    """
    a = alpha_max * _RAD2DEG
    w = omega_max * _RAD2DEG
    return 1.0 + weights.k_a * a * a + weights.k_w * w * w


# --------------------------------------------------------------------------- rays


@dataclass(frozen=True)
class Rays:
    """A batch of open-loop table motions over L steps from one state (rad, rad/s, rad/s²).

    Row r is one ray: ``accel[r]`` (its acceleration from A; NaN for REPLAY), ``shape[r]``,
    ``segment[r]`` (steps of its first segment); ``theta``, ``omega`` ``(n, L+1)`` (column 0
    is the start state, column m the state at step k+m) and ``alpha`` ``(n, L)`` (applied from
    k+m to k+m+1). Consecutive states obey eqs. 34–35 exactly, within ω_max and α_max.
    """

    accel: FloatArray
    shape: IntArray
    segment: IntArray
    theta: FloatArray
    omega: FloatArray
    alpha: FloatArray

    @property
    def n(self) -> int:
        """Number of rays."""
        return int(self.accel.shape[0])

    @property
    def length(self) -> int:
        """Steps of every ray (L)."""
        return int(self.alpha.shape[1])

    def join(self, other: Rays) -> Rays:
        """These rays followed by ``other`` (same length)."""
        return Rays(*(np.concatenate((getattr(self, name), getattr(other, name)))
                      for name in ("accel", "shape", "segment", "theta", "omega", "alpha")))


def ray_family(accels: FloatArray, length: int, segments: tuple[int, ...] = FIRST_SEGMENTS
               ) -> tuple[FloatArray, IntArray, IntArray]:
    """``(accel, shape, segment)`` of the shaped rays shot over ``length`` steps.

    For each acceleration a of ``accels``: HOLD (the paper's ray), and for each first segment
    shorter than ``length`` a COAST and a BRAKE ray; for a = 0 only BRAKE (its COAST ray is
    the HOLD ray). With the default A (23 values), p = 70 and 3 segments: 158 rays.
    """
    segs = [m for m in segments if 0 < m < length]
    acc: list[float] = []
    shp: list[int] = []
    seg: list[int] = []
    for a in accels:
        acc.append(float(a))
        shp.append(HOLD)
        seg.append(length)
        for m in segs:
            for s in (COAST, BRAKE) if a != 0.0 else (BRAKE,):
                acc.append(float(a))
                shp.append(s)
                seg.append(m)
    return np.array(acc), np.array(shp, dtype=np.intp), np.array(seg, dtype=np.intp)


def _shaped_constants(accel: FloatArray, shape: IntArray, segment: IntArray, length: int,
                      dt: float, brake_min: float
                      ) -> tuple[FloatArray, IntArray, IntArray, IntArray, FloatArray]:
    """What the shaped rays' speeds owe to their shape alone (not to the start state):
    ``(ramp, seg_at, brake_at, brake_ray, brake_drop)``.

    ``ramp`` ``(n, L+1)``: ``a·Δt·min(m, m1)`` (rad/s), the speed gained over the first
    segment; ``seg_at``: flat index of each ray's step m1 in ``(n, L+1)``; ``brake_at``: flat
    indices of the BRAKE rays' steps after m1, ``brake_ray`` their ray and ``brake_drop`` the
    speed lost by then, ``max(|a|, brake_min)·Δt·(m − m1)`` (rad/s). Each is computed with the
    very operations of :func:`shoot_rays`' closed form, so the speeds come out bit for bit."""
    m = np.arange(length + 1, dtype=float)[None, :]
    a = accel[:, None]
    seg = np.minimum(segment, length)
    m1 = seg[:, None].astype(float)
    ramp = a * dt * np.minimum(m, m1)
    n = accel.shape[0]
    seg_at = np.arange(n) * (length + 1) + seg
    after = (m > m1) & (shape[:, None] == BRAKE)
    drop = (np.maximum(np.abs(a), brake_min) * dt) * np.maximum(m - m1, 0.0)
    brake_at = np.flatnonzero(after)
    return ramp, seg_at, brake_at, brake_at // (length + 1), drop.reshape(-1)[brake_at]


def _shaped_speeds(out: FloatArray, omega0: float, omega_max: float,
                   consts: tuple[FloatArray, IntArray, IntArray, IntArray, FloatArray]) -> None:
    """Write the shaped rays' speeds ``(n, L+1)`` (rad/s) from ``omega0`` into ``out`` (C
    contiguous), from :func:`_shaped_constants`."""
    ramp, seg_at, brake_at, brake_ray, brake_drop = consts
    np.add(ramp, omega0, out=out)
    np.clip(out, -omega_max, omega_max, out=out)
    flat = out.reshape(-1)
    w1 = flat.take(seg_at).take(brake_ray)  # the speed at the end of each first segment
    braked = np.abs(w1)
    braked -= brake_drop
    np.maximum(braked, 0.0, out=braked)
    braked *= np.sign(w1)
    flat[brake_at] = braked


def _replay_speeds(out: FloatArray, omega0: float, tail: FloatArray, deltas: FloatArray,
                   dt: float, omega_max: float, alpha_max: float) -> None:
    """Write the speeds ``(n, L+1)`` (rad/s) of the replayed rays ``tail + deltas[r]`` (see
    :func:`replay_rays`) from ``omega0`` into ``out``."""
    alpha = np.add(deltas, tail)
    np.clip(alpha, -alpha_max, alpha_max, out=alpha)
    out[:, 0] = omega0
    speeds = out[:, 1:]
    np.cumsum(alpha, axis=1, out=speeds)
    speeds *= dt
    speeds += omega0
    np.clip(out, -omega_max, omega_max, out=out)


def shoot_rays(
    state: TableState,
    accel: FloatArray,
    shape: IntArray,
    segment: IntArray,
    length: int,
    dt: float,
    omega_max: float,
    brake_min: float,
) -> Rays:
    """The rays ``(accel, shape, segment)`` (see :func:`ray_family`) from ``state`` over
    ``length`` steps of ``dt`` (s), saturating at ``omega_max`` (rad/s).

    First segment (steps 1 … m1; HOLD: all of them): ``ω[m] = clip(ω0 + a·m·Δt, ±ω_max)``
    (the speed is monotone, so once it reaches ±ω_max the ray cruises there). Then COAST keeps
    ω[m1], BRAKE moves |ω| down to 0 at the rate ``max(|a|, brake_min)`` (rad/s²) and rests.
    α is ``Δω/Δt`` and θ follows eq. 35 (``θ[m+1] = θ[m] + (ω[m] + ω[m+1])·Δt/2``).
    """
    omega = np.empty((accel.shape[0], length + 1))
    _shaped_speeds(omega, state.omega, omega_max,
                   _shaped_constants(accel, shape, segment, length, dt, brake_min))
    theta, alpha = _integrate_speeds(state.theta, omega, dt)
    return Rays(accel, shape, segment, theta, omega, alpha)


def _integrate_speeds(theta0: float, omega: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """``(theta, alpha)`` of speed sequences ``omega`` ``(n, L+1)`` (eqs. 34–35 exactly)."""
    alpha = np.subtract(omega[:, 1:], omega[:, :-1])
    alpha /= dt
    theta = np.empty_like(omega)
    theta[:, 0] = theta0
    steps = np.add(omega[:, :-1], omega[:, 1:])
    steps *= 0.5 * dt
    np.cumsum(steps, axis=1, out=steps)
    np.add(steps, theta0, out=theta[:, 1:])
    return theta, alpha


def perturbations(accels: FloatArray, length: int, magnitudes: int = CHANGE_MAGNITUDES,
                  segments: tuple[int, ...] = CHANGE_SEGMENTS) -> FloatArray:
    """Changes ``(n, length)`` (rad/s²) tried on the replayed ray: none (row 0), and for each
    of the ``magnitudes`` smallest non-zero |a| of ``accels`` (both signs) and each first
    segment m1: a *box* (a over steps 0 … m1−1) and a *doublet* (then −a over m1 … 2·m1−1: the
    same end speed, the angle shifted). With the defaults: 49 rows."""
    pos = np.sort(accels[accels > 0.0])[:magnitudes]
    amps = np.concatenate((-pos, pos))
    steps = np.arange(length)
    rows = [np.zeros((1, length))]
    for m in (s for s in segments if 0 < s < length):
        box = (steps < m).astype(float)
        doublet = box - ((steps >= m) & (steps < 2 * m))
        rows.append(amps[:, None] * box[None, :])
        rows.append(amps[:, None] * doublet[None, :])
    return np.concatenate(rows)


def replay_rays(state: TableState, tail: FloatArray, deltas: FloatArray, dt: float,
                omega_max: float, alpha_max: float) -> Rays:
    """Rays applying ``tail + deltas[r]`` (rad/s²) from ``state``: ``tail`` ``(L,)`` is the
    previous step's best ray one step on, ``deltas`` ``(n, L)`` the changes. The accelerations
    are clipped to ±α_max, then the speeds to ±ω_max (clipping is 1-Lipschitz, so the speed
    steps still respect α_max). Their shape is REPLAY, their ``accel`` NaN."""
    n, length = deltas.shape
    omega = np.empty((n, length + 1))
    _replay_speeds(omega, state.omega, tail, deltas, dt, omega_max, alpha_max)
    theta, alpha_out = _integrate_speeds(state.theta, omega, dt)
    return Rays(np.full(n, np.nan), np.full(n, REPLAY, dtype=np.intp),
                np.full(n, length, dtype=np.intp), theta, omega, alpha_out)


class _Family:
    """The rays of one length L as the planner shoots them: the shaped family of
    :func:`ray_family`, then (when a plan is replayed) the replayed ray and its changes
    (:func:`perturbations`), with everything that does not depend on the state precomputed
    (:func:`_shaped_constants`). :meth:`shoot` gives the same rays, bit for bit, as
    :func:`shoot_rays` joined with :func:`replay_rays`, in one set of arrays."""

    def __init__(self, accels: FloatArray, length: int, dt: float, brake_min: float) -> None:
        self.length = length
        self.accel, self.shape, self.segment = ray_family(accels, length)
        self.changes = perturbations(accels, length)
        self.n_shaped = int(self.accel.shape[0])
        self.consts = _shaped_constants(self.accel, self.shape, self.segment, length, dt,
                                        brake_min)
        n_c = self.changes.shape[0]
        self.replayed = (np.concatenate((self.accel, np.full(n_c, np.nan))),
                         np.concatenate((self.shape, np.full(n_c, REPLAY, dtype=np.intp))),
                         np.concatenate((self.segment, np.full(n_c, length, dtype=np.intp))))
        for a in (self.accel, self.shape, self.segment, self.changes, *self.replayed):
            a.flags.writeable = False
        zero = int(np.flatnonzero((self.accel == 0.0) & (self.shape == HOLD))[0])
        #: The rays priced first: the zero-acceleration HOLD ray (and the unchanged replay).
        self.first = np.array([zero], dtype=np.intp)
        self.first_replayed = np.array([zero, self.n_shaped], dtype=np.intp)

    def shoot(self, state: TableState, tail: FloatArray | None, dt: float, omega_max: float,
              alpha_max: float) -> Rays:
        """This step's rays from ``state``; the replayed ones too where ``tail`` (the previous
        best ray's remaining accelerations, rad/s², ``(L,)``) is given."""
        n_s = self.n_shaped
        n = n_s + (0 if tail is None else self.changes.shape[0])
        omega = np.empty((n, self.length + 1))
        _shaped_speeds(omega[:n_s], state.omega, omega_max, self.consts)
        if tail is not None:
            _replay_speeds(omega[n_s:], state.omega, tail, self.changes, dt, omega_max,
                           alpha_max)
        theta, alpha = _integrate_speeds(state.theta, omega, dt)
        accel, shape, segment = ((self.accel, self.shape, self.segment) if tail is None
                                 else self.replayed)
        return Rays(accel, shape, segment, theta, omega, alpha)


# --------------------------------------------------------------------------- pricing


@dataclass(frozen=True)
class RayCosts:
    """The price of every ray of one step (cost units, eq. 42 summed over the ray).

    ``cost`` ``(n,)``: the ray's cost (inf where it was pruned); ``reach`` ``(n,)``: steps it
    reached before the forbidden area (L when it is complete; meaningless where pruned);
    ``pruned`` ``(n,)``: it stopped because it could not beat the best cost; ``columns``: how
    many columns ahead some ray was sampled; ``sampled``: how many ray steps were sampled;
    ``unpriced``: rays still being priced when the time ran out (``stop_at`` of
    :func:`evaluate_rays`; their cost is inf, and they are not ``pruned``).
    """

    cost: FloatArray
    reach: IntArray
    pruned: BoolArray
    columns: int
    sampled: int
    unpriced: int = 0

    @property
    def best(self) -> int:
        """Index of the cheapest ray (the first one on ties)."""
        return int(np.argmin(self.cost))


@functools.cache
def _chunks(length: int, first: int = FIRST_CHUNK) -> tuple[tuple[int, int], ...]:
    """Column ranges ``[s, e)`` of 0 … length in chunks of ``first``, ``2·first``, ``4·first``…"""
    out: list[tuple[int, int]] = []
    s, size = 0, first
    while s < length:
        e = min(length, s + size)
        out.append((s, e))
        s, size = e, 2 * size
    return tuple(out)


@dataclass
class _Pricing:
    """Working arrays of :func:`evaluate_rays` (cost units)."""

    theta: FloatArray       # (n, L+1) the rays' angles (rad)
    window: PackedColumns   # the map columns j0 … j0+L−1
    j0: int
    aw: FloatArray          # (n, L) α/ω cost of each ray step
    rest: FloatArray        # (n, L+1) α/ω cost of the steps after m (lower bound of the rest)
    c_obs: float
    c_unreached: float
    final: FloatArray       # (n,) final cost, inf while unknown
    terminal: FloatArray | None
    reach: IntArray
    pruned: BoolArray
    within: tuple[float, float]  # bounds of theta (rad)
    columns: int = 0
    sampled: int = 0
    unpriced: int = 0

    def sweep(self, rows: IntArray, chunks: tuple[tuple[int, int], ...],
              stop_at: float = math.inf, clock: Callable[[], float] = time.perf_counter
              ) -> None:
        """Price the rays ``rows`` (ascending indices) over column ranges ``chunks``, pruning
        the live ones against the best final cost after each (in place). Before each chunk,
        once ``clock()`` has reached ``stop_at`` (s), the live rays are left unpriced."""
        L = self.aw.shape[1]
        idx = rows  # the live rays
        part = np.zeros(idx.size)  # their cost so far
        best = float(self.final.min())
        timed = stop_at < math.inf
        for s, e in chunks:
            if idx.size == 0:
                return
            if timed and clock() >= stop_at:
                self.unpriced += idx.size
                return
            self.columns = max(self.columns, e)
            self.sampled += idx.size * (e - s)
            fv, code, w = self.window.read(self.theta[idx, 1 + s:1 + e], self.j0 + s,
                                           self.within)
            # the step costs, summed along the chunk, plus what came before (the additions in
            # the order of the definition's, so the sums are the same to the last bit)
            csum = self.aw[idx, s:e]
            csum += 1.0
            csum -= fv
            np.cumsum(csum, axis=1, out=csum)
            csum += part[:, None]
            # all reachable: both rows around every angle are (or the row it is on)
            if code.min() == 2 or (ok := code > (w > 0.0)).all():
                go, part = idx, csum[:, -1]
            else:
                hit = ~ok.all(axis=1)
                h = idx[hit]
                first = np.argmin(ok[hit], axis=1)  # chunk column of the first unreachable step
                before = np.where(first > 0, csum[hit, np.maximum(first - 1, 0)], part[hit])
                reach = s + first
                self.reach[h] = reach
                final = before + self.c_obs + (L - reach) * self.c_unreached
                self.final[h] = final
                best = min(best, float(final.min()))
                keep = ~hit
                go, part = idx[keep], csum[keep, -1]
            over = part + self.rest[go, e] > best
            if over.any():
                self.pruned[go[over]] = True
                keep = ~over
                go, part = go[keep], part[keep]
            idx = go
        self.final[idx] = part + (0.0 if self.terminal is None else self.terminal[idx])


def _step_costs(rays: Rays, weights: Weights) -> FloatArray:
    """``k_a·α[m−1]² + k_w·ω[m]²`` of each ray step ``(n, L)`` (α in deg/s², ω in deg/s)."""
    a_deg = np.multiply(rays.alpha, _RAD2DEG)
    aw = np.multiply(a_deg, weights.k_a)
    aw *= a_deg
    w_deg = np.multiply(rays.omega[:, 1:], _RAD2DEG, out=a_deg)
    w2 = np.multiply(w_deg, weights.k_w)
    w2 *= w_deg
    aw += w2
    return aw


def evaluate_rays(
    rays: Rays,
    maps: Maps,
    j0: int,
    weights: Weights,
    c_obs: float,
    c_unreached: float,
    first: IntArray | None = None,
    terminal: FloatArray | None = None,
    window: PackedColumns | None = None,
    stop_at: float = math.inf,
    clock: Callable[[], float] = time.perf_counter,
) -> RayCosts:
    """Price ``rays`` whose step m (1 … L) is location ``j0 + m − 1`` of ``maps``.

    A complete ray costs ``Σ_m (k_a·α[m−1]² + k_w·ω[m]² + 1 − f[m])`` (α in deg/s², ω in
    deg/s). A ray first out of range at step h costs its steps 1 … h−1, plus ``c_obs``, plus
    ``c_unreached`` for each of the steps h … L it did not reach; ``terminal`` (per ray, cost
    units) is added to complete rays. The rays ``first`` (indices) are priced first; then a
    ray whose lower bound (its α/ω cost, ``1 − max f`` of each column, the terminal cost or
    ``c_obs``) exceeds the best cost is pruned unread, and the others are read chunk by chunk
    and pruned once their partial cost plus the bound of their remaining steps exceeds the best
    cost. Pruning never changes the cheapest ray (``c_unreached`` must be at least the most a
    step can cost for that).

    The map is read through ``window`` (:class:`PackedColumns` holding columns j0 … j0+L−1 of
    ``maps``, e.g. the planner's, kept from step to step) or, without one, through columns
    packed for this call; both read f exactly as :func:`sample_columns`.

    ``stop_at`` (s on ``clock``'s time; inf: never) makes the pricing *anytime*: the rays
    ``first`` are always priced whole; the others are left unpriced (cost inf, counted in
    ``RayCosts.unpriced``) from the first chunk that would start at or after ``stop_at``.
    The cheapest *priced* ray is then the answer; without a stop the result is exactly the
    same as before.
    """
    n, L = rays.n, rays.length
    if window is None:
        window = PackedColumns(maps.n_angles, max(L, 1))
        window.clear(j0)
        window.append(maps.columns(j0, j0 + L), maps.valid_columns(j0, j0 + L))
    aw = _step_costs(rays, weights)
    # rest[:, m]: a lower bound of the cost of steps m+1 … L: their α/ω cost, and 1 − f at no
    # more than each column's best f; plus the terminal cost (or C_obs, if the ray hits).
    rest = np.empty((n, L + 1))
    rest[:, -1] = 0.0 if terminal is None else np.minimum(terminal, c_obs)
    bound = np.add(aw[:, ::-1], np.subtract(1.0, window.top(j0, j0 + L))[::-1])
    np.cumsum(bound, axis=1, out=bound)
    np.add(rest[:, -1:], bound[:, ::-1], out=rest[:, :-1])
    ahead = rays.theta[:, 1:]
    within = (float(ahead.min()), float(ahead.max())) if ahead.size else (0.0, 0.0)
    work = _Pricing(rays.theta, window, j0, aw, rest, c_obs, c_unreached, np.full(n, np.inf),
                    terminal, np.full(n, L, dtype=np.intp), np.zeros(n, dtype=bool), within)
    seeded = np.zeros(n, dtype=bool)
    if first is not None and len(first):
        seeded[first] = True
        work.sweep(np.flatnonzero(seeded), ((0, L),))
    others = ~seeded & (rest[:, 0] <= work.final.min())
    work.pruned[~seeded & ~others] = True
    work.sweep(np.flatnonzero(others), _chunks(L), stop_at, clock)
    return RayCosts(work.final, work.reach, work.pruned, work.columns, work.sampled,
                    work.unpriced)


class _Table:
    """One cost-to-go table: ``V_c`` of columns ``lo … anchor`` (``anchor`` costs nothing
    beyond it), built backward from the anchor, in rows ``v[c − low]`` of a buffer that may
    hold columns down to ``low``."""

    __slots__ = ("anchor", "lo", "low", "provisional", "v")

    def __init__(self, anchor: int, low: int, v: FloatArray, provisional: bool) -> None:
        self.anchor = anchor
        self.low = low
        self.lo = anchor
        self.v = v
        self.provisional = provisional  # its anchor is the last location of a growing path
        v[anchor - low] = 0.0

    def covers(self, j: int) -> bool:
        """Whether V_j is computed and j lies before the anchor."""
        return self.lo <= j < self.anchor

    def row(self, j: int) -> FloatArray:
        """V_j at the map's rows ``(n_angles,)`` (cost units)."""
        return self.v[j - self.low]


class CostToGo:
    """The terminal cost of a ray: a relaxed cost-to-go over the known path beyond the ray.

    ``V_j(θ)`` is the least ``Σ (1 − f)`` of the steps after j up to an anchor column, for a
    table that may move at most ω_max·Δt per step with no other cost (no α, no ω price, no
    α limit); an unreachable cell costs ``c_forbidden`` (the planner uses the most a step can
    cost plus ``k_d·Δt``: as if each such step were a step of delay). It is a relaxation of the
    true cost-to-go: it tells a ray which of its end angles leads to good columns *beyond* the
    lookahead. It is computed backward, one column at a time (a sliding minimum over ±r rows,
    r = ⌈ω_max·Δt / resolution⌉); V_j depends on the anchor only, not on where the backward
    recursion stops.

    **Which anchor.** The table in use was anchored at ``min(last, j' + horizon + refresh)``
    when it was due at step j' (``last``: the last known location). It is due again (*stale*)
    at the first ray end j where ``min(last, j + horizon) − anchor ≥ refresh`` — it covers
    fewer than ``horizon − refresh + 1`` columns beyond j, or the growing path has passed its
    anchor by ``refresh`` columns — or where it does not reach j (j ≥ anchor).

    **Double buffering.** The next table is built ahead, :attr:`per_step` columns per call,
    while the current one is still used: it is started :attr:`lead` (``refresh // 2``) steps
    before the current one falls due on the known path, anchored where the batch rule above
    would anchor it then (``min(last, j + lead + horizon + refresh)``), and replaces the
    current one when that falls due. So on a known path the tables, and every V, are those of
    computing each table at once when due, without the step that would pay for it. Where the
    anchor is the last location of a path still growing (``complete`` false) the next table
    replaces the current one as soon as it reaches the ray's end (it holds newer columns). A
    stale table is kept, for a step or two, until its successor reaches the ray's end; a table
    is computed at once (:attr:`batches`) only where none reaches the ray's end: the first
    step of a path, after :meth:`reset`, a change of map, or a jump past the table.
    """

    def __init__(self, horizon: int, refresh: int, c_forbidden: float, reach: float) -> None:
        self.horizon = horizon          # steps: a due table covers horizon + refresh beyond j,
        self.refresh = refresh          # and falls due covering < horizon − refresh + 1
        self.c_forbidden = c_forbidden  # cost units of an unreachable cell
        self.reach = reach              # rad: ω_max·Δt, the relaxed table's move per step
        #: Steps before the current table falls due that the next one is started.
        self.lead = max(1, refresh // 2)
        #: Columns of the next table built per call: all of them within :attr:`lead` calls.
        self.per_step = math.ceil((horizon + refresh + self.lead) / self.lead)
        self.batches = 0   # tables computed within one call
        self.switches = 0  # tables built ahead and switched to
        self._maps: Maps | None = None
        self._cur: _Table | None = None
        self._next: _Table | None = None
        self._pool: list[FloatArray] = []

    def reset(self) -> None:
        """Forget the computed columns (a new path)."""
        self._maps = None
        self._cur = self._next = None

    @property
    def anchor(self) -> int | None:
        """The anchor column of the table in use (None before the first use)."""
        return None if self._cur is None else self._cur.anchor

    def _radius(self, n_ang: int) -> int:
        """r: rows the relaxed table may move per step."""
        return max(1, min(math.ceil(self.reach / (2.0 * math.pi / n_ang) - 1e-9),
                          (n_ang - 1) // 2))

    def _table(self, n_ang: int, anchor: int, low: int, provisional: bool) -> _Table:
        """An empty table (its anchor's V only), in a pooled buffer where one is big enough."""
        rows = anchor - low + 1
        for i, buf in enumerate(self._pool):
            if buf.shape[0] >= rows and buf.shape[1] == n_ang:
                return _Table(anchor, low, self._pool.pop(i), provisional)
        size = max(rows, self.lead + self.horizon + self.refresh + 1)
        return _Table(anchor, low, np.empty((size, n_ang)), provisional)

    def _release(self, t: _Table | None) -> None:
        if t is not None and len(self._pool) < 2:
            self._pool.append(t.v)

    def _extend(self, t: _Table, maps: Maps, down_to: int) -> None:
        """Compute V of ``t``'s columns ``t.lo − 1`` down to ``down_to`` (≥ ``t.low``)."""
        if down_to >= t.lo:
            return
        f = maps.columns(down_to + 1, t.lo + 1)
        node = np.ascontiguousarray(
            np.where(maps.valid_columns(down_to + 1, t.lo + 1), 1.0 - f, self.c_forbidden).T)
        n_ang = node.shape[1]
        r = self._radius(n_ang)
        ring = np.empty(n_ang + 2 * r)  # node + V of the next column, wrapped by r rows
        inner = ring[r:r + n_ang]
        v, off = t.v, down_to + 1
        for c in range(t.lo - 1, down_to - 1, -1):
            np.add(node[c + 1 - off], v[c + 1 - t.low], out=inner)
            ring[:r] = inner[n_ang - r:]
            ring[r + n_ang:] = inner[:r]
            out = v[c - t.low]
            np.minimum(ring[:n_ang], ring[1:n_ang + 1], out=out)
            for s in range(2, 2 * r + 1):
                np.minimum(out, ring[s:s + n_ang], out=out)
        t.lo = down_to

    def batch(self, maps: Maps, j0: int, end: int) -> FloatArray:
        """V of columns ``j0 … end`` anchored at ``end``, all at once: ``(end − j0 + 1,
        n_angles)``, row i for column j0 + i (the reference the tables are built to)."""
        t = _Table(end, j0, np.empty((end - j0 + 1, maps.n_angles)), False)
        self._extend(t, maps, j0)
        return t.v

    def _stale(self, t: _Table, j: int, last: int) -> bool:
        return min(last, j + self.horizon) - t.anchor >= self.refresh

    def _switch(self) -> _Table:
        assert self._next is not None
        self._release(self._cur)
        self._cur, self._next = self._next, None
        self.switches += 1
        return self._cur

    def _in_use(self, maps: Maps, j: int, last: int) -> _Table:
        """The table to read V_j from: the current one, the next one, or one computed now."""
        cur, nxt = self._cur, self._next
        cur_ok = cur is not None and cur.covers(j)
        if nxt is not None and nxt.covers(j) and (
                cur is None or not cur_ok or nxt.provisional or self._stale(cur, j, last)):
            return self._switch()
        if cur is not None and cur_ok:
            return cur
        if nxt is not None and nxt.low <= j < nxt.anchor and not self._stale(nxt, j, last):
            self._extend(nxt, maps, j)  # a jump past the current table: finish the next now
            return self._switch()
        self._release(self._next)
        self._release(cur)
        self._next = None
        t = self._table(maps.n_angles, min(last, j + self.horizon + self.refresh), j, False)
        self._extend(t, maps, j)
        self._cur = t
        self.batches += 1
        return t

    def _plan_next(self, maps: Maps, j: int, last: int, complete: bool) -> None:
        """Start the next table where the current one falls due within :attr:`lead` steps
        on the known path (or stops reaching the ray's end by then), if it would gain
        columns; anchored where the batch rule anchors it at that step."""
        cur = self._cur
        if self._next is not None or cur is None:
            return
        lead = self.lead
        if (min(last, j + self.horizon) - cur.anchor < self.refresh - lead
                and cur.anchor - j > lead):
            return
        anchor = min(last, j + lead + self.horizon + self.refresh)
        if anchor <= cur.anchor:
            return
        self._next = self._table(maps.n_angles, anchor, j + 1, not complete and anchor == last)

    def at(self, maps: Maps, j: int, theta: FloatArray, complete: bool = True
           ) -> FloatArray | None:
        """``V_j`` (cost units) at angles ``theta`` (rad), or None where j is the last known
        location (nothing lies beyond it) or ``horizon`` is 0 (no terminal cost).

        One call per step, ray ends j not decreasing (a path's steps; any other j is answered
        too, by a table computed at once). ``complete``: no location will be added to the path
        after the last of ``maps``. Each call also builds up to :attr:`per_step` columns of the
        next table."""
        last = len(maps) - 1
        if j >= last or self.horizon <= 0:
            return None
        if maps is not self._maps:
            self.reset()
            self._maps = maps
        t = self._in_use(maps, j, last)
        self._plan_next(maps, j, last, complete)
        nxt = self._next
        if nxt is not None:
            self._extend(nxt, maps, max(nxt.lo - self.per_step, j + 1, nxt.low))
        row = t.row(j)
        i0, w = split_rows(theta, row.shape[0])
        val = np.subtract(1.0, w)
        val *= row.take(i0)
        i0 += 1
        w *= row.take(i0, mode="wrap")
        val += w
        return val


# --------------------------------------------------------------------------- the planner


class RayShooting:
    """Algorithm 2 with shaped and replayed rays, a reach-aware obstacle penalty and
    vectorised pruning (see the module docstring).

    Options (``[planners.ray_shooting]``): ``lookahead`` (steps), ``a0`` (deg/s²), ``rho``,
    ``c_obs`` (cost units); see :class:`RayShootingOptions`. After each step ``last`` holds
    that step's rays and their prices (None where no location lies ahead).

    Between steps it keeps the map columns of its lookahead packed for reading
    (:class:`PackedColumns`, one new column a step) and the cost-to-go tables
    (:class:`CostToGo`), both for the ``maps`` object of the path being planned: a step
    with another ``maps`` object starts afresh, as after :meth:`reset`.
    """

    name: ClassVar[str] = PLANNER
    description: ClassVar[str] = (
        "ray shooting (Algorithm 2): price short motions built from the accelerations of "
        "eq. 43 over the next `lookahead` steps and apply the cheapest; real time"
    )

    def __init__(self, cell: Cell, options: Mapping[str, Any] | None = None) -> None:
        self.cell = cell
        self.options = RayShootingOptions.from_mapping(options, math.degrees(cell.alpha_max))
        #: The acceleration set A of eq. 43 (rad/s²).
        self.accelerations = acceleration_set(math.radians(self.options.a0), self.options.rho,
                                              cell.alpha_max)
        self._brake_min = math.radians(self.options.a0)
        self._c_unreached = max_step_cost(cell.weights, cell.omega_max, cell.alpha_max)
        self._families: dict[tuple[int, float], _Family] = {}
        self._tail: tuple[int, TableState, FloatArray] | None = None
        self._window: PackedColumns | None = None
        self._window_maps: Maps | None = None
        self.last: tuple[Rays, RayCosts] | None = None
        self.cost_to_go = CostToGo(CTG_HORIZON, CTG_REFRESH,
                                   self._c_unreached + cell.weights.k_d * cell.dt,
                                   cell.omega_max * cell.dt)

    def reset(self, state: TableState) -> None:
        """A new path: forget the previous step's plan, the packed columns and V."""
        self._tail = None
        self.last = None
        self._window_maps = None
        self.cost_to_go.reset()

    def _family_of(self, length: int, dt: float) -> _Family:
        """The rays of ``length`` steps of ``dt`` (s), built once."""
        fam = self._families.get((length, dt))
        if fam is None:
            fam = _Family(self.accelerations, length, dt, self._brake_min)
            self._families[(length, dt)] = fam
        return fam

    def _rays_of(self, length: int) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
        """The shaped rays ``(accel, shape, segment)`` and replay changes of ``length`` steps."""
        fam = self._family_of(length, self.cell.dt)
        return fam.accel, fam.shape, fam.segment, fam.changes

    def n_rays(self, length: int) -> int:
        """Rays shot over ``length`` steps when the previous plan is replayed (the most)."""
        accel, _, _, changes = self._rays_of(length)
        return int(accel.shape[0] + changes.shape[0])

    def _columns(self, maps: Maps, j0: int, j1: int) -> PackedColumns:
        """Columns ``j0 … j1 − 1`` of ``maps``, packed: those already packed are kept, the
        new ones (one a step) appended, the ones before ``j0`` released."""
        win = self._window
        if win is None or self._window_maps is not maps or win.n_angles != maps.n_angles:
            win = self._window = PackedColumns(maps.n_angles, 4 * (self.options.lookahead + 1))
            self._window_maps = maps
            win.clear(j0)
        elif not win.base <= j0 <= win.end:
            win.clear(j0)
        win.release_before(j0)
        if win.end < j1:
            win.append(maps.columns(win.end, j1), maps.valid_columns(win.end, j1))
        return win

    def _replayed(self, ctx: StepContext, length: int) -> FloatArray | None:
        """The previous best ray's remaining accelerations, fitted to ``length`` steps (α = 0
        appended), if that ray was planned one step ago from a state leading exactly here."""
        if self._tail is None:
            return None
        k, expected, tail = self._tail
        if k != ctx.k or not (math.isclose(expected.theta, ctx.state.theta, abs_tol=1e-12)
                              and math.isclose(expected.omega, ctx.state.omega, abs_tol=1e-12)):
            return None
        out = np.zeros(length)
        m = min(length, tail.shape[0])
        out[:m] = tail[:m]
        return out

    def shoot(self, ctx: StepContext) -> tuple[Rays, RayCosts] | None:
        """Shoot and price this step's rays; None when no location lies ahead."""
        length = min(self.options.lookahead, ctx.n_known - 1 - ctx.k)
        if length < 1:
            return None
        cell = ctx.cell
        fam = self._family_of(length, cell.dt)
        tail = self._replayed(ctx, length)
        rays = fam.shoot(ctx.state, tail, cell.dt, cell.omega_max, cell.alpha_max)
        window = self._columns(ctx.maps, ctx.k + 1, ctx.k + 1 + length)
        terminal = self.cost_to_go.at(ctx.maps, ctx.k + length, rays.theta[:, -1],
                                      complete=ctx.path_complete)
        costs = evaluate_rays(rays, ctx.maps, ctx.k + 1, cell.weights, self.options.c_obs,
                              self._c_unreached, fam.first if tail is None else fam.first_replayed,
                              terminal, window, stop_at=_stop_at(ctx))
        return rays, costs

    def step(self, ctx: StepContext) -> StepResult:
        """The first acceleration of the cheapest ray, or Algorithm 1 where its next step is
        out of range (or no location lies ahead)."""
        shot = self.shoot(ctx)
        self._tail = None
        self.last = shot
        if shot is None:
            return rotate_out_of_range(ctx)
        rays, costs = shot
        cell, best = ctx.cell, costs.best
        partial = costs.unpriced > 0
        alpha = _limited(float(rays.alpha[best, 0]), ctx.state.omega, cell)
        nxt = next_state(ctx.state, alpha, cell.dt)
        window = self._window if self._window_maps is ctx.maps else None
        j = ctx.k + 1
        reached = bool(costs.reach[best] >= 1)
        if reached and not _map_in_range(ctx.maps, j, nxt.theta, window):
            if time.perf_counter() >= _stop_at(ctx):
                # no time left for the exact check (IK): answer the ray; the daemon checks
                # every answer exactly and falls back where it is out of range
                partial = True
            else:
                reached = ctx.maps.value_at(nxt.theta, j).valid
        if not reached:
            fallback = rotate_out_of_range(ctx)
            return replace(fallback, partial=True) if partial else fallback
        self._tail = (j, nxt, rays.alpha[best, 1:].copy())
        return StepResult(alpha, partial=partial)


def _stop_at(ctx: StepContext) -> float:
    """When (s, ``time.perf_counter``) this step stops pricing rays: ``STOP_MARGIN_S`` (at
    most ``STOP_MARGIN_SHARE`` of the budget) before its answer is needed; inf offline."""
    if not math.isfinite(ctx.answer_by):
        return math.inf
    budget = ctx.deadline_s if math.isfinite(ctx.deadline_s) else STOP_MARGIN_S
    return ctx.answer_by - min(STOP_MARGIN_S, STOP_MARGIN_SHARE * budget)


def _map_in_range(maps: Maps, j: int, theta: float, window: PackedColumns | None = None
                  ) -> bool:
    """Whether the map alone shows location ``j`` reachable at ``theta`` (rad): the two rows
    around ``theta`` and their outer neighbours are all reachable (False: it cannot tell, or
    it is not). The rows are read from ``window`` where it holds column j."""
    n = maps.n_angles
    i0 = math.floor(row_coordinate(theta, n))
    if window is not None and window.base <= j < window.end:
        code = window.code(j)
        if all(code[(i0 + d) % n] for d in (-1, 0, 1, 2)):
            return True
    else:
        valid = maps.valid_columns(j, j + 1)[:, 0]
        if all(valid[(i0 + d) % n] for d in (-1, 0, 1, 2)):
            return True
    return False


def _limited(alpha: float, omega: float, cell: Cell) -> float:
    """``alpha`` (rad/s²) clipped to ±α_max and so that ``|ω + α·Δt| ≤ ω_max`` (round-off)."""
    lo = max(-cell.alpha_max, (-cell.omega_max - omega) / cell.dt)
    hi = min(cell.alpha_max, (cell.omega_max - omega) / cell.dt)
    return min(hi, max(lo, alpha))


# --------------------------------------------------------------------------- benchmark


def benchmark_map(n_steps: int = 300, n_angles: int = 360) -> Any:
    """A grayscale test map (``GridMaps``): a smooth ridge drifting back and forth and once
    across ±180°, over a field in [0.2, 1], with two round obstacles (f = 0) on its way."""
    from scand.planning.gridmaps import GridMaps

    ang = -180.0 + np.arange(n_angles) * (360.0 / n_angles)
    k = np.arange(n_steps)
    ridge = 120.0 + 60.0 * np.sin(2.0 * np.pi * k / n_steps) + 0.5 * k
    d = np.abs((ang[:, None] - ridge[None, :] + 180.0) % 360.0 - 180.0)
    f = 0.2 + 0.8 * np.exp(-0.5 * (d / 40.0) ** 2)
    for centre, step, radius in ((170.0, 0.35 * n_steps, 25.0), (250.0, 0.7 * n_steps, 30.0)):
        da = np.abs((ang[:, None] - centre + 180.0) % 360.0 - 180.0)
        f[np.hypot(da, k[None, :] - step) < radius] = 0.0
    return GridMaps(f)


def main() -> None:
    """``python -m plugins.ray_shooting``: per-step compute time on one core, and the cost
    next to the ``dijkstra`` planner's where it is installed.

    Plans :func:`benchmark_map` (300 steps × 360 angles) 5 times with the default options and
    prints the median, p99 and max of the per-step times (``time.perf_counter``, as the
    runner measures them) over all runs.
    """
    from scand.bench.timing import machine_line, pin_to_one_core
    from scand.cell import default_cell
    from scand.planning.runner import plan_path

    core = pin_to_one_core()
    cell = default_cell()
    maps = benchmark_map()
    planner = RayShooting(cell, {})
    rest = TableState(0.0, 0.0)
    plans = [plan_path(cell, maps, planner, rest) for _ in range(5)]
    times = np.concatenate([p.step_times() for p in plans]) * 1e3
    cost = plans[0].cost
    print(f"ray_shooting: {len(maps)} steps x {maps.n_angles} angles, p = "
          f"{planner.options.lookahead}, {len(planner.accelerations)} accelerations, "
          f"{planner.n_rays(planner.options.lookahead)} rays: per step median "
          f"{np.median(times):.3f} ms, p99 {np.percentile(times, 99):.3f} ms, max "
          f"{times.max():.3f} ms (5 plans, CPU {core}); cost {cost.total:.4f}, "
          f"delays {cost.delayed_steps}")
    try:
        from plugins.dijkstra import Dijkstra
    except ImportError:  # pragma: no cover - dijkstra is built in
        Dijkstra = None
    if Dijkstra is not None:
        ref = plan_path(cell, maps, Dijkstra(cell, {}), rest).cost
        print(f"dijkstra: cost {ref.total:.4f}, delays {ref.delayed_steps}; ray_shooting / "
              f"dijkstra = {cost.total / ref.total:.4f}")
    print(machine_line())


if __name__ == "__main__":
    main()
