"""Pictures of configuration maps and planned paths (paper Figs. 4–11).

Pure rendering: every function takes arrays in interface units (deg, deg/s, deg/s², s) and
returns a :class:`matplotlib.figure.Figure` drawn on the non-interactive Agg canvas; nothing
here reads files or touches pyplot's global state. :func:`save_figure` writes one.

- :func:`map_figure`: the grayscale map M_G (eq. 11, Fig. 5) or the binary map M_B (eq. 8,
  Fig. 4) in two views side by side: *planar* (table angle −180..180° up, time step right,
  Fig. 5a) and *cylindrical* (the map wrapped around the table axis and seen from above it:
  polar angle = table angle, radius = time step, Fig. 5c). With a :class:`PlanTrace` the
  planned θ path is drawn over both views (wrapped into −180..180° on the planar view, broken
  at the seam), delayed and unreachable steps are marked, and two panels under the planar
  map plot the table speed ω and acceleration α with the ω_max / α_max limits dashed
  (Figs. 7–11).
- :func:`column_figure`: one location over every table angle (Fig. 6d): f and f_joints
  against θ, the obstacle and singularity factors under them, the reachable intervals
  shaded and the best angle marked.

Gray levels: the gray ramp runs from a dark gray at f = 0 to white at the map's largest f
(the colour bar gives the values), so black is kept for the forbidden cells — out of range
(M_B = 0) or f = 0.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # never switch a backend somebody already uses
    matplotlib.use("Agg")

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap, ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "FORBIDDEN_RGB",
    "PLAN_COLOR",
    "PlanTrace",
    "column_angles",
    "column_figure",
    "gray_cmap",
    "grid_angles_deg",
    "map_figure",
    "reachable_intervals",
    "save_figure",
    "wrap_angle",
    "wrap_path",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Colour of forbidden cells (RGB, 0..1): black.
FORBIDDEN_RGB: tuple[float, float, float] = (0.0, 0.0, 0.0)
#: Gray level of an allowed cell with f = 0 (the bottom of the ramp), so it is not black.
GRAY_FLOOR = 0.22
#: Colour of the planned path.
PLAN_COLOR = "#e8301c"
#: Colour of the markers of delayed steps.
DELAY_COLOR = "#ffc400"
#: Colour of the limit lines and of the shaded reachable intervals.
LIMIT_COLOR = "#1f5fbf"
#: Colour of the markers of unreachable locations.
LOST_COLOR = "#ff2bd6"
#: Colour of the centre of the cylindrical view (before step 0: not part of the map).
HOLE_COLOR = "#dfe7f1"
REACH_COLOR = "#2ca02c"

#: Default size of a saved picture (dots per inch).
DEFAULT_DPI = 110


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class PlanTrace:
    """The part of a plan a picture draws (interface units), one entry per step k.

    ``theta``: table angle (deg, continuous: any number of turns) when location k is
    measured; ``omega``: table speed there (deg/s); ``alpha``: acceleration applied from k to
    k+1 (deg/s²); ``delay``: wait inserted before step k (s); ``reachable``: false where no
    table angle reaches the location. ``omega_max`` (deg/s) and ``alpha_max`` (deg/s²) are
    the limits the plan obeys, ``dt`` (s) the step, ``label`` the legend's name of the path,
    ``cost`` the plan's cost terms (``aw``, ``adv``, ``delay``, ``total``; eqs. 36–39).
    """

    theta: FloatArray
    omega: FloatArray
    alpha: FloatArray
    delay: FloatArray
    reachable: BoolArray
    omega_max: float
    alpha_max: float
    dt: float
    label: str = "planned path"
    cost: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        fields = {}
        for name in ("theta", "omega", "alpha", "delay"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.ndim != 1:
                raise ValueError(f"PlanTrace.{name}: expected a 1-D array, got {a.shape}")
            fields[name] = a
        fields["reachable"] = np.asarray(self.reachable, dtype=bool)
        n = fields["theta"].shape[0]
        for name, a in fields.items():
            if a.shape != (n,):
                raise ValueError(f"PlanTrace.{name}: {a.shape[0] if a.ndim else 0} entries, "
                                 f"theta has {n}")
            object.__setattr__(self, name, a)
        if not np.all(np.isfinite(fields["theta"])):
            raise ValueError("PlanTrace.theta: angles must be finite")
        for name in ("omega_max", "alpha_max", "dt"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"PlanTrace.{name}: must be a finite number > 0, got {v}")
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return int(self.theta.shape[0])


# --------------------------------------------------------------------------- helpers


def gray_cmap(floor: float = GRAY_FLOOR) -> LinearSegmentedColormap:
    """The map's colour map: gray ``floor``..1 (dark gray to white) over f, black for the
    masked (forbidden) cells."""
    cmap = LinearSegmentedColormap.from_list(
        "scand_gray", [(floor, floor, floor), (1.0, 1.0, 1.0)], N=256)
    return cmap.with_extremes(bad=FORBIDDEN_RGB)


def wrap_angle(theta_deg: ArrayLike) -> FloatArray:
    """Angles (deg) wrapped into ``[-180, 180)``."""
    th = np.asarray(theta_deg, dtype=float)
    return np.asarray((th + 180.0) % 360.0 - 180.0, dtype=float)


def wrap_path(x: ArrayLike, theta_deg: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """A continuous angle path for a planar plot in ``[-180, 180]``, broken at the seam.

    ``x`` (time steps) and ``theta_deg`` (deg, continuous, any number of turns) are 1-D of
    equal length. Where a segment crosses ±180° the point where it reaches the edge is
    inserted, then a NaN (a break in the line), then the same point on the opposite edge,
    so the line leaves the picture at one edge and comes back at the other, never crossing
    it. Returns ``(x, y)`` with y in deg.
    """
    xs = np.asarray(x, dtype=float)
    th = np.asarray(theta_deg, dtype=float)
    if xs.ndim != 1 or th.shape != xs.shape:
        raise ValueError(f"x and theta must be 1-D of equal length, got {xs.shape}, {th.shape}")
    if xs.size == 0:
        return xs.copy(), th.copy()
    turn = np.floor((th + 180.0) / 360.0)  # turn index: θ in [360·t − 180, 360·t + 180)
    wrapped = th - 360.0 * turn
    out_x: list[float] = [float(xs[0])]
    out_y: list[float] = [float(wrapped[0])]
    for k in range(1, xs.size):
        a, b = th[k - 1], th[k]
        ta, tb = int(turn[k - 1]), int(turn[k])
        seams = (range(ta + 1, tb + 1) if tb > ta else range(ta, tb, -1))
        for t in seams:
            s = 360.0 * t - 180.0  # the seam crossed, in unwrapped degrees
            u = (s - a) / (b - a)
            xc = float(xs[k - 1] + u * (xs[k] - xs[k - 1]))
            top, bottom = (180.0, -180.0) if tb > ta else (-180.0, 180.0)
            out_x += [xc, math.nan, xc]
            out_y += [top, math.nan, bottom]
        out_x.append(float(xs[k]))
        out_y.append(float(wrapped[k]))
    return np.array(out_x), np.array(out_y)


def reachable_intervals(theta_deg: ArrayLike, valid: ArrayLike) -> list[tuple[float, float]]:
    """The runs of ``valid`` over the sorted sample angles ``theta_deg`` (deg) as
    ``(first, last)`` angle pairs (deg), in increasing order. A run that wraps around the
    ±180° seam comes out as two intervals (one at each end)."""
    th = np.asarray(theta_deg, dtype=float)
    ok = np.asarray(valid, dtype=bool)
    if th.ndim != 1 or ok.shape != th.shape:
        raise ValueError(f"theta and valid must be 1-D of equal length, got {th.shape}, "
                         f"{ok.shape}")
    edges = np.diff(np.concatenate(([0], ok.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1) - 1
    return [(float(th[i]), float(th[j])) for i, j in zip(starts, stops, strict=True)]


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained", dpi=DEFAULT_DPI)
    FigureCanvasAgg(fig)
    return fig


def _grid_angles_deg(n_angles: int) -> FloatArray:
    """Row angles (deg) of an ``n_angles``-row map: row i is ``-180 + i·360/n`` (eq. 7)."""
    return -180.0 + np.arange(n_angles) * (360.0 / n_angles)


def _prepare_map(values: ArrayLike, valid: ArrayLike | None, binary: bool) -> np.ma.MaskedArray:
    """The map as a masked array: masked (drawn black) where forbidden."""
    f = np.asarray(values, dtype=float)
    if f.ndim != 2 or f.shape[0] < 2 or f.shape[1] < 1:
        raise ValueError(f"a map must have shape (n_angles ≥ 2, n_steps ≥ 1), got {f.shape}")
    if not np.all(np.isfinite(f)):
        raise ValueError("the map holds NaN or infinite values")
    ok = f > 0.0 if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != f.shape:
        raise ValueError(f"valid has shape {ok.shape}, the map {f.shape}")
    if binary:
        return np.ma.MaskedArray(np.ones_like(f), mask=~ok)
    return np.ma.MaskedArray(f, mask=~ok | (f <= 0.0))


def _angle_axis(ax: Axes) -> None:
    ax.set_ylim(-180.0, 180.0)
    ax.set_yticks(np.arange(-180, 181, 45))
    ax.set_ylabel("table angle θ (deg)")


# --------------------------------------------------------------------------- map figure


def map_figure(
    values: ArrayLike,
    *,
    valid: ArrayLike | None = None,
    binary: bool = False,
    plan: PlanTrace | None = None,
    title: str | None = None,
    dt: float | None = None,
) -> Figure:
    """The configuration map, planar and cylindrical views, with an optional plan.

    ``values``: ``(n_angles, n_steps)``, row i the table angle ``-180 + i·360/n_angles`` deg
    (eq. 7), column k the location ``seq = k``: f (eq. 11) in 0..1. ``valid``: M_B (eq. 8),
    same shape (default: ``values > 0``). ``binary``: draw M_B (white allowed, black
    forbidden, Fig. 4) instead of the gray levels. ``plan``: its θ path over both views,
    its ω and α panels under the planar map and a summary box; it must have one entry per
    column. ``dt`` (s): the step, named on the time axis (default: the plan's, if any).
    ``title``: the figure's title.

    Axes carry labels (``ax.get_label()``): ``"planar"``, ``"cylindrical"``, and with a plan
    ``"omega"``, ``"alpha"`` and ``"summary"``.
    """
    data = _prepare_map(values, valid, binary)
    n_angles, n_steps = data.shape
    if plan is not None and len(plan) != n_steps:
        raise ValueError(f"the plan has {len(plan)} steps, the map {n_steps} columns")
    if dt is None and plan is not None:
        dt = plan.dt
    res = 360.0 / n_angles
    if binary:
        cmap: ListedColormap | LinearSegmentedColormap = ListedColormap(
            ["white"]).with_extremes(bad=FORBIDDEN_RGB)
        norm = Normalize(0.0, 1.0)
    else:
        cmap = gray_cmap()
        top = float(data.max()) if data.count() else 1.0
        norm = Normalize(0.0, top if top > 0.0 else 1.0)

    cax = ax_w = ax_a = ax_txt = None
    if plan is None:
        fig = _new_figure(13.0, 5.2)
        gs = fig.add_gridspec(1, 2, width_ratios=(1.7, 1.0))
        ax_map = fig.add_subplot(gs[0, 0], label="planar")
        ax_cyl = fig.add_subplot(gs[0, 1], projection="polar", label="cylindrical")
    else:
        fig = _new_figure(13.0, 8.8)
        gs = fig.add_gridspec(3, 2, width_ratios=(1.7, 1.0), height_ratios=(2.7, 1.0, 1.0))
        ax_map = fig.add_subplot(gs[0, 0], label="planar")
        ax_w = fig.add_subplot(gs[1, 0], sharex=ax_map, label="omega")
        ax_a = fig.add_subplot(gs[2, 0], sharex=ax_map, label="alpha")
        ax_cyl = fig.add_subplot(gs[0, 1], projection="polar", label="cylindrical")
        if binary:
            ax_txt = fig.add_subplot(gs[1:, 1], label="summary")
        else:
            side = gs[1:, 1].subgridspec(2, 1, height_ratios=(0.13, 1.0))
            cax = fig.add_subplot(side[0], label="colorbar")
            ax_txt = fig.add_subplot(side[1], label="summary")

    # Planar view (Fig. 5a): rows are cells centred on their grid angle.
    image = ax_map.imshow(
        data, cmap=cmap, norm=norm, origin="lower", aspect="auto", interpolation="nearest",
        extent=(-0.5, n_steps - 0.5, -180.0 - res / 2.0, 180.0 - res / 2.0))
    _angle_axis(ax_map)
    ax_map.set_xlim(-0.5, n_steps - 0.5)
    ax_map.set_title("planar view: " + ("binary map M_B" if binary else "grayscale map M_G"),
                     fontsize=10)
    step_label = "time step k" + (f" (Δt = {dt:g} s)" if dt is not None else "")
    if ax_a is None:
        ax_map.set_xlabel(step_label)
    else:
        ax_map.tick_params(labelbottom=False)

    r0 = _cylinder_view(ax_cyl, data, cmap, norm, res)

    handles: list[Line2D | Patch] = []
    if binary:
        handles += [Patch(facecolor="white", edgecolor="0.4", label="in range (M_B = 1)"),
                    Patch(facecolor="black", label="out of range (M_B = 0)")]
    else:
        label = "value function f (eq. 33); black: forbidden (out of range or f = 0)"
        if cax is not None:
            cbar = fig.colorbar(image, cax=cax, orientation="horizontal")
        else:
            label = "value function f (eq. 33)\nblack: forbidden (out of range or f = 0)"
            cbar = fig.colorbar(image, ax=ax_cyl, orientation="vertical", fraction=0.05,
                                pad=0.06, shrink=0.75)
        cbar.set_label(label, fontsize=8)
        cbar.ax.tick_params(labelsize=8)

    if plan is not None and ax_w is not None and ax_a is not None and ax_txt is not None:
        handles += _draw_plan(ax_map, ax_cyl, ax_w, ax_a, plan, r0, step_label)
        _summary(ax_txt, plan, data)
    if handles:
        ax_map.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.88)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def _cylinder_view(ax: Axes, data: np.ma.MaskedArray, cmap: ListedColormap |
                   LinearSegmentedColormap, norm: Normalize, res: float) -> float:
    """Fig. 5c: the map wrapped around the table axis and seen along it (polar angle = θ,
    radius = time step, outwards); returns the radius of step 0."""
    n_angles, n_steps = data.shape
    r0 = max(1.0, 0.3 * n_steps)  # inner radius, so the first steps are not squashed
    theta_edges = np.radians(-180.0 - res / 2.0 + np.arange(n_angles + 1) * res)
    r_edges = r0 + np.arange(n_steps + 1) - 0.5
    ax.set_facecolor(HOLE_COLOR)
    ax.pcolormesh(theta_edges, r_edges, data.T, cmap=cmap, norm=norm, shading="flat",
                  rasterized=True)
    ax.set_ylim(0.0, r_edges[-1])
    ax.set_theta_zero_location("E")
    ax.set_theta_direction(1)
    ax.set_xticks(np.radians(np.arange(0, 360, 45)))
    ax.set_xticklabels(["0°", "45°", "90°", "135°", "±180°", "−135°", "−90°", "−45°"])
    ticks = _nice_steps(n_steps)
    ax.set_yticks(r0 + ticks)
    ax.set_yticklabels([f"k={int(k)}" for k in ticks], fontsize=7, color="#0b3d91",
                       bbox={"boxstyle": "round,pad=0.15", "facecolor": "white",
                             "edgecolor": "none", "alpha": 0.8})
    ax.set_rlabel_position(112.5)
    ax.grid(color="#7a9cd6", alpha=0.55, linewidth=0.6)
    ax.set_title("cylindrical view: polar angle = table angle θ,\n"
                 "radius = time step k (outwards)", fontsize=10)
    return r0


def _nice_steps(n_steps: int) -> FloatArray:
    """Three or four round step numbers in ``0 .. n_steps - 1`` for the radial ticks."""
    last = max(n_steps - 1, 1)
    raw = last / 3.0
    mag = 10.0 ** math.floor(math.log10(raw)) if raw >= 1 else 1.0
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    step = max(1.0, round(step))
    return np.arange(0.0, last + 0.5, step)


def _draw_plan(ax_map: Axes, ax_cyl: Axes, ax_w: Axes, ax_a: Axes, plan: PlanTrace,
               r0: float, step_label: str) -> list[Line2D | Patch]:
    k = np.arange(len(plan), dtype=float)
    x, y = wrap_path(k, plan.theta)
    ax_map.plot(x, y, color=PLAN_COLOR, linewidth=1.8, solid_capstyle="butt")
    ax_cyl.plot(np.radians(plan.theta), r0 + k, color=PLAN_COLOR, linewidth=1.6)
    handles: list[Line2D | Patch] = [Line2D([], [], color=PLAN_COLOR, linewidth=1.8,
                                           label=plan.label)]
    delayed = np.flatnonzero(plan.delay > 0.0)
    if delayed.size:
        size = 40 if delayed.size <= 20 else 18
        style = {"marker": "v", "s": size, "color": DELAY_COLOR, "edgecolors": "black",
                 "linewidths": 0.5, "zorder": 4}
        ax_map.scatter(delayed, wrap_angle(plan.theta[delayed]), **style)
        ax_cyl.scatter(np.radians(plan.theta[delayed]), r0 + delayed, **style)
        handles.append(Line2D([], [], linestyle="none", marker="v", markersize=7,
                              markerfacecolor=DELAY_COLOR, markeredgecolor="black",
                              label=f"delayed step ({delayed.size})"))
    lost = np.flatnonzero(~plan.reachable)
    if lost.size:
        style = {"marker": "x", "s": 14, "color": LOST_COLOR, "linewidths": 0.9, "zorder": 4}
        ax_map.scatter(lost, wrap_angle(plan.theta[lost]), **style)
        ax_cyl.scatter(np.radians(plan.theta[lost]), r0 + lost, **style)
        handles.append(Line2D([], [], linestyle="none", marker="x", color=LOST_COLOR,
                              label=f"unreachable location ({lost.size})"))

    # ω at the steps (Figs. 8c, 9c, 11), α applied from k to k+1 (Figs. 8d, 9d, 11).
    _limit_panel(ax_w, k, plan.omega, plan.omega_max, "ω (deg/s)", "ω_max", steps=False)
    _limit_panel(ax_a, k, plan.alpha, plan.alpha_max, "α (deg/s²)", "α_max", steps=True)
    if delayed.size:  # a rug of the delayed steps along the top of the ω panel
        ax_w.plot(delayed, np.full(delayed.size, 0.97), linestyle="none", marker="v",
                  markersize=4, color=DELAY_COLOR, markeredgecolor="black",
                  markeredgewidth=0.4, transform=ax_w.get_xaxis_transform(), clip_on=False)
    ax_w.tick_params(labelbottom=False)
    ax_a.set_xlabel(step_label)
    return handles


def _limit_panel(ax: Axes, k: FloatArray, values: FloatArray, limit: float, ylabel: str,
                 limit_name: str, *, steps: bool) -> None:
    if steps:
        ax.step(k, values, where="post", color="black", linewidth=1.1)
    else:
        ax.plot(k, values, color="black", linewidth=1.1)
    for sign in (1.0, -1.0):
        ax.axhline(sign * limit, color=LIMIT_COLOR, linestyle="--", linewidth=1.0)
    ax.axhline(0.0, color="0.75", linewidth=0.6, zorder=0)
    peak = float(np.max(np.abs(values))) if values.size else 0.0
    span = max(limit, peak) * 1.3
    ax.set_ylim(-span, span)
    ax.set_ylabel(ylabel)
    right = ax.get_yaxis_transform()  # x in axes units, y in data units
    ax.text(0.995, limit, f"+{limit_name} = {limit:g}", transform=right, fontsize=7,
            va="bottom", ha="right", color=LIMIT_COLOR)
    ax.text(0.995, -limit, f"−{limit_name}", transform=right, fontsize=7, va="top",
            ha="right", color=LIMIT_COLOR)
    ax.grid(axis="x", color="0.88", linewidth=0.6)


def _summary(ax: Axes, plan: PlanTrace, data: np.ma.MaskedArray) -> None:
    """A small text box: what the plan does, in numbers."""
    ax.axis("off")
    delayed = plan.delay > 0.0
    lines = [
        f"{len(plan)} steps, Δt = {plan.dt:g} s",
        f"delayed steps: {int(delayed.sum())} ({float(plan.delay.sum()):.2f} s in all)",
        f"unreachable locations: {int((~plan.reachable).sum())}",
        f"max |ω| = {float(np.max(np.abs(plan.omega))):.3g} deg/s "
        f"(limit {plan.omega_max:g})",
        f"max |α| = {float(np.max(np.abs(plan.alpha))):.3g} deg/s² "
        f"(limit {plan.alpha_max:g})",
        f"table turned {float(np.sum(np.abs(np.diff(plan.theta)))):.0f}° in all, "
        f"{plan.theta[0]:.1f}° → {plan.theta[-1]:.1f}°",
        f"map: {100.0 * float(np.mean(np.ma.getmaskarray(data))):.0f}% forbidden",
    ]
    if plan.cost:
        c = plan.cost
        lines.append("")
        lines.append("cost (eqs. 36–39):")
        lines += [f"  C_{key} = {c[key]:.4g}" for key in ("aw", "adv", "delay", "total")
                  if key in c]
    ax.text(0.04, 0.95, "\n".join(lines), transform=ax.transAxes, va="top", ha="left",
            fontsize=8.5, family="monospace",
            bbox={"boxstyle": "round,pad=0.5", "facecolor": "0.97", "edgecolor": "0.7"})


# --------------------------------------------------------------------------- column figure


def column_figure(
    theta_deg: ArrayLike,
    f: ArrayLike,
    *,
    f_joints: ArrayLike | None = None,
    obstacle: ArrayLike | None = None,
    singularity: ArrayLike | None = None,
    valid: ArrayLike | None = None,
    mark_deg: float | None = None,
    mark_label: str = "plan",
    title: str | None = None,
) -> Figure:
    """One location over every table angle (Fig. 6d).

    ``theta_deg``: sorted sample angles (deg, spanning −180..180); ``f``: the value function
    there (eq. 33, 0..1); ``f_joints`` (eq. 10), ``obstacle`` and ``singularity`` (the
    factors, 0..1), drawn where ``valid`` (M_B; default ``f > 0``); the reachable intervals
    are shaded and the largest f is marked. ``mark_deg`` (deg, any turn) draws a vertical
    line there, labelled ``mark_label`` (a plan's angle at this step).

    Axes carry labels ``"column"`` (f and f_joints) and ``"factors"``.
    """
    th = np.asarray(theta_deg, dtype=float)
    fv = np.asarray(f, dtype=float)
    if th.ndim != 1 or th.size < 2 or fv.shape != th.shape:
        raise ValueError(f"theta and f must be 1-D of equal length ≥ 2, got {th.shape}, "
                         f"{fv.shape}")
    ok = fv > 0.0 if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != th.shape:
        raise ValueError(f"valid has shape {ok.shape}, theta {th.shape}")

    def only_valid(a: ArrayLike | None, name: str) -> FloatArray | None:
        if a is None:
            return None
        arr = np.asarray(a, dtype=float)
        if arr.shape != th.shape:
            raise ValueError(f"{name} has shape {arr.shape}, theta {th.shape}")
        return np.where(ok, arr, np.nan)

    fj = only_valid(f_joints, "f_joints")
    ob = only_valid(obstacle, "obstacle")
    sg = only_valid(singularity, "singularity")

    fig = _new_figure(9.5, 6.2)
    gs = fig.add_gridspec(2, 1, height_ratios=(2.3, 1.0))
    ax = fig.add_subplot(gs[0], label="column")
    ax_fac = fig.add_subplot(gs[1], sharex=ax, label="factors")
    intervals = reachable_intervals(th, ok)
    half = float(np.median(np.diff(th))) / 2.0
    for axis in (ax, ax_fac):
        for lo, hi in intervals:
            axis.axvspan(max(lo - half, th[0]), min(hi + half, th[-1]), color=REACH_COLOR,
                         alpha=0.13, linewidth=0)
    top = float(np.nanmax(np.where(ok, fv, np.nan))) if ok.any() else 0.0
    ax.plot(th, fv, color="black", linewidth=2.0, label="f = f_joints · obstacle · singularity")
    if fj is not None:
        ax.plot(th, fj, color="#1f77b4", linewidth=1.0, linestyle=(0, (4, 2)),
                label="f_joints (eq. 10, joint limits only)")
    if ok.any():
        i = int(np.nanargmax(np.where(ok, fv, np.nan)))
        ax.plot([th[i]], [fv[i]], "o", color=PLAN_COLOR, markersize=6,
                label=f"best: f = {fv[i]:.3f} at θ = {th[i]:.1f}°")
    if mark_deg is not None:
        m = float(wrap_angle(mark_deg))
        for axis in (ax, ax_fac):
            axis.axvline(m, color=LIMIT_COLOR, linestyle=":", linewidth=1.4)
        ax.plot([], [], color=LIMIT_COLOR, linestyle=":", label=f"{mark_label}: θ = {m:.1f}°")
    reach_total = sum(hi - lo + 2 * half for lo, hi in intervals)
    ax.plot([], [], color=REACH_COLOR, alpha=0.35, linewidth=8,
            label=f"reachable (M_B = 1): {reach_total:.0f}° of 360°")
    ax.set_ylim(0.0, max(top, float(np.nanmax(fj)) if fj is not None and ok.any() else 0.0,
                         1e-3) * 1.25)
    ax.set_ylabel("value f")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    ax.tick_params(labelbottom=False)
    ax.grid(color="0.9", linewidth=0.6)

    if ob is not None:
        ax_fac.plot(th, ob, color="#d62728", linewidth=0.9, label="obstacle factor")
    if sg is not None:
        ax_fac.plot(th, sg, color="#9467bd", linewidth=0.9, linestyle="--",
                    label="singularity factor")
    ax_fac.set_ylim(-0.03, 1.1)
    ax_fac.set_ylabel("factor")
    if ob is not None or sg is not None:
        ax_fac.legend(loc="lower right", fontsize=8, framealpha=0.9)
    ax_fac.set_xlim(th[0], th[-1])
    ax_fac.set_xticks(np.arange(-180, 181, 30))
    ax_fac.set_xlabel("table angle θ (deg)")
    ax_fac.grid(color="0.9", linewidth=0.6)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


# --------------------------------------------------------------------------- saving


def save_figure(fig: Figure, path: str | os.PathLike[str], *, dpi: float = DEFAULT_DPI,
                close: bool = False) -> Path:
    """Write ``fig`` to ``path`` (the format from its suffix: png, svg, pdf, …) at ``dpi``
    dots per inch, the whole figure (no tight crop, so a data point's pixel is where the
    figure's transforms put it). Raises ``OSError`` when the file cannot be written and
    ``ValueError`` for an unknown format. ``close``: release the figure's memory after."""
    target = Path(path)
    try:
        fig.savefig(target, dpi=dpi)
    finally:
        if close:
            fig.clear()
    return target


def column_angles(resolution_deg: float = 0.25) -> FloatArray:
    """Sample angles (deg) for :func:`column_figure`: −180..180 inclusive, ``resolution_deg``
    apart (it must divide 360)."""
    n = 360.0 / resolution_deg
    if not (math.isfinite(n) and n >= 2 and abs(n - round(n)) < 1e-9 * n):
        raise ValueError(f"resolution_deg must divide 360, got {resolution_deg!r}")
    return np.linspace(-180.0, 180.0, round(n) + 1)


def grid_angles_deg(n_angles: int) -> FloatArray:
    """Row angles (deg) of a map with ``n_angles`` rows (eq. 7's d2c, 0-based)."""
    if n_angles < 1:
        raise ValueError(f"n_angles must be ≥ 1, got {n_angles}")
    return _grid_angles_deg(n_angles)
