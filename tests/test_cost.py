"""Tests of scand.cost: path cost (eqs. 36–39), edge costs (eqs. 41–42), eqs. 34–35 integration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from scand.cost import (
    PathCost,
    Weights,
    delayed_edge_cost,
    edge_cost,
    integrate,
    node_cost,
    path_cost,
    transition_cost,
)

W = Weights(k_a=0.01, k_w=0.1, k_d=5.0)
DT = 0.1


def four_steps() -> dict[str, np.ndarray]:
    """A 4-step trajectory from rest, by hand (Δt = 0.1 s, α = 10, −20, 0 deg/s²).

    ω[1] = 0 + 10·0.1 = 1,  ω[2] = 1 − 20·0.1 = −1,  ω[3] = −1 + 0 = −1
    θ[1] = 0 + 0·0.1 + 10·0.01/2 = 0.05
    θ[2] = 0.05 + 1·0.1 − 20·0.01/2 = 0.05
    θ[3] = 0.05 − 1·0.1 + 0 = −0.05
    """
    return {
        "theta_deg": np.array([0.0, 0.05, 0.05, -0.05]),
        "omega_deg_s": np.array([0.0, 1.0, -1.0, -1.0]),
        "alpha_deg_s2": np.array([10.0, -20.0, 0.0, 99.0]),  # alpha[3] is ignored
        "f": np.array([1.0, 0.5, 0.25, 0.0]),  # the last step is unreachable: f = 0
        "delay_s": np.zeros(4),
    }


def test_four_step_trajectory_by_hand() -> None:
    # C_aw  = (0.01·10² + 0.1·1²) + (0.01·20² + 0.1·1²) + (0.01·0² + 0.1·1²) = 1.1 + 4.1 + 0.1 = 5.3
    # C_adv = (1 − 1) + (1 − 0.5) + (1 − 0.25) + (1 − 0) = 2.25
    # C_delay = 0
    c = path_cost(**four_steps(), weights=W)
    assert isinstance(c, PathCost)
    assert c.aw == pytest.approx(5.3)
    assert c.adv == pytest.approx(2.25)
    assert c.delay == 0.0
    assert c.total == pytest.approx(7.55)
    assert c.delayed_steps == 0
    assert c.total_delay_s == 0.0
    assert isinstance(c.delayed_steps, int)


def test_hand_trajectory_matches_integrate() -> None:
    steps = four_steps()
    theta, omega = integrate(0.0, 0.0, steps["alpha_deg_s2"][:3], DT)
    assert np.allclose(theta, steps["theta_deg"], atol=1e-12)
    assert np.allclose(omega, steps["omega_deg_s"], atol=1e-12)


def test_delayed_transition_skips_aw() -> None:
    # a delay of 0.3 s before step 2: transition 1 → 2 leaves C_aw (α[1] recorded as 0),
    # C_aw = 1.1 + 0.1 = 1.2, C_delay = 5·0.3 = 1.5, total = 1.2 + 2.25 + 1.5 = 4.95
    steps = four_steps()
    steps["alpha_deg_s2"][1] = 0.0
    steps["delay_s"][2] = 0.3
    c = path_cost(**steps, weights=W)
    assert c.aw == pytest.approx(1.2)
    assert c.adv == pytest.approx(2.25)
    assert c.delay == pytest.approx(1.5)
    assert c.total == pytest.approx(4.95)
    assert c.delayed_steps == 1
    assert c.total_delay_s == pytest.approx(0.3)
    # the skip does not depend on the recorded α: it is the delay that removes the term
    steps["alpha_deg_s2"][1] = -20.0
    assert path_cost(**steps, weights=W).aw == pytest.approx(1.2)


def test_step_zero_delay_is_priced_but_skips_nothing() -> None:
    steps = four_steps()
    steps["delay_s"][0] = 0.2
    c = path_cost(**steps, weights=W)
    assert c.aw == pytest.approx(5.3)
    assert c.delay == pytest.approx(1.0)
    assert c.total == pytest.approx(8.55)
    assert c.delayed_steps == 1


def test_single_and_empty_paths() -> None:
    c = path_cost([10.0], [3.0], [7.0], [0.4], [0.0], W)
    assert (c.aw, c.adv, c.delay) == (0.0, pytest.approx(0.6), 0.0)
    c = path_cost([], [], [], [], [], W)
    assert c == PathCost(0.0, 0.0, 0.0, 0.0, 0, 0.0)


def test_edge_and_node_costs_by_hand() -> None:
    assert transition_cost(10.0, 1.0, W) == pytest.approx(1.1)
    assert node_cost(-1.0, 0.25, W) == pytest.approx(0.85)
    assert edge_cost(-20.0, -1.0, 0.25, W) == pytest.approx(4.0 + 0.1 + 0.75)
    assert delayed_edge_cost(0.3, 0.25, W) == pytest.approx(1.5 + 0.75)
    out = transition_cost(np.array([10.0, -20.0]), np.array([1.0, -1.0]), W)
    assert isinstance(out, np.ndarray)
    assert np.allclose(out, [1.1, 4.1])
    grid = edge_cost(np.array([[0.0], [10.0]]), np.array([1.0, 2.0]), 1.0, W)
    assert grid.shape == (2, 2)
    assert np.allclose(grid, [[0.1, 0.4], [1.1, 1.4]])
    assert isinstance(node_cost(1.0, 1.0, W), float)


@st.composite
def plans(draw: st.DrawFn) -> tuple[np.ndarray, ...]:
    n = draw(st.integers(1, 30))
    nums = st.floats(-100.0, 100.0)
    theta = draw(hnp.arrays(float, n, elements=nums))
    omega = draw(hnp.arrays(float, n, elements=nums))
    alpha = draw(hnp.arrays(float, n, elements=nums))
    f = draw(hnp.arrays(float, n, elements=st.floats(0.0, 1.0)))
    delay = draw(hnp.arrays(float, n, elements=st.sampled_from([0.0, 0.0, 0.0, 0.05, 1.5])))
    return theta, omega, alpha, f, delay


@settings(max_examples=150, deadline=None)
@given(plans(), st.tuples(*(st.floats(0.0, 10.0),) * 3))
def test_path_cost_equals_sum_of_edge_costs(
    plan: tuple[np.ndarray, ...], w: tuple[float, ...]
) -> None:
    theta, omega, alpha, f, delay = plan
    weights = Weights(*w)
    c = path_cost(theta, omega, alpha, f, delay, weights)
    total = (1.0 - f[0]) + weights.k_d * delay[0]
    for k in range(len(theta) - 1):
        if delay[k + 1] > 0:
            total += delayed_edge_cost(delay[k + 1], f[k + 1], weights)
        else:
            total += edge_cost(alpha[k], omega[k + 1], f[k + 1], weights)
    assert c.total == pytest.approx(total, rel=1e-12, abs=1e-9)
    assert c.total == pytest.approx(c.aw + c.adv + c.delay, rel=1e-15)
    assert c.delayed_steps == int(np.count_nonzero(delay))
    assert c.aw >= 0.0
    assert 0.0 <= c.adv <= len(theta)


def integrate_loop(theta0: float, omega0: float, alpha: np.ndarray, dt: float) -> tuple[list, list]:
    theta, omega = [theta0], [omega0]
    for a in alpha:
        theta.append(theta[-1] + omega[-1] * dt + a * dt * dt / 2)
        omega.append(omega[-1] + a * dt)
    return theta, omega


@settings(max_examples=150, deadline=None)
@given(
    st.floats(-1e4, 1e4),
    st.floats(-100.0, 100.0),
    hnp.arrays(float, st.integers(0, 200), elements=st.floats(-50.0, 50.0)),
    st.floats(0.001, 1.0),
)
def test_integrate_matches_loop(theta0: float, omega0: float, alpha: np.ndarray, dt: float) -> None:
    theta, omega = integrate(theta0, omega0, alpha, dt)
    theta_ref, omega_ref = integrate_loop(theta0, omega0, alpha, dt)
    assert theta.shape == omega.shape == (len(alpha) + 1,)
    assert theta[0] == theta0
    assert omega[0] == omega0
    scale = abs(theta0) + (abs(omega0) + 50.0 * len(alpha) * dt) * len(alpha) * dt + 1.0
    assert np.allclose(theta, theta_ref, rtol=0, atol=1e-12 * scale * (1 + len(alpha)))
    assert np.allclose(
        omega, omega_ref, rtol=0, atol=1e-12 * (abs(omega0) + 50.0 * len(alpha) * dt + 1)
    )


def test_integrate_batch_of_rays() -> None:
    rng = np.random.default_rng(1)
    alpha = rng.uniform(-20, 20, (5, 7))  # 5 rays, 7 steps
    theta0 = np.arange(5.0)
    theta, omega = integrate(theta0, 2.0, alpha, DT)
    assert theta.shape == omega.shape == (5, 8)
    for r in range(5):
        th, om = integrate_loop(theta0[r], 2.0, alpha[r], DT)
        assert np.allclose(theta[r], th, atol=1e-12)
        assert np.allclose(omega[r], om, atol=1e-12)
    # constant acceleration: the closed form θ0 + ω0·t + α·t²/2
    theta, omega = integrate(1.0, 2.0, np.full(10, 3.0), DT)
    t = DT * np.arange(11)
    assert np.allclose(theta, 1.0 + 2.0 * t + 1.5 * t * t, atol=1e-12)
    assert np.allclose(omega, 2.0 + 3.0 * t, atol=1e-12)


# --------------------------------------------------------------------------- bad input

ARRAYS = ("theta_deg", "omega_deg_s", "alpha_deg_s2", "f", "delay_s")


@pytest.mark.parametrize("name", ARRAYS)
def test_mismatched_length_names_argument(name: str) -> None:
    steps = four_steps()
    steps[name] = steps[name][:3] if name != "theta_deg" else np.zeros(5)
    with pytest.raises(ValueError, match="theta_deg" if name == "theta_deg" else name):
        path_cost(**steps, weights=W)


@pytest.mark.parametrize("name", ARRAYS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_names_argument(name: str, bad: float) -> None:
    steps = four_steps()
    steps[name] = steps[name].copy()
    steps[name][2] = bad
    with pytest.raises(ValueError, match=rf"{name}\[2\]"):
        path_cost(**steps, weights=W)


@pytest.mark.parametrize("name", ARRAYS)
def test_not_one_dimensional_names_argument(name: str) -> None:
    steps = four_steps()
    steps[name] = steps[name].reshape(2, 2)
    with pytest.raises(ValueError, match=name):
        path_cost(**steps, weights=W)


@pytest.mark.parametrize("value", [-1e-9, 1.0 + 1e-9, 2.0])
def test_f_out_of_range(value: float) -> None:
    steps = four_steps()
    steps["f"][1] = value
    with pytest.raises(ValueError, match=r"f\[1\]"):
        path_cost(**steps, weights=W)


def test_negative_delay() -> None:
    steps = four_steps()
    steps["delay_s"][3] = -0.1
    with pytest.raises(ValueError, match=r"delay_s\[3\]"):
        path_cost(**steps, weights=W)


@pytest.mark.parametrize(
    ("weights", "name"),
    [
        (Weights(-1.0, 0.1, 5.0), "k_a"),
        (Weights(0.01, math.nan, 5.0), "k_w"),
        (Weights(0.01, 0.1, math.inf), "k_d"),
        (Weights(0.01, 0.1, "5"), "k_d"),  # type: ignore[arg-type]
    ],
)
def test_bad_weights(weights: Weights, name: str) -> None:
    with pytest.raises(ValueError, match=rf"weights\.{name}"):
        path_cost(**four_steps(), weights=weights)


def test_non_numeric_array() -> None:
    steps = four_steps()
    steps["f"] = ["a", "b", "c", "d"]  # type: ignore[assignment]
    with pytest.raises(ValueError, match="f"):
        path_cost(**steps, weights=W)


@pytest.mark.parametrize(
    ("args", "name"),
    [
        ((0.0, 0.0, 1.0, 0.1), "alpha"),  # a scalar, not a sequence
        ((0.0, 0.0, [1.0, math.nan], 0.1), "alpha"),
        ((0.0, 0.0, [1.0], -0.1), "dt"),
        ((0.0, 0.0, [1.0], math.nan), "dt"),
        ((math.nan, 0.0, [1.0], 0.1), "theta0"),
        ((0.0, math.inf, [1.0], 0.1), "omega0"),
    ],
)
def test_integrate_bad_input(args: tuple, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        integrate(*args)
