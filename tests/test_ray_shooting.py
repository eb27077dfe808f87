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
    CTG_HORIZON,
    CTG_REFRESH,
    HOLD,
    REPLAY,
    CostToGo,
    RayShooting,
    _map_in_range,
    acceleration_set,
    benchmark_map,
    evaluate_rays,
    max_step_cost,
    ray_family,
    replay_rays,
    shoot_rays,
)
from scand.cell import default_cell
from scand.config import DEFAULT_PLANNERS
from scand.planning.check import resulting_state, step_error
from scand.planning.fallback import next_state, rotate_out_of_range
from scand.planning.gridmaps import GridMaps
from scand.planning.interface import MapValue, StepContext, TableState
from scand.planning.runner import Plan, plan_path
from scand.planning.sampling import (
    PackedColumns,
    fractional_row,
    row_coordinate,
    sample_columns,
    split_rows,
)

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


# --------------------------------------------------------------------------- fast paths
#
# The planner reads the map through packed columns, shoots its rays from precomputed parts
# and builds its cost-to-go ahead, a few columns a step. Each is checked here against a plain
# reference — the formulas as they were written before, kept below — to the last bit, so that
# the planner's answers stay what they were.


def reference_fractional_row(theta: np.ndarray, n_angles: int) -> np.ndarray:
    """The row coordinate as first written (``np.mod``, ``np.round``, two ``np.where``)."""
    x = np.mod((np.asarray(theta, dtype=float) + math.pi) * (n_angles / (2.0 * math.pi)),
               n_angles)
    snapped = np.round(x)
    x = np.where(np.abs(x - snapped) < 1e-9, snapped, x)
    return np.where(x >= n_angles, x - n_angles, x)


def reference_sample(f: np.ndarray, valid: np.ndarray, theta: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``sample_columns`` as first written (two-dimensional fancy indexing)."""
    n_angles, m = f.shape
    c = np.broadcast_to(np.arange(m), theta.shape)
    x = reference_fractional_row(theta, n_angles)
    i0 = np.floor(x).astype(np.intp)
    w = x - i0
    i0 %= n_angles
    i1 = (i0 + 1) % n_angles
    ok = valid[i0, c] & (valid[i1, c] | (w == 0.0))
    val = (1.0 - w) * f[i0, c] + w * f[i1, c]
    return np.where(ok, val, 0.0), ok


def reference_shoot(state: TableState, accel: np.ndarray, shape: np.ndarray,
                    segment: np.ndarray, length: int, brake_min: float) -> tuple[np.ndarray, ...]:
    """``(theta, omega, alpha)`` of the shaped rays in the closed form as first written."""
    dt = CELL.dt
    m = np.arange(length + 1, dtype=float)[None, :]
    a = accel[:, None]
    seg = np.minimum(segment, length)
    m1 = seg[:, None].astype(float)
    first = np.clip(state.omega + a * dt * np.minimum(m, m1), -CELL.omega_max, CELL.omega_max)
    w1 = first[np.arange(first.shape[0]), seg][:, None]
    rate = np.maximum(np.abs(a), brake_min) * dt
    braked = np.sign(w1) * np.maximum(np.abs(w1) - rate * np.maximum(m - m1, 0.0), 0.0)
    omega = np.where((m <= m1) | (shape[:, None] != BRAKE), first, braked)
    return (*reference_integrate(state.theta, omega), omega)


def reference_integrate(theta0: float, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dt = CELL.dt
    theta = np.empty_like(omega)
    theta[:, 0] = theta0
    theta[:, 1:] = theta0 + np.cumsum((omega[:, :-1] + omega[:, 1:]) * (0.5 * dt), axis=1)
    return theta, np.diff(omega, axis=1) / dt


def reference_v(maps, j0: int, end: int, ctg: CostToGo) -> np.ndarray:
    """V of columns j0 … end anchored at end ``(n_angles, end − j0 + 1)``: the cost-to-go's
    backward recursion as first written, all at once."""
    f = maps.columns(j0, end + 1)
    node = np.where(maps.valid_columns(j0, end + 1), 1.0 - f, ctg.c_forbidden).T.copy()
    m, n_ang = node.shape
    r = max(1, min(math.ceil(ctg.reach / (2.0 * math.pi / n_ang) - 1e-9), (n_ang - 1) // 2))
    v = np.zeros((m, n_ang))
    ring = np.empty(n_ang + 2 * r)
    inner = ring[r:r + n_ang]
    for c in range(m - 2, -1, -1):
        np.add(node[c + 1], v[c + 1], out=inner)
        ring[:r] = inner[n_ang - r:]
        ring[r + n_ang:] = inner[:r]
        out = v[c]
        np.minimum(ring[:n_ang], ring[1:n_ang + 1], out=out)
        for s in range(2, 2 * r + 1):
            np.minimum(out, ring[s:s + n_ang], out=out)
    return v.T


class BatchCostToGo(CostToGo):
    """The cost-to-go as it was before double buffering: each table computed at once in the
    step it falls due (the rule of :class:`CostToGo`), read with ``reference_sample``."""

    def __init__(self, *args: float) -> None:
        super().__init__(*args)  # type: ignore[arg-type]
        self.ref: tuple[int, int, np.ndarray] | None = None

    def reset(self) -> None:
        super().reset()
        self.ref = None

    def at(self, maps, j, theta, complete=True):
        last = len(maps) - 1
        if j >= last or self.horizon <= 0:
            return None
        if (self.ref is None or not self.ref[0] <= j < self.ref[1]
                or min(last, j + self.horizon) - self.ref[1] >= self.refresh):
            end = min(last, j + self.horizon + self.refresh)
            self.ref = (j, end, reference_v(maps, j, end, self))
        j0, _, v = self.ref
        col = v[:, j - j0:j - j0 + 1]
        return reference_sample(col, np.ones(col.shape, dtype=bool), theta[:, None])[0][:, 0]


def test_row_coordinates_are_the_reference_to_the_last_bit() -> None:
    rng = np.random.default_rng(7)
    for n in (360, 720, 90, 7):
        rows = -math.pi + np.arange(-3 * n, 3 * n) * (2.0 * math.pi / n)
        for theta in (rng.uniform(-40.0, 40.0, 50_000), rows, rows + 1e-12, rows - 1e-12,
                      rows + 3e-11, rows - 3e-11, rng.uniform(2.0, 2.5, (40, 9)),
                      np.full((3, 4), -math.pi), np.array([0.0, math.pi, 1e6, -1e6]),
                      np.array(0.3)):
            want = reference_fractional_row(theta, n)
            got = fractional_row(theta, n)
            np.testing.assert_array_equal(got, want)
            i0, w = split_rows(theta, n)
            np.testing.assert_array_equal(i0, np.floor(want).astype(np.intp) % n)
            np.testing.assert_array_equal(w, want - np.floor(want))
            lo, hi = float(np.min(theta)), float(np.max(theta))
            i0b, wb = split_rows(theta, n, (lo - 0.5, hi + 0.5))  # bounds known: same
            np.testing.assert_array_equal(i0b, i0)
            np.testing.assert_array_equal(wb, w)
            for t in np.ravel(theta)[:500].tolist():
                assert row_coordinate(t, n) == float(reference_fractional_row(t, n))
    with np.errstate(invalid="ignore"):
        odd = np.array([np.nan, np.inf, 2.0**60])
        np.testing.assert_array_equal(np.isnan(fractional_row(odd, 360)),
                                      np.isnan(reference_fractional_row(odd, 360)))


@pytest.mark.parametrize("n_angles", [360, 12])
def test_packed_columns_read_like_sample_columns(n_angles: int) -> None:
    rng = np.random.default_rng(3)
    f = rng.random((n_angles, 60))
    f[rng.random(f.shape) < 0.25] = 0.0
    f[:, 4] = 0.0  # a column with no reachable row
    f[0, 7] = f[n_angles - 1, 8] = 0.0  # the wrap row pair
    maps = GridMaps(f)
    res = 2.0 * math.pi / n_angles
    packed = PackedColumns(n_angles, capacity=8)
    packed.clear(3)
    j = 3
    for j1 in (10, 12, 20, 21, 45, 60):  # grows, moves its rows to the front, reallocates
        packed.append(maps.columns(j, j1), maps.valid_columns(j, j1))
        j = j1
        packed.release_before(j1 - 15)
    assert (packed.base, packed.end) == (45, 60)
    for theta in (rng.uniform(-9.0, 9.0, (30, 15)), -math.pi + rng.integers(-n_angles, n_angles,
                  (30, 15)) * res, rng.uniform(-math.pi, -math.pi + res, (2, 15))):
        want, want_ok = reference_sample(f[:, 45:60], maps.valid[:, 45:60], theta)
        got, ok = packed.sample(theta, 45)
        np.testing.assert_array_equal(ok, want_ok)
        np.testing.assert_array_equal(got[ok], want[ok])
        got2, ok2 = sample_columns(f[:, 45:60], maps.valid[:, 45:60], theta)
        np.testing.assert_array_equal(got2, want)
        np.testing.assert_array_equal(ok2, want_ok)
        _, sub_ok = packed.sample(theta[:, 5:9], 50)
        np.testing.assert_array_equal(sub_ok, want_ok[:, 5:9])
    np.testing.assert_array_equal(packed.top(47, 60), f[:, 47:60].max(axis=0))
    np.testing.assert_array_equal(packed.code(50)[:n_angles] >= 1, maps.valid[:, 50])
    with pytest.raises(IndexError):
        packed.sample(np.zeros((1, 3)), 58)
    with pytest.raises(IndexError):
        packed.top(40, 50)  # released


@pytest.mark.parametrize("length", [1, 3, 4, 11, 70])
def test_planner_rays_are_the_reference_rays(length: int) -> None:
    planner = RayShooting(CELL, {})
    rng = np.random.default_rng(length)
    accel, shape, segment, changes = planner._rays_of(length)
    fam = planner._family_of(length, CELL.dt)
    for trial in range(30):
        omega = CELL.omega_max * (rng.choice([-1.0, 1.0]) if trial % 4 == 0 else
                                  rng.uniform(-1.0, 1.0))
        state = TableState(float(rng.uniform(-20.0, 20.0)), float(omega))
        tail = rng.uniform(-1.5, 1.5, length) * CELL.alpha_max * rng.choice([0.01, 1.0])
        theta, alpha, omega_ = reference_shoot(state, accel, shape, segment, length,
                                               planner._brake_min)
        rays = shoot_rays(state, accel, shape, segment, length, CELL.dt, CELL.omega_max,
                          planner._brake_min)
        for got, want in ((rays.theta, theta), (rays.alpha, alpha), (rays.omega, omega_)):
            np.testing.assert_array_equal(got, want)
        both = rays.join(replay_rays(state, tail, changes, CELL.dt, CELL.omega_max,
                                     CELL.alpha_max))
        w = np.clip(tail[None, :] + changes, -CELL.alpha_max, CELL.alpha_max)
        w_ref = np.empty((changes.shape[0], length + 1))
        w_ref[:, 0] = state.omega
        w_ref[:, 1:] = state.omega + CELL.dt * np.cumsum(w, axis=1)
        np.clip(w_ref, -CELL.omega_max, CELL.omega_max, out=w_ref)
        np.testing.assert_array_equal(both.omega[rays.n:], w_ref)
        np.testing.assert_array_equal(both.theta[rays.n:], reference_integrate(state.theta,
                                                                               w_ref)[0])
        for replayed in (None, tail):
            shot = fam.shoot(state, replayed, CELL.dt, CELL.omega_max, CELL.alpha_max)
            ref = rays if replayed is None else both
            for name in ("accel", "shape", "segment", "theta", "omega", "alpha"):
                np.testing.assert_array_equal(getattr(shot, name), getattr(ref, name))


@pytest.mark.parametrize("k", [0, 55, 90, 150])
def test_pricing_through_the_planners_columns_is_the_same(k: int) -> None:
    maps = wall_map()
    planner = RayShooting(CELL, {})
    ctx = StepContext(CELL, maps, k, TableState(-20.0 * DEG if k >= 90 else 0.0, -5.0 * DEG))
    shot = planner.shoot(ctx)
    assert shot is not None
    rays, priced = shot
    terminal = BatchCostToGo(CTG_HORIZON, CTG_REFRESH, planner.cost_to_go.c_forbidden,
                             planner.cost_to_go.reach).at(maps, k + rays.length,
                                                          rays.theta[:, -1])
    c_max = max_step_cost(CELL.weights, CELL.omega_max, CELL.alpha_max)
    again = evaluate_rays(rays, maps, k + 1, CELL.weights, 1000.0, c_max,
                          np.array([int(np.flatnonzero((rays.accel == 0) &
                                                       (rays.shape == HOLD))[0])]), terminal)
    for name in ("cost", "reach", "pruned"):
        np.testing.assert_array_equal(getattr(again, name), getattr(priced, name))
    assert (again.columns, again.sampled) == (priced.columns, priced.sampled)


class GrowingMaps:
    """The first ``n`` columns of a map (a path whose locations are still arriving)."""

    def __init__(self, maps: GridMaps, n: int) -> None:
        self.maps, self.n = maps, n
        self.read = 0  # columns read since the counter was last cleared

    @property
    def n_angles(self) -> int:
        return self.maps.n_angles

    def __len__(self) -> int:
        return self.n

    def columns(self, j0: int, j1: int) -> np.ndarray:
        if not 0 <= j0 <= j1 <= self.n:
            raise IndexError(f"columns {j0}..{j1} beyond the {self.n} known")
        self.read += j1 - j0
        return self.maps.columns(j0, j1)

    def valid_columns(self, j0: int, j1: int) -> np.ndarray:
        if not 0 <= j0 <= j1 <= self.n:
            raise IndexError(f"columns {j0}..{j1} beyond the {self.n} known")
        return self.maps.valid_columns(j0, j1)

    def value_at(self, theta: float, j: int):
        return self.maps.value_at(theta, j)


def ctg_pair(horizon: int = CTG_HORIZON, refresh: int = CTG_REFRESH) -> tuple[CostToGo, ...]:
    planner = RayShooting(CELL, {})
    args = (horizon, refresh, planner.cost_to_go.c_forbidden, planner.cost_to_go.reach)
    return CostToGo(*args), BatchCostToGo(*args)


def check_against_batch(ctg: CostToGo, maps, j: int, theta: np.ndarray) -> None:
    """V_j is the batch computation's for the anchor in use, to the last bit."""
    got = ctg.at(maps, j, theta)
    assert got is not None
    anchor = ctg.anchor
    assert anchor is not None
    assert j < anchor <= min(len(maps) - 1, j + ctg.horizon + ctg.refresh + ctg.lead)
    v = reference_v(maps, j, anchor, ctg)[:, :1]
    np.testing.assert_array_equal(got, reference_sample(v, np.ones(v.shape, dtype=bool),
                                                        theta[:, None])[0][:, 0])


def test_cost_to_go_built_ahead_is_the_batch_cost_to_go() -> None:
    """On a known path: the same tables (anchors) as computing each at once when due, the same
    values to the last bit, one table computed at once (the first), and at most
    ``per_step`` columns of the next table built per step."""
    grid = planutil_random_map(900, seed=11)
    maps = GrowingMaps(grid, 900)
    ctg, batch = ctg_pair()
    rng = np.random.default_rng(1)
    reads = []
    for j in range(20, 880):
        theta = rng.uniform(-4.0, 4.0, 64)
        maps.read = 0
        got = ctg.at(maps, j, theta)
        reads.append(maps.read)
        want = batch.at(maps, j, theta)
        assert got is not None
        assert want is not None
        np.testing.assert_array_equal(got, want)
        assert batch.ref is not None
        assert ctg.anchor == batch.ref[1]
    assert ctg.batches == 1
    assert ctg.switches >= 7  # a table every 2·refresh steps
    assert reads[0] == CTG_HORIZON + CTG_REFRESH  # the first step: one table at once
    assert max(reads[1:]) <= ctg.per_step  # then a few columns a step, never a table
    assert ctg.per_step == math.ceil((CTG_HORIZON + CTG_REFRESH + CTG_REFRESH // 2)
                                     / (CTG_REFRESH // 2))
    assert ctg.at(maps, 899, np.zeros(1)) is None


def test_cost_to_go_on_a_growing_path_with_jumps_and_resets() -> None:
    """A live path: one location arrives per step (sometimes a burst, sometimes none), the
    ray's end jumps (a delayed move, a step the planner was not asked), the path is reset.
    Every V is the batch computation's for the anchor in use, and a table is computed at once
    only at the start, after a reset or a jump past the tables."""
    grid = planutil_random_map(1200, seed=5)
    maps = GrowingMaps(grid, 150)
    ctg, _ = ctg_pair()
    rng = np.random.default_rng(2)
    j = 60
    batches = {"start": 0}
    for step in range(520):
        arriving = 0 if step % 37 == 5 else (30 if step % 101 == 7 else 1)
        maps.n = min(len(grid), maps.n + arriving)
        if step in (150, 300):
            ctg.reset()
            batches[f"reset {step}"] = ctg.batches
        check_against_batch(ctg, maps, j, rng.uniform(-4.0, 4.0, 32))
        anchor = ctg.anchor
        assert anchor is not None
        assert min(len(maps) - 1, j + ctg.horizon) - anchor < ctg.refresh + ctg.lead + 2
        j += 1 + (step % 29 == 3) + 3 * (step % 97 == 50)  # skipped steps
        j = min(j, len(maps) - 2)
    assert ctg.batches <= 3 + 3  # the start, two resets, and at most one per big jump
    assert ctg.switches > 10
    # A jump beyond both tables, and a step back: computed at once, still exact.
    maps.n = len(grid)
    before = ctg.batches
    beyond = max(t.anchor for t in (ctg._cur, ctg._next) if t is not None) + 5
    check_against_batch(ctg, maps, beyond, np.zeros(3))
    check_against_batch(ctg, maps, 30, np.zeros(3))
    assert ctg.batches == before + 2
    # Another map: nothing carries over.
    other = GrowingMaps(planutil_random_map(400, seed=9), 400)
    check_against_batch(ctg, other, 100, rng.uniform(-4.0, 4.0, 8))
    assert ctg.batches == before + 3


def test_cost_to_go_provisional_tables_on_a_growing_path() -> None:
    """Where the known path ends within the tables' reach (locations a few steps ahead), the
    next table is anchored at the last location known when it is started and replaces the
    current one as soon as it reaches the ray's end; with ``complete`` the batch rule's
    anchors are kept (the path's end is final)."""
    grid = planutil_random_map(400, seed=3)
    maps = GrowingMaps(grid, 130)
    ctg, _ = ctg_pair()
    lag = []
    for j in range(100, 360):  # the path is known 30 steps beyond the ray's end
        maps.n = j + 31
        got = ctg.at(maps, j, np.zeros(4), complete=False)
        assert got is not None
        check_against_batch(ctg, maps, j, np.zeros(4))  # (the call again: same table)
        lag.append(len(maps) - 1 - ctg.anchor)
    assert ctg.batches == 1
    assert max(lag) <= ctg.lead + math.ceil(31 / ctg.per_step) + 1
    assert min(lag[5:]) >= 1  # anchors follow the path as it arrives


def test_planner_plans_as_with_the_batch_cost_to_go() -> None:
    """A whole plan with tables built ahead is, answer for answer, the plan with each table
    computed at once when due (the planner before double buffering)."""
    maps = benchmark_map(420)
    plans = []
    for batch in (False, True):
        planner = RayShooting(CELL, {})
        if batch:
            ctg = planner.cost_to_go
            planner.cost_to_go = BatchCostToGo(ctg.horizon, ctg.refresh, ctg.c_forbidden,
                                               ctg.reach)
        plans.append(plan_path(CELL, maps, planner, TableState(0.0, 0.0)))
    for name in ("theta", "omega", "alpha", "delay"):
        np.testing.assert_array_equal(plans[0].array(name), plans[1].array(name))
    assert plans[0].cost.total == plans[1].cost.total


def test_range_check_through_the_planners_columns() -> None:
    maps = wall_map()
    planner = RayShooting(CELL, {})
    assert planner.shoot(StepContext(CELL, maps, 95, TableState(0.0, 0.0))) is not None
    window = planner._window
    assert window is not None
    seen = set()
    for theta in np.deg2rad(np.arange(-60.0, 60.0, 0.37)):
        through = _map_in_range(maps, 100, float(theta), window)
        assert through == _map_in_range(maps, 100, float(theta))
        seen.add(through)
    assert seen == {True, False}  # both sides of the wall's edge were checked


def planutil_random_map(n: int, seed: int) -> GridMaps:
    """A smooth random grey map with forbidden valleys (a few rows wide), ``n`` columns."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    ridge = np.cumsum(rng.normal(0.0, 1.5, n)) + 40.0 * np.sin(k / 37.0)
    d = angle_gap(ROWS_DEG[:, None], ridge[None, :])
    f = 0.15 + 0.85 * np.exp(-0.5 * (d / 35.0) ** 2)
    valley = angle_gap(ROWS_DEG[:, None], (ridge + 150.0 + 20.0 * np.sin(k / 11.0))[None, :])
    f[valley < 4.0] = 0.0
    return GridMaps(f)


@pytest.mark.parametrize("ahead", [3, 90, 400])
def test_planner_on_a_live_path(ahead: int) -> None:
    """Locations arriving ``ahead`` steps before they are measured (``path_complete`` false
    until the last), a step now and then not asked (a fallback tick), a reset between two
    paths: every answer is valid, and V is computed at once only at a path's first step."""
    grid = benchmark_map(360)
    planner = RayShooting(CELL, {})
    for _ in range(2):  # two paths through the same planner
        maps = GrowingMaps(grid, min(len(grid), ahead + 1))
        state = TableState(0.0, 0.0)
        planner.reset(state)
        batches = planner.cost_to_go.batches
        for k in range(len(grid) - 1):
            maps.n = min(len(grid), k + 1 + ahead)
            ctx = StepContext(CELL, maps, k, state, path_complete=len(maps) == len(grid))
            result = rotate_out_of_range(ctx) if k % 53 == 17 else planner.step(ctx)
            assert step_error(CELL, maps, k, state, result) is None, k
            state = resulting_state(CELL, state, result)
        assert planner.cost_to_go.batches - batches <= 1


# --------------------------------------------------------------------------- anytime pricing


def _priced_with(k: int, stop_at: float, clock) -> tuple:
    """The rays of the planner's step ``k`` on the wall map, priced by evaluate_rays with
    ``stop_at`` on ``clock``; and their brute-force costs."""
    maps = wall_map()
    planner = RayShooting(CELL, {})
    state = TableState(0.0, -5.0 * DEG)
    fam = planner._family_of(planner.options.lookahead, CELL.dt)
    rays = fam.shoot(state, None, CELL.dt, CELL.omega_max, CELL.alpha_max)
    terminal = planner.cost_to_go.at(maps, k + rays.length, rays.theta[:, -1])
    c_max = max_step_cost(CELL.weights, CELL.omega_max, CELL.alpha_max)
    priced = evaluate_rays(rays, maps, k + 1, CELL.weights, 1000.0, c_max, fam.first,
                           terminal, stop_at=stop_at, clock=clock)
    brute = _brute_force_costs(rays, maps, k + 1, 1000.0, c_max, terminal)
    return fam, priced, brute


@pytest.mark.parametrize("k", [0, 55])
def test_pricing_out_of_time_prices_the_seeded_rays_only(k: int) -> None:
    fam, priced, brute = _priced_with(k, 0.5, lambda: 1.0)  # the time is up from the start
    seeded = np.zeros(brute.size, dtype=bool)
    seeded[fam.first] = True
    np.testing.assert_allclose(priced.cost[seeded], brute[seeded], rtol=1e-12, atol=1e-9)
    assert np.isinf(priced.cost[~seeded]).all()
    assert priced.unpriced == int((~seeded & ~priced.pruned).sum()) > 0
    assert seeded[priced.best]


def test_pricing_stopped_after_a_chunk_keeps_every_price_it_made_exact() -> None:
    calls = iter([0.0] + [1.0] * 100)  # the second chunk would start after the stop
    _, priced, brute = _priced_with(90, 0.5, lambda: next(calls))
    done = np.isfinite(priced.cost)
    assert priced.unpriced > 0
    np.testing.assert_allclose(priced.cost[done], brute[done], rtol=1e-12, atol=1e-9)
    assert priced.cost[priced.best] == pytest.approx(brute[done].min(), abs=1e-9)
    _, whole, _ = _priced_with(90, math.inf, lambda: 1.0)
    assert whole.unpriced == 0
    assert whole.cost[whole.best] <= priced.cost[priced.best] + 1e-12


def test_pricing_with_time_to_spare_is_the_same_to_the_last_bit() -> None:
    _, timed, _ = _priced_with(55, 1.0, lambda: 0.0)
    _, untimed, _ = _priced_with(55, math.inf, lambda: 0.0)
    np.testing.assert_array_equal(timed.cost, untimed.cost)
    np.testing.assert_array_equal(timed.pruned, untimed.pruned)
    assert (timed.unpriced, timed.sampled) == (0, untimed.sampled)


def test_a_step_out_of_time_answers_its_best_priced_ray_marked_partial() -> None:
    import time

    maps = wall_map()
    state = TableState(0.0, -5.0 * DEG)
    late = RayShooting(CELL, {})
    ctx = StepContext(CELL, maps, 55, state, deadline_s=0.007,
                      answer_by=time.perf_counter() - 1.0)
    result = late.step(ctx)
    assert result.partial
    assert late.last is not None
    assert late.last[1].unpriced > 0
    assert step_error(CELL, maps, 55, state, result) is None  # valid, within the limits
    rays, costs = late.last
    assert result.alpha == pytest.approx(rays.alpha[costs.best, 0])
    full = RayShooting(CELL, {}).step(StepContext(CELL, maps, 55, state))
    assert not full.partial
    spare = RayShooting(CELL, {}).step(
        StepContext(CELL, maps, 55, state, deadline_s=0.007,
                    answer_by=time.perf_counter() + 3600.0))
    assert spare == full  # time to spare: the very same answer


class _CountingMaps(GridMaps):
    """A grid map that counts its exact evaluations."""

    exact = 0

    def value_at(self, theta: float, j: int) -> MapValue:
        self.exact += 1
        return super().value_at(theta, j)


def test_a_step_out_of_time_leaves_the_exact_range_check_to_the_daemon() -> None:
    import time

    base = wall_map()
    maps = _CountingMaps(base.columns(0, len(base)))
    # at the wall's edge (rows up to 40° are forbidden from step 100): the map cannot tell
    state = TableState(41.0 * DEG, 0.0)
    hurried = RayShooting(CELL, {}).step(StepContext(
        CELL, maps, 99, state, deadline_s=0.007, answer_by=time.perf_counter() - 1.0))
    assert hurried.partial
    assert not hurried.delayed
    nxt = next_state(state, hurried.alpha, CELL.dt)
    assert not _map_in_range(base, 100, nxt.theta)  # only an exact check could tell …
    assert maps.exact == 0  # … and a step out of time leaves it to the daemon
    calm = RayShooting(CELL, {}).step(StepContext(CELL, maps, 99, state))
    assert not calm.partial
    assert maps.exact >= 1  # the same step with time: checked exactly
