"""Singularity factor of the value function (section 3.6): near 0 close to a singularity,
never 0, 1 far from all of them.

The arm (spherical wrist, ``d2 = d3 = 0``) has three singularities; each has a term

    term(x) = floor + (1 - floor)·smoothstep(min(x, 1)),   smoothstep(t) = 3t² - 2t³

with a dimensionless distance x that is 0 at the singularity and 1 at the edge of its band:

- wrist (axes 4 and 6 aligned, θ5 = 0 or π): ``x = |sin θ5| / sin(wrist_deg)``;
- elbow stretched or folded (the wrist at the largest or smallest reach): with
  ``φ = atan2(d4, a3)`` the elbow triangle's angle is ``β = θ3 - φ`` (the IK's eq. 24 angle;
  β = 0 stretched, β = π folded), ``x = |sin β| / sin(elbow_deg)``;
- shoulder (wrist centre on the J1 axis): ρ, the horizontal distance of the wrist centre from
  the J1 axis, ``ρ = |a1 + a2·c2 + a3·c23 + d4·s23|``, ``x = ρ / shoulder_mm``.

(θ_i = q_i + offset_i are the DH angles.) The factor is the product of the three terms: 1 out
of every band, about ``floor`` at one singularity, never below ``floor³ > 0``. A singular pose
can be the only way to reach a location (the probe looking straight down the J1 axis); the
factor makes the planner avoid it where it can without forbidding it (paper, section 3.6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scand import config as _config
from scand.kinematics import Arm
from scand.obstacles import smoothstep

__all__ = [
    "SingularityParams",
    "elbow_phi",
    "singularity_factor",
    "singularity_factor_from",
    "singularity_terms",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SingularityParams:
    """Bands of the singularity factor: ``wrist`` and ``elbow`` (rad), ``shoulder_mm`` (mm),
    ``floor`` (1, in (0, 1]). See the module docstring."""

    wrist: float = math.radians(10.0)
    elbow: float = math.radians(10.0)
    shoulder_mm: float = 60.0
    floor: float = 0.05

    def __post_init__(self) -> None:
        for name in ("wrist", "elbow"):
            v = getattr(self, name)
            if not 0.0 < v <= math.pi / 2:
                raise ValueError(f"SingularityParams.{name}: band must be in (0, π/2] rad, got {v}")
        if not (math.isfinite(self.shoulder_mm) and self.shoulder_mm > 0.0):
            raise ValueError(f"SingularityParams.shoulder_mm: must be > 0, got {self.shoulder_mm}")
        if not 0.0 < self.floor <= 1.0:
            raise ValueError(f"SingularityParams.floor: must be in (0, 1], got {self.floor}")

    @classmethod
    def from_config(cls, s: _config.SingularityConfig) -> SingularityParams:
        """From the config section (degrees, mm)."""
        return cls(math.radians(s.wrist_deg), math.radians(s.elbow_deg), s.shoulder_mm, s.floor)

    @property
    def sin_wrist(self) -> float:
        """``sin(wrist band)``: |sin θ5| at the edge of the wrist band."""
        return math.sin(self.wrist)

    @property
    def sin_elbow(self) -> float:
        """``sin(elbow band)``: |sin β| at the edge of the elbow band."""
        return math.sin(self.elbow)


def _term(x: FloatArray, floor: float) -> FloatArray:
    return floor + (1.0 - floor) * smoothstep(x)


def elbow_phi(arm: Arm) -> float:
    """``φ = atan2(d4, a3)`` (rad): the DH θ3 at which the elbow is stretched (β = 0)."""
    return math.atan2(float(arm.d[3]), float(arm.a[2]))


def _primitives(arm: Arm, q: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    q_ = np.asarray(q, dtype=float)
    if q_.ndim == 0 or q_.shape[-1] != 6:
        raise ValueError(f"q must have shape (..., 6) (rad), got {q_.shape}")
    th = q_ + arm.offsets
    t2, t23 = th[..., 1], th[..., 1] + th[..., 2]
    rho = np.abs(arm.a[0] + arm.a[1] * np.cos(t2) + arm.a[2] * np.cos(t23)
                 + arm.d[3] * np.sin(t23))
    return np.abs(np.sin(th[..., 4])), np.abs(np.sin(th[..., 2] - elbow_phi(arm))), rho


def singularity_terms(
    arm: Arm, q: ArrayLike, params: SingularityParams
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The wrist, elbow and shoulder terms (each ``(...)``, in [floor, 1]) for q (rad,
    ``(..., 6)``)."""
    s5, sb, rho = _primitives(arm, q)
    f = params.floor
    return (_term(s5 / params.sin_wrist, f), _term(sb / params.sin_elbow, f),
            _term(rho / params.shoulder_mm, f))


def singularity_factor(arm: Arm, q: ArrayLike, params: SingularityParams) -> FloatArray:
    """The singularity factor (product of the three terms) for q (rad ``(..., 6)``)."""
    return singularity_factor_from(*_primitives(arm, q), params)


def singularity_factor_from(
    abs_sin5: ArrayLike, abs_sin_beta: ArrayLike, rho_mm: ArrayLike, params: SingularityParams
) -> FloatArray:
    """The factor from its primitives: ``|sin θ5|``, ``|sin β|`` and ρ (mm), broadcasting."""
    f = params.floor
    out = _term(np.asarray(abs_sin5, dtype=float) / params.sin_wrist, f)
    out *= _term(np.asarray(abs_sin_beta, dtype=float) / params.sin_elbow, f)
    out *= _term(np.asarray(rho_mm, dtype=float) / params.shoulder_mm, f)
    return out
