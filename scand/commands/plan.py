"""``scand plan`` (a toolpath file to a plan file) and ``scand planners`` (what is installed).

``scand plan PATH.jsonl --planner NAME [--theta0 DEG --omega0 DEG/S] -o PLAN.json`` reads the
toolpath (stopping at its first bad line, named), plans it offline with the planner, writes
the plan file of SPEC section 3 and prints a summary; locations no table angle reaches are
warned about on stderr. Exit codes: 0 planned, 1 bad input file, 2 bad usage or planner,
78 configuration error.
"""

from __future__ import annotations

import argparse
import math
import sys

from scand.commands.common import EXIT_CONFIG, add_config_argument, die


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="plan a toolpath file offline and write a plan file",
                       description="Plan the table motion for a toolpath file (SPEC section 2) "
                                   "and write the plan file (SPEC section 3).")
    p.add_argument("toolpath", metavar="PATH.jsonl", help="the toolpath (JSON Lines)")
    p.add_argument("--planner", default=None,
                   help="planner plugin (default: the config's daemon.planner)")
    p.add_argument("--theta0", type=float, default=0.0, metavar="DEG",
                   help="initial table angle (deg, default 0)")
    p.add_argument("--omega0", type=float, default=0.0, metavar="DEG_S",
                   help="initial table speed (deg/s, default 0)")
    p.add_argument("-o", "--output", metavar="PLAN.json", required=True,
                   help="where to write the plan file")
    add_config_argument(p)
    p.set_defaults(func=run_plan)

    q = sub.add_parser("planners", help="list the installed planner plugins")
    q.set_defaults(func=run_planners)


def run_planners(args: argparse.Namespace) -> int:
    from scand.planning.registry import discover

    plugins = discover()
    if not plugins:
        print("no planner plugins installed")
        return 1
    width = max(len(n) for n in plugins)
    for name, info in plugins.items():
        print(f"{name:<{width}}  {info.description}")
    return 0 if all(i.cls is not None for i in plugins.values()) else 1


def run_plan(args: argparse.Namespace) -> int:
    from scand.cell import Cell
    from scand.config import ConfigError, load_config
    from scand.maps import MapCache
    from scand.planning.interface import PlannerError, TableState
    from scand.planning.planfile import write_plan
    from scand.planning.registry import create
    from scand.planning.runner import plan_path
    from scand.toolpath import ToolpathError, read_toolpath

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return die(str(exc), EXIT_CONFIG)
    cell = Cell.from_config(config.cell)
    name = args.planner or config.daemon.planner
    for label, value in (("--theta0", args.theta0), ("--omega0", args.omega0)):
        if not math.isfinite(value):
            return die(f"{label}: must be a finite number", 2)
    if abs(args.omega0) > config.cell.omega_max:
        return die(f"--omega0: {args.omega0:g} deg/s exceeds omega_max "
                   f"{config.cell.omega_max:g} deg/s", 2)
    try:
        path = read_toolpath(args.toolpath, dt=cell.dt)
    except ToolpathError as exc:
        return die(str(exc), 1)
    except OSError as exc:
        return die(f"{args.toolpath}: {exc.strerror or exc}", 1)
    try:
        planner = create(name, cell, config.planner_options(name))
    except PlannerError as exc:
        return die(str(exc), 2)
    maps = MapCache(cell, path.poses)
    initial = TableState(math.radians(args.theta0), math.radians(args.omega0))
    plan = plan_path(cell, maps, planner, initial, name=name)
    for k in plan.unreachable:
        print(f"scand: warning: location {k} is reachable at no table angle: the arm holds",
              file=sys.stderr)
    try:
        write_plan(args.output, plan)
    except OSError as exc:
        return die(f"{args.output}: {exc.strerror or exc}", 1)
    c = plan.cost
    delays = plan.array("delay")
    print(f"{name}: {len(plan.steps)} steps, cost {c.total:.4f} (aw {c.aw:.4f}, adv {c.adv:.4f},"
          f" delay {c.delay:.4f}), {int((delays > 0).sum())} delayed steps"
          f" ({delays.sum():.3f} s), {plan.fallbacks} fallback steps,"
          f" planned in {plan.plan_s:.3f} s -> {args.output}")
    return 0
