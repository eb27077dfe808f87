"""Scan-pattern generators: the probe locations of one scanning path (paper section 2, Fig. 2).

Every generator returns the path as an ``(n, 4, 4)`` array of poses ``T_L`` (mm) in the
workpiece frame W: origin on the table's rotation axis at the table surface, z up along the
axis. The probe frame is the one ``T_L`` places:

- its **z axis is the laser axis**: it points from the probe *toward* the surface it measures,
  and the probe stands ``standoff`` mm from the measured surface point along −z, so that
  point (the *spot*) is ``p + standoff · z`` (:func:`surface_points`);
- its **x axis** varies smoothly along the path (never flips): on the sphere and the cylinder
  it is the horizontal tangent in the direction of increasing longitude (as in the paper's
  eq. 12 pose, ``roll = 90°``); on the flat raster it is constant.

Spacing: ``speed`` (mm/s) is the speed of the *spot* along the surface, so consecutive spots
are ``speed · dt`` apart along the path (the straight chord is a little shorter where the path
turns a corner). Instead of ``speed`` a generator takes ``steps``: the path then has exactly
``steps`` locations and the speed follows from the path length. The path starts at the first
location with ``seq = 0`` and the last one may fall short of the pattern's geometric end by
less than one spacing.

The patterns (:data:`PATTERNS`):

``spherical``
    the probe looks at the centre of a sphere (radius ``radius``, centre ``height`` above the
    table) from all around: meridians from ``lat_top`` down to ``lat_bottom`` and back up,
    ``density`` apart at the equator, over longitudes 0..360° (``mode="meridians"``), or one
    spiral ``density`` apart from ``lat_top`` down to ``lat_bottom`` (``mode="spiral"``).
``cylindrical``
    a helix of pitch ``density`` (``mode="helix"``) or stacked rings ``density`` apart
    (``mode="rings"``) around a cylinder (``radius``, ``height``), from the top down, the probe
    axis horizontal and pointing at the cylinder's axis.
``zigzag``
    a raster over the top face of a box (``length`` along x × ``width`` along y, top at
    ``height``), passes along x ``density`` apart, the probe pointing straight down.
``zigzag_tilted``
    the same raster with the probe tilted by ``tilt`` about the pass direction (W's x axis).
``hold``
    the paper's eq. 12 pose ``T(0,0,height)·Rz(yaw)·Ry(pitch)·Rz(roll)·T(0,0,−distance)``
    held still for ``steps`` locations.

Units at this module's interface are mm, deg and s; radians only inside.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np

from scand.geometry import (
    FloatArray,
    matrix_to_ypr,
    rot_x,
    rot_y,
    rot_z,
    transform,
    translation,
)
from scand.toolpath import Location

__all__ = [
    "DEFAULT_DENSITY",
    "DEFAULT_DT",
    "DEFAULT_SPEED",
    "DEFAULT_STANDOFF",
    "DESCRIPTIONS",
    "MAX_LOCATIONS",
    "PATTERNS",
    "STANDOFF_RANGE",
    "ScanParameters",
    "builtin_paths",
    "cylindrical",
    "generate",
    "hold",
    "pattern_parameters",
    "spherical",
    "surface_points",
    "to_locations",
    "zigzag",
    "zigzag_tilted",
]

#: The probe's measuring range (mm): a standoff must lie in it (paper section 1).
STANDOFF_RANGE: Final = (70.0, 250.0)
#: Default standoff (mm): the middle of the measuring range, rounded.
DEFAULT_STANDOFF: Final = 150.0
#: Default line spacing between passes (mm).
DEFAULT_DENSITY: Final = 10.0
#: Default speed of the measured spot along the surface (mm/s).
DEFAULT_SPEED: Final = 50.0
#: Default time step Δt between consecutive locations (s), SPEC section 1.
DEFAULT_DT: Final = 0.1
#: Most locations one generated path may have.
MAX_LOCATIONS: Final = 1_000_000

#: Length (mm) of the pieces the path is cut into before it is resampled by arc length.
_PIECE_MM = 0.25
#: Most dense samples the arc-length resampling may use.
_MAX_KNOTS = 8_000_000
#: Sub-points per coordinate segment used to estimate its length.
_ESTIMATE = 32
#: Largest longitude step (rad) of one coordinate segment on a curved path.
_MAX_DPHI = math.radians(5.0)


# --------------------------------------------------------------------------------------------
# Parameters and their validation


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return x


def _positive(name: str, value: object, unit: str) -> float:
    x = _number(name, value)
    if x <= 0.0:
        raise ValueError(f"{name} must be > 0 {unit}, got {x!r}")
    return x


def _between(name: str, value: object, lo: float, hi: float, unit: str) -> float:
    x = _number(name, value)
    if not lo <= x <= hi:
        raise ValueError(f"{name} = {x!r} {unit} is outside {lo:g}..{hi:g} {unit}")
    return x


def _standoff(name: str, value: object) -> float:
    x = _number(name, value)
    lo, hi = STANDOFF_RANGE
    if not lo <= x <= hi:
        raise ValueError(
            f"{name} = {x!r} mm is outside the probe's measuring range {lo:g}–{hi:g} mm"
        )
    return x


def _steps(value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"steps must be an integer, got {value!r}")
    n = int(value)
    if not minimum <= n <= MAX_LOCATIONS:
        raise ValueError(f"steps must be between {minimum} and {MAX_LOCATIONS}, got {n}")
    return n


def _mode(value: object, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"mode must be one of {', '.join(choices)}; got {value!r}")
    return str(value)


@dataclass(frozen=True, kw_only=True)
class ScanParameters:
    """The parameters every moving scan pattern shares, validated on construction.

    A field a pattern does not use is ``None``. Raises :class:`ValueError` naming the field.
    """

    radius: float | None = None  #: mm, sphere or cylinder radius
    height: float | None = None  #: mm, sphere centre / cylinder top / box top above the table
    length: float | None = None  #: mm, box top along W's x axis (the pass direction)
    width: float | None = None  #: mm, box top along W's y axis (across the passes)
    standoff: float = DEFAULT_STANDOFF  #: mm, probe to measured point along the laser axis
    density: float = DEFAULT_DENSITY  #: mm, line spacing between passes (at most)
    speed: float | None = None  #: mm/s of the spot along the surface; None: default or steps
    steps: int | None = None  #: number of locations; when given, the speed follows from it
    dt: float = DEFAULT_DT  #: s between consecutive locations

    def __post_init__(self) -> None:
        for name in ("radius", "length", "width"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _positive(name, value, "mm"))
        if self.height is not None:
            height = _number("height", self.height)
            if height < 0.0:
                raise ValueError(f"height must be ≥ 0 mm (above the table), got {height!r}")
            object.__setattr__(self, "height", height)
        object.__setattr__(self, "standoff", _standoff("standoff", self.standoff))
        object.__setattr__(self, "density", _positive("density", self.density, "mm"))
        object.__setattr__(self, "dt", _positive("dt", self.dt, "s"))
        if self.speed is not None and self.steps is not None:
            raise ValueError("give speed or steps, not both (steps fixes the speed)")
        if self.steps is not None:
            object.__setattr__(self, "steps", _steps(self.steps, 2))
        speed = DEFAULT_SPEED if self.speed is None else self.speed
        object.__setattr__(self, "speed", None if self.steps is not None
                           else _positive("speed", speed, "mm/s"))

    @property
    def spacing(self) -> float | None:
        """Distance (mm) between consecutive spots, ``speed · dt``; ``None`` when ``steps``
        fixes the number of locations instead."""
        return None if self.speed is None else self.speed * self.dt


# --------------------------------------------------------------------------------------------
# Arc-length resampling of a polyline in a pattern's surface coordinates

SurfaceMap = Callable[[FloatArray], FloatArray]


def _knots(corners: FloatArray, surface: SurfaceMap) -> FloatArray:
    """Dense coordinates along the straight-in-coordinates polyline through ``corners``
    ``(k, c)``: each segment cut into pieces of about :data:`_PIECE_MM` on the surface."""
    a, b = corners[:-1], corners[1:]
    frac = np.linspace(0.0, 1.0, _ESTIMATE + 1)
    sub = a[:, None, :] + frac[None, :, None] * (b - a)[:, None, :]
    length = np.linalg.norm(np.diff(surface(sub), axis=1), axis=-1).sum(axis=1)
    pieces = np.maximum(1, np.ceil(length / _PIECE_MM)).astype(np.int64)
    total = int(pieces.sum())
    if total > _MAX_KNOTS:
        raise ValueError(
            f"the path is {length.sum():.0f} mm long, too long to generate; "
            "increase density or reduce the workpiece size"
        )
    seg = np.repeat(np.arange(len(pieces)), pieces)
    first = np.cumsum(pieces) - pieces
    f = (np.arange(total) - first[seg]) / pieces[seg]
    coords = a[seg] + f[:, None] * (b - a)[seg]
    return np.concatenate([coords, corners[-1:]], axis=0)


def _resample(corners: FloatArray, surface: SurfaceMap, params: ScanParameters) -> FloatArray:
    """Surface coordinates of the locations: spots ``speed · dt`` apart by arc length along the
    polyline through ``corners`` (or ``steps`` evenly spaced ones from end to end)."""
    coords = _knots(np.asarray(corners, dtype=float), surface)
    step = np.linalg.norm(np.diff(surface(coords), axis=0), axis=-1)
    keep = np.concatenate([[True], step > 0.0])
    s = np.concatenate([[0.0], np.cumsum(step)])[keep]
    coords = coords[keep]
    total = float(s[-1])
    if params.steps is not None:
        n = params.steps
        spacing = total / (n - 1)
    else:
        spacing = params.spacing
        assert spacing is not None
        count = math.floor(total / spacing + 1e-9) + 1
        if count > MAX_LOCATIONS:
            raise ValueError(
                f"speed · dt = {spacing:g} mm over a {total:.0f} mm path gives {count} "
                f"locations, more than {MAX_LOCATIONS}; raise speed or dt"
            )
        n = count
    target = np.minimum(np.arange(n) * spacing, total)
    return np.stack([np.interp(target, s, coords[:, j]) for j in range(coords.shape[1])], axis=-1)


# --------------------------------------------------------------------------------------------
# Surfaces and probe poses


def _sphere_map(radius: float, height: float) -> SurfaceMap:
    """(longitude φ, latitude λ) rad → point on the sphere (mm, W)."""

    def surface(c: FloatArray) -> FloatArray:
        phi, lat = c[..., 0], c[..., 1]
        cl = np.cos(lat)
        return np.stack(
            [radius * cl * np.cos(phi), radius * cl * np.sin(phi), height + radius * np.sin(lat)],
            axis=-1,
        )

    return surface


def _cylinder_map(radius: float) -> SurfaceMap:
    """(longitude φ rad, height z mm) → point on the cylinder's side (mm, W)."""

    def surface(c: FloatArray) -> FloatArray:
        phi = c[..., 0]
        return np.stack([radius * np.cos(phi), radius * np.sin(phi), c[..., 1]], axis=-1)

    return surface


def _looking_in(phi: FloatArray, lat: FloatArray) -> FloatArray:
    """Probe rotations looking inward along ``−(cos λ cos φ, cos λ sin φ, sin λ)`` with the x
    axis the horizontal tangent toward increasing φ: ``Rz(φ+π)·Ry(π/2+λ)·Rz(π/2)`` (the eq. 12
    family: yaw = φ + 180°, pitch = 90° + λ, roll = 90°)."""
    return rot_z(phi + np.pi) @ rot_y(0.5 * np.pi + lat) @ rot_z(np.full_like(phi, 0.5 * np.pi))


def _down(tilt: float) -> FloatArray:
    """The raster's probe rotation: straight down (x along W's y, y along W's x, z = −z_W),
    turned by ``tilt`` (rad) about W's x axis (the pass direction)."""
    R_down = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return rot_x(tilt) @ R_down


def _poses(R: FloatArray, spot: FloatArray, standoff: float) -> FloatArray:
    """Poses whose z axis (``R[..., :, 2]``) points at ``spot`` from ``standoff`` mm away."""
    R_ = np.broadcast_to(R, (*spot.shape[:-1], 3, 3))
    return transform(R_, spot - standoff * R_[..., :, 2])


def surface_points(poses: FloatArray, standoff: float) -> FloatArray:
    """The spots measured by probe poses ``(..., 4, 4)`` (W, mm): ``p + standoff · z`` (mm)."""
    T = np.asarray(poses, dtype=float)
    return T[..., :3, 3] + standoff * T[..., :3, 2]


# --------------------------------------------------------------------------------------------
# The patterns


def spherical(
    *,
    radius: float = 60.0,
    height: float = 80.0,
    standoff: float = DEFAULT_STANDOFF,
    density: float = DEFAULT_DENSITY,
    speed: float | None = None,
    steps: int | None = None,
    dt: float = DEFAULT_DT,
    lat_top: float = 75.0,
    lat_bottom: float = -10.0,
    start_longitude: float = 180.0,
    mode: Literal["meridians", "spiral"] = "meridians",
) -> FloatArray:
    """Look at the centre of a sphere from all around (paper Fig. 2a); ``(n, 4, 4)`` poses in W.

    The sphere has radius ``radius`` (mm) and its centre ``height`` (mm) above the table on
    the table axis. The measured spot travels over the band of latitudes ``lat_top`` (deg,
    near the top) down to ``lat_bottom`` (deg, a little below the equator), over all
    longitudes, starting at ``start_longitude`` (deg; 180° faces the robot when θ = 0) and
    going toward increasing longitude:

    - ``mode="meridians"``: down one meridian, along the bottom parallel to the next, up, along
      the top parallel, …; meridians at most ``density`` (mm) apart on the equator, so the
      longitudes cover 360° once;
    - ``mode="spiral"``: one spiral from ``lat_top`` down to ``lat_bottom`` whose turns are
      ``density`` (mm) apart along the meridian (at least one full turn).

    The probe stands ``standoff`` (mm) outside the surface on the radius, its z axis toward
    the centre, its x axis the horizontal tangent toward increasing longitude (eq. 12 form:
    ``ypr = (longitude + 180°, 90° + latitude, 90°)``). Spots are ``speed · dt`` (mm) apart,
    or ``steps`` locations span the path.
    """
    p = ScanParameters(radius=radius, height=height, standoff=standoff, density=density,
                       speed=speed, steps=steps, dt=dt)
    assert p.radius is not None
    assert p.height is not None
    top = math.radians(_between("lat_top", lat_top, -89.0, 89.0, "deg"))
    bottom = math.radians(_between("lat_bottom", lat_bottom, -89.0, 89.0, "deg"))
    if bottom >= top:
        raise ValueError(f"lat_bottom ({lat_bottom!r} deg) must be below lat_top ({lat_top!r} deg)")
    lowest = p.height + p.radius * math.sin(bottom)
    if lowest < 0.0:
        raise ValueError(
            f"lat_bottom = {lat_bottom!r} deg puts the lowest spot {-lowest:.3g} mm below the "
            "table; raise lat_bottom or height"
        )
    phi0 = math.radians(_number("start_longitude", start_longitude))
    kind = _mode(mode, ("meridians", "spiral"))
    if kind == "meridians":
        n_mer = max(2, math.ceil(2.0 * math.pi * p.radius / p.density - 1e-9))
        phis = phi0 + np.arange(n_mer) * (2.0 * math.pi / n_mer)
        starts = np.where(np.arange(n_mer) % 2 == 0, top, bottom)
        ends = np.where(np.arange(n_mer) % 2 == 0, bottom, top)
        corners = np.stack(
            [np.repeat(phis, 2), np.stack([starts, ends], axis=-1).reshape(-1)], axis=-1
        )
        # Split the long parallels between meridians so that every segment is short in φ.
        corners = _split_longitude(corners)
    else:
        turns = max(1.0, (top - bottom) * p.radius / p.density)
        n_seg = max(1, math.ceil(2.0 * math.pi * turns / _MAX_DPHI))
        f = np.linspace(0.0, 1.0, n_seg + 1)
        corners = np.stack([phi0 + 2.0 * math.pi * turns * f, top + (bottom - top) * f], axis=-1)
    coords = _resample(corners, _sphere_map(p.radius, p.height), p)
    phi, lat = coords[:, 0], coords[:, 1]
    spot = _sphere_map(p.radius, p.height)(coords)
    return _poses(_looking_in(phi, lat), spot, p.standoff)


def _split_longitude(corners: FloatArray) -> FloatArray:
    """Insert corners so that no segment of a (φ, ·) polyline spans more than 5° of φ."""
    a, b = corners[:-1], corners[1:]
    pieces = np.maximum(1, np.ceil(np.abs(b[:, 0] - a[:, 0]) / _MAX_DPHI)).astype(np.int64)
    seg = np.repeat(np.arange(len(pieces)), pieces)
    first = np.cumsum(pieces) - pieces
    f = (np.arange(int(pieces.sum())) - first[seg]) / pieces[seg]
    out = a[seg] + f[:, None] * (b - a)[seg]
    return np.concatenate([out, corners[-1:]], axis=0)


def cylindrical(
    *,
    radius: float = 50.0,
    height: float = 120.0,
    standoff: float = DEFAULT_STANDOFF,
    density: float = DEFAULT_DENSITY,
    speed: float | None = None,
    steps: int | None = None,
    dt: float = DEFAULT_DT,
    margin: float = 10.0,
    start_longitude: float = 180.0,
    mode: Literal["helix", "rings"] = "helix",
) -> FloatArray:
    """Go around the side of a cylinder (paper Fig. 2b); ``(n, 4, 4)`` poses in W.

    The cylinder (radius ``radius``, height ``height``, mm) stands on the table, centred on
    its axis. The spot scans its side from ``height − margin`` down to ``margin`` (mm above
    the table), starting at ``start_longitude`` (deg) toward increasing longitude:

    - ``mode="helix"``: one helix of pitch ``density`` (mm; at least one full turn);
    - ``mode="rings"``: full rings ``density`` (mm) apart, each ring followed by a vertical
      step down to the next, every ring in the same sense.

    The probe axis is horizontal and points at the cylinder's axis from ``standoff`` (mm)
    outside the surface; its x axis is the horizontal tangent toward increasing longitude
    (``ypr = (longitude + 180°, 90°, 90°)``). Spots are ``speed · dt`` (mm) apart, or
    ``steps`` locations span the path.
    """
    p = ScanParameters(radius=radius, height=height, standoff=standoff, density=density,
                       speed=speed, steps=steps, dt=dt)
    assert p.radius is not None
    assert p.height is not None
    if p.height <= 0.0:
        raise ValueError(f"height must be > 0 mm, got {p.height!r}")
    m = _between("margin", margin, 0.0, p.height / 2.0, "mm")
    phi0 = math.radians(_number("start_longitude", start_longitude))
    kind = _mode(mode, ("helix", "rings"))
    z_hi, z_lo = p.height - m, m
    span = z_hi - z_lo
    if kind == "helix":
        turns = max(1.0, span / p.density)
        n_seg = max(1, math.ceil(2.0 * math.pi * turns / _MAX_DPHI))
        f = np.linspace(0.0, 1.0, n_seg + 1)
        corners = np.stack([phi0 + 2.0 * math.pi * turns * f, z_hi + (z_lo - z_hi) * f], axis=-1)
    else:
        n_rings = math.floor(span / p.density + 1e-9) + 1
        z = z_hi - np.arange(n_rings) * p.density
        ring_phi = phi0 + 2.0 * math.pi * np.arange(n_rings + 1)
        # Each ring: (start, z_j) → (start + 2π, z_j); then the step down at the same φ.
        corners = np.stack(
            [np.repeat(ring_phi[1:], 2)[:-1], np.repeat(z, 2)[1:]], axis=-1
        )
        corners = np.concatenate([[[phi0, z_hi]], corners], axis=0)
        corners = _split_longitude(corners)
    surface = _cylinder_map(p.radius)
    coords = _resample(corners, surface, p)
    phi = coords[:, 0]
    return _poses(_looking_in(phi, np.zeros_like(phi)), surface(coords), p.standoff)


def _raster(p: ScanParameters, tilt: float) -> FloatArray:
    """Raster of passes along x over the box top, probe rotation :func:`_down` (``tilt`` rad)."""
    assert p.length is not None
    assert p.width is not None
    assert p.height is not None
    n_pass = max(1, math.floor(p.width / p.density + 1e-9))
    y = (np.arange(n_pass) - 0.5 * (n_pass - 1)) * p.density
    half = 0.5 * p.length
    x_start = np.where(np.arange(n_pass) % 2 == 0, -half, half)
    corners = np.stack(
        [np.stack([x_start, -x_start], axis=-1).reshape(-1), np.repeat(y, 2)], axis=-1
    )
    top = p.height

    def surface(c: FloatArray) -> FloatArray:
        return np.stack([c[..., 0], c[..., 1], np.full(c.shape[:-1], top)], axis=-1)

    coords = _resample(corners, surface, p)
    return _poses(_down(tilt), surface(coords), p.standoff)


def zigzag(
    *,
    length: float = 200.0,
    width: float = 160.0,
    height: float = 60.0,
    standoff: float = DEFAULT_STANDOFF,
    density: float = DEFAULT_DENSITY,
    speed: float | None = None,
    steps: int | None = None,
    dt: float = DEFAULT_DT,
) -> FloatArray:
    """Raster over the top face of a box with the probe pointing straight down (paper
    Fig. 2c); ``(n, 4, 4)`` poses in W.

    The top face is ``length`` (mm, along W's x) × ``width`` (mm, along y), centred on the
    table axis at ``height`` (mm) above the table (a rectangle on top of a cylinder works the
    same way). Passes run along x, back and forth, ``density`` (mm) apart and centred across
    the width (``floor(width / density)`` passes, each the middle of a ``density``-wide
    stripe); the first pass starts at ``(−length/2, y_min)``. The probe stands ``standoff``
    (mm) straight above the spot, z axis = −z of W, x axis = +y of W, y axis = +x of W
    (``ypr = (−90°, 180°, 0°)``, constant). Spots are ``speed · dt`` (mm) apart, or ``steps``
    locations span the path.
    """
    p = ScanParameters(length=length, width=width, height=height, standoff=standoff,
                       density=density, speed=speed, steps=steps, dt=dt)
    return _raster(p, 0.0)


def zigzag_tilted(
    *,
    length: float = 200.0,
    width: float = 160.0,
    height: float = 60.0,
    standoff: float = DEFAULT_STANDOFF,
    density: float = DEFAULT_DENSITY,
    speed: float | None = None,
    steps: int | None = None,
    dt: float = DEFAULT_DT,
    tilt: float = 30.0,
) -> FloatArray:
    """The :func:`zigzag` raster with the probe tilted by ``tilt`` (deg, |tilt| ≤ 85) about
    the pass direction (W's x axis; paper Fig. 2d); ``(n, 4, 4)`` poses in W.

    The spots are those of :func:`zigzag`; the probe rotation is ``Rx(tilt)`` times the
    straight-down one, constant along the path, so its z axis makes the angle ``|tilt|`` with
    −z of W and, for a positive tilt, leans toward +y: the probe stands on the −y side of the
    spot, ``standoff`` (mm) from it along the tilted laser axis.
    """
    p = ScanParameters(length=length, width=width, height=height, standoff=standoff,
                       density=density, speed=speed, steps=steps, dt=dt)
    return _raster(p, math.radians(_between("tilt", tilt, -85.0, 85.0, "deg")))


def hold(
    *,
    height: float = 50.0,
    pitch: float = 100.0,
    roll: float = 90.0,
    yaw: float = 0.0,
    distance: float = 250.0,
    steps: int = 200,
    dt: float = DEFAULT_DT,
) -> FloatArray:
    """The paper's eq. 12 pose held still for ``steps`` locations; ``(steps, 4, 4)`` in W.

    ``T_L = T(0, 0, height)·Rz(yaw)·Ry(pitch)·Rz(roll)·T(0, 0, −distance)``: the probe looks
    at the point ``height`` (mm) up the table axis from ``distance`` (mm, within the measuring
    range 70–250) with Adept angles ``yaw``, ``pitch``, ``roll`` (deg). The defaults are eq. 12:
    ``T(0,0,50)·Ry(100°)·Rz(90°)·T(0,0,−250)``, the probe at
    ``(−250·sin 100°, 0, 50 − 250·cos 100°)``. ``dt`` (s) is only checked (the path does not
    move).
    """
    h = _number("height", height)
    angles = [math.radians(_number(name, v)) for name, v in
              (("yaw", yaw), ("pitch", pitch), ("roll", roll))]
    d = _standoff("distance", distance)
    n = _steps(steps, 1)
    _positive("dt", dt, "s")
    R = rot_z(angles[0]) @ rot_y(angles[1]) @ rot_z(angles[2])
    T = transform(R, [0.0, 0.0, h]) @ translation(0.0, 0.0, -d)
    return np.repeat(T[None], n, axis=0)


# --------------------------------------------------------------------------------------------
# Registry, built-in paths, conversion to locations

#: The scan patterns by name (paper Fig. 2 and eq. 12); each returns ``(n, 4, 4)`` poses in W.
PATTERNS: dict[str, Callable[..., FloatArray]] = {
    "spherical": spherical,
    "cylindrical": cylindrical,
    "zigzag": zigzag,
    "zigzag_tilted": zigzag_tilted,
    "hold": hold,
}

#: One line per pattern, for ``scand toolpath --list``.
DESCRIPTIONS: dict[str, str] = {
    "spherical": "look at a sphere's centre from all around: meridians (or a spiral) over "
                 "longitudes 0..360°, latitudes lat_top..lat_bottom",
    "cylindrical": "helix (or stacked rings) around a cylinder, probe horizontal, pointing "
                   "at the axis",
    "zigzag": "raster over a box's top face, passes along x density apart, probe straight down",
    "zigzag_tilted": "the zigzag raster with the probe tilted by tilt (deg) about the pass "
                     "direction",
    "hold": "the paper's eq. 12 pose T(0,0,50)·Ry(100°)·Rz(90°)·T(0,0,−250) held for steps "
            "locations",
}


def pattern_parameters(name: str) -> dict[str, Any]:
    """The keyword parameters of pattern ``name`` and their defaults (interface units)."""
    func = _pattern(name)
    return {k: v.default for k, v in inspect.signature(func).parameters.items()}


def _pattern(name: str) -> Callable[..., FloatArray]:
    try:
        return PATTERNS[name]
    except KeyError:
        raise ValueError(
            f"unknown pattern {name!r}; choose from {', '.join(PATTERNS)}"
        ) from None


def generate(name: str, **params: Any) -> FloatArray:
    """Poses ``(n, 4, 4)`` (W, mm) of pattern ``name`` with keyword ``params`` (interface
    units). An unknown pattern or parameter, or a bad value, raises :class:`ValueError`
    naming it."""
    func = _pattern(name)
    known = inspect.signature(func).parameters
    for key in params:
        if key not in known:
            raise ValueError(
                f"pattern {name} has no parameter {key!r} (it takes {', '.join(known)})"
            )
    return func(**params)


#: The parameters of the built-in paths (besides ``dt`` and ``steps``): each goes once around
#: the workpiece (or over the top) in about 20 s, slow enough for the default table limits
#: (ω_max 30 deg/s), and each location is reachable at some table angle in the default cell.
_BUILTIN: Final[dict[str, dict[str, Any]]] = {
    "spherical": {"mode": "meridians", "density": 30.0},
    # From 100 mm down to 40 mm: lower, the probe body would meet the table top.
    "cylindrical": {"mode": "helix", "density": 80.0, "height": 140.0, "margin": 40.0},
    "zigzag": {"density": 20.0},
    "zigzag_tilted": {"density": 20.0, "tilt": 30.0},
    "hold": {},
}


def builtin_paths(dt: float = DEFAULT_DT, steps: int = 200) -> dict[str, FloatArray]:
    """The built-in scan paths of the benchmarks and tests: ``{name: (steps, 4, 4) poses}``.

    One per pattern, each exactly ``steps`` locations ``dt`` (s) apart (200 × 0.1 s: the
    paper's 20 s test motion), with the patterns' default workpieces (sphere r 60 mm centred
    80 mm up, cylinder r 50 × 120 mm, box top 200 × 160 mm at 60 mm) and standoff 150 mm,
    for the default cell (Viper s650, table at ``T_R(θ) = T(500, 0, 200)·Rz(θ)``):

    - ``spherical``: 13 meridians (density 30 mm) from 75° down to −10° latitude, once around;
    - ``cylindrical``: a helix of pitch 80 mm on a 140 mm cylinder, from 100 mm down to 40 mm
      (lower, the probe body would meet the table top), once around;
    - ``zigzag``: 8 passes 20 mm apart, probe straight down (about a tenth of it is out of
      reach at θ = 0: the table has to turn a little);
    - ``zigzag_tilted``: the same, probe tilted 30° about the pass direction;
    - ``hold``: eq. 12 held still.
    """
    return {name: generate(name, dt=dt, steps=steps, **kw) for name, kw in _BUILTIN.items()}


def to_locations(
    poses: FloatArray,
    *,
    path_id: str | None = None,
    dt: float | None = None,
    form: Literal["T", "ypr"] = "T",
) -> list[Location]:
    """SPEC section 2 locations of one path from poses ``(n, 4, 4)`` (W, mm).

    ``seq`` counts 0..n−1 and the last location has ``end: true``; ``path`` is ``path_id``
    when given; ``t = seq · dt`` (s) when ``dt`` is given. ``form="T"`` (the default) writes
    the 4x4 matrix ``T`` (exact, no angle conversion); ``form="ypr"`` writes ``xyz`` (mm) and
    Adept ``ypr`` (deg; pitch in 0..180, roll 0 where the pitch is 0 or 180).
    """
    T = np.asarray(poses, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (n, 4, 4), got {T.shape}")
    if form not in ("T", "ypr"):
        raise ValueError(f"form must be 'T' or 'ypr', got {form!r}")
    n = T.shape[0]
    times: list[float | None] = [None] * n if dt is None else (np.arange(n) * dt).tolist()
    common: Mapping[str, Any] = {} if path_id is None else {"path": path_id}
    if form == "T":
        mats = T.copy()
        mats[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
        rows = mats.tolist()
        return [
            Location(seq=k, T=rows[k], end=k == n - 1, t=times[k], **common) for k in range(n)
        ]
    xyz = T[:, :3, 3].tolist()
    ypr = np.rad2deg(matrix_to_ypr(T[:, :3, :3])).tolist()
    return [
        Location(seq=k, xyz=xyz[k], ypr=ypr[k], end=k == n - 1, t=times[k], **common)
        for k in range(n)
    ]
