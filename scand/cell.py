"""The maths view of the cell: arm, table, limits, value-function parameters, obstacles.

:class:`Cell` holds everything the maps and the planners compute with, in radians and
millimetres (``weights`` stay in interface units, as :mod:`scand.cost` uses them). It is built
from the config's :class:`~scand.config.CellConfig` (kept as ``source``, so that a plan's
``"cell"`` header is exactly the config it came from).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scand import config as _config
from scand.body import Capsules, capsules
from scand.cost import Weights
from scand.kinematics import Arm, Configuration, Table, parse_configuration
from scand.obstacles import Cylinder, Obstacle, Scene, from_config, table_disc
from scand.singularity import SingularityParams

__all__ = ["Cell", "ClearanceParams", "default_cell"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class ClearanceParams:
    """Capsule model and band of the obstacle factor (mm): the factor is 1 from ``band_mm``
    of clearance on; ``link_radius_mm`` (6 radii, links 1..6), ``probe_radius_mm`` and
    ``probe_length_mm`` (the probe body from the flange along the tool z axis)."""

    band_mm: float = 30.0
    link_radius_mm: tuple[float, ...] = (60.0, 60.0, 50.0, 45.0, 40.0, 35.0)
    probe_radius_mm: float = 30.0
    probe_length_mm: float = 100.0
    capsules: Capsules = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.band_mm) and self.band_mm > 0.0):
            raise ValueError(f"ClearanceParams.band_mm: must be > 0, got {self.band_mm}")
        if not (math.isfinite(self.probe_length_mm) and self.probe_length_mm >= 0.0):
            raise ValueError(
                f"ClearanceParams.probe_length_mm: must be ≥ 0, got {self.probe_length_mm}"
            )
        object.__setattr__(self, "link_radius_mm", tuple(float(r) for r in self.link_radius_mm))
        object.__setattr__(self, "capsules",
                           capsules(self.link_radius_mm, self.probe_radius_mm))

    @classmethod
    def from_config(cls, c: _config.ClearanceConfig) -> ClearanceParams:
        """From the config section (mm)."""
        return cls(c.band_mm, tuple(c.link_radius_mm), c.probe_radius_mm, c.probe_length_mm)


@dataclass(frozen=True, eq=False)
class Cell:
    """The cell in maths units.

    ``arm`` (DH, limits, tool), ``table`` (eq. 2), ``configuration`` (the arm configuration
    of every path), ``dt`` (s), ``omega_max`` (rad/s), ``alpha_max`` (rad/s²), ``exponents``
    ``(6,)`` (eq. 9), ``weights`` (eqs. 36–38, interface units), ``obstacles`` (the configured
    ones, mm, each in B or W), ``clearance`` and ``singularity`` (factor parameters),
    ``resolution`` (rad, the map's angle step; it divides 2π), the table disc's
    ``table_radius_mm`` and ``table_thickness_mm``, and ``source``, the config it came from.

    Derived: ``table_disc`` (the table as a W-frame cylinder obstacle) and ``scene`` (the
    configured obstacles plus the table disc, grouped for batched clearance queries).
    """

    arm: Arm
    table: Table
    configuration: Configuration
    dt: float
    omega_max: float
    alpha_max: float
    exponents: FloatArray
    weights: Weights
    obstacles: tuple[Obstacle, ...] = ()
    clearance: ClearanceParams = field(default_factory=ClearanceParams)
    singularity: SingularityParams = field(default_factory=SingularityParams)
    resolution: float = math.radians(1.0)
    table_radius_mm: float = 250.0
    table_thickness_mm: float = 40.0
    source: _config.CellConfig | None = None
    table_disc: Cylinder = field(init=False, repr=False)
    scene: Scene = field(init=False, repr=False)

    def __post_init__(self) -> None:
        exps = np.array(self.exponents, dtype=float)
        if exps.shape != (6,) or not np.all(np.isfinite(exps)) or np.any(exps <= 0.0):
            raise ValueError(f"Cell.exponents: expected 6 finite numbers > 0, got {exps}")
        exps.setflags(write=False)
        object.__setattr__(self, "exponents", exps)
        object.__setattr__(self, "configuration", parse_configuration(self.configuration))
        for name in ("dt", "omega_max", "alpha_max", "resolution"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"Cell.{name}: must be a finite number > 0, got {v}")
            object.__setattr__(self, name, v)
        n = 2.0 * math.pi / self.resolution
        if abs(n - round(n)) > 1e-9 * n:
            raise ValueError(
                f"Cell.resolution: {math.degrees(self.resolution):g} deg does not divide 360 deg"
            )
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        disc = table_disc(self.table_radius_mm, self.table_thickness_mm)
        object.__setattr__(self, "table_disc", disc)
        object.__setattr__(self, "scene", Scene((disc, *self.obstacles), offset=self.table.offset))

    @property
    def n_angles(self) -> int:
        """Rows of a configuration map: ``2π / resolution`` table angles."""
        return round(2.0 * math.pi / self.resolution)

    @classmethod
    def from_config(cls, cell: _config.CellConfig) -> Cell:
        """The maths cell of a (validated) config cell section."""
        arm = Arm.from_dh(cell.dh, cell.joint_offsets, cell.joint_limits,
                          cell.joint_speed_limits, cell.tool_matrix())
        return cls(
            arm=arm,
            table=Table(cell.table.a_R, cell.table.d_R),
            configuration=parse_configuration(cell.configuration),
            dt=cell.dt,
            omega_max=cell.omega_max_rad,
            alpha_max=cell.alpha_max_rad,
            exponents=cell.exponents_array(),
            weights=Weights(cell.weights.k_a, cell.weights.k_w, cell.weights.k_d),
            obstacles=tuple(from_config(o) for o in cell.obstacles),
            clearance=ClearanceParams.from_config(cell.clearance),
            singularity=SingularityParams.from_config(cell.singularity),
            resolution=cell.map_resolution_rad,
            table_radius_mm=cell.table.radius,
            table_thickness_mm=cell.table.thickness,
            source=cell,
        )

    def header(self) -> dict[str, Any]:
        """The plan file's ``"cell"`` object (interface units) of the config this came from."""
        if self.source is None:
            raise ValueError("Cell.header: this cell was not built from a config (no source)")
        return _config.cell_header(self.source)


def default_cell() -> Cell:
    """The default cell (``config.default_config().cell``)."""
    return Cell.from_config(_config.default_config().cell)
