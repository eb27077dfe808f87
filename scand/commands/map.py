"""``scand map``: pictures of a toolpath's configuration map, with a plan over it.

``scand map PATH.jsonl [--plan PLAN.json] [--binary] -o MAP.png`` renders the grayscale map
M_G (eq. 11; ``--binary``: M_B, eq. 8) of the toolpath in a planar and a cylindrical view;
with ``--plan`` the plan's θ path is drawn over it and the table's ω and α are plotted
under it, with their limits (paper Figs. 4, 5, 7–11).

``scand map PATH.jsonl --column K -o COL.png`` renders location ``seq = K`` over every
table angle: f, f_joints and the obstacle and singularity factors, the reachable intervals
shaded (Fig. 6d); with ``--plan`` the plan's angle at step K is marked.

The cell is the ``--config`` one; without ``--config`` it is the plan's own (its header),
else the default cell. Exit codes: 0 written, 1 bad input file (toolpath or plan) or
unwritable output, 2 bad usage (a plan whose step count differs from the toolpath's, a
column outside the path, an unknown picture format), 78 configuration error.
"""

from __future__ import annotations

import argparse
import math
import os
from typing import TYPE_CHECKING

from scand.commands.common import EXIT_CONFIG, add_config_argument, die

if TYPE_CHECKING:
    import numpy as np
    from matplotlib.figure import Figure
    from numpy.typing import NDArray

    from scand.cell import Cell
    from scand.pictures import PlanTrace
    from scand.planning.planfile import PlanDoc

#: Exit codes.
EXIT_INPUT = 1
EXIT_USAGE = 2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "map",
        help="draw a toolpath's configuration map (and a plan's path over it) as a picture",
        description="Draw the configuration map of a toolpath (paper Figs. 4 and 5: table "
                    "angle −180..180° × time step, gray = value function f, black = "
                    "forbidden) in a planar and a cylindrical view; with --plan, the "
                    "planned table path over it and the table's speed and acceleration "
                    "under it (Figs. 7–11). With --column K, one location over every table "
                    "angle instead (Fig. 6d). See docs/pictures.md.",
    )
    p.add_argument("toolpath", metavar="PATH.jsonl", help="the toolpath (JSON Lines)")
    p.add_argument("--plan", metavar="PLAN.json", default=None,
                   help="a plan file of this toolpath (scand plan) to draw over the map; "
                        "the map is then drawn for the plan's own cell (its header) unless "
                        "--config is given")
    p.add_argument("--binary", action="store_true",
                   help="draw the binary map M_B (in range / out of range) instead of f")
    p.add_argument("--column", type=int, default=None, metavar="K",
                   help="draw location seq = K over all table angles (Fig. 6d) instead")
    p.add_argument("--dpi", type=float, default=None, metavar="N",
                   help="picture resolution, dots per inch (default 110)")
    p.add_argument("-o", "--output", metavar="PICTURE", required=True,
                   help="where to write the picture; the format follows the suffix "
                        "(.png, .svg, .pdf)")
    add_config_argument(p)
    p.set_defaults(func=run_map)


def _load_plan(path: str) -> PlanDoc | str:
    """The plan file, or the one-line reason it cannot be read."""
    import msgspec

    from scand.planning.planfile import read_plan

    try:
        return read_plan(path)
    except OSError as exc:
        return f"{path}: {exc.strerror or exc}"
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as exc:
        return f"{path}: not a plan file: {exc}"


def _cell(args: argparse.Namespace, doc: PlanDoc | None) -> tuple[Cell | None, int, str]:
    """The cell to draw with: ``(cell, 0, "")`` or ``(None, exit code, message)``."""
    from scand.cell import Cell
    from scand.config import ConfigError, cell_from_header, load_config

    if args.config is not None or doc is None:
        try:
            config = load_config(args.config)
        except ConfigError as exc:
            return None, EXIT_CONFIG, str(exc)
        return Cell.from_config(config.cell), 0, ""
    try:
        return Cell.from_config(cell_from_header(doc.cell, source=args.plan)), 0, ""
    except (ConfigError, ValueError) as exc:
        return None, EXIT_INPUT, f"{args.plan}: bad cell header: {exc}"


def _trace(doc: PlanDoc, cell: Cell) -> PlanTrace:
    import numpy as np

    from scand.pictures import PlanTrace

    steps = doc.steps
    header = doc.cell
    return PlanTrace(
        theta=np.array([s.theta for s in steps], dtype=float),
        omega=np.array([s.omega for s in steps], dtype=float),
        alpha=np.array([s.alpha for s in steps], dtype=float),
        delay=np.array([s.delay for s in steps], dtype=float),
        reachable=np.array([s.reachable for s in steps], dtype=bool),
        omega_max=float(header.get("omega_max", math.degrees(cell.omega_max))),
        alpha_max=float(header.get("alpha_max", math.degrees(cell.alpha_max))),
        dt=float(header.get("dt", cell.dt)),
        label=f"{doc.planner} path",
        cost={"aw": doc.cost.aw, "adv": doc.cost.adv, "delay": doc.cost.delay,
              "total": doc.cost.total},
    )


def _plan_words(doc: PlanDoc) -> str:
    c = doc.cost
    return (f"planner {doc.planner}, cost C_path = {c.total:.4g} "
            f"(C_aw {c.aw:.4g} + C_adv {c.adv:.4g} + C_delay {c.delay:.4g})")


def run_map(args: argparse.Namespace) -> int:
    from scand.toolpath import ToolpathError, read_toolpath

    if args.column is not None and args.binary:
        return die("--binary draws the whole map; it does not combine with --column",
                   EXIT_USAGE)
    if args.dpi is not None and not (math.isfinite(args.dpi) and 10.0 <= args.dpi <= 1200.0):
        return die(f"--dpi: must be between 10 and 1200, got {args.dpi:g}", EXIT_USAGE)
    doc = None
    if args.plan is not None:
        loaded = _load_plan(args.plan)
        if isinstance(loaded, str):
            return die(loaded, EXIT_INPUT)
        doc = loaded
    cell, code, message = _cell(args, doc)
    if cell is None:
        return die(message, code)
    try:
        path = read_toolpath(args.toolpath, dt=cell.dt)
    except ToolpathError as exc:
        return die(str(exc), EXIT_INPUT)
    except OSError as exc:
        return die(f"{args.toolpath}: {exc.strerror or exc}", EXIT_INPUT)
    n = len(path)
    if doc is not None and len(doc.steps) != n:
        return die(f"{args.plan} has {len(doc.steps)} steps but {args.toolpath} has {n} "
                   f"locations: the plan is not of this toolpath", EXIT_USAGE)
    name = os.path.basename(args.toolpath) + (f" (path {path.path_id})" if path.path_id else "")
    if args.column is not None:
        return _run_column(args, cell, path.poses, name, doc)
    return _run_map(args, cell, path.poses, name, doc)


def _save(args: argparse.Namespace, fig: Figure) -> int:
    from scand.pictures import DEFAULT_DPI, save_figure

    try:
        save_figure(fig, args.output, dpi=args.dpi or DEFAULT_DPI, close=True)
    except OSError as exc:
        return die(f"{args.output}: {exc.strerror or exc}", EXIT_INPUT)
    except ValueError as exc:
        return die(f"{args.output}: {exc}", EXIT_USAGE)
    return 0


def _run_map(args: argparse.Namespace, cell: Cell, poses: NDArray[np.float64], name: str,
             doc: PlanDoc | None) -> int:
    from scand.maps import MapCache
    from scand.pictures import map_figure

    maps = MapCache(cell, poses, store_q=False)
    f, valid = maps.grayscale(), maps.binary()
    kind = "binary map M_B" if args.binary else "grayscale map M_G"
    title = f"{name}: {kind}, {f.shape[1]} steps × {f.shape[0]} table angles"
    if doc is not None:
        title += f"\n{_plan_words(doc)}"
    fig = map_figure(f, valid=valid, binary=args.binary, title=title, dt=cell.dt,
                     plan=None if doc is None else _trace(doc, cell))
    code = _save(args, fig)
    if code == 0:
        print(f"map: {f.shape[1]} steps × {f.shape[0]} angles, "
              f"{100.0 * (1.0 - valid.mean()):.1f}% out of range"
              + (f", {doc.planner} path" if doc is not None else "") + f" -> {args.output}")
    return code


def _run_column(args: argparse.Namespace, cell: Cell, poses: NDArray[np.float64], name: str,
                doc: PlanDoc | None) -> int:
    import numpy as np

    from scand.kinematics import flange_targets
    from scand.maps import evaluate
    from scand.pictures import column_angles, column_figure

    T = poses
    k = args.column
    if not 0 <= k < T.shape[0]:
        return die(f"--column {k}: the toolpath has locations 0..{T.shape[0] - 1}", EXIT_USAGE)
    theta = column_angles(min(0.25, math.degrees(cell.resolution)))
    v = evaluate(cell, np.radians(theta), flange_targets(cell.arm, T[k:k + 1]))
    title = f"{name}: location seq {k} over all table angles"
    mark = None
    if doc is not None:
        mark = doc.steps[k].theta
        title += f"\n{_plan_words(doc)}"
    fig = column_figure(theta, v.f[:, 0], f_joints=v.f_joints[:, 0], obstacle=v.obstacle[:, 0],
                        singularity=v.singularity[:, 0], valid=v.valid[:, 0], mark_deg=mark,
                        mark_label=f"{doc.planner} at step {k}" if doc is not None else "plan",
                        title=title)
    code = _save(args, fig)
    if code == 0:
        ok = v.valid[:, 0]
        best = float(theta[int(np.argmax(np.where(ok, v.f[:, 0], -1.0)))]) if ok.any() else None
        where = f"best f {v.f[:, 0].max():.3f} at {best:.1f} deg" if best is not None else \
            "reachable at no table angle"
        print(f"column {k}: reachable on {100.0 * ok.mean():.1f}% of the circle, {where}"
              f" -> {args.output}")
    return code
