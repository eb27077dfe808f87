"""Configuration of the cell and the daemon: typed sections, TOML loading, validation.

Every section is a frozen ``msgspec.Struct`` whose defaults equal ``etc/scand.toml``
(also packaged as ``scand/data/scand.toml``), so a config file gives only what it
changes. Values are in interface units — millimetres, degrees, seconds — exactly as
written in the file; the ``CellConfig`` helpers hand the maths numpy arrays in
radians and millimetres.

A config is validated once, at load: TOML syntax, unknown keys, types, finiteness
and the semantic checks of each section. Any failure raises ``ConfigError``, whose
``str()`` is one line ``"{source}: {key}: {reason}"`` with ``key`` the dotted path of
the offending value (``cell.joint_limits[2]``, ``devices.table.baudrate``).

This module reads the config file and nothing else; it imports no Zenoh.
"""

import copy
import difflib
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Iterator, Mapping
from importlib import resources
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import msgspec
import numpy as np

__all__ = [
    "ACL_MESSAGES",
    "CONFIGURATIONS",
    "DEFAULT_PLANNERS",
    "ENDPOINT_PROTOCOLS",
    "AccessControlConfig",
    "AclPolicy",
    "AclRule",
    "AclSubject",
    "Box",
    "CellConfig",
    "ClearanceConfig",
    "Config",
    "ConfigError",
    "Cylinder",
    "DaemonConfig",
    "DevicesConfig",
    "Obstacle",
    "ProbeLinkConfig",
    "RobotLinkConfig",
    "SingularityConfig",
    "Sphere",
    "TableConfig",
    "TableLinkConfig",
    "TlsConfig",
    "Weights",
    "ZenohConfig",
    "cell_from_header",
    "cell_header",
    "default_config",
    "load_config",
    "loads_config",
]

# --------------------------------------------------------------------------- types

Configuration = Literal[
    "lefty-above-noflip",
    "lefty-above-flip",
    "lefty-below-noflip",
    "lefty-below-flip",
    "righty-above-noflip",
    "righty-above-flip",
    "righty-below-noflip",
    "righty-below-flip",
]
"""Arm configuration name: shoulder {lefty,righty} × elbow {above,below} × wrist {noflip,flip}."""

CONFIGURATIONS: tuple[str, ...] = get_args(Configuration)
"""The eight arm configuration names."""

Frame = Literal["base", "workpiece"]
ZenohMode = Literal["peer", "client", "router"]
Encoding = Literal["json", "msgpack"]
LogFormat = Literal["auto", "json", "console"]
RobotDriver = Literal["sim", "tcp"]
SerialDriver = Literal["sim", "serial"]

ENDPOINT_PROTOCOLS: tuple[str, ...] = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws")
"""Zenoh endpoint protocols accepted in ``zenoh.listen`` and ``zenoh.connect``."""

Vec3 = tuple[float, float, float]
DHRow = tuple[float, float, float]
Limit = tuple[float, float]
Row4 = tuple[float, float, float, float]
Matrix4 = tuple[Row4, Row4, Row4, Row4]

N_JOINTS = 6
MAX_WAKEUP_LATENCY_US = 1_000_000
"""µs, the longest ``daemon.wakeup_latency_us`` (a longer one asks for nothing useful)."""
_JOINT_BOUND_DEG = 720.0  # |lo|, |hi|, |lo + offset|, |hi + offset| stay within two turns
_OFFSET_BOUND_DEG = 360.0
_RIGID_TOL = 1e-6  # max|RᵀR − I| of the tool rotation, as for toolpath locations
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")  # cell id and plugin names: one Zenoh key chunk


class _Section(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of every config section: immutable, keyword-only, unknown keys rejected."""


# ---------------------------------------------------------------------------- cell


class TableConfig(_Section, kw_only=True):
    """The rotary table (eq. 2): ``T_R(θ) = T(-a_R, 0, -d_R) · Rz(θ)`` in the base frame B.

    The workpiece frame W has its origin on the rotation axis at the table surface;
    the table disc (an obstacle) occupies ``-thickness ≤ z ≤ 0``, ``r ≤ radius`` in W.
    """

    # a_R, d_R keep the paper's names (eq. 2), which are also the file's keys.
    a_R: float = -500.0  # mm, minus the x of the table axis in B
    d_R: float = -200.0  # mm, minus the z of the table surface in B
    radius: float = 250.0  # mm, table disc radius
    thickness: float = 40.0  # mm, table disc thickness below the surface


class Weights(_Section, kw_only=True):
    """Cost weights of eqs. 36–38, in interface units."""

    k_a: float = 0.001  # 1/(deg/s²)², weight of α² in C_aw
    k_w: float = 0.0001  # 1/(deg/s)², weight of ω² in C_aw
    k_d: float = 10.0  # 1/s, weight of the delays in C_delay


class SingularityConfig(_Section, kw_only=True):
    """Bands of the singularity factor (section 3.6); the factor never drops below ``floor``."""

    wrist_deg: float = 10.0  # deg, band of |q5| around the wrist singularity q5 = 0
    elbow_deg: float = 10.0  # deg, band around the stretched elbow
    shoulder_mm: float = 60.0  # mm, band of the wrist-centre distance from the J1 axis
    floor: float = 0.05  # 1, minimum of the factor, in (0, 1]


class ClearanceConfig(_Section, kw_only=True):
    """Parameters of the obstacle-clearance factor: 1 beyond ``band_mm``, 0 on contact."""

    band_mm: float = 30.0  # mm, distance beyond which the factor is 1
    link_radius_mm: tuple[float, ...] = (60.0, 60.0, 50.0, 45.0, 40.0, 35.0)  # mm, links 1..6
    probe_radius_mm: float = 30.0  # mm, capsule radius of the probe
    probe_length_mm: float = 100.0  # mm, probe capsule length from the flange along tool z


class _Obstacle(_Section, kw_only=True, tag_field="shape"):
    """Base of the obstacle shapes; the TOML/JSON key ``shape`` selects the subclass."""

    frame: Frame  # "base": fixed in B; "workpiece": fixed in W, turns with the table
    name: str = ""  # free text, used in messages

    @property
    def shape(self) -> str:
        """The shape tag: ``"box"``, ``"cylinder"`` or ``"sphere"``."""
        return typing.cast(str, type(self).__struct_config__.tag)


class Box(_Obstacle, tag="box", kw_only=True):
    """An axis-aligned box in its frame."""

    center: Vec3  # mm, centre of the box
    size: Vec3  # mm, edge lengths along the frame's x, y, z


class Cylinder(_Obstacle, tag="cylinder", kw_only=True):
    """A cylinder whose axis is the frame's z direction."""

    center: Vec3  # mm, centre of the base disc
    radius: float  # mm
    height: float  # mm, extent along +z from the base disc


class Sphere(_Obstacle, tag="sphere", kw_only=True):
    """A sphere."""

    center: Vec3  # mm
    radius: float  # mm


Obstacle = Box | Cylinder | Sphere
"""One obstacle; tagged on the ``shape`` key."""

_DEFAULT_OBSTACLES: tuple[Obstacle, ...] = (
    Box(
        frame="base",
        name="floor guard",
        center=(0.0, 0.0, -150.0),
        size=(3000.0, 3000.0, 100.0),
    ),
    Cylinder(frame="workpiece", name="fixture", center=(0.0, 0.0, 0.0), radius=40.0, height=20.0),
)


class CellConfig(_Section, kw_only=True):
    """The whole cell: arm, tool, table, limits, value function, costs and obstacles.

    Joint values are joint coordinates ``q`` (what the controller reads) in degrees;
    the DH angle is ``θ_i = q_i + offset_i``. Field names equal the keys of the plan
    file's ``"cell"`` header (``cell_header``).
    """

    id: str = "cell1"  # cell name; Zenoh prefix defaults to "scand/<id>"
    dh: tuple[DHRow, ...] = (  # standard DH rows (a mm, d mm, alpha deg), joints 1..6
        (75.0, 335.0, -90.0),
        (270.0, 0.0, 0.0),
        (-90.0, 0.0, 90.0),
        (0.0, 295.0, -90.0),
        (0.0, 0.0, 90.0),
        (0.0, 80.0, 0.0),
    )
    joint_offsets: tuple[float, ...] = (0.0,) * N_JOINTS  # deg, θ_i = q_i + offset_i
    joint_limits: tuple[Limit, ...] = (  # deg, [lo, hi] in joint coordinates
        (-170.0, 170.0),
        (-190.0, 45.0),
        (-29.0, 256.0),
        (-190.0, 190.0),
        (-120.0, 120.0),
        (-360.0, 360.0),
    )
    joint_speed_limits: tuple[float, ...] = (328.0, 300.0, 375.0, 375.0, 375.0, 600.0)  # deg/s
    tool: Matrix4 = (  # T_T, probe frame relative to the flange, translation in mm
        (1.0, 0.0, 0.0, 0.0),
        (0.0, 1.0, 0.0, 0.0),
        (0.0, 0.0, 1.0, 100.0),
        (0.0, 0.0, 0.0, 1.0),
    )
    table: TableConfig = msgspec.field(default_factory=TableConfig)
    configuration: Configuration = "lefty-above-noflip"
    dt: float = 0.1  # s, step Δt
    omega_max: float = 30.0  # deg/s, planning limit of the table speed
    alpha_max: float = 20.0  # deg/s², planning limit of the table acceleration
    exponents: tuple[float, ...] = (1.0, 1.0, 1.0, 0.5, 1.0, 0.1)  # 1, p_i of eq. 9
    weights: Weights = msgspec.field(default_factory=Weights)
    obstacles: tuple[Obstacle, ...] = _DEFAULT_OBSTACLES
    singularity: SingularityConfig = msgspec.field(default_factory=SingularityConfig)
    clearance: ClearanceConfig = msgspec.field(default_factory=ClearanceConfig)
    map_resolution: float = 1.0  # deg, angle step of configuration maps

    def dh_array(self) -> np.ndarray:
        """DH table, shape (6, 3): columns a (mm), d (mm), alpha (rad)."""
        dh = np.array(self.dh, dtype=float)
        dh[:, 2] = np.radians(dh[:, 2])
        return dh

    def offsets_rad(self) -> np.ndarray:
        """Joint offsets (rad), shape (6,): DH θ_i = q_i + offset_i."""
        return np.radians(np.array(self.joint_offsets, dtype=float))

    def limits_rad(self) -> np.ndarray:
        """Joint limits in joint coordinates q (rad), shape (6, 2): columns lo, hi."""
        return np.radians(np.array(self.joint_limits, dtype=float))

    def speed_limits_rad(self) -> np.ndarray:
        """Arm joint speed limits (rad/s), shape (6,)."""
        return np.radians(np.array(self.joint_speed_limits, dtype=float))

    def exponents_array(self) -> np.ndarray:
        """Exponents p_i of eq. 9 (dimensionless), shape (6,)."""
        return np.array(self.exponents, dtype=float)

    def tool_matrix(self) -> np.ndarray:
        """Tool transform T_T (probe in flange frame), shape (4, 4), translation in mm."""
        return np.array(self.tool, dtype=float)

    def table_offset_mm(self) -> np.ndarray:
        """Translation of T_R (mm), shape (3,): the W origin in B, ``(-a_R, 0, -d_R)``."""
        return np.array([-self.table.a_R, 0.0, -self.table.d_R], dtype=float)

    @property
    def omega_max_rad(self) -> float:
        """Planning limit of the table speed (rad/s)."""
        return math.radians(self.omega_max)

    @property
    def alpha_max_rad(self) -> float:
        """Planning limit of the table acceleration (rad/s²)."""
        return math.radians(self.alpha_max)

    @property
    def map_resolution_rad(self) -> float:
        """Angle step of the configuration maps (rad)."""
        return math.radians(self.map_resolution)

    @property
    def map_angle_count(self) -> int:
        """Number of table angles in one configuration-map column: 360 / map_resolution."""
        return round(360.0 / self.map_resolution)


# -------------------------------------------------------------------------- zenoh


class TlsConfig(_Section, kw_only=True):
    """TLS files for ``tls/`` and ``quic/`` endpoints; empty strings mean off.

    ``load_config`` resolves relative paths against the config file's directory.
    """

    root_ca: str = ""  # path to the CA certificate (PEM)
    cert: str = ""  # path to this node's certificate (PEM)
    key: str = ""  # path to this node's private key (PEM)
    mutual: bool = False  # require and check the peer's certificate


AclPermission = Literal["allow", "deny"]
AclMessage = Literal[
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
"""A Zenoh 1.x message kind an access-control rule filters."""
AclFlow = Literal["ingress", "egress"]
AclLinkProtocol = Literal[
    "tcp", "udp", "tls", "quic", "serial", "unixpipe", "unixsock-stream", "vsock", "ws"
]

ACL_MESSAGES: tuple[str, ...] = get_args(AclMessage)
"""The message kinds of ``zenoh.access_control.rules[i].messages``."""


class AclRule(_Section, kw_only=True):
    """One rule of Zenoh's access control: ``permission`` for ``messages`` on ``key_exprs``."""

    id: str  # unique among the rules; policies name it
    permission: AclPermission
    messages: tuple[AclMessage, ...]  # at least one
    key_exprs: tuple[str, ...]  # Zenoh key expressions (full keys: "scand/cell1/toolpath")
    flows: tuple[AclFlow, ...] = ("ingress", "egress")  # which direction it filters


class AclSubject(_Section, kw_only=True):
    """Who a policy applies to: every key left out matches anyone; values in one list are
    alternatives (OR), the lists together must all match (AND)."""

    id: str  # unique among the subjects; policies name it
    interfaces: tuple[str, ...] | None = None  # local network interfaces ("lo", "eth0")
    cert_common_names: tuple[str, ...] | None = None  # CN of the peer's certificate (mTLS)
    usernames: tuple[str, ...] | None = None  # Zenoh user-password authentication names
    link_protocols: tuple[AclLinkProtocol, ...] | None = None  # "tls", "tcp", …
    zids: tuple[str, ...] | None = None  # Zenoh ids of the peers (hex)


class AclPolicy(_Section, kw_only=True):
    """Applies ``rules`` to ``subjects`` (both lists of ids)."""

    id: str = ""  # optional name, unique when given
    rules: tuple[str, ...]
    subjects: tuple[str, ...]


class AccessControlConfig(_Section, kw_only=True):
    """Zenoh's access control (ACL): off by default. Mirrors Zenoh 1.x ``access_control``."""

    enabled: bool = False
    default_permission: AclPermission = "deny"  # for messages no rule of a policy matches
    rules: tuple[AclRule, ...] = ()
    subjects: tuple[AclSubject, ...] = ()
    policies: tuple[AclPolicy, ...] = ()


class ZenohConfig(_Section, kw_only=True):
    """Zenoh session settings; by default a peer listening on loopback only."""

    mode: ZenohMode = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)  # endpoints "proto/address"
    connect: tuple[str, ...] = ()  # endpoints "proto/address"
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    prefix: str = ""  # key prefix; empty means "scand/<cell.id>"
    encoding: Encoding = "json"  # encoding of state records
    tls: TlsConfig = msgspec.field(default_factory=TlsConfig)
    access_control: AccessControlConfig = msgspec.field(default_factory=AccessControlConfig)


# ------------------------------------------------------------------------- daemon


class DaemonConfig(_Section, kw_only=True):
    """The fixed-rate loop."""

    planner: str = "ray_shooting"  # active planner plugin (entry-point name)
    deadline_fraction: float = 0.7  # 1, share of Δt a planner may use, in (0, 1)
    cutoff_after: int = 20  # ticks, consecutive misses that cut the planner off (0: never)
    stall_timeout_s: float = 1.0  # s, toolpath silence after which the table stops
    queue_size: int = 100000  # locations, bound of the incoming toolpath queue
    log_format: LogFormat = "auto"
    # SCHED_FIFO priority of the loop thread, the planner's one below (0: normal scheduling;
    # else 2–99); a request: refused, the daemon runs on and says so (docs/daemon.md)
    realtime_priority: int = 0
    cpu: int = -1  # CPU the loop and planner threads run on (-1: any)
    # µs, longest CPU wake-up latency asked of the kernel while the daemon runs (a PM QoS
    # request; 0: idle CPUs poll); -1: leave power management as it is (docs/daemon.md)
    wakeup_latency_us: int = 0


class RobotLinkConfig(_Section, kw_only=True):
    """TCP session to the robot controller (or its simulator)."""

    driver: RobotDriver = "sim"
    host: str = "127.0.0.1"
    port: int = 0  # TCP port; 0 = the simulator picks a free port
    heartbeat_s: float = 0.5  # s, heartbeat period, below timeout_s
    timeout_s: float = 1.0  # s, silence after which the link is down
    reconnect_max_s: float = 5.0  # s, longest reconnect back-off


class TableLinkConfig(_Section, kw_only=True):
    """RS232 link to the rotary-table controller (or its simulator)."""

    driver: SerialDriver = "sim"
    url: str = ""  # pyserial URL ("/dev/ttyS0", "socket://127.0.0.1:5000")
    baudrate: int = 115200  # bit/s
    timeout_s: float = 0.2  # s, reply timeout
    omega_max: float = 40.0  # deg/s, the hardware's own speed limit, ≥ cell.omega_max
    alpha_max: float = 30.0  # deg/s², the hardware's own acceleration limit, ≥ cell.alpha_max


class ProbeLinkConfig(_Section, kw_only=True):
    """RS485 / serial trigger line of the laser probe (or its simulator)."""

    driver: SerialDriver = "sim"
    url: str = ""  # pyserial URL
    baudrate: int = 115200  # bit/s
    rs485: bool = False  # drive the line in RS485 mode
    timeout_s: float = 0.2  # s, reply timeout


class DevicesConfig(_Section, kw_only=True):
    """The three device links."""

    robot: RobotLinkConfig = msgspec.field(default_factory=RobotLinkConfig)
    table: TableLinkConfig = msgspec.field(default_factory=TableLinkConfig)
    probe: ProbeLinkConfig = msgspec.field(default_factory=ProbeLinkConfig)


DEFAULT_PLANNERS: Mapping[str, Mapping[str, Any]] = types.MappingProxyType(
    {
        "ray_shooting": {"lookahead": 70, "a0": 0.5, "rho": 1.5, "c_obs": 1000.0},
        "dijkstra": {"n_omega": 61, "horizon": 0},
        "local_maxima": {"search_deg": 90.0},
    }
)
"""Default planner options (plugin name → options); a config's table merges over these."""


def _default_planners() -> dict[str, dict[str, Any]]:
    return {name: dict(opts) for name, opts in DEFAULT_PLANNERS.items()}


class Config(_Section, kw_only=True):
    """The whole configuration. ``planners`` maps plugin names to their option tables.

    ``planners`` is a plain dict (msgspec cannot freeze it): treat it as read-only.
    """

    cell: CellConfig = msgspec.field(default_factory=CellConfig)
    zenoh: ZenohConfig = msgspec.field(default_factory=ZenohConfig)
    daemon: DaemonConfig = msgspec.field(default_factory=DaemonConfig)
    devices: DevicesConfig = msgspec.field(default_factory=DevicesConfig)
    planners: dict[str, dict[str, Any]] = msgspec.field(default_factory=_default_planners)

    @property
    def key_prefix(self) -> str:
        """The Zenoh key prefix: ``zenoh.prefix``, or ``scand/<cell.id>`` when that is empty."""
        return self.zenoh.prefix or f"scand/{self.cell.id}"

    def planner_options(self, name: str) -> dict[str, Any]:
        """A copy of the option table of planner ``name`` (empty when it has none)."""
        return copy.deepcopy(self.planners.get(name, {}))


# -------------------------------------------------------------------------- errors


class ConfigError(ValueError):
    """A config that cannot be used. ``str()`` is one line: ``"{source}: {key}: {reason}"``.

    ``source`` names the file (or ``"<string>"``), ``key`` is the dotted path of the
    offending value (``cell.joint_limits[2]``; ``"toml"`` for a syntax error, ``"file"``
    when the file cannot be read), ``reason`` says what is wrong.
    """

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source = source
        self.key = key
        self.reason = " ".join(str(reason).split())
        super().__init__(f"{source}: {key}: {self.reason}")

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.source, self.key, self.reason))


def _join(prefix: str, name: str) -> str:
    """Dotted key of ``name`` inside ``prefix``."""
    return f"{prefix}.{name}" if prefix and name else prefix or name


def _pattern(key: str) -> str:
    """A key with its list indices erased: ``obstacles[1].frame`` → ``obstacles[].frame``."""
    return re.sub(r"\[\d+\]", "[]", key)


# Type tables built once from the Struct annotations: the fields of every section and
# the choices of every Literal-typed key, both by key pattern (``_pattern``).
_FIELDS: dict[str, set[str]] = {}
_CHOICES: dict[str, tuple[str, ...]] = {}


def _index_types(tp: Any, key: str) -> None:
    """Fill ``_FIELDS`` and ``_CHOICES`` for type ``tp`` found at key pattern ``key``."""
    origin = get_origin(tp)
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        config = tp.__struct_config__
        names = _FIELDS.setdefault(key, set())
        if config.tag_field is not None:
            names.add(config.tag_field)
        own = _FIELDS.setdefault(f"{key}#{config.tag}", set()) if config.tag_field else names
        for field in msgspec.structs.fields(tp):
            names.add(field.encode_name)
            own.add(field.encode_name)
            _index_types(field.type, _join(key, field.encode_name))
    elif origin is Literal:
        _CHOICES[key] = tuple(get_args(tp))
    elif origin is tuple:
        for arg in get_args(tp):
            if arg is not Ellipsis:
                _index_types(arg, f"{key}[]")
    elif origin in (types.UnionType, typing.Union):
        for arg in get_args(tp):
            _index_types(arg, key)
            config = getattr(arg, "__struct_config__", None)
            if config is not None and config.tag_field is not None:
                tag_key = _join(key, config.tag_field)
                _CHOICES[tag_key] = (*_CHOICES.get(tag_key, ()), str(config.tag))


_index_types(Config, "")

_MSGSPEC_RE = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.DOTALL)
_UNKNOWN_RE = re.compile(r"^Object contains unknown field `(?P<field>[^`]*)`$")
_MISSING_RE = re.compile(r"^Object missing required field `(?P<field>[^`]*)`$")
_ENUM_RE = re.compile(r"^Invalid (?:enum )?value (?P<value>.*)$")


def _msgspec_error(err: msgspec.ValidationError, raw: Any, source: str, prefix: str) -> ConfigError:
    """Translate a msgspec validation error (``... - at `$.a.b[2]```) into a ``ConfigError``."""
    text = str(err)
    match = _MSGSPEC_RE.match(text)
    msg, path = (match["msg"], (match["path"] or "").lstrip(".")) if match else (text, "")
    key = _join(prefix, path)
    if m := _UNKNOWN_RE.match(msg):
        field = m["field"]
        known = _known_fields(key, _lookup(raw, path))
        return ConfigError(source, _join(key, field), _unknown_reason(field, known))
    if m := _MISSING_RE.match(msg):
        return ConfigError(source, _join(key, m["field"]), "required key is missing")
    if (m := _ENUM_RE.match(msg)) and _pattern(key) in _CHOICES:
        choices = ", ".join(_CHOICES[_pattern(key)])
        what = "obstacle shape" if key.endswith(".shape") else "value"
        return ConfigError(source, key, f"unknown {what} {m['value']}; expected one of: {choices}")
    reason = msg.replace("`object`", "table").replace("`", "")
    return ConfigError(source, key or "<root>", reason[:1].lower() + reason[1:])


def _lookup(raw: Any, path: str) -> Any:
    """The value at msgspec path ``path`` (``cell.obstacles[1]``) inside ``raw``, or ``None``."""
    for name, index in re.findall(r"([^.\[\]]+)|\[(\d+)\]", path):
        try:
            raw = raw[int(index)] if index else raw[name]
        except (KeyError, IndexError, TypeError):
            return None
    return raw


def _known_fields(key: str, section: Any) -> list[str]:
    """The keys allowed in the section at ``key``; for an obstacle, those of its shape."""
    pattern = _pattern(key)
    if isinstance(section, dict) and isinstance(shape := section.get("shape"), str):
        pattern_tag = f"{pattern}#{shape}"
        if pattern_tag in _FIELDS:
            return sorted({"shape", *_FIELDS[pattern_tag]})
    return sorted(_FIELDS.get(pattern, ()))


def _unknown_reason(field: str, known: list[str]) -> str:
    """Reason for an unknown key, with the closest known key of that section if any."""
    reason = f"unknown key '{field}'"
    if close := difflib.get_close_matches(field, known, n=1):
        reason += f" (did you mean '{close[0]}'?)"
    elif known:
        reason += f" (known keys: {', '.join(known)})"
    return reason


# ------------------------------------------------------------------------- loading


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML text; a syntax error becomes ``ConfigError`` with key ``toml``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(source, "toml", f"syntax error: {err}") from None


def _nonfinite(value: Any, key: str) -> str | None:
    """Key of the first NaN or infinite float inside ``value`` (dicts and lists walked)."""
    if isinstance(value, float):
        return None if math.isfinite(value) else key
    if isinstance(value, dict):
        for name, item in value.items():
            if found := _nonfinite(item, _join(key, str(name))):
                return found
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            if found := _nonfinite(item, f"{key}[{i}]"):
                return found
    return None


def _check_finite(raw: Any, source: str, prefix: str = "") -> None:
    """Reject NaN and ±inf anywhere in the raw data."""
    if (key := _nonfinite(raw, prefix)) is not None:
        raise ConfigError(source, key, "must be a finite number (NaN and inf are not allowed)")


def _merge_planners(raw: dict[str, Any], source: str) -> dict[str, Any]:
    """Merge the file's ``[planners.*]`` tables key by key over ``DEFAULT_PLANNERS``."""
    given = raw.get("planners", {})
    if not isinstance(given, dict):
        raise ConfigError(source, "planners", "expected a table of planner option tables")
    merged = _default_planners()
    for name, options in given.items():
        key = f"planners.{name}"
        if not _NAME_RE.match(name):
            raise ConfigError(source, key, "planner name must use only A-Z a-z 0-9 _ . -")
        if not isinstance(options, dict):
            got = type(options).__name__
            raise ConfigError(source, key, f"expected a table of planner options, got {got}")
        merged[name] = {**merged.get(name, {}), **options}
    return {**raw, "planners": merged}


def _convert(raw: Any, tp: type, source: str, prefix: str = "") -> Any:
    """Decode plain data into the Struct ``tp``; errors keyed under ``prefix``."""
    try:
        return msgspec.convert(raw, tp)
    except msgspec.ValidationError as err:
        raise _msgspec_error(err, raw, source, prefix) from None


def _raise_first(problems: Iterator[tuple[str, str]], source: str) -> None:
    """Raise a ``ConfigError`` for the first (key, reason) of ``problems``, if any."""
    for key, reason in problems:
        raise ConfigError(source, key, reason)


def loads_config(text: str, source: str = "<string>") -> Config:
    """Parse and validate a TOML config given as text; missing keys take their defaults.

    ``source`` names the text in error messages. Raises ``ConfigError``.
    """
    raw = _parse_toml(text, source)
    _check_finite(raw, source)
    raw = _merge_planners(raw, source)
    config: Config = _convert(raw, Config, source)
    _raise_first(_config_problems(config), source)
    return config


def load_config(path: str | os.PathLike[str] | None = None) -> Config:
    """Read, parse and validate a TOML config file (``None``: the packaged default).

    Relative TLS file paths are resolved against the file's directory. Raises
    ``ConfigError`` (key ``file`` when the file cannot be read).
    """
    if path is None:
        source = "scand/data/scand.toml"
        text = resources.files("scand").joinpath("data/scand.toml").read_text(encoding="utf-8")
        return loads_config(text, source)
    source = os.fspath(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(source, "toml", f"not UTF-8 text: {err}") from None
    except OSError as err:
        raise ConfigError(source, "file", err.strerror or str(err)) from None
    return _resolve_tls_paths(loads_config(text, source), Path(path).parent)


def _resolve_tls_paths(config: Config, base: Path) -> Config:
    """Make the non-empty relative TLS paths of ``config`` relative to ``base`` (no I/O)."""
    tls = config.zenoh.tls
    changes = {
        name: os.fspath(base / value)
        for name in ("root_ca", "cert", "key")
        if (value := getattr(tls, name)) and not Path(value).is_absolute()
    }
    if not changes:
        return config
    zenoh = msgspec.structs.replace(config.zenoh, tls=msgspec.structs.replace(tls, **changes))
    return msgspec.structs.replace(config, zenoh=zenoh)


def default_config() -> Config:
    """The default configuration (equal to the packaged ``scand/data/scand.toml``)."""
    return Config()


# ---------------------------------------------------------------------- plan header


def _plain(value: Any) -> Any:
    """Tuples to lists, recursively, so that the result is plain JSON-able data."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def cell_header(cell: CellConfig) -> dict[str, Any]:
    """The plan file's ``"cell"`` object (SPEC section 3) in interface units (mm, deg, s).

    Keys are ``CellConfig``'s fields: id, dh, joint_offsets, joint_limits,
    joint_speed_limits, tool, table {a_R, d_R, radius, thickness}, configuration, dt,
    omega_max, alpha_max, exponents, weights {k_a, k_w, k_d}, obstacles (a list of
    objects with their ``shape``), singularity {wrist_deg, elbow_deg, shoulder_mm,
    floor}, clearance {band_mm, link_radius_mm, probe_radius_mm, probe_length_mm} and
    map_resolution. ``cell_from_header`` inverts it.
    """
    return typing.cast(dict[str, Any], _plain(msgspec.to_builtins(cell)))


def cell_from_header(header: Mapping[str, Any], source: str = "<plan header>") -> CellConfig:
    """Decode and validate a plan file's ``"cell"`` object; missing keys take their defaults.

    Raises ``ConfigError`` with keys under ``cell`` (``cell.joint_limits[2]``).
    """
    raw = dict(header)
    _check_finite(raw, source, "cell")
    cell: CellConfig = _convert(raw, CellConfig, source, "cell")
    _raise_first(_cell_problems(cell), source)
    return cell


# ----------------------------------------------------------------- semantic checks

Problems = Iterator[tuple[str, str]]


def _num(x: float) -> str:
    """A number for a message: shortest form, no trailing zeros."""
    return f"{x:g}"


def _positive(key: str, value: float, unit: str = "") -> Problems:
    if value <= 0:
        yield key, f"must be > 0{' ' + unit if unit else ''}, got {_num(value)}"


def _non_negative(key: str, value: float) -> Problems:
    if value < 0:
        yield key, f"must be ≥ 0, got {_num(value)}"


def _count(key: str, values: tuple[Any, ...], what: str) -> Problems:
    if len(values) != N_JOINTS:
        yield key, f"expected {N_JOINTS} {what} (joints 1..6), got {len(values)}"


def _config_problems(config: Config) -> Problems:
    """Every semantic problem of a decoded config, in file order."""
    yield from _cell_problems(config.cell)
    yield from _zenoh_problems(config.zenoh)
    yield from _daemon_problems(config.daemon)
    yield from _devices_problems(config.devices, config.cell)


def _cell_problems(cell: CellConfig, p: str = "cell") -> Problems:
    """Semantic problems of the cell section (keys under ``p``)."""
    if not _NAME_RE.match(cell.id):
        yield f"{p}.id", f"must be non-empty and use only A-Z a-z 0-9 _ . -, got {cell.id!r}"
    yield from _count(f"{p}.dh", cell.dh, "rows [a_mm, d_mm, alpha_deg]")
    yield from _joint_problems(cell, p)
    yield from _tool_problems(cell.tool, f"{p}.tool")
    yield from _positive(f"{p}.dt", cell.dt, "s")
    yield from _positive(f"{p}.omega_max", cell.omega_max, "deg/s")
    yield from _positive(f"{p}.alpha_max", cell.alpha_max, "deg/s²")
    yield from _count(f"{p}.exponents", cell.exponents, "exponents")
    for i, e in enumerate(cell.exponents):
        yield from _positive(f"{p}.exponents[{i}]", e)
    yield from _resolution_problems(cell.map_resolution, f"{p}.map_resolution")
    yield from _positive(f"{p}.table.radius", cell.table.radius, "mm")
    yield from _positive(f"{p}.table.thickness", cell.table.thickness, "mm")
    for name in ("k_a", "k_w", "k_d"):
        yield from _non_negative(f"{p}.weights.{name}", getattr(cell.weights, name))
    yield from _singularity_problems(cell.singularity, f"{p}.singularity")
    yield from _clearance_problems(cell.clearance, f"{p}.clearance")
    for i, obstacle in enumerate(cell.obstacles):
        yield from _obstacle_problems(obstacle, f"{p}.obstacles[{i}]")


def _joint_problems(cell: CellConfig, p: str) -> Problems:
    """Offsets, limits and speed limits: six each, ordered, within two turns."""
    yield from _count(f"{p}.joint_offsets", cell.joint_offsets, "offsets")
    for i, off in enumerate(cell.joint_offsets):
        if abs(off) > _OFFSET_BOUND_DEG:
            yield f"{p}.joint_offsets[{i}]", f"J{i + 1}: |offset| must be ≤ 360 deg, got {off:g}"
    yield from _count(f"{p}.joint_limits", cell.joint_limits, "limits [lo, hi]")
    for i, (lo, hi) in enumerate(cell.joint_limits):
        key = f"{p}.joint_limits[{i}]"
        if lo >= hi:
            yield key, f"J{i + 1}: lower limit {lo:g} deg must be below upper limit {hi:g} deg"
        if max(abs(lo), abs(hi)) > _JOINT_BOUND_DEG:
            yield key, f"J{i + 1}: limits must lie within ±720 deg, got [{lo:g}, {hi:g}]"
        if i < len(cell.joint_offsets):
            off = cell.joint_offsets[i]
            if max(abs(lo + off), abs(hi + off)) > _JOINT_BOUND_DEG:
                span = f"[{lo + off:g}, {hi + off:g}]"
                yield key, f"J{i + 1}: limits plus offset {off:g} must lie within ±720 deg: {span}"
    yield from _count(f"{p}.joint_speed_limits", cell.joint_speed_limits, "speed limits")
    for i, v in enumerate(cell.joint_speed_limits):
        yield from _positive(f"{p}.joint_speed_limits[{i}]", v, "deg/s")


def _tool_problems(tool: Matrix4, key: str) -> Problems:
    """The tool must be a rigid transform: bottom row 0 0 0 1, R orthonormal, det R > 0."""
    T = np.array(tool, dtype=float)
    if tuple(T[3]) != (0.0, 0.0, 0.0, 1.0):
        row = " ".join(_num(x) for x in T[3])
        yield f"{key}[3]", f"bottom row must be exactly 0 0 0 1, got {row}"
        return
    R = T[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > _RIGID_TOL:
        yield key, f"rotation is not orthonormal: max|RᵀR − I| = {err:.3g} > 1e-6"
        return
    det = float(np.linalg.det(R))
    if det <= 0:
        yield key, f"rotation is a reflection: det R = {det:.6g}, must be > 0"


def _resolution_problems(res: float, key: str) -> Problems:
    """The map's angle step must be > 0 and divide 360 deg."""
    if res <= 0:
        yield key, f"must be > 0 deg, got {res:g}"
        return
    n = 360.0 / res
    if abs(n - round(n)) > 1e-9 * n:
        yield key, f"must divide 360 deg into whole steps, got {res:g} (360/{res:g} = {n:.6g})"


def _singularity_problems(s: SingularityConfig, p: str) -> Problems:
    yield from _positive(f"{p}.wrist_deg", s.wrist_deg, "deg")
    yield from _positive(f"{p}.elbow_deg", s.elbow_deg, "deg")
    yield from _positive(f"{p}.shoulder_mm", s.shoulder_mm, "mm")
    if not 0.0 < s.floor <= 1.0:
        yield f"{p}.floor", f"must lie in (0, 1] (the factor is never 0), got {s.floor:g}"


def _clearance_problems(c: ClearanceConfig, p: str) -> Problems:
    yield from _positive(f"{p}.band_mm", c.band_mm, "mm")
    yield from _count(f"{p}.link_radius_mm", c.link_radius_mm, "link radii")
    for i, r in enumerate(c.link_radius_mm):
        yield from _non_negative(f"{p}.link_radius_mm[{i}]", r)
    yield from _non_negative(f"{p}.probe_radius_mm", c.probe_radius_mm)
    yield from _non_negative(f"{p}.probe_length_mm", c.probe_length_mm)


def _obstacle_problems(obstacle: Obstacle, p: str) -> Problems:
    """Sizes and radii of one obstacle must be > 0."""
    if isinstance(obstacle, Box):
        for i, s in enumerate(obstacle.size):
            yield from _positive(f"{p}.size[{i}]", s, "mm")
    else:
        yield from _positive(f"{p}.radius", obstacle.radius, "mm")
        if isinstance(obstacle, Cylinder):
            yield from _positive(f"{p}.height", obstacle.height, "mm")


_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z-]+)/(?P<address>[^?#]+)(?:[?#].*)?$")
_HOST_PORT_RE = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[^:\[\]\s]+):(?P<port>\d{1,5})$")


def _endpoint_problem(endpoint: str) -> str | None:
    """Why ``endpoint`` is not a usable Zenoh endpoint ``proto/address``, or ``None``."""
    m = _ENDPOINT_RE.match(endpoint)
    if m is None or m["proto"] not in ENDPOINT_PROTOCOLS:
        protos = ", ".join(ENDPOINT_PROTOCOLS)
        return f"expected 'proto/address' with proto one of {protos}, got {endpoint!r}"
    if m["proto"] == "unixsock-stream":
        return None
    hp = _HOST_PORT_RE.match(m["address"])
    if hp is None or int(hp["port"]) > 65535:
        return f"expected 'host:port' (port 0..65535) after '{m['proto']}/', got {endpoint!r}"
    return None


def _zenoh_problems(z: ZenohConfig, p: str = "zenoh") -> Problems:
    for name in ("listen", "connect"):
        for i, endpoint in enumerate(getattr(z, name)):
            if (why := _endpoint_problem(endpoint)) is not None:
                yield f"{p}.{name}[{i}]", why
    if z.prefix:
        chunks = z.prefix.split("/")
        if any(not c for c in chunks) or any(ch in z.prefix for ch in "*$?#"):
            why = f"must be a Zenoh key without wildcards or empty chunks, got {z.prefix!r}"
            yield f"{p}.prefix", why
    yield from _tls_problems(z, f"{p}.tls")
    yield from _acl_problems(z, f"{p}.access_control")


def _secure(endpoints: tuple[str, ...]) -> bool:
    return any(e.startswith(("tls/", "quic/")) for e in endpoints)


def _tls_problems(z: ZenohConfig, p: str) -> Problems:
    """Certificate and key go together; TLS endpoints and mutual TLS need their files."""
    tls = z.tls
    if bool(tls.cert) != bool(tls.key):
        missing = "key" if tls.cert else "cert"
        yield f"{p}.{missing}", "cert and key must be given together"
    if (tls.mutual or _secure(z.listen)) and not (tls.cert and tls.key):
        why = "mutual TLS" if tls.mutual else "a tls/ or quic/ listen endpoint"
        yield f"{p}.cert", f"{why} needs cert and key"
    if (tls.mutual or _secure(z.connect)) and not tls.root_ca:
        why = "mutual TLS" if tls.mutual else "a tls/ or quic/ connect endpoint"
        yield f"{p}.root_ca", f"{why} needs root_ca"


_ACL_ID_RE = re.compile(r"^[^\s].{0,127}$")  # a non-empty id, at most 128 characters


def _acl_ids(items: tuple[Any, ...], p: str, what: str) -> Problems:
    """Ids of ``items`` (rules, subjects, policies) must be non-empty and unique."""
    seen: set[str] = set()
    for i, item in enumerate(items):
        if not item.id and what == "policies":
            continue  # a policy's id is optional
        if not _ACL_ID_RE.match(item.id):
            yield f"{p}.{what}[{i}].id", f"must be 1–128 characters, not blank, got {item.id!r}"
        elif item.id in seen:
            yield f"{p}.{what}[{i}].id", f"duplicate id {item.id!r}"
        seen.add(item.id)


def _acl_problems(z: ZenohConfig, p: str) -> Problems:
    """Access control: unique ids, non-empty lists, policies naming known rules and
    subjects, certificate common names only with mutual TLS, and no ACL that denies all."""
    acl = z.access_control
    yield from _acl_ids(acl.rules, p, "rules")
    yield from _acl_ids(acl.subjects, p, "subjects")
    yield from _acl_ids(acl.policies, p, "policies")
    for i, rule in enumerate(acl.rules):
        for name in ("messages", "key_exprs", "flows"):
            if not getattr(rule, name):
                yield f"{p}.rules[{i}].{name}", "must not be empty"
        for j, key in enumerate(rule.key_exprs):
            if not key or key.startswith("/") or key.endswith("/") or "//" in key:
                why = f"not a Zenoh key expression (empty chunk or leading/trailing /): {key!r}"
                yield f"{p}.rules[{i}].key_exprs[{j}]", why
    for i, subject in enumerate(acl.subjects):
        for name in ("interfaces", "cert_common_names", "usernames", "link_protocols", "zids"):
            values = getattr(subject, name)
            if values is not None and not values:
                yield (f"{p}.subjects[{i}].{name}",
                       "must not be empty: leave the key out to match any")
        if subject.cert_common_names and not z.tls.mutual:
            yield (f"{p}.subjects[{i}].cert_common_names",
                   "a peer shows its certificate only under mutual TLS: set zenoh.tls.mutual = "
                   "true and use tls/ or quic/ endpoints")
    rule_ids = {r.id for r in acl.rules}
    subject_ids = {s.id for s in acl.subjects}
    for i, policy in enumerate(acl.policies):
        for name, known in (("rules", rule_ids), ("subjects", subject_ids)):
            ids = getattr(policy, name)
            if not ids:
                yield f"{p}.policies[{i}].{name}", "must not be empty"
            for j, ref in enumerate(ids):
                if ref not in known:
                    listed = ", ".join(sorted(known)) or "none"
                    yield (f"{p}.policies[{i}].{name}[{j}]",
                           f"no {name[:-1]} has the id {ref!r} (ids: {listed})")
    if acl.enabled and acl.default_permission == "deny" and not acl.policies:
        yield (f"{p}.policies",
               "access control is enabled with default_permission = \"deny\" and no policy: "
               "every message would be denied")


def _daemon_problems(d: DaemonConfig, p: str = "daemon") -> Problems:
    if not _NAME_RE.match(d.planner):
        yield f"{p}.planner", f"must be a plugin name (A-Z a-z 0-9 _ . -), got {d.planner!r}"
    if not 0.0 < d.deadline_fraction < 1.0:
        yield f"{p}.deadline_fraction", f"must lie in (0, 1), got {d.deadline_fraction:g}"
    if d.cutoff_after < 0:
        yield f"{p}.cutoff_after", f"must be ≥ 0 (0: never cut off), got {d.cutoff_after}"
    yield from _positive(f"{p}.stall_timeout_s", d.stall_timeout_s, "s")
    yield from _positive(f"{p}.queue_size", d.queue_size)
    if d.realtime_priority != 0 and not 2 <= d.realtime_priority <= 99:
        yield (f"{p}.realtime_priority", "must be 0 (normal scheduling) or a SCHED_FIFO "
               f"priority in 2–99 (the planner runs one below), got {d.realtime_priority}")
    if d.cpu < -1:
        yield f"{p}.cpu", f"must be a CPU number ≥ 0, or -1 for any CPU, got {d.cpu}"
    if not -1 <= d.wakeup_latency_us <= MAX_WAKEUP_LATENCY_US:
        yield (f"{p}.wakeup_latency_us", "must be -1 (leave power management as it is) or a "
               f"latency in 0–{MAX_WAKEUP_LATENCY_US} µs, got {d.wakeup_latency_us}")


def _devices_problems(dev: DevicesConfig, cell: CellConfig, p: str = "devices") -> Problems:
    r = dev.robot
    if not r.host:
        yield f"{p}.robot.host", "must not be empty"
    if not 0 <= r.port <= 65535:
        yield f"{p}.robot.port", f"must lie in 0..65535, got {r.port}"
    if r.driver == "tcp" and r.port == 0:
        yield f"{p}.robot.port", "the tcp driver needs the controller's port (0 is for sim only)"
    for name in ("heartbeat_s", "timeout_s", "reconnect_max_s"):
        yield from _positive(f"{p}.robot.{name}", getattr(r, name), "s")
    if r.heartbeat_s >= r.timeout_s:
        why = f"must be below timeout_s ({r.timeout_s:g} s), got {r.heartbeat_s:g} s"
        yield f"{p}.robot.heartbeat_s", why
    for name, link in (("table", dev.table), ("probe", dev.probe)):
        if link.driver == "serial" and not link.url:
            yield f"{p}.{name}.url", "the serial driver needs a pyserial URL"
        yield from _positive(f"{p}.{name}.baudrate", link.baudrate, "bit/s")
        yield from _positive(f"{p}.{name}.timeout_s", link.timeout_s, "s")
    t = dev.table
    for name, unit in (("omega_max", "deg/s"), ("alpha_max", "deg/s²")):
        hw, plan = getattr(t, name), getattr(cell, name)
        if hw < plan:
            why = f"hardware limit {hw:g} {unit} is below the planning limit cell.{name} {plan:g}"
            yield f"{p}.table.{name}", f"{why} {unit}"
