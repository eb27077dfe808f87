"""Tests of scand.config: defaults, partial configs, error reporting, plan-file header."""

import json
import math
import pickle
import tomllib
from importlib import resources
from pathlib import Path

import msgspec
import numpy as np
import pytest

from scand.config import (
    CONFIGURATIONS,
    Box,
    CellConfig,
    Config,
    ConfigError,
    Cylinder,
    Sphere,
    cell_from_header,
    cell_header,
    default_config,
    load_config,
    loads_config,
)

REPO = Path(__file__).resolve().parents[1]
ETC = REPO / "etc" / "scand.toml"

SPEC_DH = [[75, 335, -90], [270, 0, 0], [-90, 0, 90], [0, 295, -90], [0, 0, 90], [0, 80, 0]]
SPEC_LIMITS = [[-170, 170], [-190, 45], [-29, 256], [-190, 190], [-120, 120], [-360, 360]]
SPEC_SPEEDS = [328, 300, 375, 375, 375, 600]


def error_of(text: str) -> ConfigError:
    """The ConfigError that loading ``text`` raises (fails the test if none)."""
    with pytest.raises(ConfigError) as info:
        loads_config(text, source="test.toml")
    err = info.value
    assert "\n" not in str(err)
    assert str(err) == f"test.toml: {err.key}: {err.reason}"
    return err


def cell_text(body: str) -> str:
    return f"[cell]\n{body}\n"


# ------------------------------------------------------------------- defaults


def test_packaged_default_is_etc_file_byte_for_byte() -> None:
    packaged = resources.files("scand").joinpath("data/scand.toml").read_bytes()
    assert packaged == ETC.read_bytes()


def test_defaults_match_spec() -> None:
    cell = load_config().cell
    assert [list(r) for r in cell.dh] == SPEC_DH
    assert [list(r) for r in cell.joint_limits] == SPEC_LIMITS
    assert list(cell.joint_speed_limits) == SPEC_SPEEDS
    assert list(cell.joint_offsets) == [0] * 6
    assert (cell.table.a_R, cell.table.d_R) == (-500, -200)
    assert cell.configuration == "lefty-above-noflip"
    assert (cell.dt, cell.omega_max, cell.alpha_max) == (0.1, 30.0, 20.0)
    assert list(cell.exponents) == [1, 1, 1, 0.5, 1, 0.1]
    np.testing.assert_array_equal(
        cell.tool_matrix(),
        np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 100], [0, 0, 0, 1]], dtype=float),
    )


def test_struct_defaults_equal_the_files() -> None:
    assert default_config() == load_config()
    assert load_config(ETC) == load_config()
    assert loads_config("") == default_config()


def test_every_key_in_the_file_has_a_unit_comment() -> None:
    for n, line in enumerate(ETC.read_text(encoding="utf-8").splitlines(), 1):
        stripped = line.strip()
        if "=" in stripped and not stripped.startswith("#") and not stripped.endswith("["):
            assert "#" in stripped, f"etc/scand.toml line {n} has no comment: {line!r}"


def test_default_daemon_sections() -> None:
    cfg = default_config()
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh.mode == "peer"
    assert not cfg.zenoh.multicast_scouting
    assert cfg.key_prefix == "scand/cell1"
    assert cfg.daemon.planner == "ray_shooting"
    assert cfg.devices.robot.driver == "sim"
    assert cfg.planners["dijkstra"] == {"n_omega": 61, "horizon": 0}
    shapes = [(o.shape, o.frame, o.name) for o in cfg.cell.obstacles]
    assert shapes == [("box", "base", "floor guard"), ("cylinder", "workpiece", "fixture")]


def test_default_floor_guard_clears_the_arm_base_and_the_table() -> None:
    cell = default_config().cell
    guard = cell.obstacles[0]
    assert isinstance(guard, Box)
    top = guard.center[2] + guard.size[2] / 2
    # The link-1 capsule starts at the base origin: radius + band must stay above the guard.
    assert top < -(cell.clearance.link_radius_mm[0] + cell.clearance.band_mm)
    table_bottom = -cell.table.d_R - cell.table.thickness
    assert top < table_bottom


# --------------------------------------------------------------- conversions


def test_radian_helpers() -> None:
    cell = default_config().cell
    dh = cell.dh_array()
    assert dh.shape == (6, 3)
    assert dh[0, 0] == 75
    assert dh[0, 1] == 335
    assert dh[0, 2] == pytest.approx(-math.pi / 2)
    assert cell.limits_rad().shape == (6, 2)
    assert cell.limits_rad()[2, 1] == pytest.approx(math.radians(256))
    assert cell.speed_limits_rad()[5] == pytest.approx(math.radians(600))
    assert cell.offsets_rad().shape == (6,)
    np.testing.assert_array_equal(cell.table_offset_mm(), [500.0, 0.0, 200.0])
    assert cell.omega_max_rad == pytest.approx(math.radians(30))
    assert cell.alpha_max_rad == pytest.approx(math.radians(20))
    assert cell.map_angle_count == 360


# ----------------------------------------------------------- partial configs


def test_partial_config_fills_defaults() -> None:
    cfg = loads_config(
        '[cell]\ndt = 0.05\n[cell.table]\na_R = -600\n[daemon]\nplanner = "dijkstra"\n'
    )
    assert cfg.cell.dt == 0.05
    assert cfg.cell.table.a_R == -600
    assert cfg.cell.table.d_R == -200  # sibling key keeps its default
    assert cfg.cell.joint_limits == default_config().cell.joint_limits
    assert cfg.daemon.planner == "dijkstra"
    assert cfg.zenoh == default_config().zenoh
    assert cfg.devices == default_config().devices


def test_planner_options_merge_over_defaults() -> None:
    cfg = loads_config("[planners.ray_shooting]\nlookahead = 30\n[planners.thirdparty]\nx = 1\n")
    assert cfg.planners["ray_shooting"] == {"lookahead": 30, "a0": 0.5, "rho": 1.5, "c_obs": 1000.0}
    assert cfg.planners["dijkstra"] == {"n_omega": 61, "horizon": 0}
    assert cfg.planners["thirdparty"] == {"x": 1}
    opts = cfg.planner_options("ray_shooting")
    opts["lookahead"] = 0
    assert cfg.planners["ray_shooting"]["lookahead"] == 30
    # defaults are not shared between configs
    default_config().planners["dijkstra"]["n_omega"] = 3
    assert default_config().planners["dijkstra"]["n_omega"] == 61


def test_obstacles_replace_the_default_list() -> None:
    text = """
[[cell.obstacles]]
shape = "sphere"
frame = "workpiece"
name = "ball"
center = [0, 0, 50]
radius = 10
"""
    obstacles = loads_config(text).cell.obstacles
    assert obstacles == (Sphere(frame="workpiece", name="ball", center=(0, 0, 50), radius=10),)


def test_sections_are_frozen() -> None:
    cfg = default_config()
    with pytest.raises(AttributeError):
        cfg.cell.dt = 1.0  # type: ignore[misc]


def test_relative_tls_paths_resolve_against_the_config_file(tmp_path: Path) -> None:
    path = tmp_path / "scand.toml"
    path.write_text(
        '[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\n'
        '[zenoh.tls]\ncert = "certs/a.pem"\nkey = "/abs/a.key"\n',
        encoding="utf-8",
    )
    tls = load_config(path).zenoh.tls
    assert tls.cert == str(tmp_path / "certs" / "a.pem")
    assert tls.key == "/abs/a.key"


# ------------------------------------------------------------------- errors


def test_unknown_key_at_top_level() -> None:
    err = error_of("[zenhoh]\nmode = 'peer'\n")
    assert err.key == "zenhoh"
    assert "unknown key 'zenhoh'" in err.reason
    assert "zenoh" in err.reason  # the suggestion


def test_unknown_nested_section() -> None:
    err = error_of("[cell.tabel]\na_R = -500\n")
    assert err.key == "cell.tabel"
    assert "did you mean 'table'" in err.reason


def test_unknown_nested_key() -> None:
    err = error_of("[devices.table]\nbaudrat = 9600\n")
    assert err.key == "devices.table.baudrat"


def test_unknown_key_in_an_obstacle_names_its_shape_keys() -> None:
    err = error_of(
        '[[cell.obstacles]]\nshape = "sphere"\nframe = "base"\n'
        "center = [0, 0, 0]\nradius = 5\nsize = [1, 1, 1]\n"
    )
    assert err.key == "cell.obstacles[0].size"
    assert "radius" in err.reason
    assert "'size'?" not in err.reason


def test_wrong_type() -> None:
    err = error_of(cell_text('dt = "fast"'))
    assert err.key == "cell.dt"
    assert "float" in err.reason
    assert "str" in err.reason


def test_wrong_type_nested() -> None:
    assert error_of('[devices.table]\nbaudrate = "fast"\n').key == "devices.table.baudrate"
    assert error_of("[cell]\ndt = true\n").key == "cell.dt"
    assert error_of("cell = 3\n").key == "cell"


@pytest.mark.parametrize("lo_hi", ["[256, -29]", "[10, 10]"])
def test_joint_limit_lo_not_below_hi(lo_hi: str) -> None:
    limits = f"[[-170,170],[-190,45],{lo_hi},[-190,190],[-120,120],[-360,360]]"
    err = error_of(cell_text(f"joint_limits = {limits}"))
    assert err.key == "cell.joint_limits[2]"
    assert "J3" in err.reason


def test_joint_limit_beyond_two_turns() -> None:
    limits = "[[-170,170],[-190,45],[-29,256],[-190,190],[-120,120],[-800,360]]"
    assert error_of(cell_text(f"joint_limits = {limits}")).key == "cell.joint_limits[5]"


def test_joint_arrays_need_six_entries() -> None:
    assert error_of(cell_text("joint_offsets = [0, 0, 0]")).key == "cell.joint_offsets"
    assert error_of(cell_text("joint_speed_limits = [1, 1, 1, 1, 1]")).key == (
        "cell.joint_speed_limits"
    )
    assert error_of(cell_text("exponents = [1, 1, 1, 1, 1, 0]")).key == "cell.exponents[5]"
    assert error_of(cell_text("dh = [[1, 2, 3]]")).key == "cell.dh"
    assert error_of(cell_text("dh = [[1, 2, 3], [1, 2]]")).key == "cell.dh[1]"
    assert error_of(cell_text("joint_speed_limits = [1, 1, 0, 1, 1, 1]")).key == (
        "cell.joint_speed_limits[2]"
    )


TOOLS = {
    "scaled": ("[[2,0,0,0],[0,2,0,0],[0,0,2,100],[0,0,0,1]]", "cell.tool", "orthonormal"),
    "reflection": ("[[-1,0,0,0],[0,1,0,0],[0,0,1,100],[0,0,0,1]]", "cell.tool", "det"),
    "bottom row": ("[[1,0,0,0],[0,1,0,0],[0,0,1,100],[0,0,0.5,1]]", "cell.tool[3]", "0 0 0 1"),
}


@pytest.mark.parametrize("case", sorted(TOOLS))
def test_non_rigid_tool(case: str) -> None:
    matrix, key, words = TOOLS[case]
    err = error_of(cell_text(f"tool = {matrix}"))
    assert err.key == key
    assert words in err.reason


def test_rigid_rotated_tool_is_accepted() -> None:
    c, s = math.cos(0.3), math.sin(0.3)
    tool = [[c, -s, 0, 10], [s, c, 0, 0], [0, 0, 1, 100], [0, 0, 0, 1]]
    cell = loads_config(cell_text(f"tool = {json.dumps(tool)}")).cell
    np.testing.assert_allclose(cell.tool_matrix(), tool)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[cell]\ndt = nan\n", "cell.dt"),
        ("[cell.weights]\nk_a = inf\n", "cell.weights.k_a"),
        ("[cell]\nexponents = [1, 1, 1, -inf, 1, 1]\n", "cell.exponents[3]"),
        ("[planners.dijkstra]\nhorizon = nan\n", "planners.dijkstra.horizon"),
    ],
)
def test_non_finite_numbers(text: str, key: str) -> None:
    err = error_of(text)
    assert err.key == key
    assert "finite" in err.reason


def test_bad_configuration_name() -> None:
    err = error_of(cell_text('configuration = "lefty-up"'))
    assert err.key == "cell.configuration"
    assert all(name in err.reason for name in CONFIGURATIONS)


@pytest.mark.parametrize("name", CONFIGURATIONS)
def test_all_configuration_names_load(name: str) -> None:
    assert loads_config(cell_text(f'configuration = "{name}"')).cell.configuration == name


@pytest.mark.parametrize("res", ["0.7", "0", "-1"])
def test_bad_map_resolution(res: str) -> None:
    assert error_of(cell_text(f"map_resolution = {res}")).key == "cell.map_resolution"


@pytest.mark.parametrize("res", [0.1, 0.5, 2.0, 7.5])
def test_good_map_resolution(res: float) -> None:
    assert loads_config(cell_text(f"map_resolution = {res}")).cell.map_angle_count == round(
        360 / res
    )


def test_toml_syntax_error() -> None:
    err = error_of("[cell]\ndt = = 1\n")
    assert err.key == "toml"
    assert "line 2" in err.reason


def test_unknown_obstacle_shape() -> None:
    err = error_of('[[cell.obstacles]]\nshape = "cone"\nframe = "base"\n')
    assert err.key == "cell.obstacles[0].shape"
    assert "cone" in err.reason
    assert "box, cylinder, sphere" in err.reason


def test_obstacle_missing_and_bad_fields() -> None:
    assert error_of('[[cell.obstacles]]\nframe = "base"\n').key == "cell.obstacles[0].shape"
    err = error_of('[[cell.obstacles]]\nshape = "sphere"\nframe = "base"\ncenter = [0, 0, 0]\n')
    assert err.key == "cell.obstacles[0].radius"
    assert "missing" in err.reason
    text = '[[cell.obstacles]]\nshape = "box"\nframe = "base"\ncenter = [0,0,0]\nsize = [1,0,1]\n'
    assert error_of(text).key == "cell.obstacles[0].size[1]"
    text = '[[cell.obstacles]]\nshape = "sphere"\nframe = "world"\ncenter = [0,0,0]\nradius = 1\n'
    assert error_of(text).key == "cell.obstacles[0].frame"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[cell]\ndt = 0\n", "cell.dt"),
        ("[cell]\nomega_max = -1\n", "cell.omega_max"),
        ("[cell]\nalpha_max = 0\n", "cell.alpha_max"),
        ("[cell.weights]\nk_w = -0.1\n", "cell.weights.k_w"),
        ("[cell.singularity]\nfloor = 0\n", "cell.singularity.floor"),
        ("[cell.singularity]\nfloor = 1.5\n", "cell.singularity.floor"),
        ("[cell.clearance]\nband_mm = 0\n", "cell.clearance.band_mm"),
        ("[cell.table]\nradius = 0\n", "cell.table.radius"),
        ("[cell]\njoint_offsets = [0, 0, 0, 0, 0, 400]\n", "cell.joint_offsets[5]"),
        ('[cell]\nid = "a/b"\n', "cell.id"),
        ("[devices.table]\nomega_max = 10\n", "devices.table.omega_max"),
        ("[devices.table]\nalpha_max = 10\n", "devices.table.alpha_max"),
        ('[devices.table]\ndriver = "serial"\n', "devices.table.url"),
        ("[devices.robot]\nheartbeat_s = 2\n", "devices.robot.heartbeat_s"),
        ('[devices.robot]\ndriver = "usb"\n', "devices.robot.driver"),
        ("[daemon]\ndeadline_fraction = 1.0\n", "daemon.deadline_fraction"),
        ("[daemon]\ndeadline_fraction = 0\n", "daemon.deadline_fraction"),
        ("[daemon]\ncutoff_after = -1\n", "daemon.cutoff_after"),
        ("[daemon]\nrealtime_priority = 1\n", "daemon.realtime_priority"),
        ("[daemon]\nrealtime_priority = 100\n", "daemon.realtime_priority"),
        ("[daemon]\ncpu = -2\n", "daemon.cpu"),
        ('[daemon]\nlog_format = "xml"\n', "daemon.log_format"),
        ('[zenoh]\nmode = "server"\n', "zenoh.mode"),
        ('[zenoh]\nlisten = ["tcp:127.0.0.1:7447"]\n', "zenoh.listen[0]"),
        ('[zenoh]\nconnect = ["tcp/127.0.0.1:7447", "serial/x"]\n', "zenoh.connect[1]"),
        ('[zenoh]\nconnect = ["tcp/127.0.0.1"]\n', "zenoh.connect[0]"),
        ('[zenoh]\nprefix = "scand/*"\n', "zenoh.prefix"),
        ('[zenoh]\nencoding = "cbor"\n', "zenoh.encoding"),
        ('[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\n', "zenoh.tls.cert"),
        ("[zenoh.tls]\nmutual = true\n", "zenoh.tls.cert"),
        ("[planners]\nray_shooting = 3\n", "planners.ray_shooting"),
    ],
)
def test_semantic_checks(text: str, key: str) -> None:
    assert error_of(text).key == key


def test_good_endpoints() -> None:
    text = (
        '[zenoh]\nmode = "client"\n'
        'listen = ["udp/0.0.0.0:7447", "unixsock-stream//tmp/scand.sock", "ws/[::1]:8000"]\n'
        'connect = ["tcp/robot-cell.local:7447", "quic/10.0.0.2:7447"]\n'
        '[zenoh.tls]\nroot_ca = "/etc/ca.pem"\n'
    )
    assert loads_config(text).zenoh.mode == "client"


def test_missing_file() -> None:
    with pytest.raises(ConfigError) as info:
        load_config("/nonexistent/scand.toml")
    assert info.value.key == "file"
    assert info.value.source == "/nonexistent/scand.toml"


def test_config_error_is_a_value_error_and_pickles() -> None:
    err = ConfigError("a.toml", "cell.dt", "must be\n > 0")
    assert isinstance(err, ValueError)
    assert str(err) == "a.toml: cell.dt: must be > 0"
    again = pickle.loads(pickle.dumps(err))
    assert (again.source, again.key, again.reason) == (err.source, err.key, err.reason)


# ------------------------------------------------------------- plan header


def test_cell_header_round_trip() -> None:
    cell = default_config().cell
    header = cell_header(cell)
    assert cell_from_header(header) == cell
    # the header is plain JSON and survives a JSON round trip too
    assert cell_from_header(json.loads(json.dumps(header))) == cell


def test_cell_header_round_trip_non_default() -> None:
    text = """
[cell]
id = "cellB"
configuration = "righty-below-flip"
joint_offsets = [0, -90, 90, 0, 0, 0]
tool = [[0, -1, 0, 1.5], [1, 0, 0, -2.25], [0, 0, 1, 123.456], [0, 0, 0, 1]]
[cell.weights]
k_d = 0.1
[[cell.obstacles]]
shape = "sphere"
frame = "base"
center = [1, 2, 3]
radius = 4
[[cell.obstacles]]
shape = "cylinder"
frame = "workpiece"
center = [0, 0, 0]
radius = 1
height = 2
"""
    cell = loads_config(text).cell
    header = json.loads(json.dumps(cell_header(cell)))
    back = cell_from_header(header)
    assert back == cell
    assert isinstance(back.obstacles[1], Cylinder)


def test_cell_header_has_the_spec_keys() -> None:
    header = cell_header(default_config().cell)
    spec_keys = {
        "dh", "joint_offsets", "joint_limits", "joint_speed_limits", "tool", "table",
        "configuration", "dt", "omega_max", "alpha_max", "exponents", "weights",
        "obstacles", "singularity",
    }  # fmt: skip
    assert spec_keys <= set(header)
    assert header["table"]["a_R"] == -500
    assert header["table"]["d_R"] == -200
    assert header["obstacles"][0]["shape"] == "box"
    assert set(header["clearance"]) == {
        "band_mm", "link_radius_mm", "probe_radius_mm", "probe_length_mm",
    }  # fmt: skip
    assert header["dh"] == SPEC_DH
    assert isinstance(header["dh"], list)
    assert isinstance(header["dh"][0], list)


def test_cell_from_header_validates() -> None:
    header = cell_header(default_config().cell)
    header["joint_limits"][4] = [100, -100]
    with pytest.raises(ConfigError) as info:
        cell_from_header(header)
    assert info.value.key == "cell.joint_limits[4]"
    header = cell_header(default_config().cell)
    header["dtt"] = 1
    with pytest.raises(ConfigError) as info:
        cell_from_header(header)
    assert info.value.key == "cell.dtt"
    header = cell_header(default_config().cell)
    header["dt"] = float("nan")
    with pytest.raises(ConfigError) as info:
        cell_from_header(header)
    assert info.value.key == "cell.dt"


def test_cell_from_header_fills_missing_keys() -> None:
    cell = cell_from_header({"dt": 0.2})
    assert cell.dt == 0.2
    assert cell.dh == CellConfig().dh


def test_config_encodes_to_plain_data() -> None:
    data = msgspec.to_builtins(default_config())
    assert isinstance(msgspec.convert(data, Config), Config)
    tomllib.loads(ETC.read_text(encoding="utf-8"))  # the file itself is valid TOML
