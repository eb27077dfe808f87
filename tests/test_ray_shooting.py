"""The ``ray_shooting`` planner (Algorithm 2, improved): the acceleration set of eq. 43, the
rays and their prices, pruning, options, and whole plans on hand-made maps (a wall to go
around, a gap that needs a reversal, a map that wraps around, a map with no free path)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from planutil import ROWS_DEG, angle_gap, check_plan, jump_map, wrap_map

from plugins.ray_shooting import (
    BRAKE,
    COAST,
    HOLD,
    REPLAY,
    CostToGo,
    RayShooting,
    acceleration_set,
    evaluate_rays,
    max_step_cost,
    ray_family,
    replay_rays,
    shoot_rays,
)
from scand.cell import default_cell
from scand.config import DEFAULT_PLANNERS
from scand.planning.gridmaps import GridMaps
from scand.planning.interface import StepContext, TableState
from scand.planning.runner import Plan, plan_path
from scand.planning.sampling import sample_columns

CELL = default_cell()
DEG = math.pi / 180.0


# --------------------------------------------------------------------------- hand-made maps


def clearance_map(forbidden: np.ndarray, band_deg: float) -> GridMaps:
    """f rises from 0 at the forbidden rows to 1 at ``band_deg`` from them, column by column."""
    f = np.ones(forbidden.shape)
    for j in range(forbidden.shape[1]):
        rows = np.flatnonzero(forbidden[:, j])
        if rows.size:
            d = angle_gap(ROWS_DEG[:, None], ROWS_DEG[rows][None, :]).min(axis=1)
            f[:, j] = np.clip(d / band_deg, 0.0, 1.0)
    return GridMaps(f)


def wall_map(n: int = 260) -> GridMaps:
    """A wall over −40° … 40° at steps 100 … 179, ahead of a table resting at 0°."""
    forbidden = np.zeros((360, n), dtype=bool)
    forbidden[np.ix_(np.abs(ROWS_DEG) <= 40.0, np.arange(100, 180))] = True
    return clearance_map(forbidden, 30.0)


def gap_map(n: int = 220) -> GridMaps:
    """Steps 60 … 159 are free only in the gap 10° … 50° (Fig. 10): a table turning clockwise
    at 10 deg/s from 0° must reverse to pass it."""
    forbidden = np.zeros((360, n), dtype=bool)
    gap = (ROWS_DEG >= 10.0) & (ROWS_DEG <= 50.0)
    forbidden[np.ix_(~gap, np.arange(60, 160))] = True
    return clearance_map(forbidden, 20.0)


# --------------------------------------------------------------------------- plan checks


def plan_of(maps: GridMaps, initial: TableState, **options: object) -> Plan:
    plan = plan_path(CELL, maps, RayShooting(CELL, options), initial)
    check_plan(CELL, plan, maps)
    return plan


# --------------------------------------------------------------------------- eq. 43


def test_acceleration_set_of_the_defaults() -> None:
    a = acceleration_set(0.5, 1.5, 20.0)
    expected = np.array([0.5 * 1.5**i for i in range(10)] + [20.0])
    assert len(a) == 23 >= 15
    np.testing.assert_allclose(a[12:], expected)
    np.testing.assert_array_equal(a, -a[::-1])  # symmetric
    assert a[11] == 0.0
    assert a[0] == -20.0
    assert a[-1] == 20.0
    assert np.all(np.diff(a) > 0.0)
    # The planner's set, in rad/s², ends exactly at ±α_max.
    planner = RayShooting(CELL, {})
    assert len(planner.accelerations) == 23
    assert planner.accelerations[-1] == CELL.alpha_max == -planner.accelerations[0]
    np.testing.assert_allclose(np.degrees(planner.accelerations), a, rtol=1e-12)


def test_acceleration_set_edges() -> None:
    np.testing.assert_array_equal(acceleration_set(2.0, 1.5, 2.0), [-2.0, 0.0, 2.0])
    # ρ²·a0 = α_max: taken once, as α_max.
    np.testing.assert_allclose(acceleration_set(1.0, 2.0, 4.0), [-4, -2, -1, 0, 1, 2, 4])
    with pytest.raises(ValueError, match="rho"):
        acceleration_set(1.0, 1.0, 4.0)


# --------------------------------------------------------------------------- options


@pytest.mark.parametrize(
    ("options", "name"),
    [
        ({"lookahead": 0}, "lookahead"),
        ({"lookahead": 2.5}, "lookahead"),
        ({"lookahead": True}, "lookahead"),
        ({"a0": 0.0}, "a0"),
        ({"a0": 25.0}, "a0"),  # above α_max = 20 deg/s²
        ({"a0": "big"}, "a0"),
        ({"rho": 1.0}, "rho"),
        ({"rho": math.nan}, "rho"),
        ({"c_obs": -1.0}, "c_obs"),
        ({"c_obs": math.inf}, "c_obs"),
        ({"lookahed": 70}, "lookahed"),
    ],
)
def test_bad_options_name_the_option_and_the_planner(options: dict, name: str) -> None:
    with pytest.raises(ValueError, match=rf"ray_shooting.*{name}"):
        RayShooting(CELL, options)


def test_default_options_and_class_attributes() -> None:
    planner = RayShooting(CELL, dict(DEFAULT_PLANNERS["ray_shooting"]))
    assert planner.options == RayShooting(CELL, {}).options == RayShooting(CELL, None).options
    assert (planner.options.lookahead, planner.options.a0, planner.options.rho,
            planner.options.c_obs) == (70, 0.5, 1.5, 1000.0)
    assert RayShooting.name == "ray_shooting"
    assert isinstance(RayShooting.description, str)
    assert "\n" not in RayShooting.description


# --------------------------------------------------------------------------- rays


def _check_rays(rays, state: TableState) -> None:
    dt = CELL.dt
    th, w, a = rays.theta, rays.omega, rays.alpha
    assert np.all(th[:, 0] == state.theta)
    assert np.all(w[:, 0] == state.omega)
    np.testing.assert_allclose(w[:, 1:], w[:, :-1] + a * dt, atol=1e-12)
    np.testing.assert_allclose(th[:, 1:], th[:, :-1] + w[:, :-1] * dt + 0.5 * a * dt * dt,
                               atol=1e-9)
    assert np.all(np.abs(w) <= CELL.omega_max * (1 + 1e-12))
    assert np.all(np.abs(a) <= CELL.alpha_max * (1 + 1e-9))


@pytest.mark.parametrize("omega_deg", [0.0, 12.0, -29.5, 30.0])
def test_rays_obey_the_dynamics_and_saturate(omega_deg: float) -> None:
    planner = RayShooting(CELL, {})
    state = TableState(0.3, omega_deg * DEG)
    accel, shape, segment = ray_family(planner.accelerations, 70)
    assert {HOLD, COAST, BRAKE} == set(shape.tolist())
    rays = shoot_rays(state, accel, shape, segment, 70, CELL.dt, CELL.omega_max, 0.5 * DEG)
    _check_rays(rays, state)
    # The HOLD ray at +α_max saturates at ω_max, then cruises with α = 0.
    i = int(np.flatnonzero((shape == HOLD) & (accel == CELL.alpha_max))[0])
    w, a = rays.omega[i], rays.alpha[i]
    top = int(np.argmax(w >= CELL.omega_max * (1 - 1e-12)))
    assert top > 0 or omega_deg == 30.0
    np.testing.assert_allclose(w[top:], CELL.omega_max)
    np.testing.assert_allclose(a[top:], 0.0, atol=1e-9)
    # A BRAKE ray ends at rest.
    j = int(np.flatnonzero((shape == BRAKE) & (segment == 3) & (accel == CELL.alpha_max))[0])
    assert rays.omega[j, -1] == 0.0
    # Replayed rays (with changes) obey the same rules.
    tail = np.full(70, 15.0 * DEG)
    changes = np.vstack([np.zeros(70), np.full(70, 20.0 * DEG), np.full(70, -40.0 * DEG)])
    replayed = replay_rays(state, tail, changes, CELL.dt, CELL.omega_max, CELL.alpha_max)
    assert set(replayed.shape.tolist()) == {REPLAY}
    _check_rays(replayed, state)


def _brute_force_costs(rays, maps: GridMaps, j0: int, c_obs: float, c_unreached: float,
                       terminal: np.ndarray) -> np.ndarray:
    """Eq. 42 summed along each ray plus the terminal cost of complete rays, no pruning (the
    definition)."""
    k_a, k_w = CELL.weights.k_a, CELL.weights.k_w
    L = rays.length
    f, ok = sample_columns(maps.columns(j0, j0 + L), maps.valid_columns(j0, j0 + L),
                           rays.theta[:, 1:])
    out = np.empty(rays.n)
    for r in range(rays.n):
        c = 0.0
        for m in range(L):
            if not ok[r, m]:
                c += c_obs + (L - m) * c_unreached
                break
            c += (k_a * math.degrees(rays.alpha[r, m]) ** 2
                  + k_w * math.degrees(rays.omega[r, m + 1]) ** 2 + 1.0 - f[r, m])
        else:
            c += terminal[r]
        out[r] = c
    return out


def test_a_late_hit_costs_less_than_an_early_one() -> None:
    state = TableState(0.0, 0.0)
    zero = np.array([0.0])
    rays = shoot_rays(state, zero, np.array([HOLD]), np.array([40]), 40, CELL.dt,
                      CELL.omega_max, 0.5 * DEG)
    c_max = max_step_cost(CELL.weights, CELL.omega_max, CELL.alpha_max)
    costs = {}
    for hit in (5, 30):  # the resting ray meets the forbidden area at step `hit`
        f = np.full((360, 41), 0.6)
        f[:, hit:] = np.where(np.abs(ROWS_DEG) <= 5.0, 0.0, 0.6)[:, None]
        maps = GridMaps(f)
        costs[hit] = evaluate_rays(rays, maps, 1, CELL.weights, 1000.0, c_max)
        assert costs[hit].reach[0] == hit - 1
        # The paper's rule (C_obs alone, c_unreached = 0) would prefer the early hit.
        costs[hit, "paper"] = evaluate_rays(rays, maps, 1, CELL.weights, 1000.0, 0.0)
    assert costs[30].cost[0] < costs[5].cost[0]
    assert costs[30, "paper"].cost[0] > costs[5, "paper"].cost[0]
    # Between two rays of the planner's own family in one map, the one that turns away from
    # a wall ahead (and so meets it later, or never) wins over the one that runs into it.
    planner = RayShooting(CELL, {})
    ctx = StepContext(CELL, wall_map(), 60, TableState(0.0, 0.0))
    shot = planner.shoot(ctx)
    assert shot is not None
    fam, priced = shot
    hold = np.flatnonzero(fam.shape == HOLD)
    straight = hold[fam.accel[hold] == 0.0][0]
    assert priced.reach[straight] < fam.length  # runs into the wall at step 100
    assert priced.cost[priced.best] < priced.cost[straight]
    assert priced.reach[priced.best] == fam.length


@pytest.mark.parametrize("k", [0, 55, 90, 150])
def test_pruning_never_changes_the_cheapest_ray(k: int) -> None:
    maps = wall_map()
    planner = RayShooting(CELL, {})
    state = TableState(-20.0 * DEG if k >= 90 else 0.0, -5.0 * DEG)
    ctx = StepContext(CELL, maps, k, state)
    shot = planner.shoot(ctx)
    assert shot is not None
    rays, priced = shot
    c_max = max_step_cost(CELL.weights, CELL.omega_max, CELL.alpha_max)
    terminal = planner.cost_to_go.at(maps, k + rays.length, rays.theta[:, -1])
    assert terminal is not None
    assert np.all(terminal >= 0.0)
    brute = _brute_force_costs(rays, maps, k + 1, 1000.0, c_max, terminal)
    kept = ~priced.pruned
    np.testing.assert_allclose(priced.cost[kept], brute[kept], rtol=1e-12, atol=1e-9)
    assert np.isinf(priced.cost[priced.pruned]).all()
    assert brute[priced.pruned].min(initial=np.inf) >= brute.min() - 1e-9
    assert brute[priced.best] == pytest.approx(brute.min(), abs=1e-9)
    assert priced.sampled <= rays.n * rays.length
    # The cheapest ray of the whole family is one of the priced ones.
    assert priced.best == int(np.argmin(np.where(kept, brute, np.inf)))


def test_cost_to_go_sees_beyond_the_lookahead() -> None:
    # f = 0.5 everywhere but a band at +90° (f = 1) from step 30 on.
    f = np.full((360, 50), 0.5)
    f[np.ix_(np.abs(ROWS_DEG - 90.0) <= 0.5, np.arange(30, 50))] = 1.0
    maps = GridMaps(f)
    ctg = CostToGo(300, 100, 2.0, CELL.omega_max * CELL.dt)  # the table moves ≤ 3° a step
    v = ctg.at(maps, 10, np.deg2rad([90.0, 0.0, -90.0]))
    assert v is not None
    # From 90°: steps 11 … 29 cost 0.5 each. From 0°: 90° at 3° a step reaches the band at
    # step 40, so steps 11 … 39 cost 0.5 each. From −90°: 180° away, never reached.
    np.testing.assert_allclose(v, [19 * 0.5, 29 * 0.5, 39 * 0.5])
    assert ctg.at(maps, 49, np.zeros(1)) is None  # nothing beyond the last location


# --------------------------------------------------------------------------- whole plans


def test_goes_around_a_wall_early_and_never_touches_it() -> None:
    maps = wall_map()
    plan = plan_of(maps, TableState(0.0, 0.0))
    f = plan.array("f")
    assert f.min() > 0.5  # far from the forbidden area all along
    assert plan.fallbacks == 0
    assert plan.cost.delayed_steps == 0
    theta_at_wall = math.degrees(plan.steps[100].theta)
    assert abs(theta_at_wall) > 55.0  # already clear when the wall starts
    assert abs(math.degrees(plan.steps[80].theta)) > 20.0  # left before it came


def test_reverses_through_a_gap_without_delay() -> None:
    maps = gap_map()
    plan = plan_of(maps, TableState(0.0, -10.0 * DEG))
    omega = plan.array("omega")
    theta = np.degrees(plan.array("theta"))
    assert omega[0] < 0.0
    assert omega.max() > 5.0 * DEG
    assert plan.cost.delayed_steps == 0
    assert plan.fallbacks == 0
    assert np.all((theta[60:160] > 10.0) & (theta[60:160] < 50.0))
    assert plan.array("f").min() > 0.3


def test_wraps_around_continuously() -> None:
    maps = wrap_map()
    plan = plan_of(maps, TableState(150.0 * DEG, 0.0))
    theta = np.degrees(plan.array("theta"))
    assert theta[-1] > 300.0  # unwrapped: 150° + 0.8°·259 ≈ 357°, not −3°
    assert np.abs(np.diff(theta)).max() <= math.degrees(CELL.omega_max * CELL.dt) + 1e-9
    assert plan.cost.delayed_steps == 0
    assert plan.fallbacks == 0
    assert plan.array("f").min() > 0.9


def test_no_free_path_delays_through_the_fallback() -> None:
    maps = jump_map()
    plan = plan_of(maps, TableState(0.0, 0.0))
    delayed = np.flatnonzero(plan.array("delay") > 0.0)
    np.testing.assert_array_equal(delayed, [40, 80])  # each jump is one delayed move
    assert plan.unreachable == []
    assert plan.fallbacks == 0  # the planner itself answered with Algorithm 1


def test_growing_path_and_last_known_location() -> None:
    maps = GridMaps(np.ones((360, 30)))
    planner = RayShooting(CELL, {})
    planner.reset(TableState(0.0, 0.0))
    # Nothing known beyond step k: Algorithm 1 brakes toward rest.
    res = planner.step(StepContext(CELL, maps, 29, TableState(0.0, 1.0 * DEG),
                                   path_complete=False))
    assert res.alpha == pytest.approx(-10.0 * DEG)
    assert planner.last is None
    # A short lookahead is enough to answer.
    res = planner.step(StepContext(CELL, maps, 25, TableState(0.0, 0.0), path_complete=False))
    assert not res.delayed
    assert planner.last is not None
    assert planner.last[0].length == 4


def test_cost_close_to_dijkstra_and_no_extra_delay() -> None:
    dijkstra = pytest.importorskip("plugins.dijkstra")
    maps = gap_map(180)
    initial = TableState(0.0, -10.0 * DEG)
    ours = plan_of(maps, initial)
    # The lattice optimum (unpolished): on this small hand-made map the polished reference is
    # 15 % lower still; the 10 % rule on the built-in patterns is in test_dijkstra.py.
    ref = plan_path(CELL, maps, dijkstra.Dijkstra(CELL, {"polish": False}), initial)
    assert ours.cost.total <= 1.10 * ref.cost.total
    assert ours.cost.delayed_steps <= ref.cost.delayed_steps == 0
