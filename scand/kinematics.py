"""Kinematics of the cell: the 6-DOF arm (standard DH), its tool, and the rotary table.

Frames (SPEC section 1): B is the robot base frame; W is the workpiece (= table) frame, origin
on the table axis at its surface, z along the axis. A probe location ``T_L`` is given in W; in
B it is ``T_R(θ)·T_L`` with ``T_R(θ) = T(-a_R, 0, -d_R)·Rz(θ)``. The arm solves
``FK(q)·T_T = T_R(θ)·T_L`` (eq. 31), where ``FK`` is the flange pose in B and ``T_T`` the probe
relative to the flange.

Joint coordinates ``q`` (rad inside the code) are what the robot controller reads; the DH joint
angle is ``θ_i = q_i + offset_i``. Lengths are mm.

The closed-form inverse (paper eqs. 13–30, re-derived in docs/kinematics.md) needs the paper's
arm structure: a spherical wrist (``a4 = a5 = a6 = 0``, ``d5 = 0``), ``d2 = d3 = 0`` and the
twists ``(-90°, 0, 90°, -90°, 90°, any)``; :class:`Arm` checks this. It is vectorised over any
batch of poses, with a plain-``math`` single-pose variant for the once-a-tick call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scand.geometry import invert

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

TWO_PI = 2.0 * math.pi

#: Below this |sin θ5| the wrist is singular and θ4 is set so that q4 = 0 (paper, after eq. 30).
WRIST_SINGULAR_EPS = 1e-12

#: Tolerance on |cos β| of the elbow triangle, so that a pose at exactly full reach is reachable.
REACH_EPS = 1e-12

#: A joint beyond its limit by at most this (rad) is rounding, not a violation: it is clamped.
LIMIT_EPS = 1e-9

#: Batches are processed in chunks of this many poses so that temporaries stay in cache.
CHUNK = 4096


class Configuration(NamedTuple):
    """One of the eight arm configurations (Adept: LEFTY/RIGHTY, ABOVE/BELOW, NOFLIP/FLIP)."""

    righty: bool
    below: bool
    flip: bool

    @property
    def name(self) -> str:
        """The configuration's name, e.g. ``"lefty-above-noflip"``."""
        return "-".join(
            (
                "righty" if self.righty else "lefty",
                "below" if self.below else "above",
                "flip" if self.flip else "noflip",
            )
        )

    @property
    def index(self) -> int:
        """Position in :data:`CONFIGURATIONS` (and along axis -2 of :func:`ik_all`)."""
        return 4 * self.righty + 2 * self.below + self.flip


#: All eight configurations, in the order :func:`ik_all` returns them.
CONFIGURATIONS: tuple[Configuration, ...] = tuple(
    Configuration(bool(i & 4), bool(i & 2), bool(i & 1)) for i in range(8)
)
CONFIGURATION_NAMES: tuple[str, ...] = tuple(c.name for c in CONFIGURATIONS)


def parse_configuration(name: str | Configuration) -> Configuration:
    """The :class:`Configuration` called ``name`` (e.g. ``"lefty-above-noflip"``)."""
    if isinstance(name, Configuration):
        return name
    try:
        return CONFIGURATIONS[CONFIGURATION_NAMES.index(name)]
    except ValueError:
        raise ValueError(
            f"unknown arm configuration {name!r}; expected one of {', '.join(CONFIGURATION_NAMES)}"
        ) from None


_TWISTS_DEG = (-90.0, 0.0, 90.0, -90.0, 90.0)


@dataclass(frozen=True, eq=False)
class Arm:
    """A 6-DOF arm in standard DH form with a spherical wrist, its limits and its tool.

    ``a``, ``d`` in mm, ``alpha`` in rad (each shape ``(6,)``); ``offsets`` (rad) map joint
    coordinates to DH angles (``θ = q + offset``); ``limits`` ``(6, 2)`` rad are ``[lo, hi]`` in
    joint coordinates; ``speed_limits`` ``(6,)`` rad/s; ``tool`` the 4x4 probe pose relative to
    the flange (mm).
    """

    a: FloatArray
    d: FloatArray
    alpha: FloatArray
    offsets: FloatArray
    limits: FloatArray
    speed_limits: FloatArray
    tool: FloatArray = field(default_factory=lambda: np.eye(4))
    tool_inv: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name, shape in (
            ("a", (6,)), ("d", (6,)), ("alpha", (6,)), ("offsets", (6,)),
            ("limits", (6, 2)), ("speed_limits", (6,)), ("tool", (4, 4)),
        ):
            value = np.array(getattr(self, name), dtype=float)
            if value.shape != shape:
                raise ValueError(f"Arm.{name}: expected shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"Arm.{name}: values must be finite")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.limits[:, 0] >= self.limits[:, 1]):
            raise ValueError("Arm.limits: every joint needs lo < hi")
        twists = np.rad2deg(self.alpha[:5])
        if (
            not np.allclose(twists, _TWISTS_DEG, atol=1e-9)
            or np.any(self.a[3:] != 0.0)
            or self.d[1] != 0.0
            or self.d[2] != 0.0
            or self.d[4] != 0.0
            or self.a[1] == 0.0
        ):
            raise ValueError(
                "Arm: the closed-form IK needs the paper's structure: twists (-90, 0, 90, -90, 90)"
                " deg, a4 = a5 = a6 = 0, d2 = d3 = d5 = 0 and a2 != 0"
            )
        tool_inv = invert(self.tool)
        tool_inv.setflags(write=False)
        object.__setattr__(self, "tool_inv", tool_inv)

    @classmethod
    def from_dh(
        cls,
        dh_deg: ArrayLike,
        offsets_deg: ArrayLike,
        limits_deg: ArrayLike,
        speed_limits_deg: ArrayLike,
        tool: ArrayLike | None = None,
    ) -> Arm:
        """Build an arm from interface units: DH rows ``(a mm, d mm, alpha deg)``, offsets and
        limits in deg, speed limits in deg/s, tool 4x4 in mm."""
        dh = np.asarray(dh_deg, dtype=float)
        if dh.shape != (6, 3):
            raise ValueError(f"Arm.from_dh: expected 6 DH rows of (a, d, alpha), got {dh.shape}")
        return cls(
            a=dh[:, 0],
            d=dh[:, 1],
            alpha=np.deg2rad(dh[:, 2]),
            offsets=np.deg2rad(np.asarray(offsets_deg, dtype=float)),
            limits=np.deg2rad(np.asarray(limits_deg, dtype=float)),
            speed_limits=np.deg2rad(np.asarray(speed_limits_deg, dtype=float)),
            tool=np.eye(4) if tool is None else np.asarray(tool, dtype=float),
        )


#: The SPEC's default arm (Adept Viper s650 class), without a tool.
VIPER_S650_DH = ((75.0, 335.0, -90.0), (270.0, 0.0, 0.0), (-90.0, 0.0, 90.0),
                 (0.0, 295.0, -90.0), (0.0, 0.0, 90.0), (0.0, 80.0, 0.0))
VIPER_S650_LIMITS = ((-170.0, 170.0), (-190.0, 45.0), (-29.0, 256.0),
                     (-190.0, 190.0), (-120.0, 120.0), (-360.0, 360.0))
VIPER_S650_SPEEDS = (328.0, 300.0, 375.0, 375.0, 375.0, 600.0)


def viper_s650(tool: ArrayLike | None = None) -> Arm:
    """The SPEC's default arm: Viper s650 class DH, zero offsets, manufacturer's limits."""
    return Arm.from_dh(VIPER_S650_DH, np.zeros(6), VIPER_S650_LIMITS, VIPER_S650_SPEEDS, tool)


@dataclass(frozen=True)
class Table:
    """The rotary table's placement in B: ``T_R(θ) = T(-a_R, 0, -d_R)·Rz(θ)`` (eq. 2), mm."""

    a_R: float = -500.0
    d_R: float = -200.0

    @property
    def offset(self) -> FloatArray:
        """Position of W's origin in B (mm)."""
        return np.array([-self.a_R, 0.0, -self.d_R])

    def transform(self, theta: ArrayLike) -> FloatArray:
        """``T_R(θ)`` for table angles ``theta`` (rad, any shape) as ``(..., 4, 4)``."""
        th = np.asarray(theta, dtype=float)
        c, s = np.cos(th), np.sin(th)
        T = np.zeros((*th.shape, 4, 4))
        T[..., 0, 0], T[..., 0, 1] = c, -s
        T[..., 1, 0], T[..., 1, 1] = s, c
        T[..., 2, 2] = T[..., 3, 3] = 1.0
        T[..., :3, 3] = self.offset
        return T


# --------------------------------------------------------------------------- forward kinematics


def dh_frames(arm: Arm, q: ArrayLike) -> FloatArray:
    """Frames ``0..6`` of the arm in B for joint coordinates ``q`` (rad, ``(..., 6)``).

    Returns ``(..., 7, 4, 4)``: index 0 is the base frame (identity), index i the frame after
    joint i; index 6 is the flange.
    """
    q_ = np.asarray(q, dtype=float)
    theta = q_ + arm.offsets
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(arm.alpha), np.sin(arm.alpha)
    A = np.zeros((*q_.shape, 4, 4))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = ct, -st * ca, st * sa, arm.a * ct
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = st, ct * ca, -ct * sa, arm.a * st
    A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = sa, ca, arm.d
    A[..., 3, 3] = 1.0
    frames = np.empty((*q_.shape[:-1], 7, 4, 4))
    frames[..., 0, :, :] = np.eye(4)
    for i in range(6):
        frames[..., i + 1, :, :] = frames[..., i, :, :] @ A[..., i, :, :]
    return frames


def fk(arm: Arm, q: ArrayLike) -> FloatArray:
    """Flange pose in B (``(..., 4, 4)``, mm) for joint coordinates ``q`` (rad, ``(..., 6)``)."""
    return dh_frames(arm, q)[..., 6, :, :]


def fk_tool(arm: Arm, q: ArrayLike) -> FloatArray:
    """Probe pose in B: ``FK(q)·T_T`` (``(..., 4, 4)``, mm)."""
    return fk(arm, q) @ arm.tool


def probe_in_workpiece(arm: Arm, table: Table, theta: ArrayLike, q: ArrayLike) -> FloatArray:
    """Probe pose in W for table angle ``theta`` (rad) and joints ``q`` (rad).

    ``T_R(θ)⁻¹·FK(q)·T_T``, the inverse of eq. 31.
    """
    return invert(table.transform(theta)) @ fk_tool(arm, q)


# --------------------------------------------------------------------------- joint limits


def fit_to_limits(arm: Arm, theta_dh: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Joint coordinates for DH angles ``theta_dh`` (rad, ``(..., 6)``) inside the limits.

    Each angle is taken modulo 2π: the representative in ``[-π, π)`` when it lies inside the
    joint's limits, else the one shifted by ±2π that does. A value beyond a limit by at most
    :data:`LIMIT_EPS` (rounding) counts as inside and is clamped onto it. Returns ``(q, ok)``
    with ``ok`` true where every joint found a representative inside ``[lo, hi]``.
    """
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    q = (theta_dh - arm.offsets + math.pi) % TWO_PI - math.pi
    q = np.where(q < lo - LIMIT_EPS, q + TWO_PI, q)
    q = np.where(q > hi + LIMIT_EPS, q - TWO_PI, q)
    ok = np.all((q >= lo - LIMIT_EPS) & (q <= hi + LIMIT_EPS), axis=-1)
    return np.clip(q, lo, hi), ok


def within_limits(arm: Arm, q: ArrayLike) -> BoolArray:
    """Whether joint coordinates ``q`` (rad, ``(..., 6)``) lie inside every joint's limits."""
    q_ = np.asarray(q, dtype=float)
    return np.all((q_ >= arm.limits[:, 0]) & (q_ <= arm.limits[:, 1]), axis=-1)


def nearest_turn(q: ArrayLike, q_ref: ArrayLike, arm: Arm) -> FloatArray:
    """Shift each joint of ``q`` by whole turns to lie nearest ``q_ref`` inside the limits.

    J4 and J6 span more than 360°, so the same arm pose has two joint values; a path that
    keeps turning must stay continuous (SPEC section 3). Where the nearest turn is outside the
    limits, the nearest one inside is kept. ``q``, ``q_ref`` rad ``(..., 6)``.
    """
    q_ = np.asarray(q, dtype=float)
    ref = np.asarray(q_ref, dtype=float)
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    k = np.round((ref - q_) / TWO_PI)
    best = q_ + k * TWO_PI
    for shift in (0.0, 1.0, -1.0):
        cand = q_ + (k + shift) * TWO_PI
        inside = (cand >= lo) & (cand <= hi)
        best_inside = (best >= lo) & (best <= hi)
        better = inside & (~best_inside | (np.abs(cand - ref) < np.abs(best - ref)))
        best = np.where(better, cand, best)
    return best


def configuration_of(arm: Arm, q: ArrayLike) -> Configuration | list[Configuration]:
    """The configuration that joint coordinates ``q`` (rad, ``(6,)`` or ``(n, 6)``) are in.

    LEFTY: the wrist centre lies in front of the J1 axis along the shoulder's heading
    (``c1·p_wx + s1·p_wy ≥ 0``), RIGHTY behind it (reaching back over the top). ABOVE: the
    elbow above the shoulder–wrist line (see :func:`_elbow_sign`). FLIP: ``θ5 < 0``. At a
    boundary (stretched elbow, ``θ5 = 0``, wrist on the J1 axis) both neighbours are correct
    answers and either may be returned.
    """
    q_ = np.atleast_2d(np.asarray(q, dtype=float))
    theta = q_ + arm.offsets
    frames = dh_frames(arm, q_)
    pw = frames[:, 4, :3, 3]  # frame 4's origin is the wrist centre
    c1, s1 = np.cos(theta[:, 0]), np.sin(theta[:, 0])
    righty = c1 * pw[:, 0] + s1 * pw[:, 1] < 0.0
    v = arm.a[2] * np.sin(theta[:, 2]) - arm.d[3] * np.cos(theta[:, 2])
    below = np.where(righty, v > 0.0, v < 0.0)
    flip = np.sin(theta[:, 4]) < 0.0
    out = [Configuration(bool(r), bool(b), bool(f)) for r, b, f in zip(righty, below, flip,
                                                                          strict=True)]
    return out[0] if np.ndim(q) == 1 else out


# --------------------------------------------------------------------------- closed-form IK


class _Pose(NamedTuple):
    """Flange pose components (flat arrays): position p, and rotation columns n, o, a."""

    px: FloatArray
    py: FloatArray
    pz: FloatArray
    nx: FloatArray
    ny: FloatArray
    nz: FloatArray
    ax: FloatArray
    ay: FloatArray
    az: FloatArray


def _pose_of(T: FloatArray) -> _Pose:
    return _Pose(T[..., 0, 3], T[..., 1, 3], T[..., 2, 3],
                 T[..., 0, 0], T[..., 1, 0], T[..., 2, 0],
                 T[..., 0, 2], T[..., 1, 2], T[..., 2, 2])


class _Shoulder(NamedTuple):
    c1: FloatArray
    s1: FloatArray
    r: FloatArray
    s: FloatArray
    K: FloatArray
    sb: FloatArray  # sin of the elbow's arccos angle β (≥ 0)
    cb: FloatArray
    reach: BoolArray


def _shoulder(arm: Arm, P: _Pose, righty: bool) -> _Shoulder:
    """J1 and the planar reach (eqs. 13–18): wrist centre, θ1, the elbow triangle."""
    a1, d1, a2, a3, d4, d6 = arm.a[0], arm.d[0], arm.a[1], arm.a[2], arm.d[3], arm.d[5]
    pwx = P.px - d6 * P.ax
    pwy = P.py - d6 * P.ay
    pwz = P.pz - d6 * P.az
    rho = np.hypot(pwx, pwy)
    on_axis = rho == 0.0
    rho_safe = np.where(on_axis, 1.0, rho)
    sign = -1.0 if righty else 1.0
    c1 = np.where(on_axis, sign, sign * pwx / rho_safe)
    s1 = np.where(on_axis, 0.0, sign * pwy / rho_safe)
    r = sign * rho - a1
    s = pwz - d1
    K = (r * r + s * s - (a2 * a2 + a3 * a3 + d4 * d4)) / (2.0 * a2)
    cb = K / math.hypot(a3, d4)
    # A pose at exactly full (or minimum) reach rounds to |cos β| = 1 + 1e-16: accept it.
    reach = np.abs(cb) <= 1.0 + REACH_EPS
    cb = np.clip(cb, -1.0, 1.0)
    sb = np.sqrt(1.0 - cb * cb)
    return _Shoulder(c1, s1, r, s, K, sb, cb, reach)


class _Elbow(NamedTuple):
    theta2: FloatArray
    theta3: FloatArray
    c1: FloatArray
    s1: FloatArray
    c23: FloatArray
    s23: FloatArray


def _elbow(arm: Arm, S: _Shoulder, sign: float) -> _Elbow:
    """θ2, θ3 (eqs. 19–24) for elbow branch ``sign`` (+1: wrist on the +y2 side of link 2)."""
    a2, a3, d4 = arm.a[1], arm.a[2], arm.d[3]
    R3 = math.hypot(a3, d4)
    cphi, sphi = a3 / R3, d4 / R3
    sbeta = sign * S.sb
    c3 = cphi * S.cb - sphi * sbeta
    s3 = sphi * S.cb + cphi * sbeta
    u = a2 + S.K
    v = R3 * sbeta
    w2 = S.r * S.r + S.s * S.s
    w2 = np.where(w2 > 0.0, w2, 1.0)
    c2 = (S.r * u - S.s * v) / w2
    s2 = (-S.s * u - S.r * v) / w2
    c23 = c2 * c3 - s2 * s3
    s23 = s2 * c3 + c2 * s3
    return _Elbow(np.arctan2(s2, c2), np.arctan2(s3, c3), S.c1, S.s1, c23, s23)


class _WristFrame(NamedTuple):
    """Entries of R36 = R03ᵀ·R06 used by the wrist (eqs. 25–27)."""

    A11: FloatArray
    A21: FloatArray
    A31: FloatArray
    A13: FloatArray
    A23: FloatArray
    A33: FloatArray


def _wrist_frame(P: _Pose, E: _Elbow) -> _WristFrame:
    c1, s1, c23, s23 = E.c1, E.s1, E.c23, E.s23
    # Columns of R03: x3 = (c1 c23, s1 c23, -s23), y3 = (-s1, c1, 0), z3 = (c1 s23, s1 s23, c23).
    x3n = c1 * c23 * P.nx + s1 * c23 * P.ny - s23 * P.nz
    y3n = c1 * P.ny - s1 * P.nx
    z3n = c1 * s23 * P.nx + s1 * s23 * P.ny + c23 * P.nz
    x3a = c1 * c23 * P.ax + s1 * c23 * P.ay - s23 * P.az
    y3a = c1 * P.ay - s1 * P.ax
    z3a = c1 * s23 * P.ax + s1 * s23 * P.ay + c23 * P.az
    return _WristFrame(x3n, y3n, z3n, x3a, y3a, z3a)


def _wrist(
    arm: Arm, W: _WristFrame, flip: bool
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """θ4, θ5, θ6 as ZYZ Euler angles of R36 (eqs. 28–30), NOFLIP: θ5 ≥ 0, FLIP: θ5 ≤ 0.

    At the wrist singularity (|sin θ5| < WRIST_SINGULAR_EPS) q4 is set to 0 and θ6 takes the
    whole rotation about the aligned axes. θ6 is computed from the residual rotation
    ``Ry(θ5)ᵀ·Rz(θ4)ᵀ·R36``, so the pose is exact whatever θ4 is.
    """
    w = -1.0 if flip else 1.0
    s5abs = np.hypot(W.A13, W.A23)
    regular = s5abs > WRIST_SINGULAR_EPS
    inv = w / np.where(regular, s5abs, 1.0)
    off4 = arm.offsets[3]
    c4 = np.where(regular, W.A13 * inv, math.cos(off4))
    s4 = np.where(regular, W.A23 * inv, math.sin(off4))
    s5 = w * s5abs
    c5 = W.A33
    c6 = c5 * (c4 * W.A11 + s4 * W.A21) - s5 * W.A31
    s6 = c4 * W.A21 - s4 * W.A11
    return np.arctan2(s4, c4), np.arctan2(s5, c5), np.arctan2(s6, c6), regular


def _elbow_sign(config: Configuration) -> float:
    """ABOVE puts the elbow above the shoulder–wrist line: for LEFTY (reaching forward) that is
    the wrist on the +y2 side of link 2, for RIGHTY (reaching back over the top) the other."""
    return 1.0 if config.righty == config.below else -1.0


def _limit(arm: Arm, j: int, t: FloatArray) -> tuple[FloatArray, BoolArray | None]:
    """Joint ``j``'s coordinate for DH angle ``t`` (rad, in [-π, π]) inside its limits, as
    :func:`fit_to_limits` does, with only the tests this joint's limits need.

    Returns ``(x, ok)``; ``ok`` is None where every value in [-π, π] is inside (J4, J6 of the
    Viper); the caller rejects non-finite poses itself.
    """
    off, lo, hi = arm.offsets[j], arm.limits[j, 0], arm.limits[j, 1]
    x = t if off == 0.0 else (t - off + math.pi) % TWO_PI - math.pi
    if lo < -math.pi and hi < math.pi:
        x = np.where(x > hi + LIMIT_EPS, x - TWO_PI, x)
    elif hi > math.pi and lo > -math.pi:
        x = np.where(x < lo - LIMIT_EPS, x + TWO_PI, x)
    if lo <= -math.pi and hi >= math.pi:
        return x, None
    ok = (x >= lo - LIMIT_EPS) & (x <= hi + LIMIT_EPS)
    return np.clip(x, lo, hi), ok


def _and(mask: BoolArray, other: BoolArray | None) -> BoolArray:
    return mask if other is None else mask & other


def _write(
    out: FloatArray, xs: tuple[FloatArray, ...], valid: BoolArray
) -> None:
    """Store joint rows ``xs`` into ``out`` (``(6, n)``), 0 where not valid (never NaN)."""
    for j, x in enumerate(xs):
        np.copyto(out[j], np.where(valid, x, 0.0))


def _solve_into(
    arm: Arm, P: _Pose, configs: tuple[Configuration, ...], q_out: FloatArray, v_out: BoolArray
) -> None:
    """Solve ``configs`` for flat poses ``P``; write joints ``(len(configs), 6, n)`` and validity
    ``(len(configs), n)``. Work shared between configurations (the shoulder, the elbow, the
    wrist's flip) is done once."""
    wanted = {c: i for i, c in enumerate(configs)}
    # NaN or infinite inputs: caught once here, since J4/J6 have no limit test to catch them.
    finite = np.isfinite(P.px + P.py + P.pz + P.nx + P.ny + P.nz + P.ax + P.ay + P.az)
    for righty in (False, True):
        if not any(c.righty == righty for c in configs):
            continue
        S = _shoulder(arm, P, righty)
        x1, ok1 = _limit(arm, 0, np.arctan2(S.s1, S.c1))
        ok1 = _and(S.reach & finite, ok1)
        for below in (False, True):
            if not any(c.righty == righty and c.below == below for c in configs):
                continue
            E = _elbow(arm, S, _elbow_sign(Configuration(righty, below, False)))
            x2, ok2 = _limit(arm, 1, E.theta2)
            x3, ok3 = _limit(arm, 2, E.theta3)
            ok123 = _and(_and(ok1, ok2), ok3)
            t4, t5, t6, regular = _wrist(arm, _wrist_frame(P, E), False)
            for flip in (False, True):
                i = wanted.get(Configuration(righty, below, flip))
                if i is None:
                    continue
                if flip:  # FLIP is NOFLIP with θ4 + π, -θ5, θ6 + π (the same when singular)
                    t4f = t4 - np.copysign(math.pi, t4)
                    t6f = t6 - np.copysign(math.pi, t6)
                    if not regular.all():
                        t4f = np.where(regular, t4f, t4)
                        t6f = np.where(regular, t6f, t6)
                    w = (t4f, -t5, t6f)
                else:
                    w = (t4, t5, t6)
                x4, ok4 = _limit(arm, 3, w[0])
                x5, ok5 = _limit(arm, 4, w[1])
                x6, ok6 = _limit(arm, 5, w[2])
                valid = _and(_and(_and(ok123, ok4), ok5), ok6)
                _write(q_out[i], (x1, x2, x3, x4, x5, x6), valid)
                v_out[i] = valid


def _components(T: FloatArray) -> _Pose:
    """Contiguous flat components of flange poses ``(n, 4, 4)``."""
    flat = T.reshape(-1, 16)
    comps = np.ascontiguousarray(flat[:, (3, 7, 11, 0, 4, 8, 2, 6, 10)].T)
    return _Pose(*comps)


def _solve_poses(
    arm: Arm, poses: _Pose | FloatArray, n: int, configs: tuple[Configuration, ...]
) -> tuple[FloatArray, BoolArray]:
    """Solve ``configs`` for ``n`` poses, in cache-sized chunks. ``poses`` is either flat
    components (:class:`_Pose`) or an ``(n, 4, 4)`` array. Returns ``q`` ``(n, k, 6)`` (a
    transposed view) and ``valid`` ``(n, k)``."""
    k = len(configs)
    q = np.empty((k, 6, n))
    valid = np.empty((k, n), dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for start in range(0, n, CHUNK):
            sl = slice(start, min(n, start + CHUNK))
            if isinstance(poses, np.ndarray):
                P = _components(poses[sl])
            else:
                P = _Pose(*(v[sl] for v in poses))
            _solve_into(arm, P, configs, q[:, :, sl], valid[:, sl])
    return np.transpose(q, (2, 0, 1)), valid.T


def ik(
    arm: Arm, T_flange: ArrayLike, config: str | Configuration = "lefty-above-noflip"
) -> tuple[FloatArray, BoolArray]:
    """Closed-form IK of one configuration for a batch of flange poses in B.

    ``T_flange`` is ``(..., 4, 4)`` (mm). Returns ``q`` ``(..., 6)`` (rad, joint coordinates,
    each inside its limits where valid) and ``valid`` ``(...)``: the pose is reachable in that
    configuration within the joint limits. Where ``valid`` is false, ``q`` is 0 (never NaN).
    """
    cfg = parse_configuration(config)
    T = np.asarray(T_flange, dtype=float)
    batch = T.shape[:-2]
    flat = T.reshape(-1, 4, 4)
    q, valid = _solve_poses(arm, flat, flat.shape[0], (cfg,))
    return q[:, 0, :].reshape((*batch, 6)), valid[:, 0].reshape(batch)


def ik_all(arm: Arm, T_flange: ArrayLike) -> tuple[FloatArray, BoolArray]:
    """All eight configurations for a batch of flange poses ``(..., 4, 4)`` in B (mm).

    Returns ``q`` ``(..., 8, 6)`` (rad) and ``valid`` ``(..., 8)``, configurations ordered as
    :data:`CONFIGURATIONS`. Invalid entries of ``q`` are 0.
    """
    T = np.asarray(T_flange, dtype=float)
    batch = T.shape[:-2]
    flat = T.reshape(-1, 4, 4)
    q, valid = _solve_poses(arm, flat, flat.shape[0], CONFIGURATIONS)
    return q.reshape((*batch, 8, 6)), valid.reshape((*batch, 8))


def ik_tool(
    arm: Arm, T_probe: ArrayLike, config: str | Configuration = "lefty-above-noflip"
) -> tuple[FloatArray, BoolArray]:
    """IK for probe poses in B: ``q = IK6(T_probe·T_T⁻¹)`` (batched, see :func:`ik`)."""
    return ik(arm, np.asarray(T_probe, dtype=float) @ arm.tool_inv, config)


def flange_targets(arm: Arm, T_L: ArrayLike) -> FloatArray:
    """``T_L·T_T⁻¹`` for locations ``T_L`` in W (``(..., 4, 4)``): the flange pose in W.

    Computed once per location; every table angle then only rotates it (:func:`ik_table`).
    """
    return np.asarray(T_L, dtype=float) @ arm.tool_inv


def ik_table(
    arm: Arm,
    table: Table,
    theta: ArrayLike,
    M: ArrayLike,
    config: str | Configuration = "lefty-above-noflip",
) -> tuple[FloatArray, BoolArray]:
    """Eq. 31 for a grid of table angles × locations: ``IK6(T_R(θ)·M)``, ``M = T_L·T_T⁻¹``.

    ``theta`` rad shape ``(m,)`` (or any shape ``A``), ``M`` ``(n, 4, 4)`` from
    :func:`flange_targets` (any batch shape ``B``). Returns ``q`` ``(*A, *B, 6)`` and ``valid``
    ``(*A, *B)``. The table rotation is applied to the pose components directly, so no 4x4
    product is formed per cell.
    """
    cfg = parse_configuration(config)
    th = np.asarray(theta, dtype=float)
    M_ = np.asarray(M, dtype=float)
    shape = (*th.shape, *M_.shape[:-2])
    c = np.cos(th).reshape((*th.shape, *(1,) * (M_.ndim - 2)))
    s = np.sin(th).reshape(c.shape)
    ox, _, oz = table.offset
    P = _pose_of(M_)

    def rot(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        return (c * x - s * y).reshape(-1), (s * x + c * y).reshape(-1)

    px, py = rot(P.px, P.py)
    nx, ny = rot(P.nx, P.ny)
    ax, ay = rot(P.ax, P.ay)
    full = shape

    def flat(v: FloatArray) -> FloatArray:
        return np.broadcast_to(v, full).reshape(-1)

    pose = _Pose(px + ox, py, flat(P.pz + oz), nx, ny, flat(P.nz), ax, ay, flat(P.az))
    q, valid = _solve_poses(arm, pose, px.size, (cfg,))
    return q[:, 0, :].reshape((*shape, 6)), valid[:, 0].reshape(shape)


def inrange(
    arm: Arm,
    table: Table,
    theta: ArrayLike,
    T_L: ArrayLike,
    config: str | Configuration = "lefty-above-noflip",
) -> BoolArray:
    """Eq. 32: whether location(s) ``T_L`` (W, ``(n, 4, 4)``) are reachable within the joint
    limits at table angle(s) ``theta`` (rad, ``(m,)``); returns ``(m, n)`` (generally
    ``(*theta.shape, *T_L batch)``)."""
    return ik_table(arm, table, theta, flange_targets(arm, T_L), config)[1]


# --------------------------------------------------------------------------- single pose


class _Scalars(NamedTuple):
    a1: float
    d1: float
    a2: float
    a3: float
    d4: float
    d6: float
    R3: float
    cphi: float
    sphi: float
    k0: float
    offsets: tuple[float, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]


_SCALARS: dict[int, _Scalars] = {}


def _scalars(arm: Arm) -> _Scalars:
    key = id(arm)
    cached = _SCALARS.get(key)
    if cached is None:
        a1, d1, a2, a3, d4, d6 = (float(x) for x in
                                  (arm.a[0], arm.d[0], arm.a[1], arm.a[2], arm.d[3], arm.d[5]))
        R3 = math.hypot(a3, d4)
        cached = _Scalars(a1, d1, a2, a3, d4, d6, R3, a3 / R3, d4 / R3,
                          a2 * a2 + a3 * a3 + d4 * d4,
                          tuple(arm.offsets.tolist()),
                          tuple(arm.limits[:, 0].tolist()), tuple(arm.limits[:, 1].tolist()))
        _SCALARS.clear()  # one arm is in use at a time; keep the cache from growing
        _SCALARS[key] = cached
    return cached


def ik_one(
    arm: Arm, T_flange: ArrayLike, config: str | Configuration = "lefty-above-noflip"
) -> tuple[float, ...] | None:
    """Closed-form IK of one flange pose (4x4, mm, in B) with plain ``math``.

    Returns the six joint coordinates (rad) inside the limits, or ``None`` when the pose is
    unreachable in ``config``. Same equations and branch rules as :func:`ik`; this is the
    once-a-tick call, where ``math`` on floats beats numpy's per-call overhead.
    """
    cfg = config if isinstance(config, Configuration) else parse_configuration(config)
    rows = T_flange.tolist() if isinstance(T_flange, np.ndarray) else T_flange
    (nx, _, ax, px), (ny, _, ay, py), (nz, _, az, pz) = rows[0], rows[1], rows[2]
    k = _scalars(arm)
    pwx, pwy, pwz = px - k.d6 * ax, py - k.d6 * ay, pz - k.d6 * az
    rho = math.hypot(pwx, pwy)
    sign = -1.0 if cfg.righty else 1.0
    if rho == 0.0:
        c1, s1 = sign, 0.0
    else:
        c1, s1 = sign * pwx / rho, sign * pwy / rho
    r = sign * rho - k.a1
    s = pwz - k.d1
    K = (r * r + s * s - k.k0) / (2.0 * k.a2)
    cb = K / k.R3
    if not -1.0 - REACH_EPS <= cb <= 1.0 + REACH_EPS:  # also false for NaN
        return None
    cb = min(1.0, max(-1.0, cb))
    sbeta = (1.0 if cfg.righty == cfg.below else -1.0) * math.sqrt(1.0 - cb * cb)
    c3 = k.cphi * cb - k.sphi * sbeta
    s3 = k.sphi * cb + k.cphi * sbeta
    u = k.a2 + K
    v = k.R3 * sbeta
    w2 = r * r + s * s
    if w2 == 0.0:
        w2 = 1.0
    c2 = (r * u - s * v) / w2
    s2 = (-s * u - r * v) / w2
    c23 = c2 * c3 - s2 * s3
    s23 = s2 * c3 + c2 * s3
    A11 = c1 * c23 * nx + s1 * c23 * ny - s23 * nz
    A21 = c1 * ny - s1 * nx
    A31 = c1 * s23 * nx + s1 * s23 * ny + c23 * nz
    A13 = c1 * c23 * ax + s1 * c23 * ay - s23 * az
    A23 = c1 * ay - s1 * ax
    A33 = c1 * s23 * ax + s1 * s23 * ay + c23 * az
    w = -1.0 if cfg.flip else 1.0
    s5abs = math.hypot(A13, A23)
    if s5abs > WRIST_SINGULAR_EPS:
        c4, s4 = w * A13 / s5abs, w * A23 / s5abs
    else:
        c4, s4 = math.cos(k.offsets[3]), math.sin(k.offsets[3])
    s5 = w * s5abs
    thetas = (
        math.atan2(s1, c1),
        math.atan2(s2, c2),
        math.atan2(s3, c3),
        math.atan2(s4, c4),
        math.atan2(s5, A33),
        math.atan2(c4 * A21 - s4 * A11, A33 * (c4 * A11 + s4 * A21) - s5 * A31),
    )
    q = []
    for t, off, lo, hi in zip(thetas, k.offsets, k.lo, k.hi, strict=True):
        x = (t - off + math.pi) % TWO_PI - math.pi
        if x < lo - LIMIT_EPS:
            x += TWO_PI
        elif x > hi + LIMIT_EPS:
            x -= TWO_PI
        if not lo - LIMIT_EPS <= x <= hi + LIMIT_EPS:
            return None
        q.append(min(hi, max(lo, x)))
    return tuple(q)
