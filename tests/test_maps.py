"""Tests of the configuration maps (scand.maps) and the maths cell (scand.cell)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from scand import config
from scand.body import body_points
from scand.cell import Cell, default_cell
from scand.geometry import rot_y, rot_z, transform, translation
from scand.kinematics import flange_targets, ik_one
from scand.maps import (
    MapCache,
    ReleasedColumnError,
    angle_to_row,
    evaluate,
    evaluate_pairs,
    grid_angles,
    row_to_angle,
    value_joints,
)
from scand.obstacles import capsule_clearance, clearance_factor, to_frame
from scand.singularity import singularity_factor

CELL = default_cell()


def eq12() -> np.ndarray:
    """Eq. 12: T(0,0,50)·Ry(100°)·Rz(90°)·T(0,0,-250), in W (mm)."""
    R = rot_y(math.radians(100.0)) @ rot_z(math.radians(90.0))
    return transform(R, [0.0, 0.0, 50.0]) @ translation(0.0, 0.0, -250.0)


def arc(n: int) -> np.ndarray:
    """Eq. 12 perturbed along a short arc: yaw 0 → 40°, pitch 100 → 120°, (n, 4, 4)."""
    s = np.linspace(0.0, 1.0, n)
    R = rot_z(math.radians(40.0) * s) @ rot_y(np.deg2rad(100.0 + 20.0 * s)) @ rot_z(
        np.full(n, math.pi / 2))
    return transform(R, [0.0, 0.0, 50.0]) @ translation(0.0, 0.0, -250.0)


def _cell_with(**changes: object) -> Cell:
    src = CELL.source
    assert src is not None
    return Cell.from_config(msgspec.structs.replace(src, **changes))


def reference(cell: Cell, theta: float, T_L: np.ndarray) -> tuple[bool, np.ndarray | None,
                                                                    float, float, float]:
    """One cell the slow way: scalar IK (ik_one), scalar eqs. 9–10, the body from q and every
    capsule against every obstacle. Returns (in_range, q, f_joints, obstacle, singularity)."""
    arm = cell.arm
    T_B = cell.table.transform(theta) @ T_L @ arm.tool_inv
    q = ik_one(arm, T_B, cell.configuration)
    if q is None:
        return False, None, 0.0, 0.0, 0.0
    qa = np.array(q)
    fj = 1.0
    for i in range(6):
        lo, hi = arm.limits[i]
        fj *= math.sin(math.pi * (qa[i] - lo) / (hi - lo)) ** cell.exponents[i]
    pts = body_points(arm, qa, cell.clearance.probe_length_mm)
    caps = cell.clearance.capsules
    best = math.inf
    for ob in (cell.table_disc, *cell.obstacles):
        P = to_frame(pts, ob.frame, cell.table.offset, theta)
        for a, b, r in zip(caps.a, caps.b, caps.radius, strict=True):
            best = min(best, float(capsule_clearance(ob, P[a], P[b], r, tol=1e-6)))
    obstacle = float(clearance_factor(best, cell.clearance.band_mm))
    return True, qa, fj, obstacle, float(singularity_factor(arm, qa, cell.singularity))


# --------------------------------------------------------------------------- eq. 7


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 9, 12, 24, 36, 72, 90, 180, 360, 720, 1440,
                               3600])
def test_rows_cover_the_circle_periodically(n: int) -> None:
    rows = np.arange(n)
    angles = row_to_angle(rows, n)
    assert np.all(angles >= -math.pi)
    assert np.all(angles < math.pi)
    if n > 1:
        np.testing.assert_allclose(np.diff(angles), 2 * math.pi / n)
    assert np.array_equal(angle_to_row(angles, n), rows)
    rng = np.random.default_rng(n)
    theta = rng.uniform(-40.0, 40.0, 2000)
    r = angle_to_row(theta, n)
    assert r.dtype.kind == "i"
    assert np.all((r >= 0) & (r < n))
    err = (theta - row_to_angle(r, n) + math.pi) % (2 * math.pi) - math.pi
    assert np.all(np.abs(err) <= math.pi / n + 1e-9)  # the nearest grid angle
    for turns in (-1000, -3, 1, 7, 1000):
        assert np.array_equal(angle_to_row(theta + 2 * math.pi * turns, n), r)


def test_row_mapping_scalars_and_bad_input() -> None:
    assert angle_to_row(0.0, 360) == 180
    assert angle_to_row(-math.pi, 360) == 0
    assert angle_to_row(math.pi, 360) == 0  # +180° is the row of −180°
    assert angle_to_row(math.radians(179.6), 360) == 0
    assert row_to_angle(180, 360) == pytest.approx(0.0)
    assert row_to_angle(-1, 360) == pytest.approx(math.radians(179.0))
    assert isinstance(angle_to_row(0.1, 360), int)
    with pytest.raises(ValueError, match="n_angles"):
        angle_to_row(0.0, 0)
    with pytest.raises(ValueError, match="n_angles"):
        row_to_angle(0, 2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="integers"):
        row_to_angle(np.array([0.5]), 360)
    with pytest.raises(ValueError, match="finite"):
        angle_to_row(math.nan, 360)


# --------------------------------------------------------------------------- eqs. 9–10


def test_value_joints() -> None:
    lim = np.deg2rad([[-170, 170], [-190, 45], [-29, 256], [-190, 190], [-120, 120], [-360, 360]])
    mid = lim.mean(axis=1)
    p = np.array([1.0, 1.0, 1.0, 0.5, 1.0, 0.1])
    assert value_joints(mid, lim, p) == pytest.approx(1.0)
    q = mid.copy()
    q[0] = math.radians(85.0)  # a quarter of J1's range from its upper limit
    assert value_joints(q, lim, p) == pytest.approx(math.sin(math.pi * 0.75))
    q[3] = math.radians(95.0)
    assert value_joints(q, lim, p) == pytest.approx(math.sin(math.pi * 0.75) *
                                                    math.sin(math.pi * 0.75) ** 0.5)
    at_limit = mid.copy()
    at_limit[4] = lim[4, 1]
    outside = mid.copy()
    outside[1] = lim[1, 0] - 0.01
    np.testing.assert_allclose(value_joints(np.stack([at_limit, outside]), lim, p), [0.0, 0.0],
                               atol=1e-15)
    assert value_joints(np.zeros((2, 3, 6)), lim, p).shape == (2, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        value_joints(np.zeros(5), lim, p)
    with pytest.raises(ValueError, match=r"\(6, 2\)"):
        value_joints(mid, lim.T, p)
    with pytest.raises(ValueError, match=r"\(6,\)"):
        value_joints(mid, lim, p[:5])


# --------------------------------------------------------------------------- evaluate


def _check_against_reference(cell: Cell, T_L: np.ndarray, rows: np.ndarray) -> int:
    theta = grid_angles(cell.n_angles)
    v = evaluate(cell, theta, flange_targets(cell.arm, T_L))
    assert v.f.shape == (cell.n_angles, T_L.shape[0])
    assert v.q.shape == (*v.f.shape, 6)
    checked = 0
    for j in range(T_L.shape[0]):
        for i in rows:
            ok, q, fj, ob, sg = reference(cell, float(theta[i]), T_L[j])
            assert bool(v.in_range[i, j]) == ok, (i, j)
            if not ok:
                assert v.f[i, j] == 0.0
                assert not v.valid[i, j]
                assert not v.q[i, j].any()
                continue
            checked += 1
            np.testing.assert_allclose(v.q[i, j], q, atol=1e-9)
            assert v.f_joints[i, j] == pytest.approx(fj, abs=1e-12)
            assert v.singularity[i, j] == pytest.approx(sg, abs=1e-12)
            assert v.obstacle[i, j] == pytest.approx(ob, abs=1e-3)  # cylinder tol 0.01 mm
            assert v.f[i, j] == pytest.approx(fj * ob * sg, abs=1e-3)
            assert bool(v.valid[i, j]) == (v.obstacle[i, j] > 0.0)
    return checked


def test_evaluate_matches_per_cell_reference() -> None:
    T_L = np.concatenate([eq12()[None], arc(5)])
    assert _check_against_reference(CELL, T_L, np.arange(0, 360, 3)) > 100


def test_evaluate_matches_reference_near_obstacles() -> None:
    """A cluttered cell: off-axis workpiece obstacles (the general path) and base obstacles
    near the arm, so that many cells are inside the band or in contact."""
    obstacles = (
        *CELL.source.obstacles,  # type: ignore[union-attr]
        config.Sphere(frame="base", center=(250.0, 0.0, 700.0), radius=60.0, name="lamp"),
        config.Box(frame="base", center=(150.0, -250.0, 400.0), size=(120.0, 80.0, 300.0)),
        config.Cylinder(frame="workpiece", center=(150.0, 0.0, 0.0), radius=30.0,
                        height=120.0, name="clamp"),
    )
    cell = _cell_with(obstacles=obstacles)
    assert not cell.scene.axial
    T_L = arc(4)
    theta = grid_angles(cell.n_angles)
    v = evaluate(cell, theta, flange_targets(cell.arm, T_L))
    inside = v.in_range & (v.obstacle < 1.0)
    assert inside.sum() > 20
    assert (v.in_range & (v.obstacle == 0.0)).sum() > 5
    assert _check_against_reference(cell, T_L, np.arange(1, 360, 4)) > 50
    # Contact cells are in range but not valid, with f = 0.
    contact = v.in_range & (v.obstacle == 0.0)
    assert np.all(v.f[contact] == 0.0)
    assert not v.valid[contact].any()


def test_value_joints_gives_the_maps_bits() -> None:
    """A plan's f_joints (eq. 10 at the commanded q) equals the map's to the last bit."""
    v = evaluate(CELL, grid_angles(CELL.n_angles), flange_targets(CELL.arm, arc(3)))
    fj = value_joints(v.q, CELL.arm.limits, CELL.exponents)
    assert np.array_equal(fj[v.in_range], v.f_joints[v.in_range])


def low_probe() -> np.ndarray:
    """Eq. 12 with pitch 88°: the probe body 40 mm over the table's rim (factor < 1)."""
    R = rot_y(math.radians(88.0)) @ rot_z(math.radians(90.0))
    return transform(R, [0.0, 0.0, 50.0]) @ translation(0.0, 0.0, -250.0)


def test_one_column_equals_the_same_column_of_a_bigger_map() -> None:
    T_L = np.concatenate([arc(11), low_probe()[None]])  # > 8 locations: the pruned path
    theta = grid_angles(CELL.n_angles)
    M = flange_targets(CELL.arm, T_L)
    whole = evaluate(CELL, theta, M)
    near = whole.in_range[:, 11] & (whole.obstacle[:, 11] < 1.0)
    assert near.any()
    assert np.all(whole.obstacle[:, 11][near] > 0.0)
    for j in (0, 3, 7, 10, 11):
        one = evaluate(CELL, theta, M[j:j + 1])
        for name in ("f", "f_joints", "obstacle", "singularity", "valid", "in_range"):
            np.testing.assert_array_equal(getattr(one, name)[:, 0], getattr(whole, name)[:, j])


def test_eq12_column_is_like_fig_6d() -> None:
    """f = 0 on part of the circle, low near the edges of each reachable arc, a maximum inside."""
    theta = grid_angles(CELL.n_angles)
    f = evaluate(CELL, theta, flange_targets(CELL.arm, eq12()[None])).f[:, 0]
    reach = f > 0.0
    assert 0.1 < reach.mean() < 0.9
    # Reachable arcs on the periodic circle.
    start = np.flatnonzero(reach & ~np.roll(reach, 1))
    assert start.size >= 1
    for s in start:
        idx = [s]
        while reach[(idx[-1] + 1) % reach.size]:
            idx.append((idx[-1] + 1) % reach.size)
        vals = f[idx]
        assert len(idx) >= 10
        peak = int(np.argmax(vals))
        assert 0 < peak < len(idx) - 1  # an interior maximum
        assert vals[0] < 0.25 * vals[peak]
        assert vals[-1] < 0.25 * vals[peak]
        assert np.all(np.diff(vals[:peak + 1]) >= -1e-3)  # rises to the peak, then falls
        assert np.all(np.diff(vals[peak:]) <= 1e-3)


def test_evaluate_bad_input() -> None:
    M = flange_targets(CELL.arm, eq12()[None])
    with pytest.raises(ValueError, match="1-D"):
        evaluate(CELL, np.zeros((2, 2)), M)
    with pytest.raises(ValueError, match=r"\(n, 4, 4\)"):
        evaluate(CELL, np.zeros(3), M[0])
    with pytest.raises(ValueError, match="finite"):
        evaluate(CELL, np.array([0.0, math.nan]), M)
    with pytest.raises(ValueError, match="one angle per"):
        evaluate_pairs(CELL, np.zeros(2), M)
    empty = evaluate(CELL, np.zeros(3), np.zeros((0, 4, 4)))
    assert empty.f.shape == (3, 0)


# --------------------------------------------------------------------------- the cache


def test_cache_columns_equal_evaluate_and_are_lazy() -> None:
    T_L = arc(12)
    cache = MapCache(CELL, T_L[:8])
    n = CELL.n_angles
    assert len(cache) == 8
    assert cache.cells_computed == 0
    a = cache.columns(2, 5)
    assert a.shape == (n, 3)
    assert cache.cells_computed == 3 * n
    b = cache.columns(0, 8)  # only 0, 1, 5, 6, 7 are new
    assert cache.cells_computed == 8 * n
    np.testing.assert_array_equal(b[:, 2:5], a)
    cache.column(3)
    cache.valid_columns(1, 6)
    cache.q_columns(0, 8)
    cache.q_at(10, 4)
    assert cache.cells_computed == 8 * n
    cache.extend(T_L[8:])
    cache.extend(T_L[11])  # a single (4, 4) location
    assert cache.n_locations == 13
    full = cache.grayscale()
    assert full.shape == (n, 13)
    assert cache.cells_computed == 13 * n
    ref = evaluate(CELL, grid_angles(n), flange_targets(CELL.arm, np.concatenate(
        [T_L, T_L[11:]])))
    np.testing.assert_array_equal(full, ref.f)
    np.testing.assert_array_equal(cache.binary(), ref.valid)
    np.testing.assert_allclose(cache.q_columns(0, 13), ref.q, atol=1e-5)  # float32
    np.testing.assert_allclose(cache.q_at(-1, 12), ref.q[-1, 12], atol=1e-5)
    np.testing.assert_array_equal(cache.location(3), T_L[3])
    cache.value_at(0.3, 2)
    assert cache.cells_computed == 13 * n  # continuous queries are not grid cells
    with pytest.raises(ValueError, match="read-only"):
        full[0, 0] = 1.0


def test_value_at_is_exact_and_periodic() -> None:
    cache = MapCache(CELL, arc(3))
    theta = grid_angles(CELL.n_angles)
    col = cache.column(1)
    i = int(np.argmax(col))
    v = cache.value_at(float(theta[i]), 1)
    assert v.valid
    assert v.f == pytest.approx(col[i], abs=1e-12)
    np.testing.assert_allclose(v.q, cache.q_at(i, 1), atol=1e-5)
    between = float(theta[i]) + 0.3 * (theta[1] - theta[0])
    for turns in (1, -3, 50):
        w = cache.value_at(between + 2 * math.pi * turns, 1)
        u = cache.value_at(between, 1)
        assert w.f == pytest.approx(u.f, abs=1e-9)
        assert w.valid == u.valid
        np.testing.assert_allclose(w.q, u.q, atol=1e-9)
    ok, _q, fj, ob, sg = reference(CELL, between, cache.location(1))
    u = cache.value_at(between, 1)
    assert ok
    assert u.f_joints == pytest.approx(fj)
    assert u.f == pytest.approx(fj * ob * sg, abs=1e-9)
    many = cache.values_at(theta[::30], np.full(12, 2))
    np.testing.assert_allclose(many.f, cache.column(2)[::30], atol=1e-12)
    with pytest.raises(ValueError, match="equal length"):
        cache.values_at(np.zeros(3), np.zeros(2, dtype=int))
    with pytest.raises(TypeError, match="integers"):
        cache.values_at(np.zeros(2), np.zeros(2))


def test_grid_is_periodic_in_rows() -> None:
    """The grid rows are θ mod 360°: evaluating θ + 360° gives the same column."""
    M = flange_targets(CELL.arm, arc(2))
    theta = grid_angles(CELL.n_angles)
    a = evaluate(CELL, theta, M)
    b = evaluate(CELL, theta + 2 * math.pi, M)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.f, b.f, atol=1e-9)


def test_release_bounds_memory_and_errors_clearly() -> None:
    T_L = arc(50)
    cache = MapCache(CELL, T_L[:10])
    first = cache.columns(0, 10)
    kept = first.copy()
    for k in range(40):  # a long session: one location a step, old ones released
        cache.extend(T_L[10 + k])
        cache.column(cache.n_locations - 1)
        cache.release_before(cache.n_locations - 10)
    assert cache.first_retained == 40
    assert cache.n_locations == 50
    assert cache._M.shape[0] <= 64
    np.testing.assert_array_equal(first, kept)  # views handed out earlier are unchanged
    with pytest.raises(ReleasedColumnError, match="released"):
        cache.column(39)
    with pytest.raises(ReleasedColumnError, match="released"):
        cache.columns(30, 45)
    with pytest.raises(ReleasedColumnError, match="released"):
        cache.value_at(0.0, 5)
    assert cache.grayscale().shape == (CELL.n_angles, 10)
    for _ in range(3000 // 64):
        cache.extend(np.repeat(T_L[-1:], 64, axis=0))
        cache.release_before(cache.n_locations - 10)
    assert cache._M.shape[0] <= 256
    cache.release_before(10**9)  # clipped to the path's length
    assert cache.first_retained == cache.n_locations


def test_cache_bad_input() -> None:
    cache = MapCache(CELL, arc(3))
    with pytest.raises(IndexError, match="outside"):
        cache.columns(2, 4)
    with pytest.raises(IndexError, match="outside"):
        cache.column(-1)
    with pytest.raises(TypeError, match="integer"):
        cache.column(1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(k, 4, 4\)"):
        cache.extend(np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        cache.extend(np.full((4, 4), math.nan))
    with pytest.raises(IndexError, match="outside"):
        cache.value_at(0.0, 3)
    no_q = MapCache(CELL, arc(3), store_q=False)
    with pytest.raises(ValueError, match="store_q"):
        no_q.q_columns(0, 1)
    i = int(np.argmax(no_q.column(0)))
    np.testing.assert_allclose(no_q.q_at(i, 0), cache.q_at(i, 0), atol=1e-5)


# --------------------------------------------------------------------------- cell


def test_cell_from_config_and_header() -> None:
    cfg = config.default_config().cell
    cell = Cell.from_config(cfg)
    assert cell.n_angles == 360
    assert cell.omega_max == pytest.approx(math.radians(cfg.omega_max))
    assert cell.alpha_max == pytest.approx(math.radians(cfg.alpha_max))
    assert cell.weights.k_a == cfg.weights.k_a
    assert cell.configuration.name == cfg.configuration
    assert [o.name for o in cell.obstacles] == [o.name for o in cfg.obstacles]
    assert cell.table_disc.radius == cfg.table.radius
    assert cell.header() == config.cell_header(cfg)
    assert cell.scene.axial  # the default W obstacles sit on the table axis
    half = _cell_with(map_resolution=0.5)
    assert half.n_angles == 720
    assert MapCache(half, arc(1)).column(0).shape == (720,)
    with pytest.raises(ValueError, match="divide"):
        Cell(cell.arm, cell.table, cell.configuration, 0.1, 1.0, 1.0, cell.exponents,
             cell.weights, resolution=math.radians(7.0))
    bare = Cell(cell.arm, cell.table, cell.configuration, 0.1, 1.0, 1.0, cell.exponents,
                cell.weights)
    with pytest.raises(ValueError, match="source"):
        bare.header()
    with pytest.raises(ValueError, match="exponents"):
        Cell(cell.arm, cell.table, cell.configuration, 0.1, 1.0, 1.0, np.ones(5), cell.weights)


def test_builtin_patterns_are_reachable_but_the_round_ones_need_the_table_to_turn() -> None:
    """Every built-in location is reachable at some table angle (obstacles included), and no
    single angle reaches the whole cylindrical or spherical path (paper, section 2)."""
    from scand.patterns import builtin_paths

    cell = default_cell()
    for name, poses in builtin_paths().items():
        valid = MapCache(cell, poses).binary()
        assert valid.any(axis=0).all(), f"{name}: a location no table angle reaches"
        whole_path_from_one_angle = valid.all(axis=1).any()
        if name in ("cylindrical", "spherical"):
            assert not whole_path_from_one_angle, name


def test_prefetch_and_adopt_hand_computed_columns_to_another_map() -> None:
    T_L = arc(40)
    n = CELL.n_angles
    loop_map = MapCache(CELL, T_L, store_q=False)
    assert loop_map.first_missing(0, 40) == 0
    assert loop_map.prefetch(5, 12) == 7
    assert loop_map.prefetch(5, 12) == 0  # nothing is computed twice
    assert loop_map.first_missing(0, 40) == 0
    assert loop_map.first_missing(5, 40) == 12
    assert loop_map.first_missing(5, 12) == 12  # all computed: the end
    with pytest.raises(ValueError, match="not all computed"):
        loop_map.computed_block(4, 12)
    block = loop_map.computed_block(5, 12)
    assert block.j0 == 5
    assert block.f.shape == (n, 7)
    assert block.q is None

    mirror = MapCache(CELL, T_L, store_q=False)
    mirror.prefetch(6, 7)  # one it has already: kept, not overwritten
    before = mirror.cells_computed
    assert mirror.adopt(block) == 6
    assert mirror.cells_computed == before  # adopted, not computed
    np.testing.assert_array_equal(mirror.columns(5, 12), loop_map.columns(5, 12))
    np.testing.assert_array_equal(mirror.valid_columns(5, 12), loop_map.valid_columns(5, 12))
    assert mirror.cells_computed == before  # reading them computes nothing
    ref = evaluate(CELL, grid_angles(n), flange_targets(CELL.arm, T_L[5:12]))
    np.testing.assert_array_equal(mirror.columns(5, 12), ref.f)

    # a map that keeps q cannot take columns without q (it computes them itself)
    with_q = MapCache(CELL, T_L)
    assert with_q.adopt(block) == 0
    # released columns are skipped, columns beyond the map's locations too
    short = MapCache(CELL, T_L[:9], store_q=False)
    short.release_before(7)
    assert short.adopt(block) == 2  # columns 7 and 8
    assert short.first_missing(7, 9) == 9


def test_value_at_remembers_its_answers_exactly() -> None:
    cache = MapCache(CELL, arc(4))
    first = cache.value_at(0.3, 2)
    again = cache.value_at(0.3, 2)
    assert again is first  # remembered
    with pytest.raises(ValueError, match="read-only"):
        again.q[0] = 1.0  # nobody can change a remembered answer
    fresh = MapCache(CELL, arc(4)).value_at(0.3, 2)
    assert (fresh.f, fresh.f_joints, fresh.valid) == (first.f, first.f_joints, first.valid)
    np.testing.assert_array_equal(fresh.q, first.q)
    for i in range(40):  # bounded: old answers are forgotten, new ones stay right
        cache.value_at(0.01 * i, 1)
    assert len(cache._memo) <= 16
    assert cache.value_at(0.3, 2).f == first.f
    cache.release_before(3)
    with pytest.raises(ReleasedColumnError):
        cache.value_at(0.3, 2)
