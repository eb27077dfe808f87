"""``local_maxima``: follow the local maxima of the configuration map (paper, section 4.2).

The map is used as a potential field. A *guide path* takes, in every column j, the local
maximum of f reached by hill-climbing from the previous column's guide angle (the initial
table angle for column 0), within ``search_deg`` of it. Where no reachable angle lies within
``search_deg``, the climb starts from the column's nearest reachable angle instead (the guide
jumps; the table will need a delayed move to follow).

Hill-climbing moves row by row; the maximum is then placed between rows at the vertex of the
parabola through the top row and its neighbours, so that a smoothly moving ridge gives a
smoothly moving guide (not a staircase of whole rows).

The guide has corners and jumps (paper, Fig. 8a), so the table does not follow it exactly: a
*tracker* smooths it within ω_max and α_max (Fig. 8b–d). At step k it aims at the guide
angle ``LEAD_STEPS`` steps ahead, e = guide[k + LEAD_STEPS] − θ (shortest way round), with
the desired speed of a braking curve with a linear end and a speed loop::

    ω_des = sign(e) · min(ω_max, √(2 · BRAKE_FRACTION · α_max · |e|), |e| / TRACK_TIME_S)
    α     = clamp((ω_des − ω) / SPEED_TIME_S, ±α_max, and |ω + α·Δt| ≤ ω_max)

The braking curve lets the table arrive at the guide angle without overshoot at a fraction of
α_max (margin for a moving guide); the linear end (time constant ``TRACK_TIME_S``) removes
the chatter of a pure braking curve near e = 0; the speed loop (``SPEED_TIME_S`` =
``TRACK_TIME_S``/4, critically damped) spreads each speed change over a few steps; the lead
(``LEAD_STEPS·Δt = TRACK_TIME_S``) cancels the lag ``TRACK_TIME_S·v`` on a guide moving at v.

Where the smoothed path's next step enters the forbidden area, the planner falls back to
:func:`scand.planning.fallback.rotate_out_of_range` (Algorithm 1), so every plan is valid. The
planner is sensitive to local maxima (the paper says so): the guide may lead into a dead end,
which costs delays rather than validity.

Units: rad, rad/s, rad/s², s inside; ``search_deg`` in deg.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.planning.fallback import next_state, rotate_out_of_range
from scand.planning.interface import Maps, StepContext, StepResult, TableState
from scand.planning.sampling import fractional_row

__all__ = ["DEFAULTS", "LocalMaxima", "climb", "parse_search_deg", "peak_offset", "track"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

PLANNER = "local_maxima"

#: Default options (interface units), as in ``[planners.local_maxima]`` of the default config.
DEFAULTS: Mapping[str, Any] = {"search_deg": 90.0}

#: The tracker aims at the guide this many steps ahead (LEAD_STEPS·Δt ≈ TRACK_TIME_S).
LEAD_STEPS = 10
#: Time constant (s) of the tracker's linear end near the guide.
TRACK_TIME_S = 1.0
#: Time constant (s) of the tracker's speed loop (TRACK_TIME_S/4: critically damped).
SPEED_TIME_S = 0.25
#: The braking curve decelerates at this fraction of α_max.
BRAKE_FRACTION = 0.5


def parse_search_deg(options: Mapping[str, Any] | None) -> float:
    """The validated ``search_deg`` option (deg, in (0, 180]); ValueError naming the planner
    and the option for a bad value or an unknown option."""
    given = dict(options or {})
    unknown = sorted(set(given) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"planner {PLANNER}: unknown option(s) {', '.join(unknown)} "
                         f"(known: {', '.join(DEFAULTS)})")
    value = given.get("search_deg", DEFAULTS["search_deg"])
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"planner {PLANNER}: option 'search_deg' must be a number, "
                         f"got {value!r}")
    if not (math.isfinite(value) and 0.0 < value <= 180.0):
        raise ValueError(f"planner {PLANNER}: option 'search_deg' must be in (0, 180] deg, "
                         f"got {value!r}")
    return float(value)


# --------------------------------------------------------------------------- the guide


def _nearest_valid_row(valid: BoolArray, row: int, window: int | None) -> int | None:
    """Offset (rows) from ``row`` to the nearest reachable row within ``window`` rows (any
    distance where ``window`` is None); ties go to the positive side."""
    n = valid.shape[0]
    reach = n // 2 if window is None else min(window, n // 2)
    for d in range(reach + 1):
        if valid[(row + d) % n]:
            return d
        if valid[(row - d) % n]:
            return -d
    return None


def climb(f: FloatArray, valid: BoolArray, row: int, window: int) -> int | None:
    """Hill-climb one map column from ``row``: the offset (rows, |offset| ≤ ``window``) of the
    local maximum of ``f`` reached by moving to the higher neighbour while f strictly rises.

    The climb starts at ``row`` where it is reachable, else at the nearest reachable row
    within ``window``, else at the nearest reachable row of the column. It never enters an
    unreachable row. Returns None where no row of the column is reachable.
    """
    n = f.shape[0]
    start = _nearest_valid_row(valid, row, window)
    if start is None:
        start = _nearest_valid_row(valid, row, None)
        if start is None:
            return None
        window = n // 2
    lo, hi = -window, window
    offs = np.arange(lo, hi + 1)
    vals = np.where(valid[(row + offs) % n], f[(row + offs) % n], -1.0)
    c = start - lo  # index of the start row in vals
    up = c + 1 < vals.size and vals[c + 1] > vals[c]
    down = c > 0 and vals[c - 1] > vals[c]
    if not (up or down):
        return start
    step = 1 if up and (not down or vals[c + 1] >= vals[c - 1]) else -1
    seq = vals[c::step] if step > 0 else vals[c::-1]
    rising = np.diff(seq) > 0.0
    run = int(np.argmin(rising)) if not rising.all() else rising.size
    return start + step * run


def peak_offset(f: FloatArray, valid: BoolArray, row: int) -> float:
    """Sub-row position (rows, in [−0.5, 0.5]) of the maximum near the local maximum ``row``:
    the vertex of the parabola through its row and its two neighbours (0 on a plateau, or
    where a neighbour is unreachable)."""
    n = f.shape[0]
    lo, hi = (row - 1) % n, (row + 1) % n
    if not (valid[lo] and valid[hi]):
        return 0.0
    curv = f[lo] - 2.0 * f[row] + f[hi]
    if curv >= 0.0:
        return 0.0
    return float(np.clip(0.5 * (f[lo] - f[hi]) / curv, -0.5, 0.5))


# --------------------------------------------------------------------------- the tracker


def track(error: float, omega: float, cell: Cell) -> float:
    """The tracker's acceleration (rad/s²) toward an angle ``error`` (rad) away at speed
    ``omega`` (rad/s): see the module docstring. ``|ω + α·Δt| ≤ ω_max`` holds."""
    mag = abs(error)
    speed = min(cell.omega_max, math.sqrt(2.0 * BRAKE_FRACTION * cell.alpha_max * mag),
                mag / TRACK_TIME_S)
    desired = math.copysign(speed, error)
    alpha = (desired - omega) / max(cell.dt, SPEED_TIME_S)
    lo = max(-cell.alpha_max, (-cell.omega_max - omega) / cell.dt)
    hi = min(cell.alpha_max, (cell.omega_max - omega) / cell.dt)
    return min(hi, max(lo, alpha))


def _wrapped(angle: float) -> float:
    """``angle`` (rad) reduced to [−π, π): the shortest way round."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------- the planner


class LocalMaxima:
    """Section 4.2 as a plugin: a hill-climbing guide path, smoothed by a bounded-acceleration
    tracker, with Algorithm 1 where the smoothed path would enter the forbidden area.

    Option (``[planners.local_maxima]``): ``search_deg`` (deg, default 90): how far from the
    previous guide angle a local maximum is searched. ``guide`` holds the guide angles (rad,
    unwrapped) of the columns computed so far.
    """

    name: ClassVar[str] = PLANNER
    description: ClassVar[str] = (
        "local maxima (section 4.2): hill-climb each column of the map from the previous guide "
        "angle and track that guide within the speed and acceleration limits"
    )

    def __init__(self, cell: Cell, options: Mapping[str, Any] | None = None) -> None:
        self.cell = cell
        self.search_deg = parse_search_deg(options)
        self.guide: list[float] = []
        self._start = 0.0

    def reset(self, state: TableState) -> None:
        """A new path: the guide starts again from the table's angle."""
        self.guide = []
        self._start = state.theta

    def _extend(self, maps: Maps, upto: int) -> None:
        """Compute the guide up to column ``upto`` (included)."""
        n = maps.n_angles
        res = 2.0 * math.pi / n
        window = max(1, int(self.search_deg / math.degrees(res)))
        j0 = len(self.guide)
        if upto < j0:
            return
        f_cols = maps.columns(j0, upto + 1)
        v_cols = maps.valid_columns(j0, upto + 1)
        for c in range(upto + 1 - j0):
            prev = self.guide[-1] if self.guide else self._start
            row = round(float(fractional_row(prev, n))) % n
            base = prev + _wrapped(-math.pi + row * res - prev)  # that row, unwrapped near prev
            offset = climb(f_cols[:, c], v_cols[:, c], row, window)
            if offset is None:
                self.guide.append(base)
                continue
            top = (row + offset) % n
            self.guide.append(base + (offset + peak_offset(f_cols[:, c], v_cols[:, c], top)) * res)

    def step(self, ctx: StepContext) -> StepResult:
        """Track the guide ``LEAD_STEPS`` ahead; Algorithm 1 where the next step would be out
        of range (or nothing is known beyond step k)."""
        k, cell, state = ctx.k, ctx.cell, ctx.state
        if k + 1 >= ctx.n_known:
            return rotate_out_of_range(ctx)
        target = min(k + LEAD_STEPS, ctx.n_known - 1)
        self._extend(ctx.maps, target)
        alpha = track(_wrapped(self.guide[target] - state.theta), state.omega, cell)
        nxt = next_state(state, alpha, cell.dt)
        if not ctx.maps.value_at(nxt.theta, k + 1).valid:
            return rotate_out_of_range(ctx)
        return StepResult(alpha)
