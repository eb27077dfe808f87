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
  so that rays see which end angles lead to good columns beyond the lookahead.
* **Pruning, vectorised.** All rays form ``(n_rays, L)`` arrays. The replayed and the
  zero-acceleration rays are priced first; their cost bounds the rest. A ray whose lower
  bound (its α/ω cost plus, per step, 1 − the best f of that column) exceeds it is never
  sampled; the others are sampled chunk by chunk (8, 16, 32, … columns) and stop once their
  partial cost plus the bound of their remaining steps exceeds the best final cost; no ray
  step is sampled once no ray is live. Pruning never changes the cheapest ray.
* **Range check.** The next step is checked on the map, and exactly (``Maps.value_at``, an IK
  evaluation on a real map) only where a row next to it is unreachable.

Units: rad, rad/s, rad/s², s inside; options in interface units (deg/s²), costs in cost units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.cost import Weights
from scand.planning.fallback import next_state, rotate_out_of_range
from scand.planning.interface import Maps, StepContext, StepResult, TableState
from scand.planning.sampling import fractional_row, sample_columns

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

#: The terminal cost-to-go covers at least this many steps beyond a ray's end (15 s at the
#: default Δt; 0: no terminal cost), and is recomputed (over CTG_HORIZON + CTG_REFRESH
#: columns) every CTG_REFRESH steps, or sooner when it no longer covers the ray's end. It
#: reads map columns up to p + CTG_HORIZON + CTG_REFRESH steps ahead.
CTG_HORIZON = 150
CTG_REFRESH = 50

#: Columns read per chunk while pricing: 8, then 16, 32, … (the granularity of pruning).
FIRST_CHUNK = 8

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
    the HOLD ray). With the default A (23 values), p = 70 and 5 segments: 248 rays.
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
    m = np.arange(length + 1, dtype=float)[None, :]
    a = accel[:, None]
    seg = np.minimum(segment, length)
    m1 = seg[:, None].astype(float)
    first = np.clip(state.omega + a * dt * np.minimum(m, m1), -omega_max, omega_max)
    w1 = first[np.arange(first.shape[0]), seg][:, None]
    rate = np.maximum(np.abs(a), brake_min) * dt
    braked = np.sign(w1) * np.maximum(np.abs(w1) - rate * np.maximum(m - m1, 0.0), 0.0)
    omega = np.where((m <= m1) | (shape[:, None] != BRAKE), first, braked)
    theta, alpha = _integrate_speeds(state.theta, omega, dt)
    return Rays(accel, shape, segment, theta, omega, alpha)


def _integrate_speeds(theta0: float, omega: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """``(theta, alpha)`` of speed sequences ``omega`` ``(n, L+1)`` (eqs. 34–35 exactly)."""
    alpha = np.diff(omega, axis=1) / dt
    theta = np.empty_like(omega)
    theta[:, 0] = theta0
    theta[:, 1:] = theta0 + np.cumsum((omega[:, :-1] + omega[:, 1:]) * (0.5 * dt), axis=1)
    return theta, alpha


def perturbations(accels: FloatArray, length: int, magnitudes: int = CHANGE_MAGNITUDES,
                  segments: tuple[int, ...] = CHANGE_SEGMENTS) -> FloatArray:
    """Changes ``(n, length)`` (rad/s²) tried on the replayed ray: none (row 0), and for each
    of the ``magnitudes`` smallest non-zero |a| of ``accels`` (both signs) and each first
    segment m1: a *box* (a over steps 0 … m1−1) and a *doublet* (then −a over m1 … 2·m1−1: the
    same end speed, the angle shifted). With the defaults: 81 rows."""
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
    alpha = np.clip(tail[None, :] + deltas, -alpha_max, alpha_max)
    n, length = alpha.shape
    omega = np.empty((n, length + 1))
    omega[:, 0] = state.omega
    omega[:, 1:] = state.omega + dt * np.cumsum(alpha, axis=1)
    np.clip(omega, -omega_max, omega_max, out=omega)
    theta, alpha_out = _integrate_speeds(state.theta, omega, dt)
    return Rays(np.full(n, np.nan), np.full(n, REPLAY, dtype=np.intp),
                np.full(n, length, dtype=np.intp), theta, omega, alpha_out)


# --------------------------------------------------------------------------- pricing


@dataclass(frozen=True)
class RayCosts:
    """The price of every ray of one step (cost units, eq. 42 summed over the ray).

    ``cost`` ``(n,)``: the ray's cost (inf where it was pruned); ``reach`` ``(n,)``: steps it
    reached before the forbidden area (L when it is complete; meaningless where pruned);
    ``pruned`` ``(n,)``: it stopped because it could not beat the best cost; ``columns``: how
    many columns ahead some ray was sampled; ``sampled``: how many ray steps were sampled.
    """

    cost: FloatArray
    reach: IntArray
    pruned: BoolArray
    columns: int
    sampled: int

    @property
    def best(self) -> int:
        """Index of the cheapest ray (the first one on ties)."""
        return int(np.argmin(self.cost))


def _chunks(length: int, first: int = FIRST_CHUNK) -> list[tuple[int, int]]:
    """Column ranges ``[s, e)`` of 0 … length in chunks of ``first``, ``2·first``, ``4·first``…"""
    out: list[tuple[int, int]] = []
    s, size = 0, first
    while s < length:
        e = min(length, s + size)
        out.append((s, e))
        s, size = e, 2 * size
    return out


@dataclass
class _Pricing:
    """Working arrays of :func:`evaluate_rays` (cost units)."""

    rays: Rays
    maps: Maps
    j0: int
    aw: FloatArray          # (n, L) α/ω cost of each ray step
    rest: FloatArray        # (n, L+1) α/ω cost of the steps after m (lower bound of the rest)
    c_obs: float
    c_unreached: float
    final: FloatArray       # (n,) final cost, inf while unknown
    terminal: FloatArray | None
    reach: IntArray
    pruned: BoolArray
    columns: int = 0
    sampled: int = 0

    def sweep(self, live: BoolArray, chunks: list[tuple[int, int]]) -> None:
        """Price the rays of ``live`` (in place) over column ranges ``chunks``, pruning the
        live ones against the best final cost after each."""
        L = self.rays.length
        partial = np.zeros(self.rays.n)
        for s, e in chunks:
            idx = np.flatnonzero(live)
            if idx.size == 0:
                return
            f_cols = self.maps.columns(self.j0 + s, self.j0 + e)
            v_cols = self.maps.valid_columns(self.j0 + s, self.j0 + e)
            self.columns = max(self.columns, e)
            self.sampled += idx.size * (e - s)
            fv, ok = sample_columns(f_cols, v_cols, self.rays.theta[idx, 1 + s:1 + e])
            csum = partial[idx, None] + np.cumsum(self.aw[idx, s:e] + 1.0 - fv, axis=1)
            hit = ~ok.all(axis=1)
            if hit.any():
                h = idx[hit]
                first = np.argmin(ok[hit], axis=1)  # chunk column of the first unreachable step
                before = np.where(first > 0, csum[hit, np.maximum(first - 1, 0)], partial[h])
                self.reach[h] = s + first
                self.final[h] = before + self.c_obs + (L - self.reach[h]) * self.c_unreached
                live[h] = False
            go = idx[~hit]
            partial[go] = csum[~hit, -1]
            stop = go[partial[go] + self.rest[go, e] > self.final.min()]
            live[stop] = False
            self.pruned[stop] = True
        self.final[live] = partial[live] + (0.0 if self.terminal is None else self.terminal[live])


def evaluate_rays(
    rays: Rays,
    maps: Maps,
    j0: int,
    weights: Weights,
    c_obs: float,
    c_unreached: float,
    first: IntArray | None = None,
    terminal: FloatArray | None = None,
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
    """
    n, L = rays.n, rays.length
    a_deg = rays.alpha * _RAD2DEG
    w_deg = rays.omega[:, 1:] * _RAD2DEG
    aw = weights.k_a * a_deg * a_deg + weights.k_w * w_deg * w_deg
    # rest[:, m]: a lower bound of the cost of steps m+1 … L: their α/ω cost, and 1 − f at no
    # more than each column's best f; plus the terminal cost (or C_obs, if the ray hits).
    best_f = maps.columns(j0, j0 + L).max(axis=0)
    step_bound = aw + (1.0 - best_f)[None, :]
    rest = np.zeros((n, L + 1))
    if terminal is not None:
        rest[:, -1] = np.minimum(terminal, c_obs)
    rest[:, :-1] = rest[:, -1:] + np.cumsum(step_bound[:, ::-1], axis=1)[:, ::-1]
    work = _Pricing(rays, maps, j0, aw, rest, c_obs, c_unreached, np.full(n, np.inf), terminal,
                    np.full(n, L, dtype=np.intp), np.zeros(n, dtype=bool))
    seeded = np.zeros(n, dtype=bool)
    if first is not None and len(first):
        seeded[first] = True
        work.sweep(seeded.copy(), [(0, L)])
    others = ~seeded & (rest[:, 0] <= work.final.min())
    work.pruned[~seeded & ~others] = True
    work.sweep(others, _chunks(L))
    return RayCosts(work.final, work.reach, work.pruned, work.columns, work.sampled)


class CostToGo:
    """The terminal cost of a ray: a relaxed cost-to-go over the known path beyond the ray.

    ``V_j(θ)`` is the least ``Σ (1 − f)`` of the steps after j up to an anchor column, for a
    table that may move at most ω_max·Δt per step with no other cost (no α, no ω price, no
    α limit); an unreachable cell costs ``c_forbidden`` (the planner uses the most a step can
    cost plus ``k_d·Δt``: as if each such step were a step of delay). It is a relaxation of the true
    cost-to-go: it tells a ray which of its end angles leads to good columns *beyond* the
    lookahead. Computed backward, one column at a time (a sliding minimum over ±r rows,
    r = ⌈ω_max·Δt / resolution⌉), over at most ``horizon + refresh`` columns from the ray's end,
    and kept while it still covers ``horizon`` columns beyond the end (or the whole known path).
    """

    def __init__(self, horizon: int, refresh: int, c_forbidden: float, reach: float) -> None:
        self.horizon = horizon          # steps beyond a ray's end that V covers (at least)
        self.refresh = refresh          # steps V is reused for before it is extended
        self.c_forbidden = c_forbidden  # cost units of an unreachable cell
        self.reach = reach              # rad: ω_max·Δt, the relaxed table's move per step
        self._j0 = 0
        self._end = -1
        self._v: FloatArray | None = None

    def reset(self) -> None:
        """Forget the computed columns (a new path)."""
        self._v = None
        self._end = -1

    def _compute(self, maps: Maps, j0: int, end: int) -> None:
        """V of columns ``j0 … end`` (``end`` costs nothing beyond it)."""
        f = maps.columns(j0, end + 1)
        node = np.where(maps.valid_columns(j0, end + 1), 1.0 - f, self.c_forbidden).T.copy()
        m, n_ang = node.shape
        r = max(1, min(math.ceil(self.reach / (2.0 * math.pi / n_ang) - 1e-9), (n_ang - 1) // 2))
        v = np.zeros((m, n_ang))  # one row per column: contiguous
        ring = np.empty(n_ang + 2 * r)  # node + V of the next column, wrapped by r rows
        inner = ring[r:r + n_ang]
        for c in range(m - 2, -1, -1):
            np.add(node[c + 1], v[c + 1], out=inner)
            ring[:r] = inner[n_ang - r:]
            ring[r + n_ang:] = inner[:r]
            out = v[c]
            np.minimum(ring[:n_ang], ring[1:n_ang + 1], out=out)
            for s in range(2, 2 * r + 1):
                np.minimum(out, ring[s:s + n_ang], out=out)
        self._j0, self._end, self._v = j0, end, v.T

    def at(self, maps: Maps, j: int, theta: FloatArray) -> FloatArray | None:
        """``V_j`` (cost units) at angles ``theta`` (rad), or None where j is the last known
        location (nothing lies beyond it) or ``horizon`` is 0 (no terminal cost)."""
        last = len(maps) - 1
        if j >= last or self.horizon <= 0:
            return None
        if (self._v is None or not self._j0 <= j < self._end
                or min(last, j + self.horizon) - self._end >= self.refresh):
            self._compute(maps, j, min(last, j + self.horizon + self.refresh))
        assert self._v is not None
        col = self._v[:, j - self._j0:j - self._j0 + 1]
        val, _ = sample_columns(col, np.ones(col.shape, dtype=bool), theta[:, None])
        return val[:, 0]


# --------------------------------------------------------------------------- the planner


class RayShooting:
    """Algorithm 2 with shaped and replayed rays, a reach-aware obstacle penalty and
    vectorised pruning (see the module docstring).

    Options (``[planners.ray_shooting]``): ``lookahead`` (steps), ``a0`` (deg/s²), ``rho``,
    ``c_obs`` (cost units); see :class:`RayShootingOptions`. After each step ``last`` holds
    that step's rays and their prices (None where no location lies ahead).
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
        self._family: dict[int, tuple[FloatArray, IntArray, IntArray, FloatArray]] = {}
        self._tail: tuple[int, TableState, FloatArray] | None = None
        self.last: tuple[Rays, RayCosts] | None = None
        self.cost_to_go = CostToGo(CTG_HORIZON, CTG_REFRESH,
                                   self._c_unreached + cell.weights.k_d * cell.dt,
                                   cell.omega_max * cell.dt)

    def reset(self, state: TableState) -> None:
        """A new path: forget the previous step's plan."""
        self._tail = None
        self.last = None
        self.cost_to_go.reset()

    def _rays_of(self, length: int) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
        """The shaped rays ``(accel, shape, segment)`` and replay changes of ``length`` steps."""
        fam = self._family.get(length)
        if fam is None:
            fam = (*ray_family(self.accelerations, length),
                   perturbations(self.accelerations, length))
            self._family[length] = fam
        return fam

    def n_rays(self, length: int) -> int:
        """Rays shot over ``length`` steps when the previous plan is replayed (the most)."""
        accel, _, _, changes = self._rays_of(length)
        return int(accel.shape[0] + changes.shape[0])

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
        accel, shape, segment, changes = self._rays_of(length)
        rays = shoot_rays(ctx.state, accel, shape, segment, length, cell.dt, cell.omega_max,
                          self._brake_min)
        first = [int(np.flatnonzero((accel == 0.0) & (shape == HOLD))[0])]
        tail = self._replayed(ctx, length)
        if tail is not None:
            first.append(rays.n)  # the unchanged replay (row 0 of the changes)
            rays = rays.join(replay_rays(ctx.state, tail, changes, cell.dt, cell.omega_max,
                                         cell.alpha_max))
        terminal = self.cost_to_go.at(ctx.maps, ctx.k + length, rays.theta[:, -1])
        costs = evaluate_rays(rays, ctx.maps, ctx.k + 1, cell.weights, self.options.c_obs,
                              self._c_unreached, np.array(first, dtype=np.intp), terminal)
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
        alpha = _limited(float(rays.alpha[best, 0]), ctx.state.omega, cell)
        nxt = next_state(ctx.state, alpha, cell.dt)
        if costs.reach[best] < 1 or not _in_range(ctx.maps, ctx.k + 1, nxt.theta):
            return rotate_out_of_range(ctx)
        self._tail = (ctx.k + 1, nxt, rays.alpha[best, 1:].copy())
        return StepResult(alpha)


def _in_range(maps: Maps, j: int, theta: float) -> bool:
    """Whether location ``j`` is reachable at ``theta`` (rad): from the map where the two rows
    around ``theta`` and their outer neighbours are all reachable, else exactly
    (``Maps.value_at``, an IK evaluation on a real map: only near the forbidden area)."""
    valid = maps.valid_columns(j, j + 1)[:, 0]
    n = valid.shape[0]
    i0 = math.floor(float(fractional_row(theta, n)))
    if all(valid[(i0 + d) % n] for d in (-1, 0, 1, 2)):
        return True
    return maps.value_at(theta, j).valid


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
