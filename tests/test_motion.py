"""Tests of scand.motion: time-optimal double-integrator motion, feasible durations, delays."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from scand.cost import integrate
from scand.motion import (
    Profile,
    blocked_interval,
    delay_for,
    feasible_duration,
    min_time,
    periodic_delta,
    profile,
)

# --------------------------------------------------------------------------- strategies

limits = st.tuples(
    st.floats(0.5, 200.0),  # v_max
    st.floats(0.5, 200.0),  # a_max
)
positions = st.floats(-1000.0, 1000.0, allow_subnormal=False)
fractions = st.floats(-1.0, 1.0, allow_subnormal=False)


# on a grid: realistic magnitudes, exact zeros, exact ±v_max and exact D = D_direct cases
grid_limits = st.tuples(
    st.integers(5, 2000).map(lambda i: i / 10), st.integers(5, 2000).map(lambda i: i / 10)
)
grid_positions = st.integers(-(10**6), 10**6).map(lambda i: i / 1000)
grid_fractions = st.integers(-1000, 1000).map(lambda i: i / 1000)


@st.composite
def problems(
    draw: st.DrawFn, grid: bool = False
) -> tuple[float, float, float, float, float, float]:
    """(x0, v0, x1, v1, v_max, a_max) with |v0|, |v1| ≤ v_max (boundaries included).

    ``grid=False`` draws arbitrary floats (round-off stress), ``grid=True`` draws on a fine grid
    (for comparisons against grid-based brute force, which cannot resolve 1e-300 distances).
    """
    lim, pos, frac = (
        (grid_limits, grid_positions, grid_fractions) if grid else (limits, positions, fractions)
    )
    v_max, a_max = draw(lim)
    v0 = draw(frac) * v_max
    v1 = draw(frac) * v_max
    return draw(pos), v0, draw(pos), v1, v_max, a_max


def x_scale(
    x0: float, v0: float, x1: float, v1: float, v_max: float, a_max: float, T: float = 0.0
) -> float:
    """Size of the terms whose round-off reaches a position (the scale of motion.RTOL)."""
    speeds = abs(v0) + abs(v1)
    return abs(x0) + abs(x1) + (v_max + speeds) * (T + speeds / a_max)


# --------------------------------------------------------------------------- brute force


def three_phase(v0: float, v1: float, a_max: float, vc: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """Displacement of accelerate-to-vc, cruise tc, accelerate-to-v1, summed phase by phase."""
    t1 = np.abs(vc - v0) / a_max
    t3 = np.abs(v1 - vc) / a_max
    return 0.5 * (v0 + vc) * t1 + vc * tc + 0.5 * (vc + v1) * t3


def brute_min_time(x0: float, v0: float, x1: float, v1: float, v_max: float, a_max: float) -> float:
    """Smallest three-phase duration over a dense grid of cruise speeds (tc solved from D)."""
    D = x1 - x0
    near_zero = np.geomspace(1e-13 * v_max, v_max, 3000)
    vc = np.concatenate((np.linspace(-v_max, v_max, 20001), near_zero, -near_zero, [v0, v1]))
    accel_time = (np.abs(vc - v0) + np.abs(v1 - vc)) / a_max
    remaining = D - three_phase(v0, v1, a_max, vc, np.zeros_like(vc))
    exact = np.abs(remaining) <= 1e-14 * x_scale(x0, v0, x1, v1, v_max, a_max)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tc = np.where(exact, 0.0, np.where(vc != 0.0, remaining / vc, -1.0))
    ok = tc >= 0.0
    return float(np.min(accel_time[ok] + tc[ok]))


def brute_range(v0: float, v1: float, v_max: float, a_max: float, T: float) -> tuple[float, float]:
    """Smallest and largest three-phase displacement of duration exactly T (grid over vc)."""
    vc = np.concatenate((np.linspace(-v_max, v_max, 4001), [v0, v1]))
    tc = T - (np.abs(vc - v0) + np.abs(v1 - vc)) / a_max
    ok = tc >= -1e-12 * (1 + T)
    tc = np.maximum(tc, 0.0)
    if not np.any(ok):
        return math.inf, -math.inf
    x = three_phase(v0, v1, a_max, vc[ok], tc[ok])
    return float(x.min()), float(x.max())


def check_profile(
    p: Profile, x1: float, v1: float, v_max: float, a_max: float, scale: float
) -> None:
    """The profile ends at (x1, v1) and never exceeds the limits (checked densely)."""
    for duration, accel in p.phases:
        assert duration > 0.0
        assert abs(accel) <= a_max * (1 + 1e-12)
    x_end, v_end = p.end_state()
    assert x_end == pytest.approx(x1, abs=1e-8 * scale)
    assert v_end == pytest.approx(v1, abs=1e-9 * (v_max + a_max * p.total_time))
    t = np.linspace(0.0, p.total_time, 257)
    x, v, a = p.sample(t)
    assert np.all(np.abs(v) <= v_max * (1 + 1e-9))
    assert np.all(np.abs(a) <= a_max * (1 + 1e-12))
    # the sampled motion is consistent: x integrates v (trapezoid error ≤ a_max·h²/4 at a kink)
    h = np.diff(t)
    err = np.abs(np.diff(x) - 0.5 * (v[1:] + v[:-1]) * h)
    assert np.all(err <= a_max * h * h / 4 * (1 + 1e-9) + 1e-9 * scale)


# --------------------------------------------------------------------------- hand-computed


def test_rest_to_rest_trapezoid() -> None:
    # cruise at 30 deg/s: 90/30 + 30/20
    assert min_time(0.0, 0.0, 90.0, 0.0, 30.0, 20.0) == pytest.approx(4.5, rel=1e-14)
    assert min_time(0.0, 0.0, -90.0, 0.0, 30.0, 20.0) == pytest.approx(4.5, rel=1e-14)


def test_rest_to_rest_triangle() -> None:
    # 10 deg < v²/a = 45 deg: never reaches 30 deg/s, t = 2·√(D/a)
    assert min_time(0.0, 0.0, 10.0, 0.0, 30.0, 20.0) == pytest.approx(
        2 * math.sqrt(10 / 20), rel=1e-14
    )
    # the boundary case D = v²/a: both formulas give 3 s
    assert min_time(5.0, 0.0, 50.0, 0.0, 30.0, 20.0) == pytest.approx(3.0, rel=1e-14)


def test_same_direction_speeds() -> None:
    # 10 → 30 deg/s (1 s, 20 deg), cruise, 30 → 20 deg/s (0.5 s, 12.5 deg): cruise 67.5/30 = 2.25 s
    assert min_time(0.0, 10.0, 100.0, 20.0, 30.0, 20.0) == pytest.approx(3.75, rel=1e-14)


def test_at_v_max_keeps_cruising() -> None:
    assert min_time(0.0, 30.0, 30.0, 30.0, 30.0, 20.0) == pytest.approx(1.0, rel=1e-14)
    assert min_time(0.0, -30.0, -60.0, -30.0, 30.0, 20.0) == pytest.approx(2.0, rel=1e-14)


def test_overshoot_and_come_back() -> None:
    # moving at 30 deg/s, stop 10 deg ahead: the stopping distance is 22.5 deg, so it overshoots,
    # reverses to −√(450 − 200) and comes back: T = (30 + 2·√250)/20
    assert min_time(0.0, 30.0, 10.0, 0.0, 30.0, 20.0) == pytest.approx(
        (30 + 2 * math.sqrt(250)) / 20
    )
    # moving backwards at 5, end 1 ahead at −5: reverse to √26 and back
    assert min_time(0.0, -5.0, 1.0, -5.0, 10.0, 1.0) == pytest.approx(2 * math.sqrt(26) + 10)


def test_zero_distance_different_speeds() -> None:
    # 0 → 10 deg/s at the same angle: back up to −√50, then accelerate to 10
    assert min_time(0.0, 0.0, 0.0, 10.0, 10.0, 1.0) == pytest.approx(10 + 2 * math.sqrt(50))
    assert min_time(3.0, 2.0, 3.0, 2.0, 10.0, 1.0) == 0.0


def test_direct_single_phase() -> None:
    # exactly one constant-acceleration phase: D = (v0 + v1)/2 · (v1 − v0)/a
    assert min_time(0.0, 0.0, 2.5, 5.0, 10.0, 5.0) == pytest.approx(1.0, rel=1e-14)
    p = profile(0.0, 0.0, 2.5, 5.0, 10.0, 5.0)
    assert p.phases == ((1.0, 5.0),)


def test_profile_phases_rest_to_rest() -> None:
    p = profile(0.0, 0.0, 90.0, 0.0, 30.0, 20.0)
    assert p.phases == ((1.5, 20.0), (1.5, 0.0), (1.5, -20.0))
    assert p.total_time == pytest.approx(4.5)
    x, v, a = p.sample(2.25)
    assert (x, v, a) == (pytest.approx(45.0), pytest.approx(30.0), 0.0)
    x, v, a = p.sample(np.array([0.0, 1.5, 4.5, 5.5]))
    assert np.allclose(x, [0.0, 22.5, 90.0, 90.0])
    assert np.allclose(v, [0.0, 30.0, 0.0, 0.0])
    assert np.allclose(a, [20.0, 0.0, 0.0, 0.0])


def test_profile_exact_duration_rest_to_rest() -> None:
    # 90 deg in 6 s: 30 = vc·(6 − vc/20)… vc² − 120 vc + 1800 = 0 → vc = 60 − √1800
    p = profile(0.0, 0.0, 90.0, 0.0, 30.0, 20.0, duration=6.0)
    vc = 60 - math.sqrt(1800)
    assert p.total_time == pytest.approx(6.0, rel=1e-12)
    assert p.phases[0] == (pytest.approx(vc / 20), 20.0)
    check_profile(p, 90.0, 0.0, 30.0, 20.0, 100.0)


def test_blocked_interval_backwards() -> None:
    # moving at −5, same place and speed: T = 0 works, then nothing until a full reversal (20 s)
    assert min_time(0.0, -5.0, 0.0, -5.0, 10.0, 1.0) == 0.0
    a, b = blocked_interval(0.0, -5.0, 0.0, -5.0, 10.0, 1.0)
    assert (a, b) == (pytest.approx(0.0), pytest.approx(20.0))
    assert not feasible_duration(0.0, -5.0, 0.0, -5.0, 10.0, 1.0, 10.0)
    assert feasible_duration(0.0, -5.0, 0.0, -5.0, 10.0, 1.0, 20.0)
    assert feasible_duration(0.0, -5.0, 0.0, -5.0, 10.0, 1.0, 25.0)
    with pytest.raises(ValueError, match="duration"):
        profile(0.0, -5.0, 0.0, -5.0, 10.0, 1.0, duration=10.0)
    check_profile(
        profile(0.0, -5.0, 0.0, -5.0, 10.0, 1.0, duration=25.0), 0.0, -5.0, 10.0, 1.0, 100
    )
    assert delay_for(0.0, -5.0, 0.0, -5.0, 0.1, 10.0, 1.0) == pytest.approx(19.9)


def test_blocked_interval_forwards() -> None:
    # moving at 5, 0.1 ahead at 5: fast window [T_min, T_a], then blocked until a reversal
    t_min = min_time(0.0, 5.0, 0.1, 5.0, 10.0, 1.0)
    a, b = blocked_interval(0.0, 5.0, 0.1, 5.0, 10.0, 1.0)
    assert t_min == pytest.approx(2 * math.sqrt(25.1) - 10)
    assert a == pytest.approx(10 - 2 * math.sqrt(24.9))
    assert b == pytest.approx(10 + 2 * math.sqrt(24.9))
    assert t_min < a < b
    for T, ok in ((0.5 * (t_min + a), True), (1.0, False), (b + 1.0, True)):
        assert feasible_duration(0.0, 5.0, 0.1, 5.0, 10.0, 1.0, T) is ok
    assert delay_for(0.0, 5.0, 0.1, 5.0, 1.0, 10.0, 1.0) == pytest.approx(b - 1.0)


def test_no_blocked_interval_rest_to_rest() -> None:
    a, b = blocked_interval(0.0, 0.0, 90.0, 0.0, 30.0, 20.0)
    assert math.isnan(a)
    assert math.isnan(b)


def test_delay_when_target_too_far() -> None:
    # 10 deg from rest needs √2 s; a 0.1 s step needs 1.3142 s more
    d = delay_for(0.0, 0.0, 10.0, 0.0, 0.1, 30.0, 20.0)
    assert d == pytest.approx(math.sqrt(2) - 0.1)
    assert d > 0
    assert feasible_duration(0.0, 0.0, 10.0, 0.0, 30.0, 20.0, 0.1 + d)
    # a speed change larger than α_max·Δt also needs a delay
    assert delay_for(0.0, 0.0, 0.1, 3.0, 0.1, 30.0, 20.0) > 0


def test_delay_for_step_zero_uses_dt_zero() -> None:
    assert delay_for(0.0, 0.0, 0.0, 0.0, 0.0, 30.0, 20.0) == 0.0
    assert delay_for(0.0, 0.0, 90.0, 0.0, 0.0, 30.0, 20.0) == pytest.approx(4.5)


def test_vectorised_matches_scalar() -> None:
    rng = np.random.default_rng(7)
    n = 200
    V = rng.uniform(1, 50, n)
    A = rng.uniform(1, 50, n)
    x0, x1 = rng.uniform(-100, 100, (2, n))
    v0, v1 = rng.uniform(-1, 1, (2, n)) * V
    T = rng.uniform(0, 10, n)
    tm = min_time(x0, v0, x1, v1, V, A)
    fe = feasible_duration(x0, v0, x1, v1, V, A, T)
    de = delay_for(x0, v0, x1, v1, T, V, A)
    ga, gb = blocked_interval(x0, v0, x1, v1, V, A)
    assert isinstance(tm, np.ndarray)
    assert tm.shape == (n,)
    for i in range(n):
        args = (x0[i], v0[i], x1[i], v1[i], V[i], A[i])
        assert tm[i] == min_time(*args)
        assert fe[i] == feasible_duration(*args, T[i])
        assert de[i] == delay_for(x0[i], v0[i], x1[i], v1[i], T[i], V[i], A[i])
        a, b = blocked_interval(*args)
        assert (math.isnan(a) and math.isnan(ga[i])) or a == ga[i]
        assert (math.isnan(b) and math.isnan(gb[i])) or b == gb[i]
    assert isinstance(min_time(0.0, 0.0, 1.0, 0.0, 1.0, 1.0), float)
    assert isinstance(feasible_duration(0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 3.0), bool)
    # broadcasting a scalar against an array
    assert min_time(0.0, 0.0, np.array([10.0, 90.0]), 0.0, 30.0, 20.0) == pytest.approx(
        [math.sqrt(2), 4.5]
    )


# --------------------------------------------------------------------------- properties


@settings(max_examples=150, deadline=None)
@given(problems())
def test_min_time_profile_reaches_goal_within_limits(prob: tuple[float, ...]) -> None:
    x0, v0, x1, v1, V, A = prob
    T = min_time(*prob)
    p = profile(*prob)
    assert p.total_time == pytest.approx(T, rel=1e-12, abs=1e-12)
    check_profile(p, x1, v1, V, A, x_scale(x0, v0, x1, v1, V, A, T))
    assert feasible_duration(*prob, T)


@settings(max_examples=100, deadline=None)
@given(problems(grid=True))
def test_min_time_against_brute_force(prob: tuple[float, ...]) -> None:
    T = min_time(*prob)
    T_bf = brute_min_time(*prob)
    assert T_bf >= T - 1e-9 * (1 + T)
    assert T_bf <= T * (1 + 1e-3) + 1e-9


@settings(max_examples=150, deadline=None)
@given(problems(), st.floats(0.0, 50.0))
def test_exact_duration_profiles(prob: tuple[float, ...], extra: float) -> None:
    x0, v0, x1, v1, V, A = prob
    T = min_time(*prob) + extra
    a, b = blocked_interval(*prob)
    ok = feasible_duration(*prob, T)
    if ok:
        p = profile(*prob, duration=T)
        assert p.total_time == pytest.approx(T, rel=1e-12, abs=1e-12)
        check_profile(p, x1, v1, V, A, x_scale(x0, v0, x1, v1, V, A, T))
    else:
        assert a < T < b
        with pytest.raises(ValueError, match="not feasible"):
            profile(*prob, duration=T)


@settings(max_examples=150, deadline=None)
@given(problems(grid=True), st.floats(0.0, 30.0))
def test_feasible_duration_against_brute_force(prob: tuple[float, ...], T: float) -> None:
    x0, v0, x1, v1, V, A = prob
    D = x1 - x0
    lo, hi = brute_range(v0, v1, V, A, T)
    margin = 1e-6 * x_scale(x0, v0, x1, v1, V, A, T) + T * 2.02 * V / 4000  # + grid resolution
    assume(abs(A * T - abs(v1 - v0)) > 1e-6 * (V + A * T))  # not at the speed-change boundary
    if lo + margin < D < hi - margin:
        assert feasible_duration(*prob, T)
    elif lo - margin > D or hi + margin < D:
        assert not feasible_duration(*prob, T)


@settings(max_examples=150, deadline=None)
@given(problems(grid=True))
def test_symmetries(prob: tuple[float, ...]) -> None:
    x0, v0, x1, v1, V, A = prob
    T = min_time(*prob)
    tol = 1e-9 * (1 + T)
    # mirror image, time reversal, translation
    assert min_time(-x0, -v0, -x1, -v1, V, A) == pytest.approx(T, abs=tol)
    assert min_time(x1, -v1, x0, -v0, V, A) == pytest.approx(T, abs=tol)
    assume(abs(x1 - x0 - (v0 + v1) * abs(v1 - v0) / (2 * A)) > 1e-6 * x_scale(x0, v0, x1, v1, V, A))
    assert min_time(x0 + 123.0, v0, x1 + 123.0, v1, V, A) == pytest.approx(T, abs=tol)


@settings(max_examples=150, deadline=None)
@given(grid_positions, grid_positions, limits, st.floats(1.0, 4.0))
def test_rest_to_rest_monotonic(d1: float, d2: float, lim: tuple[float, float], k: float) -> None:
    V, A = lim
    near, far = sorted((abs(d1), abs(d2)))
    assert min_time(0.0, 0.0, near, 0.0, V, A) <= min_time(0.0, 0.0, far, 0.0, V, A)
    T = min_time(0.0, 0.0, far, 0.0, V, A)
    assert min_time(0.0, 0.0, far, 0.0, k * V, A) <= T * (1 + 1e-12)
    assert min_time(0.0, 0.0, far, 0.0, V, k * A) <= T * (1 + 1e-12)


@settings(max_examples=150, deadline=None)
@given(problems(grid=True), st.floats(1.0, 4.0))
def test_larger_limits_never_slower(prob: tuple[float, ...], k: float) -> None:
    x0, v0, x1, v1, V, A = prob
    assume(abs(x1 - x0 - (v0 + v1) * abs(v1 - v0) / (2 * A)) > 1e-6 * x_scale(x0, v0, x1, v1, V, A))
    assume(
        abs(x1 - x0 - (v0 + v1) * abs(v1 - v0) / (2 * k * A)) > 1e-6 * x_scale(x0, v0, x1, v1, V, A)
    )
    T = min_time(*prob)
    assert min_time(x0, v0, x1, v1, V, k * A) <= T * (1 + 1e-9) + 1e-12
    assert min_time(x0, v0, x1, v1, k * V, A) <= T * (1 + 1e-9) + 1e-12


@st.composite
def table_steps(draw: st.DrawFn) -> tuple[float, float, float, float, float, float, float]:
    """One eq. 34–35 step with |α| ≤ α_max and both speeds within ±ω_max (boundaries included)."""
    w_max, a_max = draw(limits)
    dt = draw(st.floats(0.001, 1.0))
    w0 = draw(fractions) * w_max
    lo = max(-a_max, (-w_max - w0) / dt)
    hi = min(a_max, (w_max - w0) / dt)
    alpha = lo + (hi - lo) * draw(st.floats(0.0, 1.0))
    th0 = draw(st.floats(-1e5, 1e5))
    th1 = th0 + w0 * dt + alpha * dt * dt / 2
    w1 = w0 + alpha * dt
    return th0, w0, th1, w1, dt, w_max, a_max


@settings(max_examples=300, deadline=None)
@given(table_steps())
def test_eq34_35_steps_need_no_delay(step: tuple[float, ...]) -> None:
    th0, w0, th1, w1, dt, w_max, a_max = step
    assert delay_for(th0, w0, th1, w1, dt, w_max, a_max) == 0.0
    assert feasible_duration(th0, w0, th1, w1, w_max, a_max, dt)
    check_profile(
        profile(th0, w0, th1, w1, w_max, a_max, duration=dt),
        th1,
        w1,
        w_max,
        a_max,
        x_scale(th0, w0, th1, w1, w_max, a_max, dt),
    )


def test_integrated_paths_need_no_delay() -> None:
    rng = np.random.default_rng(3)
    w_max, a_max, dt = 30.0, 20.0, 0.1
    alpha = np.empty(500)
    w = 5.0
    for k in range(alpha.size):  # keep |ω| ≤ ω_max, sometimes at the limits exactly
        lo, hi = max(-a_max, (-w_max - w) / dt), min(a_max, (w_max - w) / dt)
        alpha[k] = rng.choice([lo, hi, rng.uniform(lo, hi)])
        w += alpha[k] * dt
    theta, omega = integrate(3000.0, 5.0, alpha, dt)
    omega = np.clip(omega, -w_max, w_max)
    d = delay_for(theta[:-1], omega[:-1], theta[1:], omega[1:], dt, w_max, a_max)
    assert np.all(d == 0.0)


@settings(max_examples=200, deadline=None)
@given(problems(grid=True), st.floats(0.0, 2.0))
def test_delay_is_smallest_feasible(prob: tuple[float, ...], dt: float) -> None:
    x0, v0, x1, v1, V, A = prob
    d = delay_for(x0, v0, x1, v1, dt, V, A)
    assert d >= 0.0
    assert feasible_duration(*prob, dt + d)
    if d > 0.0:
        assert not feasible_duration(*prob, dt)
        # halfway there it is clearly infeasible (independent brute-force range)
        T = dt + 0.5 * d
        lo, hi = brute_range(v0, v1, V, A, T)
        margin = 1e-6 * x_scale(x0, v0, x1, v1, V, A, T) + T * 2.02 * V / 4000
        assert not (lo + margin < x1 - x0 < hi - margin)


@settings(max_examples=100, deadline=None)
@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_periodic_delta_range(a: float, b: float) -> None:
    r = periodic_delta(a, b)
    assert -180.0 - 1e-9 <= r <= 180.0 + 1e-9
    turns = (a - b - r) / 360.0
    assert turns == pytest.approx(round(turns), abs=1e-9)


def test_periodic_delta_values() -> None:
    assert periodic_delta(10.0, 350.0) == pytest.approx(20.0)
    assert periodic_delta(350.0, 10.0) == pytest.approx(-20.0)
    assert periodic_delta(725.0, 0.0) == pytest.approx(5.0)
    assert periodic_delta(math.pi, 0.0, period=2 * math.pi) == pytest.approx(-math.pi)
    out = periodic_delta(np.array([0.0, 90.0, 270.0]), 0.0)
    assert np.allclose(out, [0.0, 90.0, -90.0])


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"v0": 31.0}, "v0"),
        ({"v1": -31.0}, "v1"),
        ({"v_max": 0.0}, "v_max"),
        ({"v_max": -1.0}, "v_max"),
        ({"a_max": 0.0}, "a_max"),
        ({"a_max": math.inf}, "a_max"),
        ({"x0": math.nan}, "x0"),
        ({"x1": math.inf}, "x1"),
        ({"v0": math.nan}, "v0"),
        ({"x1": "far"}, "x1"),
        ({"x1": np.array([1.0, math.nan])}, "x1"),
    ],
)
def test_min_time_bad_input(kwargs: dict[str, object], name: str) -> None:
    args: dict[str, object] = {
        "x0": 0.0,
        "v0": 0.0,
        "x1": 90.0,
        "v1": 0.0,
        "v_max": 30.0,
        "a_max": 20.0,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        min_time(**args)  # type: ignore[arg-type]
    if not isinstance(kwargs.get("x1"), np.ndarray):
        with pytest.raises(ValueError, match=name):
            profile(**args)  # type: ignore[arg-type]


def test_speed_at_limit_with_round_off_is_accepted() -> None:
    assert min_time(0.0, 30.0 * (1 + 1e-12), 30.0, 30.0, 30.0, 20.0) == pytest.approx(1.0)


def test_profile_bad_duration() -> None:
    with pytest.raises(ValueError, match="duration"):
        profile(0.0, 0.0, 90.0, 0.0, 30.0, 20.0, duration=-1.0)
    with pytest.raises(ValueError, match="duration"):
        profile(0.0, 0.0, 90.0, 0.0, 30.0, 20.0, duration=4.0)  # shorter than 4.5 s
    with pytest.raises(ValueError, match="duration"):
        profile(0.0, 0.0, 90.0, 0.0, 30.0, 20.0, duration=math.nan)
    with pytest.raises(ValueError, match="x1"):
        profile(0.0, 0.0, np.array([1.0, 2.0]), 0.0, 30.0, 20.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="t must"):
        profile(0.0, 0.0, 90.0, 0.0, 30.0, 20.0).sample(-1.0)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"dt": -0.1}, "dt"),
        ({"dt": math.nan}, "dt"),
        ({"omega_prev": 40.0}, "omega_prev"),
        ({"omega_next": -40.0}, "omega_next"),
        ({"theta_prev": math.nan}, "theta_prev"),
        ({"theta_next": math.inf}, "theta_next"),
        ({"omega_max": 0.0}, "omega_max"),
        ({"alpha_max": -2.0}, "alpha_max"),
    ],
)
def test_delay_for_bad_input(kwargs: dict[str, object], name: str) -> None:
    args: dict[str, object] = {
        "theta_prev": 0.0,
        "omega_prev": 0.0,
        "theta_next": 1.0,
        "omega_next": 0.0,
        "dt": 0.1,
        "omega_max": 30.0,
        "alpha_max": 20.0,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        delay_for(**args)  # type: ignore[arg-type]


def test_feasible_duration_and_periodic_bad_input() -> None:
    with pytest.raises(ValueError, match="T"):
        feasible_duration(0.0, 0.0, 1.0, 0.0, 30.0, 20.0, -1.0)
    with pytest.raises(ValueError, match="period"):
        periodic_delta(0.0, 1.0, period=0.0)
    with pytest.raises(ValueError, match="theta_to"):
        periodic_delta(math.nan, 1.0)
