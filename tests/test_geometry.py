"""Rotations, transforms, Adept ypr, axis-angle and the path interpolation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from scand.geometry import (
    axis_angle,
    axis_angle_to_matrix,
    interpolate,
    invert,
    matrix_to_quaternion,
    matrix_to_rotvec,
    matrix_to_ypr,
    quaternion_to_matrix,
    rigidity_error,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle_between,
    rotvec_to_matrix,
    transform,
    translation,
    wrap_angle,
    ypr_to_matrix,
)

angles = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
ypr_vectors = arrays(float, 3, elements=angles)


def test_elementary_rotations_by_hand() -> None:
    c, s = math.cos(0.3), math.sin(0.3)
    np.testing.assert_allclose(rot_z(0.3), [[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(rot_y(0.3), [[c, 0, s], [0, 1, 0], [-s, 0, c]])
    np.testing.assert_allclose(rot_x(0.3), [[1, 0, 0], [0, c, -s], [0, s, c]])
    assert rot_z(np.zeros((2, 5))).shape == (2, 5, 3, 3)


def test_ypr_is_adept_zyz() -> None:
    # Adept V+: R = Rz(yaw)·Ry(pitch)·Rz(roll).
    ypr = np.deg2rad([30.0, 100.0, 90.0])
    np.testing.assert_allclose(ypr_to_matrix(ypr), rot_z(ypr[0]) @ rot_y(ypr[1]) @ rot_z(ypr[2]),
                               atol=1e-15)
    # Eq. 12's orientation: pitch 100° tilts the approach (z) axis past horizontal.
    R = ypr_to_matrix(np.deg2rad([0.0, 100.0, 90.0]))
    np.testing.assert_allclose(R[:, 2], [math.sin(math.radians(100)), 0.0,
                                         math.cos(math.radians(100))], atol=1e-15)


@settings(max_examples=300, deadline=None)
@given(ypr=ypr_vectors)
@example(ypr=np.full(3, -6.34388243e-13))  # a pitch just off 0: the singular branch, CI found
def test_ypr_round_trip(ypr: np.ndarray) -> None:
    R = ypr_to_matrix(ypr)
    back = matrix_to_ypr(R)
    assert 0.0 <= back[1] <= math.pi
    np.testing.assert_allclose(ypr_to_matrix(back), R, atol=1e-12)


@pytest.mark.parametrize("pitch", [0.0, math.pi])
def test_ypr_singular_pitch(pitch: float) -> None:
    R = ypr_to_matrix([0.4, pitch, 0.7])
    back = matrix_to_ypr(R)
    assert back[2] == 0.0
    np.testing.assert_allclose(ypr_to_matrix(back), R, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(v=arrays(float, 3, elements=st.floats(-1.0, 1.0)), angle=st.floats(0.0, math.pi))
def test_rotvec_round_trip_including_pi(v: np.ndarray, angle: float) -> None:
    if np.linalg.norm(v) < 1e-3:
        v = np.array([0.0, 0.0, 1.0])
    axis = v / np.linalg.norm(v)
    R = axis_angle_to_matrix(axis, angle)
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(R)), R, atol=1e-12)
    ax, an = axis_angle(R)
    assert an == pytest.approx(angle, abs=1e-7)
    if 1e-6 < angle < math.pi - 1e-6:
        np.testing.assert_allclose(ax, axis, atol=1e-7)


def test_axis_angle_of_identity_and_half_turn() -> None:
    ax, an = axis_angle(np.eye(3))
    assert an == 0.0
    np.testing.assert_array_equal(ax, [0.0, 0.0, 1.0])
    ax, an = axis_angle(rot_x(math.pi))
    assert an == pytest.approx(math.pi)
    assert abs(ax[0]) == pytest.approx(1.0)


@settings(max_examples=200, deadline=None)
@given(ypr=ypr_vectors)
def test_quaternion_round_trip(ypr: np.ndarray) -> None:
    R = ypr_to_matrix(ypr)
    q = matrix_to_quaternion(R)
    assert q[0] >= 0.0
    assert np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)


def test_transforms_and_inverse() -> None:
    T = transform(rot_z(0.5), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-15)
    np.testing.assert_allclose(translation(1, 2, 3)[:3, 3], [1, 2, 3])
    batch = transform(rot_z(np.zeros(4)), np.zeros((4, 3)))
    assert batch.shape == (4, 4, 4)


def test_interpolation_endpoints_midpoint_and_fixed_axis() -> None:
    T0 = transform(rot_z(0.2), [0.0, 0.0, 0.0])
    T1 = transform(rot_z(0.2) @ rot_x(1.0), [10.0, -20.0, 30.0])
    np.testing.assert_allclose(interpolate(T0, T1, 0.0), T0, atol=1e-15)
    np.testing.assert_allclose(interpolate(T0, T1, 1.0), T1, atol=1e-12)
    mid = interpolate(T0, T1, 0.5)
    np.testing.assert_allclose(mid[:3, 3], [5.0, -10.0, 15.0])
    # Rotation about the fixed relative axis (x of T0's frame) by half the angle.
    np.testing.assert_allclose(mid[:3, :3], rot_z(0.2) @ rot_x(0.5), atol=1e-12)
    # Vectorised over s.
    s = np.linspace(0.0, 1.0, 5)
    path = interpolate(T0, T1, s)
    assert path.shape == (5, 4, 4)
    angles_from_start = rotation_angle_between(T0[:3, :3], path[:, :3, :3])
    np.testing.assert_allclose(angles_from_start, s * 1.0, atol=1e-12)


def test_rigidity_error_names_the_reason() -> None:
    good = transform(rot_y(0.3), [1, 2, 3])
    assert rigidity_error(good) is None
    scaled = good.copy()
    scaled[:3, :3] *= 1.01
    assert "not orthonormal" in rigidity_error(scaled)
    mirror = good.copy()
    mirror[:3, 0] *= -1
    assert "det < 0" in rigidity_error(mirror)
    bottom = good.copy()
    bottom[3, 0] = 0.5
    assert "bottom row" in rigidity_error(bottom)
    nan = good.copy()
    nan[0, 3] = np.nan
    assert "NaN" in rigidity_error(nan)
    assert "4x4" in rigidity_error(np.eye(3))


def test_wrap_angle() -> None:
    np.testing.assert_allclose(wrap_angle([0.0, math.pi, 3 * math.pi, -math.pi - 0.1]),
                               [0.0, -math.pi, -math.pi, math.pi - 0.1])
