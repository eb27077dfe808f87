"""Path cost of a planned table trajectory (eqs. 34–39, 41–42), shared by planners and reports.

Costs are computed in interface units: θ in deg, ω in deg/s, α in deg/s², delays in s. The
weights therefore carry units: ``k_a`` in s⁴/deg² (per (deg/s²)²), ``k_w`` in s²/deg² (per
(deg/s)²), ``k_d`` per s; every cost is dimensionless.

For a path of n steps (step k is location seq = k)::

    C_aw    = Σ_{k=0}^{n−2} [d[k+1] = 0] · (k_a·α[k]² + k_w·ω[k+1]²)      (eq. 36)
    C_adv   = Σ_{k=0}^{n−1} (1 − f[k])                                   (eq. 37)
    C_delay = k_d · Σ_{k=0}^{n−1} d[k]                                   (eq. 38)
    C_path  = C_aw + C_adv + C_delay                                     (eq. 39)

ω[k+1] = ω[k] + α[k]·Δt is the speed *after* the transition k → k+1 (eq. 34), so ω[0] is never
priced. A delayed transition (d[k+1] > 0) is priced by C_delay alone: its α[k] is recorded as 0
and it adds nothing to C_aw. Unreachable steps count f = 0.

The graph and ray planners price one transition k → k+1 with :func:`edge_cost` (eq. 42), or
:func:`delayed_edge_cost` when it needs a delay, so that::

    C_path = (1 − f[0]) + k_d·d[0] + Σ_{k=0}^{n−2} edge_k

exactly as :func:`path_cost` computes it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "PathCost",
    "Weights",
    "delayed_edge_cost",
    "edge_cost",
    "integrate",
    "node_cost",
    "path_cost",
    "transition_cost",
]

FloatArray = NDArray[np.float64]


class Weights(NamedTuple):
    """Cost weights in interface units (cost is dimensionless)."""

    k_a: float
    """Weight of the squared table acceleration, per (deg/s²)²."""
    k_w: float
    """Weight of the squared table speed, per (deg/s)²."""
    k_d: float
    """Weight of the delays, per s."""


class PathCost(NamedTuple):
    """The terms of eq. 39 for one path, plus delay statistics."""

    aw: float
    """C_aw, eq. 36 (delayed transitions excluded)."""
    adv: float
    """C_adv, eq. 37: Σ (1 − f) over all n steps."""
    delay: float
    """C_delay, eq. 38: k_d · Σ d."""
    total: float
    """C_path = aw + adv + delay, eq. 39."""
    delayed_steps: int
    """Number of steps k with d[k] > 0 (step 0 included)."""
    total_delay_s: float
    """Σ d (s)."""


# --------------------------------------------------------------------------- shared pieces


def transition_cost(
    alpha: ArrayLike, omega_next: ArrayLike, weights: Weights
) -> float | FloatArray:
    """Eq. 36 term of one transition k → k+1: ``k_a·α[k]² + k_w·ω[k+1]²``.

    ``alpha`` (deg/s²) is the acceleration applied from step k to k+1 and ``omega_next`` (deg/s)
    the speed *reached* at step k+1 (ω[k] + α[k]·Δt). Vectorised, no input checks (hot loop).
    """
    a = np.asarray(alpha, dtype=float)
    w = np.asarray(omega_next, dtype=float)
    out = weights.k_a * a * a + weights.k_w * w * w
    return out.item() if out.ndim == 0 else out


def node_cost(omega: ArrayLike, f: ArrayLike, weights: Weights) -> float | FloatArray:
    """Eq. 41 node cost of a step: ``k_w·ω[k]² + 1 − f[k]``, with ω[k] (deg/s) the step's own speed.

    For k ≥ 1 this ω[k] is the ω[k+1] of the incoming transition, so do not add it to
    :func:`transition_cost` of that transition (that would count ``k_w·ω²`` twice); use
    :func:`edge_cost`. Step 0's speed is not priced: its share of C_path is ``1 − f[0]`` only.
    Vectorised, no input checks.
    """
    w = np.asarray(omega, dtype=float)
    out = weights.k_w * w * w + (1.0 - np.asarray(f, dtype=float))
    return out.item() if out.ndim == 0 else out


def edge_cost(
    alpha: ArrayLike, omega_next: ArrayLike, f_next: ArrayLike, weights: Weights
) -> float | FloatArray:
    """Eq. 42 cost of an undelayed transition k → k+1: ``k_a·α[k]² + k_w·ω[k+1]² + 1 − f[k+1]``.

    Equals ``k_a·α[k]² + node_cost(ω[k+1], f[k+1])``. Vectorised, no input checks.
    """
    a = np.asarray(alpha, dtype=float)
    out = weights.k_a * a * a + np.asarray(node_cost(omega_next, f_next, weights))
    return out.item() if out.ndim == 0 else out


def delayed_edge_cost(
    delay_s: ArrayLike, f_next: ArrayLike, weights: Weights
) -> float | FloatArray:
    """Cost of a transition k → k+1 that needs a delay d[k+1] > 0 (s): ``k_d·d[k+1] + 1 − f[k+1]``.

    The motion during the delay adds nothing to C_aw. Vectorised, no input checks.
    """
    out = weights.k_d * np.asarray(delay_s, dtype=float) + (1.0 - np.asarray(f_next, dtype=float))
    return out.item() if out.ndim == 0 else out


# --------------------------------------------------------------------------- dynamics


def integrate(
    theta0: ArrayLike, omega0: ArrayLike, alpha: ArrayLike, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Apply eqs. 34–35 to a sequence of accelerations; returns ``(theta, omega)``.

    ``ω[k+1] = ω[k] + α[k]·Δt`` and ``θ[k+1] = θ[k] + ω[k]·Δt + α[k]·Δt²/2``, in closed form::

        ω[k] = ω0 + Δt·Σ_{j<k} α[j]
        θ[k] = θ0 + Δt·Σ_{j<k} ω[j] + (Δt²/2)·Σ_{j<k} α[j]

    Units are those of the inputs (deg, deg/s, deg/s², s — or rad). ``alpha`` has shape
    ``(..., m)`` (a batch of sequences, e.g. one per ray); ``theta0`` and ``omega0`` broadcast
    against ``alpha.shape[:-1]``. The results have shape ``(..., m + 1)``, index 0 being the
    initial state. Angles are not wrapped; no limits are checked.
    """
    a = np.asarray(alpha, dtype=float)
    if a.ndim == 0:
        raise ValueError("alpha must be a sequence of accelerations, got a scalar")
    if not np.all(np.isfinite(a)):
        raise ValueError("alpha must be finite (got NaN or infinity)")
    try:
        step = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt must be a number, got {dt!r}") from None
    if not np.isfinite(step) or step < 0.0:
        raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
    batch = a.shape[:-1]
    initial = {}
    for name, value in (("theta0", theta0), ("omega0", omega0)):
        try:
            initial[name] = np.broadcast_to(np.asarray(value, dtype=float), batch)
        except (TypeError, ValueError):
            raise ValueError(
                f"{name} must be a number or an array broadcastable to alpha.shape[:-1] = {batch}"
            ) from None
    th0, w0 = initial["theta0"], initial["omega0"]
    for name, value in (("theta0", th0), ("omega0", w0)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name} must be finite (got NaN or infinity)")
    sum_a = np.cumsum(a, axis=-1)
    omega = np.empty((*batch, a.shape[-1] + 1))
    omega[..., 0] = w0
    omega[..., 1:] = w0[..., None] + step * sum_a
    theta = np.empty_like(omega)
    theta[..., 0] = th0
    theta[..., 1:] = (
        th0[..., None] + step * np.cumsum(omega[..., :-1], axis=-1) + (0.5 * step * step) * sum_a
    )
    return theta, omega


# --------------------------------------------------------------------------- path cost


def _vector(name: str, value: ArrayLike) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 1-D array of numbers") from None
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is not finite ({arr[bad[0]]})")
    return arr


def _check_weights(weights: Weights) -> None:
    for name in Weights._fields:
        value = getattr(weights, name)
        if not isinstance(value, int | float | np.floating | np.integer):
            raise ValueError(f"weights.{name} must be a number, got {value!r}")
        if not np.isfinite(value) or value < 0.0:
            raise ValueError(f"weights.{name} must be finite and >= 0, got {value!r}")


def path_cost(
    theta_deg: ArrayLike,
    omega_deg_s: ArrayLike,
    alpha_deg_s2: ArrayLike,
    f: ArrayLike,
    delay_s: ArrayLike,
    weights: Weights,
) -> PathCost:
    """C_path of eq. 39 for an n-step plan, with its terms (see the module docstring).

    All arrays have length n, indexed by step k: ``theta_deg`` (deg; checked, not priced),
    ``omega_deg_s`` (deg/s), ``alpha_deg_s2`` (deg/s², applied from step k to k+1; ``alpha[n−1]``
    is ignored), ``f`` (value function at each step, in [0, 1], 0 where unreachable) and
    ``delay_s`` (s, the wait inserted before step k; ``delay_s[0]`` is the move from the initial
    state). The aw term of transition k → k+1 is skipped when ``delay_s[k+1] > 0``.

    Raises ValueError naming the argument for mismatched lengths, non-1-D arrays, NaN or infinite
    values, f outside [0, 1], negative delays, or negative/non-finite weights.
    """
    _check_weights(weights)
    arrays = {
        "theta_deg": _vector("theta_deg", theta_deg),
        "omega_deg_s": _vector("omega_deg_s", omega_deg_s),
        "alpha_deg_s2": _vector("alpha_deg_s2", alpha_deg_s2),
        "f": _vector("f", f),
        "delay_s": _vector("delay_s", delay_s),
    }
    n = len(arrays["theta_deg"])
    for name, arr in arrays.items():
        if len(arr) != n:
            raise ValueError(
                f"{name} has length {len(arr)}, expected {n} (the length of theta_deg)"
            )
    ff, d = arrays["f"], arrays["delay_s"]
    bad = np.flatnonzero((ff < 0.0) | (ff > 1.0))
    if bad.size:
        raise ValueError(f"f[{bad[0]}] = {ff[bad[0]]} is outside [0, 1]")
    bad = np.flatnonzero(d < 0.0)
    if bad.size:
        raise ValueError(f"delay_s[{bad[0]}] = {d[bad[0]]} is negative")

    alpha, omega = arrays["alpha_deg_s2"], arrays["omega_deg_s"]
    undelayed = d[1:] == 0.0
    terms = np.asarray(transition_cost(alpha[:-1], omega[1:], weights), dtype=float)
    aw = float(np.sum(terms[undelayed]))
    adv = float(np.sum(1.0 - ff))
    total_delay = float(np.sum(d))
    delay = float(weights.k_d * total_delay)
    return PathCost(
        aw=aw,
        adv=adv,
        delay=delay,
        total=aw + adv + delay,
        delayed_steps=int(np.count_nonzero(d > 0.0)),
        total_delay_s=total_delay,
    )
