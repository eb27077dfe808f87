"""The ``dijkstra`` planner: the exact optimum of its lattice (against brute force), plans that
obey eqs. 34–35 and the limits, delays where nothing else reaches the map, the plugin's modes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from planutil import band_map

from plugins.dijkstra import (
    ANGLE_MARGIN,
    DEFAULT_N_OMEGA,
    Dijkstra,
    Lattice,
    Trajectory,
    _lattice_map,
    benchmark_maps,
    solve,
)
from scand.cell import Cell, default_cell
from scand.cost import Weights, path_cost
from scand.motion import delay_for, feasible_duration
from scand.planning.fallback import MIN_DELAY_S, rotate_out_of_range
from scand.planning.gridmaps import GridMaps
from scand.planning.interface import StepContext, StepResult, TableState
from scand.planning.runner import Plan, plan_path
from scand.planning.sampling import sample_columns

CELL = default_cell()
DEG = math.pi / 180.0
N_FAST = 41  # speed levels of the quick tests (the plugin's minimum)
TOL = 1e-9


# --------------------------------------------------------------------------- helpers


def map_f(maps: GridMaps, theta: np.ndarray) -> np.ndarray:
    """f along a trajectory (0 where unreachable), as the runner and path_cost read it."""
    f, _ = sample_columns(maps.f, maps.valid, theta)
    return f


def cost_of(cell: Cell, maps: GridMaps, theta, omega, alpha, delay) -> float:
    """cost.path_cost of a trajectory (radians in), f read from the map."""
    theta = np.asarray(theta, dtype=float)
    return path_cost(np.rad2deg(theta), np.rad2deg(omega), np.rad2deg(alpha), map_f(maps, theta),
                     delay, cell.weights).total


def check_dynamics(cell: Cell, traj: Trajectory | Plan) -> None:
    """Eqs. 34–35 exactly on every undelayed step, the limits everywhere, and every delayed
    step a feasible move to rest in Δt + d with α = 0."""
    if isinstance(traj, Plan):
        th, om, al, d = (traj.array(n) for n in ("theta", "omega", "alpha", "delay"))
    else:
        th, om, al, d = traj.theta, traj.omega, traj.alpha, traj.delay
    dt = cell.dt
    assert np.all(np.abs(al) <= cell.alpha_max * (1.0 + TOL))
    assert np.all(np.abs(om) <= cell.omega_max * (1.0 + TOL))
    for k in range(len(th) - 1):
        if d[k + 1] > 0.0:
            assert al[k] == 0.0
            assert feasible_duration(th[k], om[k], th[k + 1], om[k + 1], cell.omega_max,
                                     cell.alpha_max, dt + d[k + 1])
        else:
            assert th[k + 1] == pytest.approx(th[k] + om[k] * dt + 0.5 * al[k] * dt * dt,
                                              abs=TOL)
            assert om[k + 1] == pytest.approx(om[k] + al[k] * dt, abs=TOL)


def assert_reachable(maps: GridMaps, theta: np.ndarray) -> None:
    """Every step of the trajectory reaches its location."""
    for k, th in enumerate(theta):
        assert maps.value_at(float(th), k).valid, f"step {k} at {math.degrees(th):.3f} deg"


class _RotateOOR:
    """The paper's rotate-when-out-of-range as a planner (the project's fallback)."""

    name = "rotate_oor"
    description = "reference"

    def reset(self, state: TableState) -> None:
        """Nothing to remember."""

    def step(self, ctx: StepContext) -> StepResult:
        """Algorithm 1."""
        return rotate_out_of_range(ctx)


class _ZeroAccel:
    """Never accelerates; the runner's fallback steps in where that leaves the map."""

    name = "zero"
    description = "reference"

    def reset(self, state: TableState) -> None:
        """Nothing to remember."""

    def step(self, ctx: StepContext) -> StepResult:
        """α = 0."""
        return StepResult(0.0)


def check_against_references(cell: Cell, maps: GridMaps, initial: TableState,
                             traj: Trajectory) -> None:
    """The plan's cost is its path_cost, ≤ that of constant zero acceleration and ≤ that of
    rotate-when-out-of-range (both run as valid plans by the runner)."""
    mine = cost_of(cell, maps, traj.theta, traj.omega, traj.alpha, traj.delay)
    assert mine == pytest.approx(traj.cost, abs=1e-9)
    for reference in (_ZeroAccel(), _RotateOOR()):
        assert mine <= plan_path(cell, maps, reference, initial).cost.total + 1e-9


# --------------------------------------------------------------------------- the lattice


@pytest.mark.parametrize(("n_omega", "m", "a"), [(41, 1, 4800), (61, 2, 7200), (101, 3, 12000)])
def test_lattice_of_the_default_cell(n_omega: int, m: int, a: int) -> None:
    lat = Lattice.build(CELL, n_omega)
    assert (lat.W, lat.M, lat.A, lat.n_cols) == ((n_omega - 1) // 2, m, a, a // 2)
    assert lat.delta * lat.A == pytest.approx(2.0 * math.pi, rel=1e-15)
    assert lat.d_omega * lat.dt == pytest.approx(2.0 * lat.delta, rel=1e-15)
    assert lat.W * lat.d_omega <= CELL.omega_max * (1.0 + 1e-12)
    assert lat.M * lat.d_alpha <= CELL.alpha_max * (1.0 + 1e-12)
    assert (lat.M + 1) * lat.d_alpha > CELL.alpha_max
    assert Lattice.build(CELL, n_omega, m_max=1).M == 1


def test_lattice_rejects_too_few_speed_levels() -> None:
    with pytest.raises(ValueError, match="n_omega ≥ 31"):
        Lattice.build(CELL, 21)
    with pytest.raises(ValueError, match="odd"):
        Lattice.build(CELL, 40)


def test_off_lattice_initial_state_anchors_the_lattice() -> None:
    """The first edge takes α = (w₁Δω − ω0)/Δt; afterwards every state is θ_c + N·δ with
    θ_c = θ0 + ω0·Δt/2 and ω = w·Δω."""
    maps = GridMaps(np.full((360, 12), 0.7) + 0.2 * np.cos(np.deg2rad(
        np.arange(360) - 180.0 - 40.0))[:, None])
    initial = TableState(0.3, 7.3 * DEG)
    traj = solve(CELL, maps, initial, 0, 12, N_FAST)
    lat = traj.lattice
    theta_c = initial.theta + 0.5 * initial.omega * CELL.dt
    n = (traj.theta[1:] - theta_c) / lat.delta
    w = traj.omega[1:] / lat.d_omega
    np.testing.assert_allclose(n, np.rint(n), atol=1e-6)
    np.testing.assert_allclose(w, np.rint(w), atol=1e-9)
    assert np.all((np.rint(n) + np.rint(w)) % 2 == 0)  # the parity class of N + w
    assert traj.alpha[0] == pytest.approx((traj.omega[1] - initial.omega) / CELL.dt, abs=1e-12)
    assert abs(traj.alpha[0]) <= CELL.alpha_max
    assert traj.theta[1] > initial.theta  # it turns toward the better angles at +40°
    check_dynamics(CELL, traj)


@pytest.mark.parametrize("theta_c", [0.0, 0.123456])
def test_lattice_angles_read_the_map_like_sample_columns(theta_c: float) -> None:
    """f and reachability at the lattice angles are sample_columns', except that an angle on
    a row counts as reachable only if both intervals beside it are (round-off safety)."""
    rng = np.random.default_rng(3)
    f = rng.uniform(0.05, 1.0, (360, 5))
    f[rng.random(f.shape) < 0.2] = 0.0
    maps = GridMaps(f)
    lat = Lattice.build(CELL, N_FAST)
    lm = _lattice_map(maps, 0, 5, theta_c, lat)
    angles = theta_c + lat.delta * np.arange(lat.A)
    want_f, want_ok = sample_columns(maps.f, maps.valid, np.repeat(angles[:, None], 5, axis=1))
    both = np.ones_like(want_ok)
    for e in (-ANGLE_MARGIN, ANGLE_MARGIN):
        both &= sample_columns(maps.f, maps.valid, np.repeat(angles[:, None] + e, 5, axis=1))[1]
    np.testing.assert_array_equal(lm.ok, (want_ok & both).T)
    np.testing.assert_allclose(lm.f, np.where(want_ok & both, want_f, 0.0).T, atol=1e-12)
    if theta_c == 0.0:  # every 20th lattice angle is a row: some sit on a free set's end
        assert (want_ok & ~both).any()


# --------------------------------------------------------------------------- brute force


def tiny_cell(alpha_max_deg: float) -> Cell:
    """A coarse cell: Δt 0.5 s, ω_max 90 deg/s; n_omega 5 gives Δω 45 deg/s, δ 11.25° (A 32)."""
    return dataclasses.replace(CELL, dt=0.5, omega_max=90.0 * DEG, alpha_max=alpha_max_deg * DEG,
                               weights=Weights(0.001, 0.0001, 10.0))


def _node(maps: GridMaps, theta: float, j: int) -> tuple[bool, float]:
    """The lattice graph's node rule: reachable at θ ± ANGLE_MARGIN, f read at θ."""
    f, v = maps.columns(j, j + 1), maps.valid_columns(j, j + 1)
    ok = all(bool(sample_columns(f, v, np.array([[theta + e]]))[1][0, 0])
             for e in (-ANGLE_MARGIN, ANGLE_MARGIN))
    return ok, float(sample_columns(f, v, np.array([[theta]]))[0][0, 0])


def _nearest_even(b: float, step: int, reachable_even: set[int], a: int) -> int:
    """The first even lattice index from the braking point ``b`` in direction ``step``."""
    n = math.ceil(b - 1e-9) if step > 0 else math.floor(b + 1e-9)
    while not (n % 2 == 0 and n % a in reachable_even):
        n += step
    return n


def brute_force(cell: Cell, maps: GridMaps, initial: TableState, n_omega: int
                ) -> tuple[float, int]:
    """Enumerate every acceleration sequence of the lattice graph (normal edges, and the delay
    edges of layers no normal edge reaches), integrating eqs. 34–35 in continuous variables.
    Returns the least path_cost and the number of complete paths."""
    lat = Lattice.build(cell, n_omega)
    dt, n = cell.dt, len(maps)
    theta_c = initial.theta + 0.5 * initial.omega * dt
    f0, ok0 = sample_columns(maps.columns(0, 1), maps.valid_columns(0, 1),
                             np.array([initial.theta]))
    f0 = float(f0[0]) if ok0[0] else 0.0
    # a partial path: (theta, omega, alpha, delay, f, w)
    paths: list[tuple[list, list, list, list, list, int | None]] = [
        ([initial.theta], [initial.omega], [], [0.0], [f0], None)]
    for j in range(1, n):
        reachable = [_node(maps, theta_c + k * lat.delta, j)[0] for k in range(lat.A)]
        blocked = not any(reachable)
        grown = []
        for th, om, al, de, fs, w in paths:
            nxt = range(-lat.W, lat.W + 1) if w is None else range(
                max(-lat.W, w - lat.M), min(lat.W, w + lat.M) + 1)
            for w2 in nxt:
                a = (w2 * lat.d_omega - om[-1]) / dt if w is None else (w2 - w) * lat.d_alpha
                if abs(a) > cell.alpha_max * (1.0 + 1e-12):
                    continue
                th2, om2 = th[-1] + om[-1] * dt + 0.5 * a * dt * dt, om[-1] + a * dt
                ok, f = (True, 0.0) if blocked else _node(maps, th2, j)
                if ok:
                    grown.append(([*th, th2], [*om, om2], [*al, a], [*de, 0.0], [*fs, f], w2))
        if not grown:  # a delay layer: to rest at the nearest reachable even lattice angles
            even = {k for k in range(0, lat.A, 2) if reachable[k]}
            assert even, "the test maps keep an even rest target"
            for th, om, al, de, fs, _ in paths:
                b = (th[-1] - theta_c + om[-1] * abs(om[-1]) / (2.0 * cell.alpha_max)) / lat.delta
                for n_to in {_nearest_even(b, 1, even, lat.A), _nearest_even(b, -1, even, lat.A)}:
                    th2 = theta_c + n_to * lat.delta
                    d = max(float(delay_for(th[-1], om[-1], th2, 0.0, dt, cell.omega_max,
                                            cell.alpha_max)), MIN_DELAY_S)
                    grown.append(([*th, th2], [*om, 0.0], [*al, 0.0], [*de, d],
                                  [*fs, _node(maps, th2, j)[1]], 0))
        paths = grown
    costs = [path_cost(np.rad2deg(th), np.rad2deg(om), np.rad2deg([*al, 0.0]), fs, de,
                       cell.weights).total for th, om, al, de, fs, _ in paths]
    return min(costs), len(paths)


@pytest.mark.parametrize("seed", range(16))
def test_optimum_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_angles, n_steps = int(rng.integers(24, 37)), int(rng.integers(4, 7))
    cell = tiny_cell(float(rng.choice([90.0, 180.0])))  # M = 1 or 2
    f = rng.uniform(0.1, 1.0, (n_angles, n_steps))
    f[rng.random(f.shape) < 0.08] = 0.0
    if seed % 3 == 0:  # a column reachable only in a narrow far window: delays
        c = int(rng.integers(1, n_steps))
        r = int(rng.integers(n_angles - 3))
        f[:, c] = 0.0
        f[r:r + 3, c] = 0.6
    maps = GridMaps(f)
    initial = TableState(float(rng.uniform(-3.0, 3.0)), float(rng.uniform(-80.0, 80.0)) * DEG)
    n_omega = int(rng.choice([5, 7]))
    best, n_paths = brute_force(cell, maps, initial, n_omega)
    traj = solve(cell, maps, initial, 0, n_steps, n_omega)
    assert n_paths >= 1
    assert traj.cost == pytest.approx(best, abs=1e-9)
    assert cost_of(cell, maps, traj.theta, traj.omega, traj.alpha, traj.delay) == pytest.approx(
        best, abs=1e-9)
    check_dynamics(cell, traj)


def test_brute_force_cases_include_delays_and_many_paths() -> None:
    """The enumeration above is not vacuous: some seeds delay, some have thousands of paths."""
    delayed, most = 0, 0
    for seed in (0, 3, 6, 9, 10):
        rng = np.random.default_rng(seed)
        n_angles, n_steps = int(rng.integers(24, 37)), int(rng.integers(4, 7))
        cell = tiny_cell(float(rng.choice([90.0, 180.0])))
        f = rng.uniform(0.1, 1.0, (n_angles, n_steps))
        f[rng.random(f.shape) < 0.08] = 0.0
        if seed % 3 == 0:
            c = int(rng.integers(1, n_steps))
            r = int(rng.integers(n_angles - 3))
            f[:, c] = 0.0
            f[r:r + 3, c] = 0.6
        initial = TableState(float(rng.uniform(-3.0, 3.0)), float(rng.uniform(-80.0, 80.0)) * DEG)
        n_omega = int(rng.choice([5, 7]))
        traj = solve(cell, GridMaps(f), initial, 0, n_steps, n_omega)
        delayed += int(np.count_nonzero(traj.delay) > 0)
        most = max(most, brute_force(cell, GridMaps(f), initial, n_omega)[1])
    assert delayed >= 1
    assert most >= 100


# --------------------------------------------------------------------------- hand-made maps


def test_goes_around_a_wall_early() -> None:
    """A wall ±35° wide across steps 25–40 in front of the start: the plan leaves 0° before it
    and never enters f = 0."""
    n = 60
    angles = np.deg2rad(-180.0 + np.arange(360.0))
    f = np.repeat((0.55 + 0.35 * np.cos(angles))[:, None], n, axis=1)
    f[np.abs(angles) < 35.0 * DEG, 25:41] = 0.0
    maps = GridMaps(f)
    initial = TableState(0.0, 0.0)
    traj = solve(CELL, maps, initial, 0, n, N_FAST)
    assert_reachable(maps, traj.theta)
    assert np.all(np.abs(traj.theta[25:41]) >= 35.0 * DEG)
    assert abs(traj.theta[15]) > 5.0 * DEG  # it is already on its way well before the wall
    assert not traj.delay.any()
    check_dynamics(CELL, traj)
    check_against_references(CELL, maps, initial, traj)


def test_follows_a_corridor_that_reverses() -> None:
    """Like the paper's Fig. 10: the free corridor first goes one way, then back."""
    n = 80
    centre = 40.0 * np.sin(np.pi * np.arange(n) / n)
    maps = GridMaps(band_map(centre, 15.0))
    initial = TableState(0.0, 0.0)
    traj = solve(CELL, maps, initial, 0, n, N_FAST)
    assert_reachable(maps, traj.theta)
    assert traj.omega.max() > 5.0 * DEG
    assert traj.omega.min() < -5.0 * DEG
    assert np.argmax(traj.omega) < np.argmin(traj.omega)
    assert math.degrees(traj.theta.max()) > 25.0
    assert not traj.delay.any()
    check_dynamics(CELL, traj)
    check_against_references(CELL, maps, initial, traj)


def test_crosses_the_seam_continuously() -> None:
    """A corridor drifting from 150° through ±180° to −110°: θ stays unwrapped."""
    n = 42
    centre = 150.0 + 2.4 * np.arange(n)
    maps = GridMaps(band_map(centre, 15.0))
    initial = TableState(150.0 * DEG, 24.0 * DEG)
    traj = solve(CELL, maps, initial, 0, n, N_FAST)
    assert_reachable(maps, traj.theta)
    assert np.all(np.abs(np.diff(traj.theta)) < 5.0 * DEG)
    assert traj.theta[-1] > math.pi
    assert math.degrees(traj.theta[-1]) == pytest.approx(centre[-1], abs=10.0)
    check_dynamics(CELL, traj)
    check_against_references(CELL, maps, initial, traj)


def _jump_map() -> GridMaps:
    """Free near 0° for steps 0–14, then only near 180°: no motion within Δt gets there."""
    centre = np.where(np.arange(30) < 15, 0.0, 180.0)
    return GridMaps(band_map(centre, 15.0))


def test_delays_where_nothing_else_reaches_the_map() -> None:
    maps = _jump_map()
    initial = TableState(0.0, 0.0)
    traj = solve(CELL, maps, initial, 0, len(maps), N_FAST)
    assert np.flatnonzero(traj.delay).tolist() == [15]
    k = 14
    assert traj.alpha[k] == 0.0
    assert traj.omega[k + 1] == 0.0
    assert maps.value_at(float(traj.theta[k + 1]), k + 1).valid
    want = delay_for(traj.theta[k], traj.omega[k], traj.theta[k + 1], 0.0, CELL.dt,
                     CELL.omega_max, CELL.alpha_max)
    assert want > 1.0  # half a turn
    assert traj.delay[k + 1] == pytest.approx(max(want, MIN_DELAY_S), rel=1e-12)
    assert abs(math.degrees(traj.theta[k + 1])) == pytest.approx(180.0, abs=15.0)
    assert_reachable(maps, traj.theta)
    check_dynamics(CELL, traj)
    check_against_references(CELL, maps, initial, traj)


def test_unreachable_step_is_carried_through() -> None:
    """A column no angle reaches: the step is unreachable (f 0), the plan goes on."""
    f = band_map(np.zeros(20), 25.0)
    f[:, 8] = 0.0
    maps = GridMaps(f)
    traj = solve(CELL, maps, TableState(0.0, 0.0), 0, 20, N_FAST)
    assert traj.f[8] == 0.0
    assert not traj.delay.any()
    assert all(maps.value_at(float(traj.theta[k]), k).valid for k in range(20) if k != 8)
    check_dynamics(CELL, traj)
    assert cost_of(CELL, maps, traj.theta, traj.omega, traj.alpha, traj.delay) == pytest.approx(
        traj.cost, abs=1e-9)


def test_benchmark_size_plan_is_valid_and_beats_the_references() -> None:
    """200 steps × 360 angles × 61 speeds (the benchmark of docs/dijkstra.md)."""
    maps = benchmark_maps()
    initial = TableState(0.0, 0.0)
    traj = solve(CELL, maps, initial, 0, len(maps), DEFAULT_N_OMEGA)
    assert (traj.lattice.n_omega, traj.lattice.M) == (61, 2)
    assert_reachable(maps, traj.theta)
    check_dynamics(CELL, traj)
    check_against_references(CELL, maps, initial, traj)


# --------------------------------------------------------------------------- the plugin


def test_plugin_through_the_runner_matches_solve() -> None:
    maps = _jump_map()
    plan = plan_path(CELL, maps, Dijkstra(CELL, {"n_omega": N_FAST, "polish": False}))
    traj = solve(CELL, maps, TableState(0.0, 0.0), 0, len(maps), N_FAST)
    assert plan.fallbacks == 0
    np.testing.assert_array_equal(plan.array("theta"), traj.theta)
    np.testing.assert_array_equal(plan.array("delay"), traj.delay)
    assert plan.cost.total == pytest.approx(traj.cost, abs=1e-9)
    assert plan.cost.delayed_steps == 1
    check_dynamics(CELL, plan)


def test_receding_horizon_covering_the_path_equals_whole_path() -> None:
    n = 40
    maps = GridMaps(band_map(40.0 * np.sin(np.pi * np.arange(n) / n), 15.0))
    lattice_only = {"n_omega": N_FAST, "polish": False}
    whole = plan_path(CELL, maps, Dijkstra(CELL, lattice_only))
    receding = plan_path(CELL, maps, Dijkstra(CELL, {**lattice_only, "horizon": n}))
    assert whole.fallbacks == receding.fallbacks == 0
    assert receding.cost.total == pytest.approx(whole.cost.total, rel=1e-9, abs=1e-9)
    check_dynamics(CELL, receding)


def test_short_receding_horizon_gives_a_valid_plan() -> None:
    maps = _jump_map()
    plan = plan_path(CELL, maps, Dijkstra(CELL, {"n_omega": N_FAST, "horizon": 8}))
    assert plan.fallbacks == 0
    assert plan.cost.delayed_steps == 1
    assert all(s.reachable for s in plan.steps)
    check_dynamics(CELL, plan)
    assert_reachable(maps, plan.array("theta"))


def test_replans_when_the_path_grows_or_the_state_leaves_the_plan() -> None:
    f = band_map(30.0 * np.sin(np.pi * np.arange(40) / 40), 20.0)
    full, prefix = GridMaps(f), GridMaps(f[:, :20])
    planner = Dijkstra(CELL, {"n_omega": N_FAST, "polish": False})
    start = TableState(0.0, 0.0)
    planner.reset(start)
    first = planner.step(StepContext(CELL, prefix, 0, start, path_complete=False))
    short = solve(CELL, prefix, start, 0, 20, N_FAST)
    assert first == short.result(0)
    s1 = TableState(float(short.theta[1]), float(short.omega[1]))
    grown = planner.step(StepContext(CELL, full, 1, s1))
    assert grown == solve(CELL, full, s1, 1, 40, N_FAST).result(1)
    off = TableState(s1.theta + 0.01, s1.omega)  # e.g. after a fallback step
    assert planner.step(StepContext(CELL, full, 1, off)) == solve(
        CELL, full, off, 1, 40, N_FAST).result(1)
    # Nothing known beyond the last location: keep the speed.
    assert planner.step(StepContext(CELL, prefix, 19, s1, path_complete=False)) == StepResult(0.0)


@pytest.mark.parametrize(("options", "match"), [
    ({"n_omega": 39}, "≥ 41"),
    ({"n_omega": 60}, "odd"),
    ({"n_omega": 61.0}, "integer"),
    ({"n_omega": True}, "integer"),
    ({"horizon": -1}, "≥ 0"),
    ({"lookahead": 3}, "unknown option"),
    ({"polish": "yes"}, "true or false"),
])
def test_plugin_rejects_bad_options(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Dijkstra(CELL, options)


def test_plugin_metadata() -> None:
    assert Dijkstra.name == "dijkstra"
    assert isinstance(Dijkstra.description, str)
    assert Dijkstra.description
    planner = Dijkstra(CELL, {})
    assert (planner.n_omega, planner.horizon) == (DEFAULT_N_OMEGA, 0)


# --------------------------------------------------------------------------- polishing


def test_polish_never_costs_more_and_keeps_every_constraint() -> None:
    from plugins.dijkstra import benchmark_maps, polished

    cell = default_cell()
    maps = benchmark_maps(n_steps=80)
    raw = solve(cell, maps, TableState(0.0, 0.0), 0, len(maps))
    pol = polished(cell, maps, raw)
    assert pol.cost <= raw.cost + 1e-9
    dt = cell.dt
    th, om, al = pol.theta, pol.omega, pol.alpha
    plain = pol.delay[1:] == 0.0
    np.testing.assert_allclose(om[1:][plain], (om[:-1] + al[:-1] * dt)[plain], atol=1e-9)
    np.testing.assert_allclose(th[1:][plain],
                               (th[:-1] + om[:-1] * dt + 0.5 * al[:-1] * dt * dt)[plain],
                               atol=1e-9)
    assert np.all(np.abs(al) <= cell.alpha_max * (1 + 1e-9))
    assert np.all(np.abs(om) <= cell.omega_max * (1 + 1e-9))
    for k in range(len(maps)):
        if raw.f[k] > 0.0:
            assert maps.value_at(float(th[k]), k).valid
    c = path_cost(np.rad2deg(th), np.rad2deg(om), np.rad2deg(al), pol.f, pol.delay,
                  cell.weights)
    assert c.total == pytest.approx(pol.cost)


def test_dijkstra_costs_at_most_every_other_planner_on_the_builtin_patterns() -> None:
    """The acceptance rule of the planner benchmark, checked on every built-in pattern."""
    from scand.maps import MapCache
    from scand.patterns import builtin_paths
    from scand.planning.registry import create
    from scand.planning.runner import plan_path

    cell = default_cell()
    for name, poses in builtin_paths().items():
        maps = MapCache(cell, poses)
        costs = {p: plan_path(cell, maps, create(p, cell)).cost.total
                 for p in ("dijkstra", "ray_shooting", "local_maxima", "rotate_oor")}
        best_other = min(v for p, v in costs.items() if p != "dijkstra")
        assert costs["dijkstra"] <= best_other + 1e-9, (name, costs)
        # ray_shooting stays within 10 % of the reference.
        assert costs["ray_shooting"] <= 1.10 * costs["dijkstra"], (name, costs)
