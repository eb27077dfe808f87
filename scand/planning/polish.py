"""Polishing a planned trajectory in the continuum: the lattice optimum, made smoother.

A lattice planner (``dijkstra``) can only use the accelerations of its lattice. Between its
delays, this module lowers the same cost (eqs. 36–39, interface units; the map read with the
planners' reachability rule, :mod:`scand.planning.sampling`, but through a C¹ cubic) by
damped, projected Newton steps on the accelerations of each delay-free segment. A backtracking
line search accepts a step only if it lowers the cost and keeps every constraint: |α| ≤ α_max,
|ω| ≤ ω_max, every step on a reachable angle, and (for a segment that ends in a delayed move)
the delay priced at its new value. The segment's first state is fixed, so the dynamics stay
exactly those of eqs. 34–35, and the result never costs more than its input.

Radians and seconds inside; the cost is computed in deg, deg/s, deg/s², s like
:func:`scand.cost.path_cost`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.motion import delay_for
from scand.planning.interface import Maps
from scand.planning.sampling import fractional_row

FloatArray = NDArray[np.float64]
D = 180.0 / math.pi  # rad → deg


@dataclass(frozen=True)
class _Segment:
    """Steps ``a .. b−1`` of the trajectory with no delay after step a; ``target`` is the
    state of step b when a delayed move follows (its delay is priced), else None."""

    a: int
    b: int
    target: tuple[float, float] | None


def _segments(delay: FloatArray) -> list[_Segment]:
    n = len(delay)
    starts = [0, *[i for i in range(1, n) if delay[i] > 0.0]]
    out = []
    for s, a in enumerate(starts):
        b = starts[s + 1] if s + 1 < len(starts) else n
        out.append(_Segment(a, b, None))
    return out


class _SegmentProblem:
    """The cost of one segment as a function of its free accelerations ``α[a .. b−2]``."""

    def __init__(self, cell: Cell, maps: Maps, j0: int, seg: _Segment, theta0: float,
                 omega0: float, target: tuple[float, float] | None) -> None:
        self.cell = cell
        self.m = seg.b - seg.a  # steps in the segment
        cols = slice(j0 + seg.a + 1, j0 + seg.b)
        self.f = np.asarray(maps.columns(cols.start, cols.stop), dtype=float)
        self.valid = np.asarray(maps.valid_columns(cols.start, cols.stop), dtype=bool)
        self.required = self.valid.any(axis=0)  # steps some angle reaches
        self.theta0, self.omega0 = theta0, omega0
        self.target = target
        self.n_angles = self.f.shape[0]
        i = np.arange(1, self.m)  # step offsets 1..m−1 after the segment's start
        j = np.arange(self.m - 1)
        # θ_i = θ0 + ω0·i·Δt + Σ_{j<i} α_j·Δt²·(i − j − ½): the lower-triangular weights.
        dt = cell.dt
        self.W_theta = np.where(i[:, None] > j[None, :], (i[:, None] - j[None, :] - 0.5) * dt * dt,
                                0.0)
        self.W_omega = np.where(i[:, None] > j[None, :], dt, 0.0)
        self.base_theta = theta0 + omega0 * i * dt
        self.base_omega = omega0 + 0.0 * i

    def states(self, alpha: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.base_theta + self.W_theta @ alpha, self.base_omega + self.W_omega @ alpha

    def _read(self, theta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """f, its slope (per rad) and reachability at each step's angle.

        Reachability is the planners' rule (both neighbouring rows). The value is a
        Catmull–Rom cubic through the four nearest rows: C¹, unlike the linear reading, so
        the descent is not stuck on the kinks a linear reading puts at every row (where a
        lattice optimum sits), and closer to the smooth exact map.
        """
        n = self.n_angles
        x = fractional_row(theta, n)
        fl = np.floor(x)
        i0 = fl.astype(np.intp) % n
        i1, im, i2 = (i0 + 1) % n, (i0 - 1) % n, (i0 + 2) % n
        t = x - fl
        c = np.arange(len(theta))
        p0, p1, pm, p2 = self.f[i0, c], self.f[i1, c], self.f[im, c], self.f[i2, c]
        ok = self.valid[i0, c] & (self.valid[i1, c] | (t == 0.0))
        # Catmull–Rom: p(t) = p0 + t·m0 + t²·(…) + t³·(…), tangents m = (p_next − p_prev)/2.
        m0, m1 = 0.5 * (p1 - pm), 0.5 * (p2 - p0)
        a2 = 3.0 * (p1 - p0) - 2.0 * m0 - m1
        a3 = 2.0 * (p0 - p1) + m0 + m1
        val = p0 + t * (m0 + t * (a2 + t * a3))
        dval = m0 + t * (2.0 * a2 + 3.0 * t * a3)
        ddval = 2.0 * a2 + 6.0 * t * a3
        scale = n / (2.0 * math.pi)
        val = np.where(ok, np.clip(val, 0.0, 1.0), 0.0)
        slope = np.where(ok, dval * scale, 0.0)
        self.curvature = np.where(ok, ddval * scale * scale, 0.0)
        return val, slope, ok

    def cost(self, alpha: FloatArray) -> float:
        """The segment's cost, or inf where a constraint breaks."""
        c = self.cell
        if np.any(np.abs(alpha) > c.alpha_max * (1.0 + 1e-12)):
            return math.inf
        theta, omega = self.states(alpha)
        if np.any(np.abs(omega) > c.omega_max * (1.0 + 1e-12)):
            return math.inf
        f, _, ok = self._read(theta)
        if np.any(self.required & ~ok):
            return math.inf
        w = c.weights
        total = float(np.sum(w.k_a * (D * alpha) ** 2 + w.k_w * (D * omega) ** 2)
                      + np.sum(1.0 - f))
        if self.target is not None:
            end_theta = theta[-1] if len(theta) else self.theta0
            end_omega = omega[-1] if len(omega) else self.omega0
            d = float(delay_for(end_theta, end_omega, self.target[0], self.target[1], c.dt,
                                c.omega_max, c.alpha_max))
            total += w.k_d * max(d, 0.0)
        return total

    def hessian(self, alpha: FloatArray) -> FloatArray:
        """A positive semi-definite model of the cost's Hessian in α: the exact quadratic
        part plus the map's curvature where the map is concave (Gauss–Newton style)."""
        c = self.cell
        w = c.weights
        theta, _ = self.states(alpha)
        self._read(theta)
        concave = np.maximum(-self.curvature, 0.0)  # d²(1 − f)/dθ² = −f'' where ≥ 0
        H = 2.0 * D * D * (w.k_a * np.eye(len(alpha)) + w.k_w * (self.W_omega.T @ self.W_omega))
        return H + self.W_theta.T @ (concave[:, None] * self.W_theta)

    def gradient(self, alpha: FloatArray) -> FloatArray:
        """d cost / d α of the smooth part (the delay term is left to the line search)."""
        c = self.cell
        theta, omega = self.states(alpha)
        _, slope, _ = self._read(theta)
        w = c.weights
        g_omega = 2.0 * w.k_w * D * D * omega  # d/dω_i of k_w (Dω_i)²
        g_theta = -slope  # d/dθ_i of (1 − f_i)
        return (2.0 * w.k_a * D * D * alpha + self.W_omega.T @ g_omega
                + self.W_theta.T @ g_theta)


def _descend(problem: _SegmentProblem, alpha: FloatArray, iterations: int) -> FloatArray:
    """Damped Newton steps on the model Hessian, projected onto |α| ≤ α_max, each accepted
    only if the true cost of the segment drops (backtracking)."""
    best = alpha.copy()
    best_cost = problem.cost(best)
    if not math.isfinite(best_cost) or best.size == 0:
        return alpha
    a_max = problem.cell.alpha_max
    eye = np.eye(best.size)
    for _ in range(iterations):
        g = problem.gradient(best)
        H = problem.hessian(best)
        damping = 1e-9 * float(np.trace(H)) / best.size
        try:
            step = np.linalg.solve(H + damping * eye, g)
        except np.linalg.LinAlgError:
            step = g
        scale = 1.0
        improved = False
        for _ in range(30):
            cand = np.clip(best - scale * step, -a_max, a_max)
            cost = problem.cost(cand)
            if cost < best_cost - 1e-12:
                improved = True
                break
            scale *= 0.5
        if not improved:
            break
        gain = best_cost - cost
        best, best_cost = cand, cost
        if gain < 1e-9:
            break
    return best


def polish(cell: Cell, maps: Maps, j0: int, theta: FloatArray, omega: FloatArray,
           alpha: FloatArray, delay: FloatArray, *, iterations: int = 30
           ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A trajectory of steps ``j0 …`` (rad, rad/s, rad/s²; ``delay`` s) with each delay-free
    segment's accelerations polished; never costlier, same constraints, same delayed targets.

    Returns new ``(theta, omega, alpha)``; the delays of delayed steps are those the caller
    recomputes from the new states (the targets are kept).
    """
    theta, omega, alpha = theta.copy(), omega.copy(), alpha.copy()
    for seg in _segments(delay):
        if seg.b - seg.a < 2:
            continue
        target = (float(theta[seg.b]), float(omega[seg.b])) if seg.b < len(theta) else None
        problem = _SegmentProblem(cell, maps, j0, seg, float(theta[seg.a]),
                                  float(omega[seg.a]), target)
        free = alpha[seg.a:seg.b - 1]
        new = _descend(problem, free, iterations)
        th, om = problem.states(new)
        theta[seg.a + 1:seg.b] = th
        omega[seg.a + 1:seg.b] = om
        alpha[seg.a:seg.b - 1] = new
    return theta, omega, alpha
