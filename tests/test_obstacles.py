"""Tests of the body capsules (scand.body) and the obstacle clearance (scand.obstacles)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from scand import config
from scand.body import (
    POINT_NAMES,
    body_points,
    capsule_lengths,
    capsules,
    moving_points,
    workpiece_fixed_points,
)
from scand.cell import Cell, default_cell
from scand.geometry import rot_x, rot_z, transform
from scand.kinematics import dh_frames, fk, flange_targets, viper_s650
from scand.maps import evaluate_pairs
from scand.obstacles import (
    Bodies,
    Box,
    Cylinder,
    Scene,
    Sphere,
    capsule_clearance,
    clearance_factor,
    from_config,
    point_distance,
    segment_distance,
    smoothstep,
    table_disc,
    to_frame,
)

RNG_SEED = 20240611


# --------------------------------------------------------------------------- body


def test_body_points_match_dh_frames() -> None:
    tool = transform(rot_x(0.3) @ rot_z(-0.7), [10.0, 20.0, 100.0])
    arm = viper_s650(tool)
    q = np.random.default_rng(RNG_SEED).uniform(-3.0, 3.0, (200, 6))
    P = body_points(arm, q, 77.0)
    F = dh_frames(arm, q)
    tool_z = F[:, 6, :3, :3] @ tool[:3, 2]
    expected = np.stack([F[:, 0, :3, 3], F[:, 1, :3, 3], F[:, 2, :3, 3], F[:, 3, :3, 3],
                         F[:, 4, :3, 3], F[:, 6, :3, 3], F[:, 6, :3, 3] + 77.0 * tool_z], axis=1)
    assert P.shape == (200, len(POINT_NAMES), 3)
    np.testing.assert_allclose(P, expected, atol=1e-9)
    # The wrist centre is frame 4's and frame 5's origin (spherical wrist).
    np.testing.assert_allclose(F[:, 4, :3, 3], F[:, 5, :3, 3], atol=1e-9)
    shoulder, elbow, frame3 = moving_points(arm, q)
    np.testing.assert_allclose(np.stack([shoulder, elbow, frame3], 1), expected[:, 1:4],
                               atol=1e-9)
    W = workpiece_fixed_points(arm, fk(arm, q) @ np.linalg.inv(np.eye(4)), 77.0)
    np.testing.assert_allclose(W, expected[:, 4:], atol=1e-9)


def test_body_points_any_batch_shape_and_bad_input() -> None:
    arm = viper_s650()
    q = np.zeros((2, 3, 6))
    assert body_points(arm, q, 100.0).shape == (2, 3, 7, 3)
    assert body_points(arm, np.zeros(6), 100.0).shape == (7, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        body_points(arm, np.zeros(5), 100.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        workpiece_fixed_points(arm, np.eye(3), 100.0)


def test_capsules_and_lengths() -> None:
    arm = viper_s650(transform(None, [0.0, 0.0, 100.0]))
    caps = capsules((60, 60, 50, 45, 40, 35), 30)
    # The wrist ball (40 mm) lies inside the 45 mm forearm capsule that ends at the wrist.
    assert "link5" not in caps.names
    assert caps.a == (0, 1, 2, 3, 4, 5)
    assert caps.b == (1, 2, 3, 4, 5, 6)
    fat = capsules((60, 60, 50, 45, 70, 35), 30)
    assert "link5" in fat.names
    assert fat.a[4] == fat.b[4] == 4
    q = np.random.default_rng(1).uniform(-2.0, 2.0, (50, 6))
    P = body_points(arm, q, 100.0)
    for c in (caps, fat):
        L = capsule_lengths(arm, 100.0, c)
        seg = np.linalg.norm(P[:, list(c.b)] - P[:, list(c.a)], axis=-1)
        np.testing.assert_allclose(seg, np.broadcast_to(L, seg.shape), atol=1e-9)
    with pytest.raises(ValueError, match="6 radii"):
        capsules((60, 60), 30)
    with pytest.raises(ValueError, match="≥ 0"):
        capsules((60, 60, 50, 45, -1, 35), 30)


# --------------------------------------------------------------------------- shapes


def test_shapes_validate_and_convert_from_config() -> None:
    box = from_config(config.Box(frame="base", center=(1.0, 2.0, 3.0), size=(10.0, 20.0, 30.0)))
    assert isinstance(box, Box)
    np.testing.assert_allclose(box.half, [5.0, 10.0, 15.0])
    cyl = from_config(config.Cylinder(frame="workpiece", center=(0.0, 0.0, 0.0), radius=4.0,
                                      height=2.0, name="fixture"))
    assert isinstance(cyl, Cylinder)
    assert cyl.frame == "workpiece"
    assert cyl.name == "fixture"
    sph = from_config(config.Sphere(frame="base", center=(0.0, 0.0, 0.0), radius=4.0))
    assert isinstance(sph, Sphere)
    with pytest.raises(ValueError, match="frame"):
        Sphere(np.zeros(3), 1.0, "tool")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="> 0"):
        Box(np.zeros(3), np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="3 finite"):
        Cylinder(np.zeros(2), 1.0, 1.0)
    with pytest.raises(ValueError, match="> 0"):
        Cylinder(np.zeros(3), -1.0, 1.0)


def test_point_distances_known_values() -> None:
    disc = table_disc(250.0, 40.0)
    assert disc.frame == "workpiece"
    pts = [[0, 0, -20], [0, 0, 10], [260, 0, -20], [0, 260, 10], [0, 0, -50]]
    np.testing.assert_allclose(point_distance(disc, pts), [0, 10, 10, math.hypot(10, 10), 10])
    box = Box(np.array([0.0, 0.0, -150.0]), np.array([1500.0, 1500.0, 50.0]))
    np.testing.assert_allclose(point_distance(box, [[0, 0, 0], [0, 0, -150], [1503, 1504, -100]]),
                               [100, 0, 5])
    ball = Sphere(np.array([1.0, 2.0, 3.0]), 2.0)
    np.testing.assert_allclose(point_distance(ball, [[1, 2, 3], [1, 2, 8]]), [-2, 3])
    assert point_distance(ball, np.array([1.0, 2.0, 8.0])).shape == ()
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        point_distance(ball, np.zeros((4, 2)))


def _brute(obstacle: Box | Cylinder | Sphere, p0: np.ndarray, p1: np.ndarray,
           n: int = 4001) -> tuple[float, float]:
    """Dense sampling: the minimum over samples and its worst-case excess over the true
    minimum (half the sample spacing, distance being 1-Lipschitz)."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    d = point_distance(obstacle, p0 + t * (p1 - p0)).min()
    return float(d), 0.5 * float(np.linalg.norm(p1 - p0)) / (n - 1)


@pytest.mark.parametrize("shape", ["box", "cylinder", "sphere"])
def test_segment_distance_against_dense_sampling(shape: str) -> None:
    rng = np.random.default_rng(RNG_SEED)
    obstacle: Box | Cylinder | Sphere
    if shape == "box":
        obstacle = Box(np.array([10.0, -20.0, 30.0]), np.array([100.0, 40.0, 25.0]))
    elif shape == "cylinder":
        obstacle = Cylinder(np.array([10.0, -5.0, -40.0]), 120.0, 40.0)
    else:
        obstacle = Sphere(np.array([10.0, -5.0, 20.0]), 80.0)
    n = 400
    p0 = rng.uniform(-300.0, 300.0, (n, 3))
    p1 = p0 + rng.normal(0.0, 150.0, (n, 3))
    p1[:50, :2] = p0[:50, :2]  # axis-parallel segments
    p1[50:100, 2] = p0[50:100, 2]
    p1[100:110] = p0[100:110]  # points
    d = segment_distance(obstacle, p0, p1)
    assert d.shape == (n,)
    for i in range(n):
        brute, slack = _brute(obstacle, p0[i], p1[i])
        assert d[i] <= brute + 1e-9  # never above a sampled distance
        tol = 0.01 if shape == "cylinder" else 1e-9  # CYLINDER_TOL_MM
        assert d[i] >= brute - slack - tol - 1e-9, (i, d[i], brute)


def test_segment_distance_contact_and_inside() -> None:
    cyl = Cylinder(np.zeros(3), 50.0, 20.0)
    assert segment_distance(cyl, [-100.0, 0.0, 10.0], [100.0, 0.0, 10.0]) == 0.0  # through it
    assert segment_distance(cyl, [0.0, 0.0, 5.0], [0.0, 0.0, 6.0]) == 0.0  # inside
    box = Box(np.zeros(3), np.array([1.0, 1.0, 1.0]))
    assert segment_distance(box, [-5.0, 0.0, 0.0], [5.0, 0.0, 0.0]) == 0.0
    assert segment_distance(box, [-5.0, 3.0, 0.0], [5.0, 3.0, 0.0]) == pytest.approx(2.0)
    ball = Sphere(np.zeros(3), 10.0)
    assert segment_distance(ball, [-50.0, 0.0, 0.0], [50.0, 0.0, 0.0]) == pytest.approx(-10.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        segment_distance(ball, np.zeros(2), np.zeros(3))


def test_clearance_factor_is_c1_smoothstep() -> None:
    band = 30.0
    c = np.array([-5.0, 0.0, 10.0, 15.0, 30.0, 100.0])
    np.testing.assert_allclose(clearance_factor(c, band), [0, 0, 7 / 27, 0.5, 1, 1])
    x = np.linspace(-10, 40, 5001)
    f = clearance_factor(x, band)
    assert np.all(np.diff(f) >= 0.0)
    slope = np.diff(f) / np.diff(x)
    assert np.max(np.abs(np.diff(slope))) < 1e-3  # no kink (C¹)
    assert smoothstep(0.5) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="band"):
        clearance_factor(c, 0.0)


def test_to_frame_turns_with_the_table() -> None:
    offset = np.array([500.0, 0.0, 200.0])
    p_B = np.array([500.0 + 100.0, 0.0, 250.0])
    assert np.array_equal(to_frame(p_B, "base", offset, 1.0), p_B)
    # Table turned by +90°: a point on the B x axis through the table is at −90° in W.
    np.testing.assert_allclose(to_frame(p_B, "workpiece", offset, math.pi / 2), [0, -100, 50],
                               atol=1e-12)


# --------------------------------------------------------------------------- scene


def _random_bodies(rng: np.random.Generator, N: int) -> np.ndarray:
    """(3, 5, N) chains of points around the origin (mm)."""
    start = rng.uniform(-400.0, 400.0, (3, 1, N))
    steps = rng.normal(0.0, 120.0, (3, 4, N))
    return np.concatenate([start, start + np.cumsum(steps, axis=1)], axis=1)


def test_scene_min_clearance_equals_pairwise_minimum() -> None:
    rng = np.random.default_rng(RNG_SEED)
    obstacles = (
        Box(np.array([0.0, 0.0, -300.0]), np.array([300.0, 200.0, 50.0])),
        Cylinder(np.array([100.0, 50.0, -40.0]), 150.0, 40.0),
        Cylinder(np.array([-200.0, 0.0, 0.0]), 40.0, 300.0),
        Sphere(np.array([0.0, 250.0, 100.0]), 60.0),
    )
    scene = Scene(obstacles)
    N, band = 300, 30.0
    P = _random_bodies(rng, N)
    a, b = (0, 1, 2, 3), (1, 2, 3, 4)
    radius = np.array([40.0, 30.0, 20.0, 10.0])
    got = scene.min_clearance({"base": Bodies(P, a, b, radius)}, band)
    want = np.full(N, np.inf)
    for ob in obstacles:
        for i in range(4):
            c = capsule_clearance(ob, P[:, a[i]].T, P[:, b[i]].T, radius[i], tol=1e-6)
            want = np.minimum(want, c)
    far = want >= band
    assert np.all(got[far] == band)
    contact = want <= 0.0
    assert np.all(got[contact] <= 0.0)
    mid = ~far & ~contact
    assert mid.sum() > 10  # the case is exercised
    np.testing.assert_allclose(got[mid], want[mid], atol=0.011)
    # Capsules of the same length in every body: giving the lengths changes nothing.
    lengths = np.array([200.0, 150.0, 100.0, 50.0])
    steps = P[:, 1:] - P[:, :-1]
    steps *= lengths[None, :, None] / np.linalg.norm(steps, axis=0)[None]
    Q = np.concatenate([P[:, :1], P[:, :1] + np.cumsum(steps, axis=1)], axis=1)
    with_l = scene.min_clearance({"base": Bodies(Q, a, b, radius, lengths)}, band)
    without = scene.min_clearance({"base": Bodies(Q, a, b, radius)}, band)
    np.testing.assert_allclose(with_l, without, atol=1e-9)
    # Capsules given by index (not a chain) take the general path.
    perm = scene.min_clearance({"base": Bodies(P, b, a, radius)}, band)
    np.testing.assert_allclose(perm, got, atol=1e-9)
    # Without the point-distance stage: every pair exact, the same clearances.
    exact = scene.min_clearance({"base": Bodies(P, a, b, radius)}, band, prune=False)
    np.testing.assert_allclose(exact[~contact], got[~contact], atol=1e-9)
    assert np.all(exact[contact] <= 0.0)


def test_scene_axial_workpiece_obstacles_in_base() -> None:
    offset = np.array([500.0, 0.0, 200.0])
    on_axis = Scene((table_disc(250.0, 40.0), Sphere(np.array([0.0, 0.0, 80.0]), 30.0,
                                                     "workpiece")), offset=offset)
    assert on_axis.axial
    assert on_axis.groups_in_base
    off_axis = Scene((Sphere(np.array([100.0, 0.0, 80.0]), 30.0, "workpiece"),), offset=offset)
    assert not off_axis.axial
    assert not off_axis.groups_in_base
    rng = np.random.default_rng(3)
    N = 200
    P_B = _random_bodies(rng, N) + offset[:, None, None]
    theta = rng.uniform(-math.pi, math.pi, N)
    c, s = np.cos(theta), np.sin(theta)
    d = P_B - offset[:, None, None]
    P_W = np.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
    caps = ((0, 1, 2, 3), (1, 2, 3, 4), np.full(4, 25.0))
    in_w = on_axis.min_clearance({"workpiece": Bodies(P_W, *caps)}, 30.0)
    in_b = on_axis.min_clearance({"workpiece@base": Bodies(P_B, *caps)}, 30.0)
    np.testing.assert_allclose(in_b, in_w, atol=1e-9)
    with pytest.raises(ValueError, match="axis"):
        off_axis.min_clearance({"workpiece@base": Bodies(P_B, *caps)}, 30.0)


# --------------------------------------------------------------------------- in the maps


def _cell_with(obstacles: tuple[config.Obstacle, ...]) -> Cell:
    src = default_cell().source
    assert src is not None
    return Cell.from_config(msgspec.structs.replace(src, obstacles=obstacles))


#: A lefty-above-noflip pose with the arm reaching backwards, far from the table (mm, deg).
Q_BACK = np.deg2rad([150.0, -60.0, 150.0, 0.0, 60.0, 0.0])


def _location_for(cell: Cell, q: np.ndarray, theta: float) -> np.ndarray:
    """The flange target M (W, ``(1, 4, 4)``) putting the arm at q with the table at theta."""
    T_B = fk(cell.arm, q)
    T_L = np.linalg.inv(cell.table.transform(theta)) @ T_B @ cell.arm.tool
    return flange_targets(cell.arm, T_L)[None]


@pytest.mark.parametrize(("gap_mm", "expected"), [(-5.0, 0.0), (10.0, 7 / 27), (45.0, 1.0),
                                                  (-0.5, 0.0), (15.0, 0.5)])
def test_sphere_near_the_upper_arm(gap_mm: float, expected: float) -> None:
    """A sphere at a known distance from link 2 (shoulder → elbow): factor by hand."""
    base = default_cell()
    P = body_points(base.arm, Q_BACK, base.clearance.probe_length_mm)
    mid = 0.5 * (P[1] + P[2])
    c1, s1 = math.cos(Q_BACK[0]), math.sin(Q_BACK[0])
    normal = np.array([-s1, c1, 0.0])  # J2 axis: perpendicular to the arm's plane
    R, r2 = 20.0, base.clearance.link_radius_mm[1]
    center = mid + (R + r2 + gap_mm) * normal
    cell = _cell_with((config.Sphere(frame="base", center=tuple(center), radius=R),))
    v = evaluate_pairs(cell, np.array([0.3]), _location_for(cell, Q_BACK, 0.3))
    assert v.in_range[0]
    np.testing.assert_allclose(v.q[0], Q_BACK, atol=1e-9)
    assert v.obstacle[0] == pytest.approx(expected, abs=1e-9)
    assert bool(v.valid[0]) == (expected > 0.0)
    assert v.f[0] == pytest.approx(v.f_joints[0] * v.singularity[0] * expected)


def test_workpiece_obstacle_moves_with_the_table() -> None:
    """A W-frame sphere equals, at each table angle, a B-frame sphere where the table put it;
    and the same arm pose meets it at one angle and not at another."""
    base = default_cell()
    offset = base.table.offset
    P = body_points(base.arm, Q_BACK, base.clearance.probe_length_mm)
    target_B = 0.5 * (P[1] + P[2])  # on the upper arm's axis: contact
    theta0 = 0.8
    c, s = math.cos(theta0), math.sin(theta0)
    d = target_B - offset
    c_W = (c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2])
    cell_W = _cell_with((config.Sphere(frame="workpiece", center=c_W, radius=20.0),))
    assert not cell_W.scene.axial  # off-axis: the general path
    factors = []
    for theta in (theta0, theta0 + 0.5, theta0 + math.pi):
        M = _location_for(cell_W, Q_BACK, theta)
        v_W = evaluate_pairs(cell_W, np.array([theta]), M)
        ct, st = math.cos(theta), math.sin(theta)
        c_B = offset + np.array([ct * c_W[0] - st * c_W[1], st * c_W[0] + ct * c_W[1], c_W[2]])
        cell_B = _cell_with((config.Sphere(frame="base", center=tuple(c_B), radius=20.0),))
        v_B = evaluate_pairs(cell_B, np.array([theta]), M)
        np.testing.assert_allclose(v_W.q, v_B.q, atol=1e-9)
        assert v_W.obstacle[0] == pytest.approx(v_B.obstacle[0], abs=1e-9)
        factors.append(float(v_W.obstacle[0]))
    assert factors[0] == 0.0  # in contact at theta0
    assert factors[2] == 1.0  # the sphere has turned away
