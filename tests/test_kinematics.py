"""Forward and closed-form inverse kinematics of the Viper s650 class arm, tool and table."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from scand.geometry import (
    rot_y,
    rot_z,
    rotation_angle_between,
    transform,
    translation,
    ypr_to_matrix,
)
from scand.kinematics import (
    CONFIGURATION_NAMES,
    CONFIGURATIONS,
    Arm,
    Table,
    configuration_of,
    dh_frames,
    fit_to_limits,
    fk,
    fk_tool,
    flange_targets,
    ik,
    ik_all,
    ik_one,
    ik_table,
    ik_tool,
    inrange,
    nearest_turn,
    parse_configuration,
    probe_in_workpiece,
    viper_s650,
    within_limits,
)

ARM = viper_s650()
TOOL = translation(0.0, 0.0, 100.0)
ARM_TOOL = viper_s650(TOOL)
TABLE = Table()
LO, HI = ARM.limits[:, 0], ARM.limits[:, 1]
POS_TOL_MM = 1e-6
ROT_TOL_RAD = 1e-9


def pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (mm) and rotation error (rad) between two batches of poses."""
    pos = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    rot = rotation_angle_between(T_a[..., :3, :3], T_b[..., :3, :3])
    return pos, rot


def angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a − b| modulo 2π, in [0, π]."""
    return np.abs((np.asarray(a) - np.asarray(b) + math.pi) % (2 * math.pi) - math.pi)


joint_vectors = st.tuples(
    *(st.floats(float(lo), float(hi), allow_nan=False) for lo, hi in ARM.limits)
).map(np.array)
# Joints away from their limits by 1e-6 rad: near a singularity the joint angles (not the
# pose) are ill-conditioned, so a joint exactly at a limit may round just outside it there.
interior_joint_vectors = st.tuples(
    *(st.floats(float(lo) + 1e-6, float(hi) - 1e-6, allow_nan=False) for lo, hi in ARM.limits)
).map(np.array)


# --------------------------------------------------------------------------- known poses


def test_zero_pose_by_hand() -> None:
    # q = 0: upper arm horizontal forward (a2), forearm straight up (d4), flange up (d6).
    # x = a1 + a2 + a3 = 75 + 270 − 90, z = d1 + d4 + d6 = 335 + 295 + 80.
    T = fk(ARM, np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [255.0, 0.0, 710.0], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_ready_pose_by_hand() -> None:
    # Adept READY (0, −90, 180, 0, 0, 0): upper arm vertical, forearm forward, tool forward.
    # x = a1 + d4 + d6 = 75 + 295 + 80, z = d1 + a2 − a3 = 335 + 270 + 90.
    q = np.deg2rad([0.0, -90.0, 180.0, 0.0, 0.0, 0.0])
    T = fk(ARM, q)
    np.testing.assert_allclose(T[:3, 3], [450.0, 0.0, 695.0], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    # The wrist is singular there (θ5 = 0): the paper's rule gives q4 = 0.
    sol = ik(ARM, T, "lefty-above-noflip")
    assert sol[1]
    np.testing.assert_allclose(sol[0], q, atol=1e-12)
    assert ik_one(ARM, T, "lefty-above-noflip") == pytest.approx(tuple(q), abs=1e-12)


def test_zero_pose_is_below_configuration() -> None:
    # At q = 0 the forearm points up from a horizontal upper arm: the elbow is below the
    # shoulder–wrist line, so q = 0 is the LEFTY-BELOW solution.
    T = fk(ARM, np.zeros(6))
    q, valid = ik(ARM, T, "lefty-below-noflip")
    assert valid
    np.testing.assert_allclose(q, np.zeros(6), atol=1e-12)
    assert configuration_of(ARM, np.deg2rad([0.0, -90.0, 180.0, 0.0, 10.0, 0.0])).name == (
        "lefty-above-noflip"
    )


def test_joint_one_and_six_by_hand() -> None:
    # Turning J1 by 90° turns the whole zero pose about the base z axis.
    T = fk(ARM, np.deg2rad([90.0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(T[:3, 3], [0.0, 255.0, 710.0], atol=1e-9)
    # J6 by 90° turns the flange about its own z axis.
    T6 = fk(ARM, np.deg2rad([0, 0, 0, 0, 0, 90.0]))
    np.testing.assert_allclose(T6[:3, :3], rot_z(math.pi / 2), atol=1e-12)


def test_tool_and_table_composition() -> None:
    q = np.deg2rad([10.0, -60.0, 160.0, 20.0, 40.0, 30.0])
    np.testing.assert_allclose(fk_tool(ARM_TOOL, q), fk(ARM_TOOL, q) @ TOOL)
    # T_R(θ) = T(−a_R, 0, −d_R)·Rz(θ) = T(500, 0, 200)·Rz(θ) for the defaults.
    np.testing.assert_allclose(
        TABLE.transform(math.pi / 2), translation(500.0, 0.0, 200.0) @ transform(rot_z(math.pi / 2))
    )
    T_W = probe_in_workpiece(ARM_TOOL, TABLE, 0.3, q)
    np.testing.assert_allclose(TABLE.transform(0.3) @ T_W, fk_tool(ARM_TOOL, q), atol=1e-9)


def test_dh_frames_end_in_the_flange() -> None:
    q = np.deg2rad([[5.0, -30, 100, 40, -50, 60], [0, 0, 0, 0, 0, 0]])
    frames = dh_frames(ARM, q)
    assert frames.shape == (2, 7, 4, 4)
    np.testing.assert_allclose(frames[:, 0], np.broadcast_to(np.eye(4), (2, 4, 4)))
    np.testing.assert_allclose(frames[:, 6], fk(ARM, q))
    # Frame 4's origin is the wrist centre: d6 behind the flange along its z axis.
    flange = frames[:, 6]
    np.testing.assert_allclose(frames[:, 4, :3, 3], flange[:, :3, 3] - 80.0 * flange[:, :3, 2],
                               atol=1e-9)


# --------------------------------------------------------------------------- round trips


@settings(max_examples=300, deadline=None)
@given(q=joint_vectors)
def test_round_trip_every_configuration(q: np.ndarray) -> None:
    T = fk(ARM, q)
    qs, valid = ik_all(ARM, T)
    assert valid.any()
    assert np.all(np.isfinite(qs))
    pos, rot = pose_errors(fk(ARM, qs[valid]), np.broadcast_to(T, (int(valid.sum()), 4, 4)))
    assert pos.max() < POS_TOL_MM
    assert rot.max() < ROT_TOL_RAD
    assert within_limits(ARM, qs[valid]).all()
    # The configuration q is in gives back q itself (J4/J6 modulo a turn).
    cfg = configuration_of(ARM, q)
    assert valid[cfg.index]
    if abs(math.sin(q[4])) > 1e-6:
        assert angle_diff(qs[cfg.index], q).max() < 1e-7


@settings(max_examples=200, deadline=None)
@given(q=interior_joint_vectors, eps=st.floats(-1e-7, 1e-7))
def test_round_trip_near_wrist_singularity(q: np.ndarray, eps: float) -> None:
    q = q.copy()
    q[4] = eps
    T = fk(ARM, q)
    for name in ("lefty-above-noflip", "lefty-above-flip", "lefty-below-noflip"):
        sol, valid = ik(ARM, T, name)
        if valid:
            pos, rot = pose_errors(fk(ARM, sol), T)
            assert pos < POS_TOL_MM
            assert rot < ROT_TOL_RAD
    sol, valid = ik(ARM, T, configuration_of(ARM, q))
    assert valid


def test_exact_wrist_singularity_sets_q4_to_zero() -> None:
    q = np.deg2rad([20.0, -70.0, 150.0, 55.0, 0.0, 40.0])
    sol, valid = ik(ARM, fk(ARM, q), "lefty-above-noflip")
    assert valid
    assert sol[3] == 0.0
    assert sol[4] == pytest.approx(0.0, abs=1e-12)
    # θ4 + θ6 is what the pose fixes.
    assert sol[5] == pytest.approx(q[3] + q[5], abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(q=interior_joint_vectors, eps=st.floats(-1e-6, 1e-6))
def test_round_trip_near_stretched_elbow(q: np.ndarray, eps: float) -> None:
    q = q.copy()
    q[2] = math.atan2(295.0, -90.0) + eps  # θ3 = φ: wrist centre at full reach
    T = fk(ARM, q)
    qs, valid = ik_all(ARM, T)
    assert valid.any()
    pos, rot = pose_errors(fk(ARM, qs[valid]), np.broadcast_to(T, (int(valid.sum()), 4, 4)))
    assert pos.max() < POS_TOL_MM
    assert rot.max() < ROT_TOL_RAD


@settings(max_examples=100, deadline=None)
@given(
    ypr=arrays(float, 3, elements=st.floats(-math.pi, math.pi)),
    z=st.floats(100.0, 900.0),
)
def test_round_trip_wrist_centre_on_the_j1_axis(ypr: np.ndarray, z: float) -> None:
    R = ypr_to_matrix(ypr)
    p = np.array([0.0, 0.0, z]) + 80.0 * R[:, 2]  # wrist centre exactly on the J1 axis
    T = transform(R, p)
    qs, valid = ik_all(ARM, T)
    if valid.any():
        pos, rot = pose_errors(fk(ARM, qs[valid]), np.broadcast_to(T, (int(valid.sum()), 4, 4)))
        assert pos.max() < POS_TOL_MM
        assert rot.max() < ROT_TOL_RAD


@settings(max_examples=100, deadline=None)
@given(q=joint_vectors, joint=st.sampled_from([0, 1, 2, 4]), side=st.sampled_from([0, 1]),
       inside=st.floats(1e-9, 1e-6))
def test_near_limits(q: np.ndarray, joint: int, side: int, inside: float) -> None:
    q = q.copy()
    q[joint] = LO[joint] + inside if side == 0 else HI[joint] - inside
    cfg = configuration_of(ARM, q)
    sol, valid = ik(ARM, fk(ARM, q), cfg)
    assert valid
    assert angle_diff(sol[joint], q[joint]) < 1e-7
    # Just beyond the limit (J1 and J5 have no second turn inside their range) it is invalid.
    if joint in (0, 4):
        q[joint] = LO[joint] - 1e-6 if side == 0 else HI[joint] + 1e-6
        assert not ik(ARM, fk(ARM, q), configuration_of(ARM, q))[1]


def test_batch_shapes_and_single_config_agree_with_all() -> None:
    rng = np.random.default_rng(7)
    q = rng.uniform(LO, HI, (3, 50, 6))
    T = fk(ARM, q)
    qs, valid = ik_all(ARM, T)
    assert qs.shape == (3, 50, 8, 6)
    assert valid.shape == (3, 50, 8)
    for cfg in CONFIGURATIONS:
        q1, v1 = ik(ARM, T, cfg)
        assert q1.shape == (3, 50, 6)
        np.testing.assert_array_equal(v1, valid[..., cfg.index])
        np.testing.assert_array_equal(q1, qs[..., cfg.index, :])


def test_large_batch_uses_chunks_consistently() -> None:
    rng = np.random.default_rng(8)
    q = rng.uniform(LO, HI, (20000, 6))
    T = fk(ARM, q)
    qs, valid = ik(ARM, T)
    q_small, v_small = ik(ARM, T[:1000])
    np.testing.assert_array_equal(valid[:1000], v_small)
    np.testing.assert_array_equal(qs[:1000], q_small)
    pos, rot = pose_errors(fk(ARM, qs[valid]), T[valid])
    assert pos.max() < POS_TOL_MM
    assert rot.max() < ROT_TOL_RAD


def test_single_pose_call_matches_batch() -> None:
    rng = np.random.default_rng(9)
    T = fk(ARM, rng.uniform(LO, HI, (300, 6)))
    qs, valid = ik_all(ARM, T)
    for j in range(T.shape[0]):
        for cfg in CONFIGURATIONS:
            one = ik_one(ARM, T[j].tolist(), cfg)
            if valid[j, cfg.index]:
                assert one is not None
                np.testing.assert_allclose(one, qs[j, cfg.index], atol=1e-12)
            else:
                assert one is None


def test_unreachable_and_non_finite_poses_are_invalid_never_nan() -> None:
    far = translation(2000.0, 0.0, 500.0)
    bad = fk(ARM, np.zeros((3, 6)))
    bad[0, 0, 0] = np.nan
    bad[1, 0, 3] = np.inf
    bad[2, 1, 0] = np.nan  # only the normal column: would reach θ6 alone
    poses = np.concatenate([far[None], bad])
    qs, valid = ik_all(ARM, poses)
    assert not valid.any()
    assert np.all(qs == 0.0)
    for T in poses:
        assert ik_one(ARM, T, "lefty-above-noflip") is None or not np.isfinite(T).all()


# --------------------------------------------------------------------------- table and eq. 31/32


def eq12_pose() -> np.ndarray:
    """T(0,0,50)·Ry(100°)·Rz(90°)·T(0,0,−250), the paper's eq. 12 location in W."""
    return (transform(rot_y(np.deg2rad(100.0)) @ rot_z(np.deg2rad(90.0)), [0.0, 0.0, 50.0])
            @ translation(0.0, 0.0, -250.0))


def test_eq12_pose_position_by_hand() -> None:
    T = eq12_pose()
    s, c = math.sin(math.radians(100.0)), math.cos(math.radians(100.0))
    np.testing.assert_allclose(T[:3, 3], [-250.0 * s, 0.0, 50.0 - 250.0 * c], atol=1e-9)


def test_eq12_reachable_for_some_table_angles_only() -> None:
    theta = np.deg2rad(np.arange(-180.0, 180.0, 1.0))
    reach = inrange(ARM_TOOL, TABLE, theta, eq12_pose()[None])[:, 0]
    assert 0 < reach.sum() < reach.size
    # Facing the robot with the probe between it and the table (θ = 0) is too close; from
    # the far side of the table (θ = 180°) it is too far; ±60° reaches it.
    row = {round(d): bool(r) for d, r in zip(np.rad2deg(theta), reach, strict=True)}
    assert not row[0]
    assert not row[-180]
    assert row[60]
    assert row[-60]


def test_ik_table_equals_composed_transforms() -> None:
    rng = np.random.default_rng(10)
    q = rng.uniform(LO, HI, (40, 6))
    T_L = probe_in_workpiece(ARM_TOOL, TABLE, 0.0, q)  # reachable at θ = 0 by construction
    theta = np.deg2rad(np.arange(-180.0, 180.0, 7.5))
    M = flange_targets(ARM_TOOL, T_L)
    q_grid, v_grid = ik_table(ARM_TOOL, TABLE, theta, M)
    assert q_grid.shape == (theta.size, 40, 6)
    T_B = TABLE.transform(theta)[:, None] @ M[None]
    q_ref, v_ref = ik(ARM_TOOL, T_B)
    np.testing.assert_array_equal(v_grid, v_ref)
    np.testing.assert_allclose(q_grid, q_ref, atol=1e-12)
    row0 = int(np.argmin(np.abs(theta)))
    assert theta[row0] == 0.0
    assert v_grid[row0].sum() >= 1
    # ik_tool is the same solve from probe poses in B.
    _, v_t = ik_tool(ARM_TOOL, TABLE.transform(theta)[:, None] @ T_L[None])
    np.testing.assert_array_equal(v_t, v_ref)


# --------------------------------------------------------------------------- helpers


def test_configuration_names_round_trip() -> None:
    assert len(set(CONFIGURATION_NAMES)) == 8
    for i, name in enumerate(CONFIGURATION_NAMES):
        cfg = parse_configuration(name)
        assert cfg.name == name
        assert cfg.index == i
    with pytest.raises(ValueError, match="unknown arm configuration 'lefty-up'"):
        parse_configuration("lefty-up")


def test_fit_to_limits_takes_the_turn_inside() -> None:
    theta = np.deg2rad([[170.0, 175.0, -20.0, 0.0, 0.0, 0.0],  # J2 175° → −185°
                        [0.0, 0.0, 250.0, 0.0, 0.0, 0.0],      # J3 250° stays (≡ −110°)
                        [175.0, 0.0, 0.0, 0.0, 0.0, 0.0]])     # J1 175° has no turn inside
    q, ok = fit_to_limits(ARM, theta)
    np.testing.assert_allclose(np.rad2deg(q[0, :3]), [170.0, -185.0, -20.0], atol=1e-9)
    np.testing.assert_allclose(np.rad2deg(q[1, 2]), 250.0, atol=1e-9)
    np.testing.assert_array_equal(ok, [True, True, False])


def test_nearest_turn_keeps_j6_continuous() -> None:
    ref = np.deg2rad([0.0, -60.0, 150.0, 170.0, 30.0, 350.0])
    q = np.deg2rad([0.0, -60.0, 150.0, -185.0, 30.0, -5.0])
    out = np.rad2deg(nearest_turn(q, ref, ARM))
    np.testing.assert_allclose(out, [0.0, -60.0, 150.0, 175.0, 30.0, 355.0], atol=1e-9)
    # A turn that would leave the limits is not taken: J6 at 300° near a reference of 400°
    # would be 660°, outside ±360°.
    out2 = nearest_turn(np.deg2rad([0, 0, 0, 0, 0, 300.0]), np.deg2rad([0, 0, 0, 0, 0, 700.0]),
                        ARM)
    assert np.rad2deg(out2[5]) == pytest.approx(300.0)


def test_arm_rejects_a_structure_the_closed_form_cannot_solve() -> None:
    dh = np.array(viper_s650().a), np.array(viper_s650().d)
    with pytest.raises(ValueError, match="closed-form IK needs the paper's structure"):
        Arm.from_dh([[75, 335, -90], [270, 0, 0], [-90, 0, 90], [0, 295, -90], [10, 0, 90],
                     [0, 80, 0]], np.zeros(6), np.rad2deg(ARM.limits), [1.0] * 6)
    with pytest.raises(ValueError, match="lo < hi"):
        Arm.from_dh(np.array([list(r) for r in zip(*dh, np.rad2deg(ARM.alpha), strict=True)]),
                    np.zeros(6), [[10, -10]] * 6, [1.0] * 6)
    with pytest.raises(ValueError, match="expected 6 DH rows"):
        Arm.from_dh([[1, 2, 3]], np.zeros(6), np.rad2deg(ARM.limits), [1.0] * 6)


def test_joint_offsets_shift_joint_coordinates() -> None:
    # With offsets, q = θ − offset: the same pose gives q shifted by the offsets.
    offsets = np.array([0.0, -90.0, 90.0, 0.0, 0.0, 0.0])
    limits = np.rad2deg(ARM.limits) - offsets[:, None]
    shifted = Arm.from_dh(
        [[75, 335, -90], [270, 0, 0], [-90, 0, 90], [0, 295, -90], [0, 0, 90], [0, 80, 0]],
        offsets, limits, np.rad2deg(ARM.speed_limits),
    )
    q = np.deg2rad([10.0, -60.0, 160.0, 20.0, 40.0, 30.0])
    T = fk(ARM, q)
    q_shift = q - np.deg2rad(offsets)
    np.testing.assert_allclose(fk(shifted, q_shift), T, atol=1e-9)
    sol, valid = ik(shifted, T, configuration_of(ARM, q))
    assert valid
    np.testing.assert_allclose(angle_diff(sol, q_shift), 0.0, atol=1e-9)
