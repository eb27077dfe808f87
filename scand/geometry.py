"""Rigid-body geometry: rotations, homogeneous transforms, Adept ypr, axis-angle, interpolation.

Every function is vectorised over leading batch dimensions: a rotation is an array of shape
``(..., 3, 3)``, a homogeneous transform ``(..., 4, 4)``, a vector ``(..., 3)``. Angles are
radians and lengths millimetres; frames are whatever the caller's transforms relate (the
docstrings of the callers name them).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Tolerance of the rigidity test (SPEC section 2): ``max|RᵀR − I|`` above this is not a rotation.
RIGID_TOL = 1e-6


def rot_x(angle: ArrayLike) -> FloatArray:
    """Rotation about x by ``angle`` (rad), shape ``(..., 3, 3)``."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape((*a.shape, 3, 3))


def rot_y(angle: ArrayLike) -> FloatArray:
    """Rotation about y by ``angle`` (rad), shape ``(..., 3, 3)``."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape((*a.shape, 3, 3))


def rot_z(angle: ArrayLike) -> FloatArray:
    """Rotation about z by ``angle`` (rad), shape ``(..., 3, 3)``."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape((*a.shape, 3, 3))


def transform(R: ArrayLike | None = None, p: ArrayLike | None = None) -> FloatArray:
    """Homogeneous transform ``(..., 4, 4)`` from a rotation ``(..., 3, 3)`` and a translation
    ``(..., 3)`` (mm); either may be omitted (identity rotation, zero translation) and both
    broadcast against each other."""
    R_ = np.eye(3) if R is None else np.asarray(R, dtype=float)
    p_ = np.zeros(3) if p is None else np.asarray(p, dtype=float)
    batch = np.broadcast_shapes(R_.shape[:-2], p_.shape[:-1])
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R_
    T[..., :3, 3] = p_
    T[..., 3, 3] = 1.0
    return T


def translation(x: ArrayLike, y: ArrayLike = 0.0, z: ArrayLike = 0.0) -> FloatArray:
    """Pure translation ``T(x, y, z)`` (mm) as ``(..., 4, 4)``."""
    p = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, z))), axis=-1)
    return transform(None, p)


def homogeneous(R: ArrayLike) -> FloatArray:
    """Embed a rotation ``(..., 3, 3)`` in a transform ``(..., 4, 4)`` with zero translation."""
    return transform(R, None)


def invert(T: ArrayLike) -> FloatArray:
    """Inverse of rigid transforms ``(..., 4, 4)`` (uses Rᵀ, so only valid for rigid ones)."""
    T_ = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T_[..., :3, :3], -1, -2)
    return transform(Rt, -np.einsum("...ij,...j->...i", Rt, T_[..., :3, 3]))


def rigidity_error(T: ArrayLike, tol: float = RIGID_TOL) -> str | None:
    """Why ``T`` (one 4x4 transform) is not rigid, or ``None`` when it is.

    Checks, in order: shape 4x4, finite entries, bottom row exactly ``0 0 0 1``, rotation
    orthonormal (``max|RᵀR − I| <= tol``) and proper (``det R > 0``).
    """
    T_ = np.asarray(T, dtype=float)
    if T_.shape != (4, 4):
        return f"expected a 4x4 matrix, got shape {T_.shape}"
    if not np.all(np.isfinite(T_)):
        return "matrix has NaN or infinite entries"
    if not np.array_equal(T_[3], [0.0, 0.0, 0.0, 1.0]):
        return f"bottom row must be 0 0 0 1, got {T_[3].tolist()}"
    R = T_[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol:
        return f"rotation is not orthonormal (max|RᵀR − I| = {err:.3g} > {tol:g})"
    if np.linalg.det(R) <= 0.0:
        return "rotation has det < 0 (a reflection, not a rotation)"
    return None


def ypr_to_matrix(ypr: ArrayLike) -> FloatArray:
    """Adept V+ yaw-pitch-roll (rad, ``(..., 3)``) to rotation.

    ``R = Rz(yaw)·Ry(pitch)·Rz(roll)`` (SPEC section 1).
    """
    a = np.asarray(ypr, dtype=float)
    cy, sy = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cr, sr = np.cos(a[..., 2]), np.sin(a[..., 2])
    R = np.empty((*a.shape[:-1], 3, 3))
    R[..., 0, 0] = cy * cp * cr - sy * sr
    R[..., 0, 1] = -cy * cp * sr - sy * cr
    R[..., 0, 2] = cy * sp
    R[..., 1, 0] = sy * cp * cr + cy * sr
    R[..., 1, 1] = -sy * cp * sr + cy * cr
    R[..., 1, 2] = sy * sp
    R[..., 2, 0] = -sp * cr
    R[..., 2, 1] = sp * sr
    R[..., 2, 2] = cp
    return R


def matrix_to_ypr(R: ArrayLike, eps: float = 1e-12) -> FloatArray:
    """Rotation ``(..., 3, 3)`` to Adept yaw-pitch-roll (rad, ``(..., 3)``).

    Pitch is in ``[0, π]``. Where ``sin(pitch) < eps`` (the approach axis along ±z) only
    yaw ± roll is defined: pitch is taken as exactly 0 or π, roll is set to 0 and yaw
    carries the whole rotation about z (the angles so give ``R`` back within ``eps``).
    """
    R_ = np.asarray(R, dtype=float)
    sp = np.hypot(R_[..., 0, 2], R_[..., 1, 2])
    pitch = np.arctan2(sp, R_[..., 2, 2])
    regular = sp >= eps
    yaw = np.where(regular, np.arctan2(R_[..., 1, 2], R_[..., 0, 2]), 0.0)
    roll = np.where(regular, np.arctan2(R_[..., 2, 1], -R_[..., 2, 0]), 0.0)
    # Singular: R = Rz(yaw ± roll)·Ry(0 or π); with roll = 0, R·Ry(pitch)ᵀ = Rz(yaw).
    sign = np.where(R_[..., 2, 2] >= 0.0, 1.0, -1.0)
    yaw_sing = np.arctan2(sign * R_[..., 1, 0], sign * R_[..., 0, 0])
    yaw = np.where(regular, yaw, yaw_sing)
    pitch = np.where(regular, pitch, np.where(sign > 0.0, 0.0, np.pi))
    return np.stack([yaw, pitch, roll], axis=-1)


def matrix_to_quaternion(R: ArrayLike) -> FloatArray:
    """Rotation ``(..., 3, 3)`` to unit quaternion ``(..., 4)`` as ``(w, x, y, z)`` with w ≥ 0.

    Uses the numerically stable largest-component branch (Shepperd), vectorised.
    """
    R_ = np.asarray(R, dtype=float)
    m00, m11, m22 = R_[..., 0, 0], R_[..., 1, 1], R_[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate (unnormalised) quaternions, each stable when its leading term is large.
    cand = np.stack(
        [
            np.stack([1 + tr, R_[..., 2, 1] - R_[..., 1, 2], R_[..., 0, 2] - R_[..., 2, 0],
                      R_[..., 1, 0] - R_[..., 0, 1]], axis=-1),
            np.stack([R_[..., 2, 1] - R_[..., 1, 2], 1 + m00 - m11 - m22,
                      R_[..., 0, 1] + R_[..., 1, 0], R_[..., 0, 2] + R_[..., 2, 0]], axis=-1),
            np.stack([R_[..., 0, 2] - R_[..., 2, 0], R_[..., 0, 1] + R_[..., 1, 0],
                      1 - m00 + m11 - m22, R_[..., 1, 2] + R_[..., 2, 1]], axis=-1),
            np.stack([R_[..., 1, 0] - R_[..., 0, 1], R_[..., 0, 2] + R_[..., 2, 0],
                      R_[..., 1, 2] + R_[..., 2, 1], 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )
    lead = np.stack([tr, m00, m11, m22], axis=-1).argmax(axis=-1)
    q = np.take_along_axis(cand, lead[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: ArrayLike) -> FloatArray:
    """Unit quaternion ``(..., 4)`` as ``(w, x, y, z)`` to rotation ``(..., 3, 3)``."""
    q_ = np.asarray(q, dtype=float)
    q_ = q_ / np.linalg.norm(q_, axis=-1, keepdims=True)
    w, x, y, z = q_[..., 0], q_[..., 1], q_[..., 2], q_[..., 3]
    R = np.empty((*q_.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_rotvec(R: ArrayLike) -> FloatArray:
    """Rotation ``(..., 3, 3)`` to rotation vector ``axis · angle`` (rad, ``(..., 3)``), angle in
    ``[0, π]``; stable at every angle including 0 and π."""
    q = matrix_to_quaternion(R)
    vnorm = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(vnorm, q[..., 0])
    # angle / sin(angle/2) → 2 as the angle → 0.
    scale = np.where(vnorm > 1e-12, angle / np.where(vnorm > 1e-12, vnorm, 1.0), 2.0)
    return q[..., 1:] * scale[..., None]


def rotvec_to_matrix(rotvec: ArrayLike) -> FloatArray:
    """Rotation vector ``(..., 3)`` (rad) to rotation ``(..., 3, 3)`` (Rodrigues' formula)."""
    v = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    half = 0.5 * angle
    # sin(half)/angle → 1/2 as the angle → 0.
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    q = np.concatenate([np.cos(half)[..., None], v * k[..., None]], axis=-1)
    return quaternion_to_matrix(q)


def axis_angle(R: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Rotation ``(..., 3, 3)`` to ``(axis (..., 3) unit, angle (...) rad in [0, π])``.

    For the identity the axis is undefined and returned as ``(0, 0, 1)``.
    """
    v = matrix_to_rotvec(R)
    angle = np.linalg.norm(v, axis=-1)
    safe = np.where(angle > 0, angle, 1.0)[..., None]
    axis = np.where(angle[..., None] > 0, v / safe, np.array([0.0, 0.0, 1.0]))
    return axis, angle


def axis_angle_to_matrix(axis: ArrayLike, angle: ArrayLike) -> FloatArray:
    """Rotation of ``angle`` (rad, ``(...)``) about the unit ``axis`` (``(..., 3)``)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    return rotvec_to_matrix(a * np.asarray(angle, dtype=float)[..., None])


def interpolate(T0: ArrayLike, T1: ArrayLike, s: ArrayLike) -> FloatArray:
    """Pose between ``T0`` and ``T1`` at fraction ``s`` (0 → T0, 1 → T1), SPEC section 2.

    Position moves on the straight line; orientation turns about the fixed axis of the relative
    rotation ``R0ᵀ·R1`` (axis-angle), by ``s`` times its angle. ``T0``, ``T1`` are
    ``(..., 4, 4)`` and ``s`` broadcasts against their batch shape.
    """
    T0_ = np.asarray(T0, dtype=float)
    T1_ = np.asarray(T1, dtype=float)
    s_ = np.asarray(s, dtype=float)
    R0 = T0_[..., :3, :3]
    rel = matrix_to_rotvec(np.swapaxes(R0, -1, -2) @ T1_[..., :3, :3])
    R = R0 @ rotvec_to_matrix(rel * s_[..., None])
    p = T0_[..., :3, 3] + s_[..., None] * (T1_[..., :3, 3] - T0_[..., :3, 3])
    return transform(R, p)


def rotation_angle_between(R0: ArrayLike, R1: ArrayLike) -> FloatArray:
    """Angle (rad, in ``[0, π]``) of the rotation taking ``R0`` to ``R1``; a pose-error metric."""
    rel = np.swapaxes(np.asarray(R0, dtype=float), -1, -2) @ np.asarray(R1, dtype=float)
    return np.linalg.norm(matrix_to_rotvec(rel), axis=-1)


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap angles (rad) into ``[-π, π)``."""
    a = np.asarray(angle, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi
