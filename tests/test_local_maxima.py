"""The ``local_maxima`` planner (section 4.2): hill-climbing, the guide path, the tracker that
smooths it, options, and whole plans on hand-made maps (an obstacle to go around, a gap that
needs a reversal, a map that wraps around, a map with no free path, random maps)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from planutil import ROWS_DEG, angle_gap, check_plan, jump_map, wrap_map

from plugins.local_maxima import LocalMaxima, climb, peak_offset, track
from scand.cell import default_cell
from scand.config import DEFAULT_PLANNERS
from scand.planning.gridmaps import GridMaps
from scand.planning.interface import StepContext, TableState
from scand.planning.runner import Plan, plan_path

CELL = default_cell()
DEG = math.pi / 180.0


# --------------------------------------------------------------------------- hand-made maps


def disc_map(n: int = 240, centre_deg: float = 10.0, k0: int = 130, radius: float = 40.0
             ) -> GridMaps:
    """A round obstacle in (angle, step) space (1 step counted as 1°) centred a little to the
    positive side of a table resting at 0°; f rises from 0 on it to 1 at 40 from it, so the
    map announces it in the columns before it."""
    k = np.arange(n)[None, :]
    d = np.hypot(angle_gap(ROWS_DEG[:, None], centre_deg), k - k0) - radius
    return GridMaps(np.clip(d / 40.0, 0.0, 1.0))


def gap_map(n: int = 220) -> GridMaps:
    """Steps 60 … 159 are free only in the gap 10° … 50° (Fig. 10), f rising over 20° from its
    edges: a table turning clockwise at 10 deg/s from 0° must reverse to pass it."""
    f = np.ones((360, n))
    gap = (ROWS_DEG >= 10.0) & (ROWS_DEG <= 50.0)
    inside = np.minimum(ROWS_DEG - 10.0, 50.0 - ROWS_DEG)
    f[:, 60:160] = np.where(gap, np.clip(inside / 20.0, 0.0, 1.0), 0.0)[:, None]
    return GridMaps(f)


def random_map(seed: int, n: int = 80) -> GridMaps:
    """Smooth random waves with forbidden valleys (f clipped at 0)."""
    rng = np.random.default_rng(seed)
    th = np.deg2rad(ROWS_DEG)[:, None]
    k = np.arange(n)[None, :]
    f = np.zeros((360, n))
    for _ in range(5):
        f += rng.uniform(0.2, 1.0) * np.cos(rng.integers(1, 4) * th + rng.uniform(0, 6.3)
                                            + rng.uniform(-0.05, 0.05) * k)
    f = (f - f.min()) / (f.max() - f.min())
    return GridMaps(np.clip(1.6 * f - 0.4, 0.0, 1.0))


# --------------------------------------------------------------------------- plan checks


def plan_of(maps: GridMaps, initial: TableState, **options: object) -> Plan:
    plan = plan_path(CELL, maps, LocalMaxima(CELL, options), initial)
    check_plan(CELL, plan, maps)
    return plan


# --------------------------------------------------------------------------- hill-climbing


def test_climb_reaches_the_local_maximum_not_the_global_one() -> None:
    f = np.full(360, 0.2)
    f[100:131] = 0.5 - 0.01 * np.abs(np.arange(100, 131) - 115)  # local peak at row 115
    f[300] = 1.0  # the global one, far away
    valid = f > 0
    assert climb(f, valid, 108, 90) == 7
    assert climb(f, valid, 125, 90) == -10
    assert climb(f, valid, 50, 90) == 0  # on a plateau: stays
    assert climb(f, valid, 108, 3) == 3  # not beyond the search window


def test_climb_never_enters_the_forbidden_area_and_restarts_where_it_must() -> None:
    f = np.zeros(360)
    f[200:211] = np.linspace(0.1, 1.0, 11)  # rising toward row 210, forbidden after it
    valid = f > 0
    assert climb(f, valid, 180, 90) == 30  # starts at the nearest reachable row (200)
    assert climb(f, valid, 205, 90) == 5
    # Nothing reachable within the window: the climb starts at the nearest reachable row.
    assert climb(f, valid, 40, 10) == 170  # row 200, then up to 210
    assert climb(f, valid, 20, 10) == -170  # the nearest way round is the other way
    assert climb(np.zeros(360), np.zeros(360, dtype=bool), 0, 90) is None


def test_peak_offset_is_the_parabola_vertex() -> None:
    rows = np.arange(360.0)
    f = np.clip(1.0 - 0.01 * (rows - 100.3) ** 2, 0.0, 1.0)
    assert peak_offset(f, f > 0, 100) == pytest.approx(0.3)
    assert peak_offset(np.ones(360), np.ones(360, dtype=bool), 5) == 0.0


# --------------------------------------------------------------------------- the tracker


@pytest.mark.parametrize("error_deg", [-170.0, -3.0, -0.01, 0.0, 0.5, 40.0, 179.0])
@pytest.mark.parametrize("omega_deg", [-30.0, -4.0, 0.0, 12.0, 30.0])
def test_tracker_respects_the_limits(error_deg: float, omega_deg: float) -> None:
    alpha = track(error_deg * DEG, omega_deg * DEG, CELL)
    assert abs(alpha) <= CELL.alpha_max * (1 + 1e-12)
    assert abs(omega_deg * DEG + alpha * CELL.dt) <= CELL.omega_max * (1 + 1e-12)
    if error_deg == 0.0 and omega_deg == 0.0:
        assert alpha == 0.0
    if error_deg == 40.0 and omega_deg <= 0.0:
        assert alpha == pytest.approx(CELL.alpha_max)  # far away: full acceleration toward


def test_tracker_converges_without_overshoot_on_a_step() -> None:
    theta, omega, target = 0.0, 0.0, 60.0 * DEG
    history = []
    for _ in range(150):
        alpha = track(target - theta, omega, CELL)
        theta += omega * CELL.dt + 0.5 * alpha * CELL.dt**2
        omega += alpha * CELL.dt
        history.append(theta)
    assert max(history) <= target * (1 + 1e-3)
    assert history[-1] == pytest.approx(target, abs=0.05 * DEG)


# --------------------------------------------------------------------------- options


@pytest.mark.parametrize("value", [0.0, -5.0, 200.0, math.nan, "wide", True])
def test_bad_search_deg_names_the_option_and_the_planner(value: object) -> None:
    with pytest.raises(ValueError, match=r"local_maxima.*search_deg"):
        LocalMaxima(CELL, {"search_deg": value})


def test_unknown_option_and_defaults() -> None:
    with pytest.raises(ValueError, match=r"local_maxima.*serch_deg"):
        LocalMaxima(CELL, {"serch_deg": 90.0})
    assert LocalMaxima(CELL, dict(DEFAULT_PLANNERS["local_maxima"])).search_deg == 90.0
    assert LocalMaxima(CELL, None).search_deg == 90.0
    assert LocalMaxima(CELL, {"search_deg": 45}).search_deg == 45.0
    assert LocalMaxima.name == "local_maxima"
    assert isinstance(LocalMaxima.description, str)
    assert "\n" not in LocalMaxima.description


# --------------------------------------------------------------------------- whole plans


def test_goes_around_an_obstacle_early_and_never_touches_it() -> None:
    maps = disc_map()
    plan = plan_of(maps, TableState(0.0, 0.0))
    assert plan.array("f").min() > 0.5
    assert plan.fallbacks == 0
    assert plan.cost.delayed_steps == 0
    theta = np.degrees(plan.array("theta"))
    assert theta[90] < -40.0  # turned away (to the far side) well before the obstacle
    assert theta[130] < -30.0 - 20.0  # and clear of it (its edge is at −30° there)


def test_reverses_through_a_gap() -> None:
    maps = gap_map()
    plan = plan_of(maps, TableState(0.0, -10.0 * DEG))
    omega = plan.array("omega")
    assert omega[0] < 0.0
    assert omega.max() > 5.0 * DEG
    theta = np.degrees(plan.array("theta"))
    assert np.all((theta[60:160] > 10.0) & (theta[60:160] < 50.0))


def test_wraps_around_continuously() -> None:
    maps = wrap_map()
    plan = plan_of(maps, TableState(150.0 * DEG, 0.0))
    theta = np.degrees(plan.array("theta"))
    assert theta[-1] > 300.0  # unwrapped beyond 180°
    assert np.abs(np.diff(theta)).max() <= math.degrees(CELL.omega_max * CELL.dt) + 1e-9
    assert plan.cost.delayed_steps == 0
    assert plan.array("f").min() > 0.9


def test_no_free_path_delays_through_the_fallback() -> None:
    maps = jump_map()
    plan = plan_of(maps, TableState(0.0, 0.0))
    delayed = np.flatnonzero(plan.array("delay") > 0.0)
    np.testing.assert_array_equal(delayed, [40, 80])
    assert plan.unreachable == []


@pytest.mark.parametrize("seed", range(4))
def test_always_a_valid_plan_on_random_maps(seed: int) -> None:
    maps = random_map(seed)
    start = float(np.deg2rad(ROWS_DEG[np.argmax(maps.columns(0, 1)[:, 0])]))
    plan_of(maps, TableState(start, 0.0))
    plan_of(maps, TableState(start + 1.0, 10.0 * DEG), search_deg=30.0)


def test_last_known_location_brakes_and_reset_restarts_the_guide() -> None:
    maps = wrap_map(30)
    planner = LocalMaxima(CELL, {})
    planner.reset(TableState(150.0 * DEG, 0.0))
    res = planner.step(StepContext(CELL, maps, 29, TableState(150.0 * DEG, 1.0 * DEG),
                                   path_complete=False))
    assert res.alpha == pytest.approx(-10.0 * DEG)
    planner.step(StepContext(CELL, maps, 0, TableState(150.0 * DEG, 0.0)))
    assert len(planner.guide) == 11  # columns 0 … LEAD_STEPS
    assert math.degrees(planner.guide[0]) == pytest.approx(150.0, abs=0.5)
    planner.reset(TableState(0.0, 0.0))
    assert planner.guide == []
