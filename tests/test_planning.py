"""The planning backbone: plugin registry, fallback (Algorithm 1), answer checks, the offline
runner and the plan file."""

from __future__ import annotations

import importlib
import json
import math
import textwrap
from pathlib import Path

import numpy as np
import planutil
import pytest

from scand.cell import default_cell
from scand.motion import delay_for
from scand.planning import registry
from scand.planning.check import step_error
from scand.planning.fallback import MIN_DELAY_S, initial_move, rotate_out_of_range
from scand.planning.gridmaps import GridMaps
from scand.planning.interface import PlannerError, StepContext, StepResult, TableState
from scand.planning.planfile import decode_plan, encode_plan, plan_document, verify_plan
from scand.planning.runner import plan_path
from scand.planning.sampling import nearest_valid_angle, sample_columns

CELL = default_cell()
DEG = math.pi / 180.0


def band_map(n_steps: int, centre_deg, half_width_deg: float = 20.0, n_angles: int = 360
             ) -> np.ndarray:
    """:func:`planutil.band_map` over ``n_steps`` columns: here ``centre_deg`` may also be one
    angle, held on every step (it is broadcast to ``(n_steps,)``)."""
    centre = np.broadcast_to(np.asarray(centre_deg, dtype=float), (n_steps,))
    return planutil.band_map(centre, half_width_deg, n_angles)


# --------------------------------------------------------------------------- sampling


def test_sampling_interpolates_and_needs_both_rows() -> None:
    f = np.zeros((4, 1))
    f[1, 0], f[2, 0] = 0.4, 0.8  # rows at −90° and 0°
    valid = f > 0
    vals, ok = sample_columns(f, valid, np.deg2rad([[-90.0], [-45.0], [0.0], [45.0]]))
    np.testing.assert_allclose(vals[:, 0], [0.4, 0.6, 0.8, 0.0])
    np.testing.assert_array_equal(ok[:, 0], [True, True, True, False])
    # Periodic: 360° later reads the same.
    vals2, _ = sample_columns(f, valid, np.deg2rad([[-45.0 + 360.0]]))
    assert vals2[0, 0] == pytest.approx(0.6)


def test_nearest_valid_angle_is_unwrapped_near_the_query() -> None:
    col = np.zeros(360, dtype=bool)
    col[10] = True  # −170°
    theta = math.radians(175.0 + 720.0)
    got = nearest_valid_angle(col, theta)
    assert got == pytest.approx(math.radians(190.0 + 720.0))
    assert nearest_valid_angle(np.zeros(360, dtype=bool), 0.0) is None


# --------------------------------------------------------------------------- fallback


def test_fallback_brakes_while_in_range() -> None:
    maps = GridMaps(band_map(5, 0.0, 60.0))
    ctx = StepContext(CELL, maps, 0, TableState(0.0, 10 * DEG))
    res = rotate_out_of_range(ctx)
    assert not res.delayed
    assert res.alpha == pytest.approx(-CELL.alpha_max)  # 10 deg/s cannot stop in one step


def test_fallback_smallest_rotation_with_trapezoidal_delay() -> None:
    # Column 1's free band is at +100° ± 10°: from rest at 0°, the nearest free angle is 90°.
    f = np.concatenate([band_map(1, 0.0, 10.0), band_map(1, 100.0, 10.0)], axis=1)
    maps = GridMaps(f)
    ctx = StepContext(CELL, maps, 0, TableState(0.0, 0.0))
    res = rotate_out_of_range(ctx)
    assert res.delayed
    assert res.alpha == 0.0
    assert math.degrees(res.target.theta) == pytest.approx(91.0)  # first row with f > 0
    assert res.target.omega == 0.0
    expected = delay_for(0.0, 0.0, res.target.theta, 0.0, CELL.dt, CELL.omega_max,
                         CELL.alpha_max)
    assert res.delay == pytest.approx(expected)
    # 91° at 30 deg/s, 20 deg/s²: 91/30 + 30/20 = 4.533 s, minus Δt.
    assert res.delay == pytest.approx(91.0 / 30.0 + 1.5 - 0.1)
    assert step_error(CELL, maps, 0, ctx.state, res) is None


def test_fallback_prefers_a_constant_acceleration_into_range() -> None:
    # Column 1 is free on [1°, 19°]. At 10 deg/s from 0°, braking (−20 deg/s²) stops short at
    # 0.9°; coasting (α = 0, the candidate nearest braking that reaches) lands on 1.0°.
    f = np.concatenate([band_map(1, 0.0, 10.0), band_map(1, 10.0, 9.4)], axis=1)
    maps = GridMaps(f)
    state = TableState(0.0, 10 * DEG)
    res = rotate_out_of_range(StepContext(CELL, maps, 0, state))
    assert not res.delayed
    assert res.alpha == pytest.approx(0.0, abs=1e-15)
    assert step_error(CELL, maps, 0, state, res) is None


def test_fallback_where_nothing_reaches_the_location() -> None:
    f = band_map(2, 0.0)
    f[:, 1] = 0.0
    res = rotate_out_of_range(StepContext(CELL, GridMaps(f), 0, TableState(0.0, 5 * DEG)))
    assert not res.delayed
    assert res.alpha < 0.0


def test_initial_move_before_step_zero() -> None:
    maps = GridMaps(band_map(3, 90.0, 10.0))
    state, delay = initial_move(CELL, maps, TableState(0.0, 0.0))
    assert math.degrees(state.theta) == pytest.approx(81.0)
    assert delay == pytest.approx(delay_for(0.0, 0.0, state.theta, 0.0, 0.0, CELL.omega_max,
                                            CELL.alpha_max))
    assert delay > MIN_DELAY_S
    same, zero = initial_move(CELL, maps, TableState(math.radians(90.0), 0.0))
    assert zero == 0.0
    assert same.theta == pytest.approx(math.radians(90.0))


# --------------------------------------------------------------------------- checks


@pytest.mark.parametrize(
    ("result", "fragment"),
    [
        ("nonsense", "not a StepResult"),
        (StepResult(float("nan")), "not finite"),
        (StepResult(30 * DEG), "exceeds alpha_max"),
        (StepResult(0.0, delay=0.5), "needs the target state"),
        (StepResult(1.0, target=TableState(0.0, 0.0), delay=1.0), "alpha 0"),
        (StepResult(0.0, target=TableState(math.radians(170.0), 0.0), delay=0.01),
         "cannot be done"),
        (StepResult(0.0, target=TableState(0.0, 40 * DEG), delay=5.0), "exceeds omega_max"),
    ],
)
def test_step_error_names_the_problem(result: object, fragment: str) -> None:
    maps = GridMaps(band_map(3, 0.0, 179.0))
    reason = step_error(CELL, maps, 0, TableState(0.0, 0.0), result)
    assert reason is not None
    assert fragment in reason


def test_step_error_speed_and_range() -> None:
    maps = GridMaps(band_map(3, 0.0, 20.0))
    fast = TableState(0.0, 29.9 * DEG)
    assert "exceeds omega_max" in step_error(CELL, maps, 0, fast, StepResult(19 * DEG))
    assert "out of range" in step_error(CELL, maps, 0, TableState(math.radians(19.0), 29 * DEG),
                                        StepResult(0.0))
    assert step_error(CELL, maps, 0, TableState(0.0, 0.0), StepResult(5 * DEG)) is None


# --------------------------------------------------------------------------- runner


class ConstantPlanner:
    """Always the same acceleration (rad/s²); optionally raises at one step."""

    name = "constant"
    description = "test planner"

    def __init__(self, alpha: float, raise_at: int | None = None) -> None:
        self.alpha, self.raise_at, self.resets = alpha, raise_at, 0

    def reset(self, state: TableState) -> None:
        self.resets += 1

    def step(self, ctx: StepContext) -> StepResult:
        if ctx.k == self.raise_at:
            raise RuntimeError("boom")
        return StepResult(self.alpha)


def test_runner_applies_answers_and_dynamics() -> None:
    maps = GridMaps(band_map(30, 0.0, 179.0))
    planner = ConstantPlanner(2 * DEG)
    plan = plan_path(CELL, maps, planner)
    assert planner.resets == 1
    assert len(plan.steps) == 30
    assert plan.fallbacks == 0
    dt = CELL.dt
    for a, b in zip(plan.steps, plan.steps[1:], strict=False):
        assert b.omega == pytest.approx(a.omega + a.alpha * dt, abs=1e-12)
        assert b.theta == pytest.approx(a.theta + a.omega * dt + 0.5 * a.alpha * dt * dt,
                                        abs=1e-12)
    assert plan.steps[-1].alpha == 0.0  # no transition after the last step


def test_runner_falls_back_on_bad_answers_and_exceptions() -> None:
    maps = GridMaps(band_map(10, 0.0, 179.0))
    plan = plan_path(CELL, maps, ConstantPlanner(50 * DEG, raise_at=3))
    assert plan.fallbacks == 9  # every transition: α beyond the limit, or the exception
    assert "exceeds alpha_max" in plan.steps[1].reason
    assert "raised RuntimeError: boom" in plan.steps[4].reason
    assert all(abs(s.alpha) <= CELL.alpha_max for s in plan.steps)


def test_runner_marks_unreachable_steps_and_holds() -> None:
    f = band_map(6, 0.0, 179.0)
    f[:, 3] = 0.0
    plan = plan_path(CELL, GridMaps(f), ConstantPlanner(0.0))
    assert plan.unreachable == [3]
    assert plan.steps[3].f == 0.0
    assert plan.cost.adv >= 1.0


def test_runner_rejects_bad_initial_state() -> None:
    maps = GridMaps(band_map(3, 0.0))
    with pytest.raises(ValueError, match="omega_max"):
        plan_path(CELL, maps, ConstantPlanner(0.0), TableState(0.0, 31 * DEG))
    with pytest.raises(ValueError, match="finite"):
        plan_path(CELL, maps, ConstantPlanner(0.0), TableState(math.nan, 0.0))


# --------------------------------------------------------------------------- registry


def test_builtin_planners_are_registered() -> None:
    found = registry.discover()
    assert {"rotate_oor", "local_maxima", "dijkstra", "ray_shooting"} <= set(found)
    assert found["rotate_oor"].cls is not None
    assert "Algorithm 1" in found["rotate_oor"].description


def test_unknown_planner_names_the_installed_ones() -> None:
    with pytest.raises(PlannerError, match=r"unknown planner 'nope' \(installed: .*rotate_oor"):
        registry.load("nope")


def test_rotate_oor_rejects_options() -> None:
    with pytest.raises(PlannerError, match="unknown option"):
        registry.create("rotate_oor", CELL, {"speed": 3})


@pytest.fixture
def external_distribution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A planner distribution installed outside the tree: a module and its .dist-info with
    three entry points (a good plugin, one that cannot import, one of the wrong type)."""
    (tmp_path / "ext_planner.py").write_text(textwrap.dedent("""
        from scand.planning.interface import StepResult

        class Coast:
            name = "ext_coast"
            description = "an external planner that never accelerates"

            def __init__(self, cell, options):
                self.options = options

            def reset(self, state):
                pass

            def step(self, ctx):
                return StepResult(0.0)

        not_a_class = 42
    """))
    info = tmp_path / "ext_planner-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ext-planner\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[scand.planners]\n"
        "ext_coast = ext_planner:Coast\n"
        "ext_broken = ext_planner_missing:Planner\n"
        "ext_wrong = ext_planner:not_a_class\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    return tmp_path


def test_external_and_broken_plugins(external_distribution: Path) -> None:
    found = registry.discover()
    assert found["ext_coast"].cls is not None
    assert found["ext_coast"].distribution == "ext-planner"
    assert "cannot import ext_planner_missing:Planner" in found["ext_broken"].error
    assert "ModuleNotFoundError" in found["ext_broken"].error
    assert "not a class" in found["ext_wrong"].error
    # The broken ones do not stop the others from loading.
    assert found["rotate_oor"].cls is not None
    planner = registry.create("ext_coast", CELL, {"x": 1})
    assert planner.options == {"x": 1}
    with pytest.raises(PlannerError, match="planner 'ext_broken' is broken"):
        registry.load("ext_broken")
    plan = plan_path(CELL, GridMaps(band_map(5, 0.0, 90.0)), planner)
    assert plan.planner == "ext_coast"


# --------------------------------------------------------------------------- plan file


def test_plan_file_round_trip_and_verification() -> None:
    maps = GridMaps(band_map(20, np.linspace(0.0, 60.0, 20), 15.0))
    plan = plan_path(CELL, maps, registry.create("rotate_oor", CELL), name="rotate_oor")
    data = encode_plan(plan)
    doc = json.loads(data)
    assert doc["format"] == "scand.plan/1"
    assert set(doc) == {"format", "planner", "cell", "initial", "steps", "cost", "timing"}
    assert set(doc["steps"][0]) == {"k", "theta", "omega", "alpha", "delay", "q", "f_joints",
                                    "f", "reachable"}
    assert set(doc["timing"]["step_ms"]) == {"median", "p99", "max"}
    assert doc["cell"]["dt"] == CELL.dt
    back = decode_plan(data)
    assert back == plan_document(plan)
    assert verify_plan(back) == []
    # Full precision: the written numbers are the plan's, not rounded.
    assert doc["steps"][5]["theta"] == math.degrees(plan.steps[5].theta)
    assert doc["cost"]["total"] == plan.cost.total


def test_verify_plan_catches_broken_plans() -> None:
    maps = GridMaps(band_map(10, 0.0, 90.0))
    doc = plan_document(plan_path(CELL, maps, ConstantPlanner(1 * DEG)))
    doc.steps[4].theta += 0.01
    doc.steps[6].alpha = 25.0
    problems = verify_plan(doc)
    assert any("step 4: breaks eqs. 34–35" in p for p in problems)
    assert any("step 6: |alpha| 25 deg/s² > alpha_max" in p for p in problems)
    with pytest.raises(ValueError, match=r"not a scand\.plan/1"):
        decode_plan(encode_plan(doc).replace(b"scand.plan/1", b"other/2"))
