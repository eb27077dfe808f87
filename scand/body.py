"""The arm's body as capsules, computed analytically from joint coordinates.

Body points (all in B, mm), index: meaning

====  ==============================================================================
0     base origin (frame 0)
1     shoulder, frame 1 origin ``(a1·c1, a1·s1, d1)``
2     elbow, frame 2 origin: ``+ a2·x2``
3     frame 3 origin: ``+ a3·x3``
4     wrist centre, frame 4 (= frame 5) origin: ``+ d4·z3``
5     flange, frame 6 origin: ``+ d6·z5``
6     probe end: ``flange + probe_length·z_T`` (z_T the tool frame's z axis)
====  ==============================================================================

Capsules (core segment between two points, radius from ``[cell.clearance]``):

====  ========  ===================  =============================================
#     points    radius               note
====  ========  ===================  =============================================
0     0 → 1     link_radius_mm[0]    column and shoulder offset
1     1 → 2     link_radius_mm[1]    upper arm
2     2 → 3     link_radius_mm[2]    elbow offset (a3)
3     3 → 4     link_radius_mm[3]    forearm
4     4 → 4     link_radius_mm[4]    the wrist (a ball: the Viper's a4 = a5 = d5 = 0)
5     4 → 5     link_radius_mm[5]    wrist to flange (d6)
6     5 → 6     probe_radius_mm      the probe body
====  ========  ===================  =============================================

The probe body is the physical probe: from the flange, ``probe_length_mm`` along the tool z
axis. With the default tool (100 mm along flange z) and ``probe_length_mm = 100`` it ends at
the tool frame origin. The tool origin itself is a point of the measurement (where the
location ``T_L`` puts the probe), not necessarily of the body.

:func:`capsules` drops the wrist ball when a neighbouring capsule that ends at the wrist is at
least as thick (then the ball lies inside it and can never be the closest part): this does
not change any clearance.

Everything is vectorised over any batch ``(..., 6)`` of q with a few trigonometric calls and
products of scalars, no 4x4 products (the arm structure is the one :class:`~scand.kinematics.Arm`
checks: spherical wrist, ``d2 = d3 = d5 = 0``, ``a4 = a5 = a6 = 0``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scand.kinematics import Arm

__all__ = [
    "CAPSULE_NAMES",
    "N_POINTS",
    "POINT_NAMES",
    "WORKPIECE_FIXED_POINTS",
    "Capsules",
    "body_points",
    "capsule_lengths",
    "capsules",
    "moving_points",
    "workpiece_fixed_points",
]

FloatArray = NDArray[np.float64]

POINT_NAMES = ("base", "shoulder", "elbow", "frame3", "wrist", "flange", "probe_end")
N_POINTS = len(POINT_NAMES)
CAPSULE_NAMES = ("link1", "link2", "link3", "link4", "link5", "link6", "probe")
_SEGMENTS = ((0, 1), (1, 2), (2, 3), (3, 4), (4, 4), (4, 5), (5, 6))

#: Points that are fixed in W for a given flange pose (the wrist centre, the flange, the probe
#: end): the table angle only moves them rigidly with the table.
WORKPIECE_FIXED_POINTS = (4, 5, 6)


@dataclass(frozen=True, eq=False)
class Capsules:
    """Capsule list: capsule i joins points ``a[i]`` and ``b[i]`` with radius ``radius[i]``
    (mm); ``names[i]`` says which part of the body it is."""

    a: tuple[int, ...]
    b: tuple[int, ...]
    radius: FloatArray
    names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.a)


def capsules(link_radius_mm: ArrayLike, probe_radius_mm: float) -> Capsules:
    """The body's capsules (see the module docstring), wrist ball dropped when redundant."""
    r = np.asarray(link_radius_mm, dtype=float)
    if r.shape != (6,):
        raise ValueError(f"link_radius_mm: expected 6 radii (links 1..6), got shape {r.shape}")
    radii = [*r.tolist(), float(probe_radius_mm)]
    if any(not np.isfinite(x) or x < 0.0 for x in radii):
        raise ValueError(f"capsule radii must be finite and ≥ 0 mm, got {radii}")
    keep = [i for i in range(7) if not (i == 4 and radii[4] <= max(radii[3], radii[5]))]
    return Capsules(
        tuple(_SEGMENTS[i][0] for i in keep),
        tuple(_SEGMENTS[i][1] for i in keep),
        np.array([radii[i] for i in keep]),
        tuple(CAPSULE_NAMES[i] for i in keep),
    )


def _q(arm: Arm, q: ArrayLike) -> FloatArray:
    q_ = np.asarray(q, dtype=float)
    if q_.ndim == 0 or q_.shape[-1] != 6:
        raise ValueError(f"q must have shape (..., 6) (rad), got {q_.shape}")
    return q_ + arm.offsets


def moving_points(arm: Arm, q: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Shoulder, elbow and frame-3 origin in B (mm), each ``(..., 3)``, from q (rad ``(..., 6)``;
    only q1..q3 matter)."""
    th = _q(arm, q)
    c1, s1 = np.cos(th[..., 0]), np.sin(th[..., 0])
    t2, t23 = th[..., 1], th[..., 1] + th[..., 2]
    c2, s2, c23, s23 = np.cos(t2), np.sin(t2), np.cos(t23), np.sin(t23)
    a1, d1, a2, a3 = arm.a[0], arm.d[0], arm.a[1], arm.a[2]
    r1, r2, r3 = a1, a1 + a2 * c2, a1 + a2 * c2 + a3 * c23  # reach along x1 = (c1, s1, 0)
    z2 = d1 - a2 * s2
    z3 = z2 - a3 * s23  # y1 = (0, 0, -1)
    shoulder = np.stack([r1 * c1, r1 * s1, np.broadcast_to(d1, c1.shape)], axis=-1)
    elbow = np.stack([r2 * c1, r2 * s1, z2], axis=-1)
    frame3 = np.stack([r3 * c1, r3 * s1, z3], axis=-1)
    return shoulder, elbow, frame3


def body_points(arm: Arm, q: ArrayLike, probe_length_mm: float) -> FloatArray:
    """All body points (module docstring) in B (mm), ``(..., 7, 3)``, for q (rad ``(..., 6)``).

    The probe end is ``probe_length_mm`` from the flange along the tool z axis
    (``FK(q)·T_T``'s third column).
    """
    th = _q(arm, q)
    c1, s1 = np.cos(th[..., 0]), np.sin(th[..., 0])
    t2, t23 = th[..., 1], th[..., 1] + th[..., 2]
    c2, s2, c23, s23 = np.cos(t2), np.sin(t2), np.cos(t23), np.sin(t23)
    c4, s4 = np.cos(th[..., 3]), np.sin(th[..., 3])
    c5, s5 = np.cos(th[..., 4]), np.sin(th[..., 4])
    c6, s6 = np.cos(th[..., 5]), np.sin(th[..., 5])
    a1, d1, a2, a3, d4, d6 = arm.a[0], arm.d[0], arm.a[1], arm.a[2], arm.d[3], arm.d[5]
    zero = np.zeros_like(c1)
    # Frame 1 axes in B: x1 = (c1, s1, 0), y1 = (0, 0, -1), z1 = (-s1, c1, 0).
    # Frame 3 axes: x3 = c23·x1 + s23·y1, y3 = z1, z3 = s23·x1 - c23·y1.
    x3 = np.stack([c1 * c23, s1 * c23, -s23], axis=-1)
    y3 = np.stack([-s1, c1, zero], axis=-1)
    z3 = np.stack([c1 * s23, s1 * s23, c23], axis=-1)
    r_w = a1 + a2 * c2 + a3 * c23 + d4 * s23
    wrist = np.stack([r_w * c1, r_w * s1, d1 - a2 * s2 - a3 * s23 + d4 * c23], axis=-1)
    # R36 = Rz(θ4)·Ry(θ5)·Rz(θ6), then Rx(α6): columns of R06 = R03·R36·Rx(α6).
    ca6, sa6 = np.cos(arm.alpha[5]), np.sin(arm.alpha[5])
    z5 = (c4 * s5)[..., None] * x3 + (s4 * s5)[..., None] * y3 + c5[..., None] * z3
    x6 = ((c4 * c5 * c6 - s4 * s6)[..., None] * x3 + (s4 * c5 * c6 + c4 * s6)[..., None] * y3
          - (s5 * c6)[..., None] * z3)
    y6_ = ((-c4 * c5 * s6 - s4 * c6)[..., None] * x3 + (-s4 * c5 * s6 + c4 * c6)[..., None] * y3
           + (s5 * s6)[..., None] * z3)
    y6 = ca6 * y6_ + sa6 * z5
    z6 = -sa6 * y6_ + ca6 * z5
    flange = wrist + d6 * z5
    t = arm.tool[:3, 2]
    tool_z = t[0] * x6 + t[1] * y6 + t[2] * z6
    shoulder = np.stack([a1 * c1, a1 * s1, np.broadcast_to(d1, c1.shape)], axis=-1)
    r2 = a1 + a2 * c2
    elbow = np.stack([r2 * c1, r2 * s1, d1 - a2 * s2], axis=-1)
    r3 = r2 + a3 * c23
    frame3 = np.stack([r3 * c1, r3 * s1, d1 - a2 * s2 - a3 * s23], axis=-1)
    base = np.zeros_like(shoulder)
    probe_end = flange + float(probe_length_mm) * tool_z
    return np.stack([base, shoulder, elbow, frame3, wrist, flange, probe_end], axis=-2)


def workpiece_fixed_points(arm: Arm, M: ArrayLike, probe_length_mm: float) -> FloatArray:
    """Wrist centre, flange and probe end in W (mm), ``(..., 3, 3)``, for flange targets
    ``M = T_L·T_T⁻¹`` (``(..., 4, 4)``, W): they do not depend on the table angle.

    wrist = flange - d6·z_flange; probe end = flange + probe_length·z_T, z_T = R_M·T_T's z.
    """
    M_ = np.asarray(M, dtype=float)
    if M_.shape[-2:] != (4, 4):
        raise ValueError(f"flange targets must have shape (..., 4, 4), got {M_.shape}")
    out = np.empty((*M_.shape[:-2], 3, 3))
    flange = M_[..., :3, 3]
    out[..., 1, :] = flange
    np.multiply(M_[..., :3, 2], -arm.d[5], out=out[..., 0, :])
    out[..., 0, :] += flange
    np.multiply(M_[..., :3, :3] @ arm.tool[:3, 2], float(probe_length_mm), out=out[..., 2, :])
    out[..., 2, :] += flange
    return out


def capsule_lengths(arm: Arm, probe_length_mm: float, caps: Capsules) -> FloatArray:
    """Lengths (mm) of the capsules' core segments; constant for the arm structure:
    ``hypot(a1, d1)``, ``|a2|``, ``|a3|``, ``|d4|``, 0 (wrist ball), ``|d6|``, probe length."""
    a1, d1, a2, a3, d4, d6 = (float(v) for v in
                              (arm.a[0], arm.d[0], arm.a[1], arm.a[2], arm.d[3], arm.d[5]))
    by_name = {"link1": np.hypot(a1, d1), "link2": abs(a2), "link3": abs(a3), "link4": abs(d4),
               "link5": 0.0, "link6": abs(d6), "probe": float(probe_length_mm)}
    return np.array([by_name[n] for n in caps.names])
