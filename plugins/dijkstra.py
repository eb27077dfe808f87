"""``dijkstra``: the optimal reference planner over angle × time × angular velocity (paper 4.3).

The paper's Dijkstra-like search, made exact: a dynamic programme over time layers (time only
moves forward, so Dijkstra's priority queue reduces to one sweep, layer by layer) on a lattice
of table states that is *closed under the exact dynamics* (eqs. 34–35). Its answer is the
exact optimum of that lattice graph, and its trajectory obeys eqs. 34–35 to round-off.

The lattice (derivation and figures in ``docs/dijkstra.md``):

* speeds ``ω = w·Δω`` (``|w| ≤ W = (n_omega − 1)/2``), accelerations ``α = m·Δω/Δt``
  (``|m| ≤ M``, ``M·Δω/Δt ≤ α_max``);
* one step moves the table by ``(ω_k + ω_{k+1})·Δt/2 = (w_k + w_{k+1})·δ`` with
  ``δ = Δω·Δt/2 = 2π/A`` (``A`` even), so every angle is ``θ_c + N·δ``: the states of a layer
  are ``(N mod A, w)``, anchored at ``θ_c = θ0 + ω0·Δt/2`` by the continuous initial state;
* ``N + w`` keeps its parity along every edge (and is even after the first), so only half the
  states are stored: sheared columns ``q = (N + w)/2 mod A/2``, in which the min over the
  accelerations is a pure row shift and the move is a per-row roll by ``w``.

Edge cost (eq. 42, interface units as :func:`scand.cost.path_cost`): ``k_a·α² + k_w·ω'² +
(1 − f(θ', k+1))``; unreachable nodes are forbidden. Where no normal edge of a layer reaches a
reachable state, *delay edges* lead to rest at the reachable lattice angles nearest the braking
point, priced ``k_d·d + (1 − f)``. Radians and seconds inside.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.cost import Weights, path_cost
from scand.motion import delay_for
from scand.planning.fallback import MIN_DELAY_S
from scand.planning.interface import Maps, StepContext, StepResult, TableState
from scand.planning.polish import polish
from scand.planning.sampling import fractional_row, sample_columns

__all__ = ["DEFAULT_N_OMEGA", "MIN_N_OMEGA", "Dijkstra", "Lattice", "Trajectory", "solve"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: Speed levels of the lattice unless the options say otherwise.
DEFAULT_N_OMEGA = 61
#: Fewest speed levels the plugin accepts (``solve`` itself takes any odd number ≥ 3).
MIN_N_OMEGA = 41
#: Relative slack on α_max and ω_max when choosing the lattice (round-off of δ = 2π/A only).
LIMIT_SLACK = 1e-12
#: A lattice angle counts as reachable when the map is reachable this far (rad) on both of its
#: sides: the free set is robust to the round-off between lattice and integrated angles.
ANGLE_MARGIN = 1e-9
#: Integrated and lattice angles (rad) and speeds (rad/s) agree to this (relative to 1 + |x|).
LATTICE_TOL = 1e-9
#: A stored plan is reused while the table's state matches it to this (relative to 1 + |x|).
STATE_TOL = 1e-9


# --------------------------------------------------------------------------- the lattice


@dataclass(frozen=True)
class Lattice:
    """The state lattice of a cell for ``n_omega`` speed levels.

    ``W`` (speeds ``w·d_omega``, ``|w| ≤ W``), ``M`` (accelerations ``m·d_omega/dt``,
    ``|m| ≤ M``), ``A`` (even: lattice angles per turn), ``delta`` (rad, ``2π/A``), ``d_omega``
    (rad/s, ``2·delta/dt``), ``dt`` (s). ``delta·A = 2π`` and ``d_omega·dt = 2·delta`` hold by
    construction; ``W·d_omega ≤ ω_max`` and ``M·d_omega/dt ≤ α_max`` (to 1e-12 relative).
    """

    n_omega: int
    W: int
    M: int
    A: int
    delta: float
    d_omega: float
    dt: float

    @property
    def n_cols(self) -> int:
        """Stored columns per speed row: the states of one parity, ``A/2``."""
        return self.A // 2

    @property
    def d_alpha(self) -> float:
        """Acceleration step (rad/s²): ``d_omega/dt``."""
        return self.d_omega / self.dt

    @classmethod
    def build(cls, cell: Cell, n_omega: int, m_max: int | None = None) -> Lattice:
        """The lattice of ``cell`` with ``n_omega`` speed levels (odd, ≥ 3).

        ``Δω₀ = 2·ω_max/(n_omega − 1)``, ``δ₀ = Δω₀·Δt/2``; ``A = ⌈2π/δ₀⌉`` rounded up to even;
        then ``δ = 2π/A`` and ``Δω = 2δ/Δt ≤ Δω₀``, and ``M = ⌊α_max·Δt/Δω⌋`` (capped at
        ``m_max`` if given, for coarse test lattices). ValueError when no acceleration fits.
        """
        if isinstance(n_omega, bool) or not isinstance(n_omega, int | np.integer):
            raise ValueError(f"n_omega must be an integer, got {n_omega!r}")
        if n_omega < 3 or n_omega % 2 == 0:
            raise ValueError(f"n_omega must be odd and ≥ 3, got {n_omega}")
        W = (int(n_omega) - 1) // 2
        d_omega0 = cell.omega_max / W
        ratio = 2.0 * math.pi / (0.5 * d_omega0 * cell.dt)
        A = math.ceil(ratio * (1.0 - LIMIT_SLACK))
        A += A % 2
        delta = 2.0 * math.pi / A
        d_omega = 2.0 * delta / cell.dt
        M = math.floor(cell.alpha_max * cell.dt / d_omega * (1.0 + LIMIT_SLACK))
        if m_max is not None:
            M = min(M, int(m_max))
        if M < 1:
            need = 2.0 * cell.omega_max / (cell.alpha_max * cell.dt) + 1.0
            raise ValueError(
                f"n_omega = {n_omega}: the speed step {math.degrees(d_omega):.4g} deg/s exceeds "
                f"alpha_max·dt = {math.degrees(cell.alpha_max * cell.dt):.4g} deg/s; use "
                f"n_omega ≥ {math.ceil(need)}"
            )
        if M > 60:
            raise ValueError(f"n_omega = {n_omega}: {M} acceleration levels per sign (max 60)")
        return cls(int(n_omega), W, M, A, delta, d_omega, cell.dt)


class _Costs:
    """Edge-cost pieces in interface units: ``ca[m + M] = k_a·α_m²`` (α in deg/s²),
    ``kw[w + W] = k_w·ω_w²`` (ω in deg/s), and the weights."""

    def __init__(self, lat: Lattice, weights: Weights) -> None:
        self.weights = weights
        m = np.arange(-lat.M, lat.M + 1)
        w = np.arange(-lat.W, lat.W + 1)
        self.ca = weights.k_a * np.rad2deg(m * lat.d_alpha) ** 2
        self.kw = weights.k_w * np.rad2deg(w * lat.d_omega) ** 2

    def accel(self, alpha: FloatArray) -> FloatArray:
        """``k_a·α²`` for accelerations ``alpha`` (rad/s²)."""
        return self.weights.k_a * np.rad2deg(alpha) ** 2


# --------------------------------------------------------------------------- the map on the lattice


@dataclass(frozen=True)
class _LatticeMap:
    """The map columns ``j0 .. j1−1`` at the lattice angles ``θ_c + N·δ``, ``N = 0 .. A−1``.

    ``g[k, N] = 1 − f`` where reachable, ``inf`` where not; a *blocked* layer (no lattice
    angle reachable) has ``g = 1`` everywhere (f counts 0, every angle allowed: the arm holds).
    ``f[k, N]`` is the value the cost uses (0 where unreachable or blocked), ``ok`` reachability.
    """

    g: FloatArray
    f: FloatArray
    ok: BoolArray
    blocked: BoolArray


def _lattice_map(maps: Maps, j0: int, j1: int, theta_c: float, lat: Lattice) -> _LatticeMap:
    """Read columns ``j0 .. j1−1`` at the lattice angles (see :class:`_LatticeMap`).

    The same reading as :func:`scand.planning.sampling.sample_columns` (linear between rows,
    reachable where both neighbouring rows are), done once for all columns since the lattice
    angles are the same in every column; reachable requires it at ``θ ± ANGLE_MARGIN`` too.
    """
    f_cols = np.asarray(maps.columns(j0, j1), dtype=float)
    v_cols = np.asarray(maps.valid_columns(j0, j1), dtype=bool)
    n_rows = f_cols.shape[0]
    angles = theta_c + lat.delta * np.arange(lat.A)
    x = fractional_row(angles, n_rows)
    i0 = np.floor(x).astype(np.intp)
    frac = (x - i0)[:, None]
    i0 %= n_rows
    i1 = (i0 + 1) % n_rows
    f_lat = (1.0 - frac) * f_cols[i0] + frac * f_cols[i1]
    ok = v_cols[i0] & v_cols[i1]
    # Angles within the margin of a row: reachable only if reachable on both sides of it.
    tol = ANGLE_MARGIN * n_rows / (2.0 * math.pi)
    near = np.flatnonzero((frac[:, 0] <= tol) | (frac[:, 0] >= 1.0 - tol))
    for side in (-ANGLE_MARGIN, ANGLE_MARGIN):
        i = np.floor(fractional_row(angles[near] + side, n_rows)).astype(np.intp) % n_rows
        ok[near] &= v_cols[i] & v_cols[(i + 1) % n_rows]
    f_lat, ok = f_lat.T.copy(), ok.T.copy()
    blocked = ~ok.any(axis=1)
    f_used = np.where(ok, f_lat, 0.0)
    g = np.where(ok, 1.0 - f_used, np.inf)
    g[blocked] = 1.0
    return _LatticeMap(g, f_used, ok, blocked)


# --------------------------------------------------------------------------- delay edges


@dataclass(frozen=True)
class _DelayLayer:
    """Delay edges into one layer, by target column ``q`` of the rest row (``w = 0``):
    ``src`` (flat index ``i·H + q`` of the source state, −1 for none or the initial state),
    ``shift`` (``N' − N`` of the source, or ``N'`` itself from the initial state), ``d`` (s)."""

    src: IntArray
    shift: IntArray
    d: FloatArray


def _rest_targets(n_src: FloatArray, omega: FloatArray, even: IntArray, lat: Lattice,
                  alpha_max: float) -> tuple[IntArray, IntArray]:
    """For every source (lattice coordinate ``n_src``, speed ``omega`` rad/s): the reachable
    even lattice angles nearest above and below its braking point (``θ + ω|ω|/(2·α_max)``),
    unwrapped near it. ``even`` are the reachable even ``N`` in ``[0, A)``, sorted, non-empty.
    Returns ``(index of the source, N')`` for both sides."""
    b = n_src + omega * np.abs(omega) / (2.0 * alpha_max * lat.delta)
    base = np.floor(b / lat.A) * lat.A
    bm = b - base
    ext = np.concatenate((even - lat.A, even, even + lat.A, even + 2 * lat.A)).astype(float)
    up = ext[np.searchsorted(ext, bm, side="left")] + base
    down = ext[np.searchsorted(ext, bm, side="right") - 1] + base
    src = np.arange(n_src.size)
    return np.concatenate((src, src)), np.rint(np.concatenate((up, down))).astype(np.int64)


def _delay_edges(cell: Cell, lat: Lattice, costs: _Costs, g_next: FloatArray, even: IntArray,
                 n_src: FloatArray, omega: FloatArray, base_cost: FloatArray
                 ) -> tuple[IntArray, IntArray, IntArray, FloatArray, FloatArray]:
    """The best delay edge into each rest target: ``(target q, source index, N', d, cost)``.

    The delay is ``delay_for(θ, ω, θ', 0, Δt, ω_max, α_max)`` (at least ``MIN_DELAY_S``, as
    every delayed step of the project), the edge cost ``k_d·d + (1 − f(θ'))``.
    """
    src, n_to = _rest_targets(n_src, omega, even, lat, cell.alpha_max)
    d = np.asarray(delay_for(n_src[src] * lat.delta, omega[src], n_to * lat.delta, 0.0,
                             cell.dt, cell.omega_max, cell.alpha_max), dtype=float)
    d = np.maximum(d, MIN_DELAY_S)
    cost = base_cost[src] + costs.weights.k_d * d + g_next[n_to % lat.A]
    q = (n_to % lat.A) // 2
    order = np.lexsort((cost, q))
    first = order[np.flatnonzero(np.r_[True, q[order][1:] != q[order][:-1]])]
    return q[first], src[first], n_to[first], d[first], cost[first]


# --------------------------------------------------------------------------- the sweep


#: Target rows per block of the min over the accelerations (keeps the block in the L2 cache).
ROW_BLOCK = 12

#: Steps of back-pointer memory a planner allocates when it is built (its thread's workspace).
WARM_STEPS = 256

_Shift = tuple[int, int, int, int, FloatArray]


def _row_blocks(lat: Lattice, costs: _Costs) -> list[tuple[int, int, FloatArray, list[_Shift]]]:
    """The blocks of target rows ``[r0, r1)`` with their m = 0 cost column and, for every
    other acceleration ``m``, ``(code, m, lo, hi, cost column)`` over the target rows
    ``[lo, hi)`` of the block that have a source row ``w' − m`` (code j: the j-th m ≠ 0)."""
    n = lat.n_omega
    kw = costs.kw[:, None]
    blocks = []
    for r0 in range(0, n, ROW_BLOCK):
        r1 = min(n, r0 + ROW_BLOCK)
        shifts: list[_Shift] = []
        code = 0
        for m in range(-lat.M, lat.M + 1):
            if m == 0:
                continue
            code += 1
            lo, hi = max(r0, m), min(r1, n + m)
            if hi > lo:
                shifts.append((code, m, lo, hi, costs.ca[m + lat.M] + kw[lo:hi]))
        blocks.append((r0, r1, costs.ca[lat.M] + kw[r0:r1], shifts))
    return blocks


class _Workspace:
    """Buffers of one lattice shape ``(n_omega, H)``, reused from one solve to the next in a
    thread: the scratch layers and the back-pointers (fresh memory costs page faults)."""

    def __init__(self, n: int, H: int) -> None:
        self.shape = (n, H)
        self.V = np.empty((n, H))
        self.next = np.empty((n, H))
        self.U = np.empty((n, H))
        self.T = np.empty((ROW_BLOCK, H))
        self.mask = np.empty((ROW_BLOCK, H), dtype=bool)
        self.t8 = np.empty((ROW_BLOCK, H), dtype=np.int8)
        self._bp = np.empty((0, n, H), dtype=np.int8)

    def backpointers(self, L: int) -> NDArray[np.int8]:
        """``(L, n_omega, H)`` int8 back-pointer layers (contents undefined)."""
        if self._bp.shape[0] < L:
            self._bp = np.empty((L, *self.shape), dtype=np.int8)
        return self._bp[:L]

    def warm(self, L: int) -> None:
        """Allocate and touch back-pointers for ``L`` steps now, so a plan of up to L steps
        does not pay the page faults of fresh memory."""
        self.backpointers(L).fill(0)


_LOCAL = threading.local()


def _workspace(lat: Lattice) -> _Workspace:
    """This thread's workspace for the lattice's shape (only the latest shape is kept)."""
    ws: _Workspace | None = getattr(_LOCAL, "workspace", None)
    if ws is None or ws.shape != (lat.n_omega, lat.n_cols):
        ws = _Workspace(lat.n_omega, lat.n_cols)
        _LOCAL.workspace = ws
    return ws


class _Sweep:
    """The forward dynamic programme over the layers of one solve, with its back-pointers.

    ``V`` (``(n_omega, H)``, costs in interface units) holds the best cost to each state of
    the current layer: row ``w + W``, sheared column ``q = (N + w)/2 mod H``. A normal layer's
    back-pointer ``bp[k][w', q' − w']`` (the source column, before the roll) codes the
    acceleration of the best edge into the state ``(w', q')``:
    0 for ``m = 0``, ``j`` for the j-th entry of ``m_of`` (the min over m keeps the last strict
    improvement, so the code is the largest ``j`` that improved).
    """

    def __init__(self, cell: Cell, lat: Lattice, lmap: _LatticeMap, costs: _Costs) -> None:
        self.cell, self.lat, self.lmap, self.costs = cell, lat, lmap, costs
        self.L = lmap.g.shape[0]
        ws = _workspace(lat)
        self.ws = ws
        self.bp = ws.backpointers(self.L)
        self.V, self._next = ws.V, ws.next
        self.delays: dict[int, _DelayLayer] = {}
        self._initial = (0.0, 0.0)
        self._blocks = _row_blocks(lat, costs)
        self.m_of = np.array([0, *(m for m in range(-lat.M, lat.M + 1) if m != 0)],
                             dtype=np.int64)

    # ------------------------------------------------------------------ layer 1

    def _start(self) -> None:
        """Layer 1 from the continuous initial state: ``α = (w₁·Δω − ω0)/Δt`` for every
        lattice speed with ``|α| ≤ α_max``; the state lands on ``N₁ = w₁`` (``q = w₁``)."""
        lat, H = self.lat, self.lat.n_cols
        _, omega0 = self._initial
        w = np.arange(-lat.W, lat.W + 1)
        alpha = (w * lat.d_omega - omega0) / lat.dt
        adm = np.abs(alpha) <= self.cell.alpha_max * (1.0 + LIMIT_SLACK)
        cost = self.costs.accel(alpha) + self.costs.kw + self.lmap.g[1][w % lat.A]
        cost = np.where(adm, cost, np.inf)
        self.V.fill(np.inf)
        self.V[w + lat.W, w % H] = cost
        if self.lmap.blocked[1] or np.isfinite(cost).any():
            return
        n_src = np.array([-omega0 * lat.dt / (2.0 * lat.delta)])
        if not self._delay_into(self.V, 1, n_src, np.array([omega0]), np.zeros(1), None):
            self._block(1)
            self._start()

    # ------------------------------------------------------------------ normal layers

    def _relax(self, k: int) -> bool:
        """Normal edges from layer ``k`` (``self.V``) into ``self._next`` (layer ``k+1``);
        whether they reach any state (a finite cost).

        By blocks of target rows, so that the rows in use stay in the CPU cache: for each
        block, ``U[w'] = min_m V[w' − m] + k_a·α_m² + k_w·ω_w'²`` (with the back-pointers),
        then the roll of those rows into the next layer.
        """
        ws, V, bp = self.ws, self.V, self.bp[k + 1]
        U, T, mk, t8 = ws.U, ws.T, ws.mask, ws.t8
        g = self.lmap.g[k + 1]
        ge = np.concatenate((g[0::2], g[0::2]))
        go = np.concatenate((g[1::2], g[1::2]))
        reached = False
        for r0, r1, c0, shifts in self._blocks:
            np.add(V[r0:r1], c0, out=U[r0:r1])
            bp[r0:r1].fill(0)
            for code, m, lo, hi, cv in shifts:
                rows = hi - lo
                t, u, sel, e, b = T[:rows], U[lo:hi], mk[:rows], t8[:rows], bp[lo:hi]
                np.add(V[lo - m:hi - m], cv, out=t)
                np.less(t, u, out=sel)
                np.minimum(u, t, out=u)
                np.multiply(sel, code, out=e)
                np.maximum(b, e, out=b)
            self._roll_in(r0, r1, ge, go)
            reached = reached or bool(self._next[r0:r1].min() < np.inf)
        return reached

    def _roll_in(self, r0: int, r1: int, ge: FloatArray, go: FloatArray) -> None:
        """``next[w, q] = U[w, q − w] + g(N = 2q − w)`` for rows ``r0 .. r1−1`` (the move, in
        sheared columns); ``ge``/``go`` are the even/odd lattice angles' g, twice over."""
        H, W = self.lat.n_cols, self.lat.W
        U, out = self.ws.U, self._next
        for i in range(r0, r1):
            w = i - W
            s = w % H
            r = ((w + 1) // 2) % H
            gr = (go if w % 2 else ge)[H - r:2 * H - r]
            row, u = out[i], U[i]
            np.add(u[:H - s], gr[s:], out=row[s:])
            np.add(u[H - s:], gr[:s], out=row[:s])

    # ------------------------------------------------------------------ delay layers

    def _block(self, k: int) -> None:
        """Treat layer ``k`` as unreachable: f counts 0 and every angle is allowed."""
        self.lmap.g[k], self.lmap.f[k], self.lmap.blocked[k] = 1.0, 0.0, True

    def _delay_into(self, out: FloatArray, k: int, n_src: FloatArray, omega: FloatArray,
                    base: FloatArray, flat: IntArray | None) -> bool:
        """Fill ``out`` with layer ``k`` made of the delay edges from the given sources
        (lattice states of layer ``k−1``, ``flat`` their indices, or the initial state when
        ``flat`` is None). False, leaving ``out`` alone, when the layer has no reachable even
        lattice angle (no rest target of the reachable parity)."""
        lat, lmap, H = self.lat, self.lmap, self.lat.n_cols
        even = np.flatnonzero(lmap.ok[k, 0::2]) * 2
        if even.size == 0:
            return False
        q, src, n_to, d, cost = _delay_edges(self.cell, lat, self.costs, lmap.g[k], even, n_src,
                                             omega, base)
        rec = _DelayLayer(np.full(H, -1, dtype=np.int64), np.zeros(H, dtype=np.int64),
                          np.zeros(H))
        if flat is None:
            rec.shift[q] = n_to
        else:
            rec.src[q] = flat[src]
            rec.shift[q] = n_to - np.rint(n_src[src]).astype(np.int64)
        rec.d[q] = d
        out.fill(np.inf)
        out[lat.W, q] = cost
        self.delays[k] = rec
        return True

    def _delay_from_layer(self, k: int) -> bool:
        """Layer ``k+1`` (``self._next``) of delay edges from every finite state of layer k."""
        lat = self.lat
        flat = np.flatnonzero(np.isfinite(self.V))
        i, q = np.divmod(flat, lat.n_cols)
        w = i - lat.W
        n_src = ((2 * q - w) % lat.A).astype(float)
        return self._delay_into(self._next, k + 1, n_src, w * lat.d_omega,
                                self.V.ravel()[flat], flat)

    # ------------------------------------------------------------------ the sweep

    def run(self, theta0: float, omega0: float) -> None:
        """All layers: normal edges, delay edges where no normal edge reaches the map."""
        self._initial = (theta0, omega0)
        self._start()
        for k in range(1, self.L - 1):
            reached = self._relax(k)
            if not (reached or self.lmap.blocked[k + 1] or self._delay_from_layer(k)):
                self._block(k + 1)
                self._relax(k)
            self.V, self._next = self._next, self.V

    def backtrack(self) -> tuple[IntArray, IntArray, FloatArray]:
        """Per layer 1 .. L−1 of the best path: speed index ``w``, the unwrapped ``N``
        (relative to θ_c) and the delay (s, 0 for a normal edge)."""
        lat, L, H = self.lat, self.L, self.lat.n_cols
        w_path = np.zeros(L, dtype=np.int64)
        shift = np.zeros(L, dtype=np.int64)
        d = np.zeros(L)
        i, q = divmod(int(np.argmin(self.V)), H)
        for k in range(L - 1, 0, -1):
            w_path[k] = i - lat.W
            rec = self.delays.get(k)
            if rec is not None:
                d[k], shift[k] = rec.d[q], rec.shift[q]
                if k > 1:
                    i, q = divmod(int(rec.src[q]), H)
            elif k > 1:  # the back-pointer sits at the source column (before the roll)
                q = (q - int(w_path[k])) % H
                i -= int(self.m_of[self.bp[k][i, q]])
        if d[1] == 0.0 and q != w_path[1] % H:
            raise RuntimeError("dijkstra: the back-pointers do not lead to the initial state")
        n_path = np.zeros(L, dtype=np.int64)
        for k in range(1, L):
            if d[k] > 0.0:
                n_path[k] = shift[k] if k == 1 else n_path[k - 1] + shift[k]
            else:
                n_path[k] = w_path[1] if k == 1 else n_path[k - 1] + w_path[k - 1] + w_path[k]
        return w_path, n_path, d


# --------------------------------------------------------------------------- the trajectory


@dataclass(frozen=True)
class Trajectory:
    """The lattice optimum for steps ``j0 .. j0 + n − 1`` (radians and seconds).

    The table is at ``theta[i]`` (rad, unwrapped) with ``omega[i]`` (rad/s) at step ``j0 + i``;
    ``alpha[i]`` (rad/s²) applies from step ``j0 + i`` to the next (``alpha[n−1] = 0``, and 0
    before a delayed step); ``delay[i]`` (s) is the wait before step ``j0 + i`` (``delay[0] =
    0``: step j0 is the given state). ``f[i]`` is the map value the cost used (0 where the step
    is unreachable). ``cost`` is the lattice optimum in interface units, equal to
    :func:`scand.cost.path_cost` of this trajectory; ``lattice`` the lattice it was found on.
    """

    j0: int
    theta: FloatArray
    omega: FloatArray
    alpha: FloatArray
    delay: FloatArray
    f: FloatArray
    cost: float
    lattice: Lattice

    @property
    def j1(self) -> int:
        """One past the last step planned."""
        return self.j0 + len(self.theta)

    def result(self, k: int) -> StepResult:
        """The planner's answer for the transition from step ``k`` to ``k + 1``."""
        i = k - self.j0
        if not 0 <= i < len(self.theta) - 1:
            raise IndexError(f"step {k} is outside the planned transitions "
                             f"{self.j0}..{self.j1 - 2}")
        if self.delay[i + 1] > 0.0:
            target = TableState(float(self.theta[i + 1]), float(self.omega[i + 1]))
            return StepResult(0.0, target=target, delay=float(self.delay[i + 1]))
        return StepResult(float(self.alpha[i]))

    def matches(self, k: int, state: TableState) -> bool:
        """Whether ``state`` is this plan's state at step ``k`` (to ``STATE_TOL``)."""
        i = k - self.j0
        if not 0 <= i < len(self.theta):
            return False
        return (abs(self.theta[i] - state.theta) <= STATE_TOL * (1.0 + abs(state.theta))
                and abs(self.omega[i] - state.omega) <= STATE_TOL * (1.0 + abs(state.omega)))


def _integrate(cell: Cell, lat: Lattice, initial: TableState, w_path: IntArray,
               n_path: IntArray, d: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact integration (eqs. 34–35, as the runner does it) of the chosen accelerations from
    the exact initial state; a delayed step lands on its rest target. Checks every state
    against the lattice (``θ_c + N·δ``, ``w·Δω``) to ``LATTICE_TOL``."""
    L, dt = len(w_path), lat.dt
    theta, omega, alpha = np.zeros(L), np.zeros(L), np.zeros(L)
    theta[0], omega[0] = initial.theta, initial.omega
    theta_c = initial.theta + 0.5 * initial.omega * dt
    lat_theta = theta_c + n_path * lat.delta
    lat_omega = w_path * lat.d_omega
    for k in range(L - 1):
        if d[k + 1] > 0.0:
            theta[k + 1], omega[k + 1] = lat_theta[k + 1], 0.0
            continue
        if k == 0:
            a = (lat_omega[1] - initial.omega) / dt
        else:  # from a lattice state (a delayed one rests: w = 0)
            a = (w_path[k + 1] - w_path[k]) * lat.d_alpha
        a = min(cell.alpha_max, max(-cell.alpha_max, float(a)))
        alpha[k] = a
        theta[k + 1] = theta[k] + omega[k] * dt + 0.5 * a * dt * dt
        omega[k + 1] = omega[k] + a * dt
    bad = (np.abs(theta[1:] - lat_theta[1:]) > LATTICE_TOL * (1.0 + np.abs(theta[1:]))) | (
        np.abs(omega[1:] - lat_omega[1:]) > LATTICE_TOL * (1.0 + np.abs(omega[1:])))
    if bad.any():
        k = int(np.flatnonzero(bad)[0]) + 1
        raise RuntimeError(f"dijkstra: integrated state of step {k} left the lattice")
    return theta, omega, alpha


def solve(cell: Cell, maps: Maps, initial: TableState, j0: int, j1: int,
          n_omega: int = DEFAULT_N_OMEGA, *, m_max: int | None = None,
          polish: bool = False) -> Trajectory:
    """The optimal table trajectory over map columns ``j0 .. j1−1`` from ``initial`` at step j0.

    ``initial`` (rad, rad/s) is continuous; ``n_omega`` (odd) the speed levels of the lattice
    (:meth:`Lattice.build`; ``m_max`` caps the acceleration levels, for coarse test lattices).
    Returns the exact optimum of the lattice graph described in ``docs/dijkstra.md``; with
    ``polish``, that optimum polished in the continuum (:func:`polished`), never costlier.
    """
    if not 0 <= j0 < j1 <= len(maps):
        raise ValueError(f"solve: need 0 ≤ j0 < j1 ≤ {len(maps)}, got j0={j0}, j1={j1}")
    lat = Lattice.build(cell, n_omega, m_max)
    costs = _Costs(lat, cell.weights)
    theta0, omega0 = float(initial.theta), float(initial.omega)
    f0_arr, ok0 = sample_columns(np.asarray(maps.columns(j0, j0 + 1), dtype=float),
                                 np.asarray(maps.valid_columns(j0, j0 + 1), dtype=bool),
                                 np.array([theta0]))
    f0 = float(f0_arr[0]) if ok0[0] else 0.0
    L = j1 - j0
    if L == 1:
        one = np.array([theta0]), np.array([omega0]), np.zeros(1), np.zeros(1)
        return Trajectory(j0, *one, np.array([f0]), 1.0 - f0, lat)
    theta_c = theta0 + 0.5 * omega0 * cell.dt
    lmap = _lattice_map(maps, j0, j1, theta_c, lat)
    sweep = _Sweep(cell, lat, lmap, costs)
    sweep.run(theta0, omega0)
    best = float(np.min(sweep.V))
    w_path, n_path, d = sweep.backtrack()
    theta, omega, alpha = _integrate(cell, lat, TableState(theta0, omega0), w_path, n_path, d)
    f = np.empty(L)
    f[0] = f0
    f[1:] = lmap.f[np.arange(1, L), n_path[1:] % lat.A]
    traj = Trajectory(j0, theta, omega, alpha, d, f, best + 1.0 - f0, lat)
    return polished(cell, maps, traj) if polish else traj


def polished(cell: Cell, maps: Maps, traj: Trajectory) -> Trajectory:
    """``traj`` with the accelerations of its delay-free segments polished in the continuum
    (:func:`scand.planning.polish.polish`): no lattice restricts them any more, the dynamics
    stay exact, and the cost (same model) never rises. If the exact map (``value_at``) does
    not reach a polished step the lattice reached, the lattice optimum is kept."""
    theta, omega, alpha = polish(cell, maps, traj.j0, traj.theta, traj.omega, traj.alpha,
                                 traj.delay)
    delay = traj.delay.copy()
    for i in np.flatnonzero(delay > 0.0):
        if i == 0:
            continue
        d = float(delay_for(theta[i - 1], omega[i - 1], theta[i], omega[i], cell.dt,
                            cell.omega_max, cell.alpha_max))
        delay[i] = max(d, MIN_DELAY_S)
    cols = np.arange(traj.j0, traj.j1)
    f_cols = np.asarray(maps.columns(traj.j0, traj.j1), dtype=float)
    v_cols = np.asarray(maps.valid_columns(traj.j0, traj.j1), dtype=bool)
    f, ok = sample_columns(f_cols, v_cols, theta[None, :])
    f, ok = f[0], ok[0]
    reached = np.flatnonzero(traj.f[1:] > 0.0) + 1
    values_at = getattr(maps, "values_at", None)
    if values_at is not None:  # the map cache's batched exact query
        exact_ok = np.asarray(values_at(theta[reached], cols[reached]).valid, dtype=bool)
    else:
        exact_ok = np.array([maps.value_at(float(theta[i]), int(cols[i])).valid
                             for i in reached], dtype=bool)
    if not exact_ok.all():
        return traj
    c = path_cost(np.rad2deg(theta), np.rad2deg(omega), np.rad2deg(alpha), np.where(ok, f, 0.0),
                  delay, cell.weights)
    if c.total > traj.cost + 1e-9:
        return traj
    return Trajectory(traj.j0, theta, omega, alpha, delay, np.where(ok, f, 0.0), c.total,
                      traj.lattice)


# --------------------------------------------------------------------------- the plugin


def _int_option(options: Mapping[str, Any], key: str, default: int) -> int:
    """An integer option of ``[planners.dijkstra]``; ValueError naming it otherwise."""
    value = options.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"planners.dijkstra.{key} must be an integer, got {value!r}")
    return int(value)


class Dijkstra:
    """The optimal reference planner (paper 4.3) as a plugin.

    Options (``[planners.dijkstra]``): ``n_omega`` (odd speed levels, ≥ 41, default 61),
    ``polish`` (default true: polish the lattice optimum in the continuum, :func:`polished`)
    and ``horizon`` (steps; 0 = plan the whole known path at once and serve the stored plan,
    re-planning when the path grows or the table leaves the plan; p > 0 = receding horizon:
    re-plan over the next p steps at every step and answer the first transition).
    """

    name: ClassVar[str] = "dijkstra"
    description: ClassVar[str] = (
        "optimal reference (section 4.3): exact dynamic programme over angle × time × "
        "angular velocity on a lattice closed under the table dynamics, with delay edges"
    )

    def __init__(self, cell: Cell, options: Mapping[str, Any] | None = None) -> None:
        opts = dict(options or {})
        unknown = sorted(set(opts) - {"n_omega", "horizon", "polish"})
        if unknown:
            raise ValueError(f"planner dijkstra: unknown option(s) {', '.join(unknown)}")
        n_omega = _int_option(opts, "n_omega", DEFAULT_N_OMEGA)
        if n_omega < MIN_N_OMEGA or n_omega % 2 == 0:
            raise ValueError(
                f"planners.dijkstra.n_omega must be odd and ≥ {MIN_N_OMEGA}, got {n_omega}")
        horizon = _int_option(opts, "horizon", 0)
        if horizon < 0:
            raise ValueError(f"planners.dijkstra.horizon must be ≥ 0, got {horizon}")
        polish_opt = opts.get("polish", True)
        if not isinstance(polish_opt, bool):
            raise ValueError(f"planners.dijkstra.polish must be true or false, got {polish_opt!r}")
        self.polish = polish_opt
        self.lattice = Lattice.build(cell, n_omega)  # fails here, not at the first step
        _workspace(self.lattice).warm(WARM_STEPS)
        self.cell = cell
        self.n_omega = n_omega
        self.horizon = horizon
        self._plan: Trajectory | None = None

    def reset(self, state: TableState) -> None:
        """A new path: forget the stored plan."""
        self._plan = None

    def step(self, ctx: StepContext) -> StepResult:
        """The planned transition from ``ctx.k`` to ``ctx.k + 1`` (α = 0 when nothing is known
        beyond step k)."""
        k = ctx.k
        if k + 1 >= ctx.n_known:
            return StepResult(0.0)
        if self.horizon > 0:
            j1 = min(k + self.horizon, ctx.n_known - 1) + 1
            return solve(self.cell, ctx.maps, ctx.state, k, j1, self.n_omega,
                         polish=self.polish).result(k)
        plan = self._plan
        if (plan is None or plan.j1 < ctx.n_known or not plan.j0 <= k < plan.j1 - 1
                or not plan.matches(k, ctx.state)):
            plan = solve(self.cell, ctx.maps, ctx.state, k, ctx.n_known, self.n_omega,
                         polish=self.polish)
            self._plan = plan
        return plan.result(k)


# --------------------------------------------------------------------------- benchmark


def benchmark_maps(n_steps: int = 200, n_angles: int = 360, seed: int = 7) -> Any:
    """A realistic grayscale test map (``GridMaps``): a smooth value field in (0.2, 1] with two
    obstacles (f = 0 blobs) across the drifting optimum."""
    from scand.planning.gridmaps import GridMaps

    rng = np.random.default_rng(seed)
    ang = np.deg2rad(-180.0 + np.arange(n_angles) * 360.0 / n_angles)[:, None]
    t = np.arange(n_steps)[None, :] / n_steps
    field = 0.6 + 0.25 * np.cos(ang - 2.0 * np.pi * t * 0.7) + 0.15 * np.sin(3 * ang + 5 * t)
    field += 0.02 * rng.standard_normal(field.shape)
    f = np.clip(field, 0.2, 1.0)
    for c_deg, k_mid, half_deg, half_k in ((30.0, 60, 25.0, 15), (-100.0, 140, 30.0, 20)):
        da = np.rad2deg((ang - math.radians(c_deg) + np.pi) % (2 * np.pi) - np.pi) / half_deg
        dk = (np.arange(n_steps)[None, :] - k_mid) / half_k
        f[(da**2 + dk**2) < 1.0] = 0.0
    return GridMaps(f)


def main() -> None:
    """``python -m plugins.dijkstra``: time a whole 200-step plan on one core.

    Prints, per lattice, the first (cold: buffers allocated) and the median of 5 further
    whole plans (wall time, ``time.perf_counter``) on :func:`benchmark_maps`.
    """
    import time

    from scand.bench.timing import machine_line, median_time, pin_to_one_core
    from scand.cell import default_cell

    pin_to_one_core()
    cell = default_cell()
    maps = benchmark_maps()
    rest = TableState(0.0, 0.0)
    for n_omega in (MIN_N_OMEGA, DEFAULT_N_OMEGA):
        lat = Lattice.build(cell, n_omega)
        _LOCAL.workspace = None
        t0 = time.perf_counter()
        traj = solve(cell, maps, rest, 0, len(maps), n_omega)
        cold = time.perf_counter() - t0
        warm = median_time(lambda n=n_omega: solve(cell, maps, rest, 0, len(maps), n),
                           repeats=5, warmup=0)
        print(f"n_omega={n_omega} (M={lat.M}, A={lat.A}, {lat.n_omega}x{lat.n_cols} states a "
              f"layer), {len(maps)} steps x {maps.n_angles} angles: median {warm:.3f} s "
              f"(first {cold:.3f} s), cost {traj.cost:.6f}, "
              f"delays {int(np.count_nonzero(traj.delay))}")
    print(machine_line())


if __name__ == "__main__":
    main()
