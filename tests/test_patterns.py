"""Tests of scand.patterns (scan-pattern generators) and the ``scand toolpath`` command.

Geometry is checked independently of the generators: the measured spot is found by
intersecting the laser ray (from the probe along its z axis) with the workpiece surface.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from scand import patterns as pt
from scand.cli import main
from scand.toolpath import poses_array, read_toolpath

FloatArray = np.ndarray

# --------------------------------------------------------------------------- helpers


def _rotations_ok(T: FloatArray) -> None:
    R = T[:, :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    assert err < 1e-12
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-12)
    assert np.array_equal(T[:, 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (len(T), 4)))


def _x_axis_smooth(T: FloatArray, max_deg: float = 20.0) -> None:
    """No flips: consecutive probe x axes turn by less than ``max_deg``."""
    x = T[:, :3, 0]
    cos = np.clip(np.einsum("ij,ij->i", x[:-1], x[1:]), -1.0, 1.0)
    assert np.degrees(np.arccos(cos)).max() < max_deg


def _ray_sphere(T: FloatArray, centre: FloatArray, radius: float) -> FloatArray:
    """Distance along each probe's z axis to its first hit on the sphere (nan: a miss)."""
    p, z = T[:, :3, 3], T[:, :3, 2]
    rel = p - centre
    b = np.einsum("ij,ij->i", z, rel)
    disc = b**2 - (np.einsum("ij,ij->i", rel, rel) - radius**2)
    return np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0.0)), np.nan)


def _spots(T: FloatArray, standoff: float) -> FloatArray:
    return T[:, :3, 3] + standoff * T[:, :3, 2]


def _spacing(T: FloatArray, standoff: float) -> FloatArray:
    return np.linalg.norm(np.diff(_spots(T, standoff), axis=0), axis=1)


def _longitudes_cover_circle(xy: FloatArray, max_gap_deg: float) -> None:
    """The longitudes of points ``(n, 2)`` go all the way around: every circular gap between
    sorted longitudes is below ``max_gap_deg`` and the path's unwrapped travel is ≥ 360° minus
    that gap."""
    lon = np.sort(np.degrees(np.arctan2(xy[:, 1], xy[:, 0])))
    gaps = np.diff(np.concatenate([lon, [lon[0] + 360.0]]))
    assert gaps.max() < max_gap_deg
    travel = np.unwrap(np.arctan2(xy[:, 1], xy[:, 0]))
    assert np.degrees(travel.max() - travel.min()) >= 360.0 - max_gap_deg


# --------------------------------------------------------------------------- spherical


@pytest.mark.parametrize("mode", ["meridians", "spiral"])
def test_spherical_looks_at_the_centre_from_standoff(mode: str) -> None:
    r, h, s = 60.0, 80.0, 150.0
    T = pt.spherical(radius=r, height=h, standoff=s, mode=mode)
    _rotations_ok(T)
    centre = np.array([0.0, 0.0, h])
    # The laser ray hits the sphere at standoff, and the z axis points at the centre.
    assert np.allclose(_ray_sphere(T, centre, r), s, atol=1e-9)
    to_centre = centre - T[:, :3, 3]
    to_centre /= np.linalg.norm(to_centre, axis=1, keepdims=True)
    assert np.allclose(T[:, :3, 2], to_centre, atol=1e-12)
    # The probe stands r + standoff from the centre; x axis horizontal, smooth.
    assert np.allclose(np.linalg.norm(T[:, :3, 3] - centre, axis=1), r + s)
    assert np.allclose(T[:, 2, 0], 0.0, atol=1e-12)
    _x_axis_smooth(T)


@pytest.mark.parametrize("mode", ["meridians", "spiral"])
def test_spherical_goes_all_the_way_around(mode: str) -> None:
    r, h, s, density = 60.0, 80.0, 150.0, 10.0
    T = pt.spherical(radius=r, height=h, standoff=s, density=density, mode=mode,
                    lat_top=75.0, lat_bottom=-10.0)
    spot = _spots(T, s)
    _longitudes_cover_circle(spot[:, :2], max_gap_deg=math.degrees(density / r) + 1.0)
    lat = np.degrees(np.arcsin((spot[:, 2] - h) / r))
    assert lat.max() == pytest.approx(75.0, abs=1.0)
    assert lat.min() == pytest.approx(-10.0, abs=1.0)


def test_spherical_first_location_faces_the_robot() -> None:
    """Default start longitude 180°: the probe is on W's −x side, toward the robot at θ = 0."""
    T = pt.spherical()
    assert T[0, 0, 3] < 0.0
    assert abs(T[0, 1, 3]) < 1e-9


def test_spherical_at_latitude_10_is_the_eq12_family() -> None:
    """A spiral point at latitude 10°, longitude 180°, centre 50 mm up and radius + standoff
    250 mm has eq. 12's orientation (ypr = 0, 100, 90)."""
    T = pt.spherical(radius=100.0, height=50.0, standoff=150.0, lat_top=10.0,
                    lat_bottom=-10.0, mode="spiral", start_longitude=180.0)
    eq12 = pt.hold()[0]
    assert np.allclose(T[0], eq12, atol=1e-9)


def test_spiral_spacing_is_speed_dt() -> None:
    s, speed, dt = 150.0, 40.0, 0.1
    T = pt.spherical(standoff=s, speed=speed, dt=dt, mode="spiral")
    # Arc length speed · dt; the chord is shorter by (arc / ρ)² / 24 on a turn of radius ρ
    # (ρ = 60 cos 75° = 15.5 mm at the top: 0.3 %).
    assert np.allclose(_spacing(T, s), speed * dt, rtol=5e-3)


def test_meridians_spacing_is_speed_dt_except_at_turns() -> None:
    s, speed, dt = 150.0, 50.0, 0.1
    d = _spacing(pt.spherical(standoff=s, speed=speed, dt=dt), s)
    step = speed * dt
    assert d.max() <= step * (1 + 1e-6)
    # Where the path turns the chord is shorter: near the top the connection between two
    # meridians (60 cos 75° · 360°/38 = 2.6 mm) is shorter than a step, so a chord may span
    # a U-turn.
    assert d.min() >= 0.4 * step
    assert np.mean(np.abs(d - step) < 2e-3 * step) > 0.9


# --------------------------------------------------------------------------- cylindrical


@pytest.mark.parametrize("mode", ["helix", "rings"])
def test_cylindrical_geometry(mode: str) -> None:
    r, H, s, margin = 50.0, 120.0, 150.0, 10.0
    T = pt.cylindrical(radius=r, height=H, standoff=s, margin=margin, mode=mode)
    _rotations_ok(T)
    p, z = T[:, :3, 3], T[:, :3, 2]
    # Horizontal laser axis pointing at the cylinder's axis.
    assert np.allclose(z[:, 2], 0.0, atol=1e-12)
    radial = p[:, :2] / np.linalg.norm(p[:, :2], axis=1, keepdims=True)
    assert np.allclose(z[:, :2], -radial, atol=1e-12)
    # Standoff: the probe is r + s from the axis, so the ray hits the side after s.
    assert np.allclose(np.linalg.norm(p[:, :2], axis=1) - r, s, atol=1e-9)
    spot = _spots(T, s)
    assert np.allclose(np.linalg.norm(spot[:, :2], axis=1), r)
    assert spot[:, 2].min() >= margin - 1e-9
    assert spot[:, 2].max() <= H - margin + 1e-9
    assert spot[0, 2] == pytest.approx(H - margin)  # from the top down
    _x_axis_smooth(T)
    _longitudes_cover_circle(spot[:, :2], max_gap_deg=5.0)


def test_helix_spacing_and_pitch() -> None:
    r, s, density, speed, dt = 50.0, 150.0, 10.0, 30.0, 0.1
    T = pt.cylindrical(radius=r, standoff=s, density=density, speed=speed, dt=dt)
    assert np.allclose(_spacing(T, s), speed * dt, rtol=1e-3)
    spot = _spots(T, s)
    turn = np.unwrap(np.arctan2(spot[:, 1], spot[:, 0]))
    slope = np.polyfit(turn, spot[:, 2], 1)[0]  # mm per rad
    assert -slope * 2 * math.pi == pytest.approx(density, rel=1e-6)


def test_rings_are_density_apart() -> None:
    s, density = 150.0, 20.0
    spot = _spots(pt.cylindrical(standoff=s, density=density, mode="rings"), s)
    heights = np.unique(np.round(spot[:, 2], 6))
    rings = [z for z in heights if np.sum(np.isclose(spot[:, 2], z)) > 5]
    assert np.allclose(np.diff(rings), density)


# --------------------------------------------------------------------------- zigzag


def test_zigzag_points_straight_down_from_standoff() -> None:
    L, W, H, s, density = 150.0, 100.0, 60.0, 120.0, 10.0
    T = pt.zigzag(length=L, width=W, height=H, standoff=s, density=density)
    _rotations_ok(T)
    assert np.allclose(T[:, :3, 2], [0.0, 0.0, -1.0], atol=1e-15)
    assert np.allclose(T[:, 2, 3] - H, s)
    spot = _spots(T, s)
    assert np.allclose(spot[:, 2], H)
    assert np.all(np.abs(spot[:, 0]) <= L / 2 + 1e-9)
    assert np.all(np.abs(spot[:, 1]) <= W / 2 + 1e-9)
    _x_axis_smooth(T, max_deg=1e-6)
    # Passes along x, density apart, covering the width.
    ys = np.unique(np.round(spot[:, 1], 9))
    passes = [y for y in ys if np.sum(np.isclose(spot[:, 1], y)) > 3]
    assert len(passes) == math.floor(W / density)
    assert np.allclose(np.diff(passes), density)
    assert passes[0] == pytest.approx(-W / 2 + density / 2)
    # Each pass covers the whole length (to one spacing).
    on_first = np.isclose(spot[:, 1], passes[0])
    assert np.ptp(spot[on_first, 0]) >= L - 50.0 * 0.1


def test_zigzag_spacing_is_speed_dt_except_at_turns() -> None:
    s, speed, dt = 150.0, 50.0, 0.1
    d = _spacing(pt.zigzag(standoff=s, speed=speed, dt=dt), s)
    step = speed * dt
    assert d.max() <= step * (1 + 1e-9)
    assert d.min() >= step / math.sqrt(2) - 1e-9
    assert np.mean(np.isclose(d, step, rtol=1e-9)) > 0.9


@pytest.mark.parametrize("tilt", [30.0, -20.0, 0.0, 60.0])
def test_zigzag_tilted_angle_and_standoff(tilt: float) -> None:
    H, s = 60.0, 150.0
    T = pt.zigzag_tilted(height=H, standoff=s, tilt=tilt)
    _rotations_ok(T)
    z = T[:, :3, 2]
    angle = np.degrees(np.arccos(np.clip(-z[:, 2], -1.0, 1.0)))
    assert np.allclose(angle, abs(tilt), atol=1e-9)
    assert np.allclose(z[:, 0], 0.0, atol=1e-15)  # tilted about the pass direction x
    # The ray reaches the top plane z = H after exactly the standoff.
    t_hit = (H - T[:, 2, 3]) / z[:, 2]
    assert np.allclose(t_hit, s)
    # Same spots as the straight-down raster.
    straight = pt.zigzag(height=H, standoff=s)
    assert np.allclose(_spots(T, s), _spots(straight, s))
    _x_axis_smooth(T, max_deg=1e-6)


# --------------------------------------------------------------------------- hold (eq. 12)


def test_hold_is_eq12() -> None:
    a = math.radians(100.0)
    # T(0,0,50)·Ry(100°)·Rz(90°)·T(0,0,-250), computed by hand.
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R = Ry @ Rz
    position = np.array([-250.0 * math.sin(a), 0.0, 50.0 - 250.0 * math.cos(a)])
    T = pt.hold(steps=7)
    assert T.shape == (7, 4, 4)
    for k in range(7):
        assert np.allclose(T[k, :3, :3], R, atol=1e-15)
        assert np.allclose(T[k, :3, 3], position, atol=1e-12)
    assert np.array_equal(T[0], T[-1])
    # The probe looks at the point 50 mm up the table axis from 250 mm.
    assert np.allclose(_spots(T, 250.0), [0.0, 0.0, 50.0], atol=1e-12)


def test_hold_parameters() -> None:
    T = pt.hold(height=80.0, pitch=90.0, roll=0.0, yaw=0.0, distance=200.0, steps=3)
    assert np.allclose(T[0, :3, 3], [-200.0, 0.0, 80.0])
    assert np.allclose(T[0, :3, 2], [1.0, 0.0, 0.0], atol=1e-15)


# --------------------------------------------------------------------------- steps, registry


@pytest.mark.parametrize("name", ["spherical", "cylindrical", "zigzag", "zigzag_tilted"])
def test_steps_fixes_the_count_and_spans_the_path(name: str) -> None:
    s = pt.DEFAULT_STANDOFF
    fine = pt.generate(name, speed=5.0)  # spots 0.5 mm apart: the path to 0.5 mm
    fitted = pt.generate(name, steps=57)
    assert fitted.shape == (57, 4, 4)
    assert np.allclose(fitted[0], fine[0])
    # The last location is the path's end, and the locations are evenly spaced by arc length
    # (found on the fine path: the arc length up to each fitted spot's nearest fine spot).
    spots, fine_spots = _spots(fitted, s), _spots(fine, s)
    assert np.linalg.norm(spots[-1] - fine_spots[-1]) <= 0.5 + 1e-9
    arc = np.concatenate([[0.0], np.cumsum(_spacing(fine, s))])
    nearest = np.linalg.norm(spots[:, None, :] - fine_spots[None, :, :], axis=-1).argmin(axis=1)
    at = arc[nearest]
    assert np.allclose(np.diff(at), at[-1] / 56, atol=1.0)


def test_registry_and_generate() -> None:
    assert set(pt.PATTERNS) == {"spherical", "cylindrical", "zigzag", "zigzag_tilted", "hold"}
    assert set(pt.DESCRIPTIONS) == set(pt.PATTERNS)
    assert np.array_equal(pt.generate("zigzag", density=20.0), pt.zigzag(density=20.0))
    with pytest.raises(ValueError, match="unknown pattern 'bogus'"):
        pt.generate("bogus")
    with pytest.raises(ValueError, match="no parameter 'tilt'"):
        pt.generate("spherical", tilt=10.0)
    assert pt.pattern_parameters("zigzag_tilted")["tilt"] == 30.0


def test_builtin_paths() -> None:
    paths = pt.builtin_paths()
    assert set(paths) == set(pt.PATTERNS)
    for T in paths.values():
        assert T.shape == (200, 4, 4)
        _rotations_ok(T)
    short = pt.builtin_paths(dt=0.05, steps=40)
    assert all(T.shape == (40, 4, 4) for T in short.values())
    # The spherical and cylindrical ones go once around.
    for name in ("spherical", "cylindrical"):
        spot = _spots(paths[name], pt.DEFAULT_STANDOFF)
        _longitudes_cover_circle(spot[:, :2], max_gap_deg=30.0)


def test_builtin_paths_are_reachable_in_the_default_cell() -> None:
    """Every built-in location is reachable at some table angle (default cell, default arm
    configuration); the sphere and the cylinder are not reachable all at one angle."""
    from scand.config import default_config
    from scand.kinematics import Arm, Table, inrange

    cell = default_config().cell
    arm = Arm.from_dh(cell.dh, cell.joint_offsets, cell.joint_limits,
                      cell.joint_speed_limits, cell.tool)
    table = Table(cell.table.a_R, cell.table.d_R)
    theta = np.deg2rad(np.arange(-180.0, 180.0, 2.0))
    for name, T in pt.builtin_paths().items():
        ok = inrange(arm, table, theta, T, cell.configuration)
        assert ok.any(axis=0).all(), name
        if name in ("spherical", "cylindrical"):
            assert not ok.all(axis=1).any(), name  # the table has to turn
        if name in ("zigzag", "hold"):
            assert not ok[90].all(), name  # θ = 0 does not reach all of it


# --------------------------------------------------------------------------- bad parameters


BAD: list[tuple[Callable[..., FloatArray], dict[str, object], str]] = [
    (pt.spherical, {"standoff": 60.0}, "standoff"),
    (pt.spherical, {"standoff": 251.0}, "standoff"),
    (pt.zigzag, {"standoff": float("nan")}, "standoff"),
    (pt.cylindrical, {"standoff": "150"}, "standoff"),
    (pt.spherical, {"radius": 0.0}, "radius"),
    (pt.cylindrical, {"radius": -5.0}, "radius"),
    (pt.cylindrical, {"height": 0.0}, "height"),
    (pt.zigzag, {"height": -1.0}, "height"),
    (pt.zigzag, {"length": 0.0}, "length"),
    (pt.zigzag, {"width": float("inf")}, "width"),
    (pt.zigzag, {"density": 0.0}, "density"),
    (pt.spherical, {"speed": -1.0}, "speed"),
    (pt.spherical, {"speed": 1e-6}, "speed"),  # too many locations
    (pt.zigzag, {"dt": 0.0}, "dt"),
    (pt.zigzag, {"speed": 10.0, "steps": 10}, "speed or steps"),
    (pt.zigzag, {"steps": 1}, "steps"),
    (pt.zigzag, {"steps": 2.5}, "steps"),
    (pt.zigzag_tilted, {"tilt": 90.0}, "tilt"),
    (pt.spherical, {"lat_top": 90.0}, "lat_top"),
    (pt.spherical, {"lat_bottom": 80.0}, "lat_bottom"),
    (pt.spherical, {"lat_bottom": -60.0, "height": 20.0}, "lat_bottom"),
    (pt.spherical, {"mode": "rings"}, "mode"),
    (pt.cylindrical, {"margin": 70.0}, "margin"),
    (pt.cylindrical, {"mode": "spiral"}, "mode"),
    (pt.hold, {"distance": 300.0}, "distance"),
    (pt.hold, {"steps": 0}, "steps"),
    (pt.hold, {"pitch": float("nan")}, "pitch"),
    (pt.hold, {"dt": -0.1}, "dt"),
]


@pytest.mark.parametrize(("func", "kwargs", "name"), BAD)
def test_bad_parameters_raise_naming_them(
    func: Callable[..., FloatArray], kwargs: dict[str, object], name: str
) -> None:
    with pytest.raises(ValueError, match=name):
        func(**kwargs)


def test_standoff_range_is_inclusive() -> None:
    for s in pt.STANDOFF_RANGE:
        assert len(pt.zigzag(standoff=s)) > 0


# --------------------------------------------------------------------------- locations


def test_to_locations_matrix_form() -> None:
    T = pt.zigzag(steps=5)
    locs = pt.to_locations(T, path_id="top", dt=0.1)
    assert [loc.seq for loc in locs] == [0, 1, 2, 3, 4]
    assert [loc.end for loc in locs] == [False] * 4 + [True]
    assert all(loc.path == "top" for loc in locs)
    assert [loc.t for loc in locs] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert all(loc.xyz is None and loc.ypr is None for loc in locs)
    assert np.array_equal(poses_array(locs), T)


def test_to_locations_ypr_form() -> None:
    for T in (pt.spherical(steps=50), pt.zigzag(steps=20), pt.hold(steps=2)):
        locs = pt.to_locations(T, form="ypr")
        assert all(loc.T is None and loc.t is None and loc.path is None for loc in locs)
        assert np.allclose(poses_array(locs), T, atol=1e-9)
    assert pt.to_locations(pt.hold(steps=1), form="ypr")[0].ypr == pytest.approx([0, 100, 90])


# --------------------------------------------------------------------------- the CLI


def test_cli_round_trip_through_a_file(tmp_path: Path) -> None:
    out = tmp_path / "sphere.jsonl"
    assert main(["toolpath", "spherical", "--path-id", "s1", "--time", "-o", str(out)]) == 0
    path = read_toolpath(out, dt=0.1)
    assert path.path_id == "s1"
    assert path.locations[-1].end
    assert np.array_equal(path.poses, pt.spherical())


def test_cli_round_trip_through_stdout(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    args = ["toolpath", "cylindrical", "--radius", "40", "--height", "100", "--density", "15",
            "--speed", "30", "--standoff", "120", "--mode", "rings"]
    assert main(args) == 0
    text = capsys.readouterr().out
    first = json.loads(text.splitlines()[0])
    assert first["seq"] == 0
    assert "T" in first
    f = tmp_path / "c.jsonl"
    f.write_text(text)
    expected = pt.cylindrical(radius=40.0, height=100.0, density=15.0, speed=30.0,
                             standoff=120.0, mode="rings")
    assert np.array_equal(read_toolpath(f, dt=0.1).poses, expected)


def test_cli_ypr_form_and_steps(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["toolpath", "zigzag_tilted", "--tilt", "20", "--steps", "30",
                 "--form", "ypr", "--dt", "0.05", "--time"]) == 0
    f = tmp_path / "z.jsonl"
    f.write_text(capsys.readouterr().out)
    path = read_toolpath(f, dt=0.05)
    assert len(path) == 30
    assert np.allclose(path.poses, pt.zigzag_tilted(tilt=20.0, steps=30, dt=0.05), atol=1e-9)


def test_cli_hold(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["toolpath", "hold", "--steps", "3", "--form", "ypr"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 3
    assert lines[0]["ypr"] == pytest.approx([0.0, 100.0, 90.0])
    assert lines[-1]["end"] is True


def test_cli_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["toolpath", "--list"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in out] == list(pt.PATTERNS)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["spherical", "--standoff", "300"], "standoff"),
        (["zigzag", "--density", "-1"], "density"),
        (["zigzag_tilted", "--tilt", "95"], "tilt"),
        (["spherical", "--tilt", "10"], "--tilt"),
        (["zigzag", "--speed", "10", "--steps", "5"], "--steps"),
        (["nonesuch"], "nonesuch"),
        ([], "PATTERN"),
        (["hold", "--path-id", ""], "--path-id"),
    ],
)
def test_cli_bad_parameters(
    capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    assert main(["toolpath", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err.strip()
    assert "\n" not in err
    assert needle in err


@pytest.mark.parametrize(
    ("args", "needle"),
    [(["zigzag", "--standoff", "abc"], "--standoff"), (["hold", "--steps", "2.5"], "--steps"),
     (["zigzag", "--speed", "nan"], "--speed")],
)
def test_cli_unparsable_values(
    capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["toolpath", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert needle in err


def test_cli_unwritable_output(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    target = tmp_path / "missing" / "x.jsonl"
    assert main(["toolpath", "hold", "-o", str(target)]) == 1
    assert "cannot write" in capsys.readouterr().err
