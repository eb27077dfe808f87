"""Tests of the singularity factor (scand.singularity)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scand import config
from scand.body import body_points
from scand.kinematics import fk, ik, viper_s650
from scand.singularity import (
    SingularityParams,
    elbow_phi,
    singularity_factor,
    singularity_factor_from,
    singularity_terms,
)

ARM = viper_s650()
PARAMS = SingularityParams.from_config(config.SingularityConfig())
FLOOR = PARAMS.floor

#: Far from every singularity: wrist bent 60°, elbow well bent, wrist centre far from J1.
Q_FAR = np.deg2rad([10.0, -60.0, 150.0, 20.0, 60.0, 0.0])


def _smooth(x: float) -> float:
    t = min(max(x, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def test_params_from_config_and_validation() -> None:
    assert PARAMS.wrist == pytest.approx(math.radians(10.0))
    assert PARAMS.elbow == pytest.approx(math.radians(10.0))
    assert PARAMS.shoulder_mm == 60.0
    assert FLOOR == 0.05
    with pytest.raises(ValueError, match="floor"):
        SingularityParams(floor=0.0)
    with pytest.raises(ValueError, match="shoulder"):
        SingularityParams(shoulder_mm=-1.0)
    with pytest.raises(ValueError, match="wrist"):
        SingularityParams(wrist=0.0)


def test_far_from_singularities_is_one() -> None:
    assert singularity_factor(ARM, Q_FAR, PARAMS) == pytest.approx(1.0)
    assert all(t == pytest.approx(1.0) for t in singularity_terms(ARM, Q_FAR, PARAMS))


@pytest.mark.parametrize("q5_deg", [0.0, 180.0, -180.0])
def test_wrist_singularity(q5_deg: float) -> None:
    q = Q_FAR.copy()
    q[4] = math.radians(q5_deg)
    wrist, elbow, shoulder = singularity_terms(ARM, q, PARAMS)
    assert wrist == pytest.approx(FLOOR, abs=1e-12)
    assert elbow == pytest.approx(1.0)
    assert shoulder == pytest.approx(1.0)
    assert singularity_factor(ARM, q, PARAMS) == pytest.approx(FLOOR, abs=1e-12)


def test_wrist_term_in_the_band_by_hand() -> None:
    q = Q_FAR.copy()
    q[4] = math.radians(4.0)
    x = math.sin(math.radians(4.0)) / math.sin(math.radians(10.0))
    expected = FLOOR + (1.0 - FLOOR) * _smooth(x)
    assert singularity_terms(ARM, q, PARAMS)[0] == pytest.approx(expected)
    q[4] = math.radians(-12.0)  # beyond the band, either side
    assert singularity_terms(ARM, q, PARAMS)[0] == pytest.approx(1.0)


def test_elbow_stretched() -> None:
    phi = elbow_phi(ARM)
    assert math.degrees(phi) == pytest.approx(90.0 + math.degrees(math.atan2(90.0, 295.0)))
    q = Q_FAR.copy()
    q[2] = phi  # θ3 = φ: shoulder–wrist distance at its largest
    P = body_points(ARM, q, 0.0)
    reach = np.linalg.norm(P[4] - P[1])
    assert reach == pytest.approx(270.0 + math.hypot(90.0, 295.0))
    assert singularity_terms(ARM, q, PARAMS)[1] == pytest.approx(FLOOR, abs=1e-12)
    q[2] = phi + math.radians(5.0)
    x = math.sin(math.radians(5.0)) / math.sin(math.radians(10.0))
    assert singularity_terms(ARM, q, PARAMS)[1] == pytest.approx(FLOOR + (1 - FLOOR) * _smooth(x))


def test_wrist_centre_over_the_j1_axis() -> None:
    # A flange pose with its wrist centre on the J1 axis (x = y = 0), reached by the IK.
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 720.0 + ARM.d[5]]
    q, valid = ik(ARM, T, "lefty-above-noflip")
    assert valid
    P = body_points(ARM, q, 0.0)
    assert math.hypot(P[4][0], P[4][1]) == pytest.approx(0.0, abs=1e-9)
    shoulder = singularity_terms(ARM, q, PARAMS)[2]
    assert shoulder == pytest.approx(FLOOR, abs=1e-9)
    factor = singularity_factor(ARM, q, PARAMS)
    assert FLOOR**3 <= factor <= FLOOR + 1e-9


def test_rho_is_the_wrist_centres_distance_from_the_j1_axis() -> None:
    rng = np.random.default_rng(7)
    q = rng.uniform(ARM.limits[:, 0], ARM.limits[:, 1], (500, 6))
    P = body_points(ARM, q, 0.0)
    rho = np.hypot(P[:, 4, 0], P[:, 4, 1])
    x = np.minimum(rho / PARAMS.shoulder_mm, 1.0)
    expected = FLOOR + (1 - FLOOR) * x * x * (3 - 2 * x)
    np.testing.assert_allclose(singularity_terms(ARM, q, PARAMS)[2], expected, atol=1e-9)


def test_never_zero_never_above_one_and_consistent() -> None:
    rng = np.random.default_rng(11)
    q = rng.uniform(-math.pi, math.pi, (5000, 6))
    q[:500, 4] = 0.0  # exactly singular wrists
    q[500:1000, 2] = elbow_phi(ARM)  # exactly stretched elbows
    f = singularity_factor(ARM, q, PARAMS)
    assert f.shape == (5000,)
    assert np.all(f >= FLOOR**3)
    assert np.all(f <= 1.0)
    assert np.all(f[:1000] <= FLOOR + 1e-12)
    w, e, s = singularity_terms(ARM, q, PARAMS)
    np.testing.assert_allclose(f, w * e * s, rtol=1e-12)
    th = q + ARM.offsets
    P = body_points(ARM, q, 0.0)
    prim = singularity_factor_from(np.abs(np.sin(th[:, 4])),
                                   np.abs(np.sin(th[:, 2] - elbow_phi(ARM))),
                                   np.hypot(P[:, 4, 0], P[:, 4, 1]), PARAMS)
    np.testing.assert_allclose(prim, f, rtol=1e-9)


def test_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        singularity_factor(ARM, np.zeros(5), PARAMS)
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        singularity_terms(ARM, 0.0, PARAMS)


def test_the_flange_pose_does_not_matter_only_q() -> None:
    """The factor is a function of q: the same q from FK and back through IK gives it again."""
    T = fk(ARM, Q_FAR)
    q, valid = ik(ARM, T, "lefty-above-noflip")
    assert valid
    assert singularity_factor(ARM, q, PARAMS) == pytest.approx(
        singularity_factor(ARM, Q_FAR, PARAMS))
