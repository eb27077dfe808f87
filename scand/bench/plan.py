"""``scand bench plan``: every installed planner on every built-in scan pattern.

Prints one table (and writes it as JSON with ``--json``): per planner and pattern the cost
terms (C_aw, C_adv, C_delay, total), delayed steps and total delay, max |ω|, max |α|, min f
along the path, fallback steps, and the per-step compute time (median, p99, max) and whole
plan time. The planners share one map cache per pattern, computed before timing starts, so
the per-step times are the planners' own.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from scand.bench.timing import machine_line, pin_to_one_core, write_json

NAME = "plan"
HELP = "every installed planner on the built-in scan patterns: cost, delays, limits, timing"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planners", default=None,
                        help="comma-separated planner names (default: all installed)")
    parser.add_argument("--patterns", default=None,
                        help="comma-separated pattern names (default: all built-in)")
    parser.add_argument("--steps", type=int, default=200, help="locations per pattern")
    parser.add_argument("--config", default=None, help="cell configuration (TOML)")


def measure(planners: list[str] | None, patterns: list[str] | None, steps: int,
            config_path: str | None) -> dict:
    """Run the planners; returns ``{"machine", "rows": [...]}`` (interface units)."""
    from scand.cell import Cell
    from scand.config import load_config
    from scand.maps import MapCache
    from scand.patterns import builtin_paths
    from scand.planning.registry import create, discover
    from scand.planning.runner import plan_path

    config = load_config(config_path)
    cell = Cell.from_config(config.cell)
    paths = builtin_paths(dt=cell.dt, steps=steps)
    names = planners or [n for n, info in discover().items() if info.cls is not None]
    rows = []
    for pattern in patterns or list(paths):
        maps = MapCache(cell, paths[pattern])
        maps.columns(0, len(maps))  # the shared map, computed once before any timing
        for name in names:
            planner = create(name, cell, config.planner_options(name))
            plan = plan_path(cell, maps, planner, name=name)
            c = plan.cost
            times = plan.step_times() * 1e3
            delays = plan.array("delay")
            rows.append({
                "planner": name, "pattern": pattern, "steps": len(plan.steps),
                "C_aw": c.aw, "C_adv": c.adv, "C_delay": c.delay, "total": c.total,
                "delayed_steps": int((delays > 0).sum()), "total_delay_s": float(delays.sum()),
                "max_abs_omega": math.degrees(float(np.abs(plan.array("omega")).max())),
                "max_abs_alpha": math.degrees(float(np.abs(plan.array("alpha")).max())),
                "min_f": float(plan.array("f").min()),
                "fallbacks": plan.fallbacks,
                "unreachable": len(plan.unreachable),
                "step_ms_median": float(np.median(times)),
                "step_ms_p99": float(np.percentile(times, 99)),
                "step_ms_max": float(times.max()),
                "plan_s": plan.plan_s,
            })
    return {"machine": machine_line(), "omega_max": config.cell.omega_max,
            "alpha_max": config.cell.alpha_max, "rows": rows}


def _split(text: str | None) -> list[str] | None:
    return None if text is None else [x.strip() for x in text.split(",") if x.strip()]


def run(args: argparse.Namespace) -> int:
    cpu = pin_to_one_core(args.cpu)
    figures = measure(_split(args.planners), _split(args.patterns), args.steps, args.config)
    figures["cpu"] = cpu
    print(f"scand bench plan — {figures['machine']}, pinned to CPU {cpu}; "
          f"limits ω_max {figures['omega_max']:g} deg/s, α_max {figures['alpha_max']:g} deg/s²")
    head = (f"{'pattern':<14}{'planner':<14}{'C_aw':>8}{'C_adv':>9}{'C_delay':>9}{'total':>9}"
            f"{'delayed':>8}{'delay s':>8}{'max|ω|':>8}{'max|α|':>8}{'min f':>7}{'fb':>4}"
            f"{'med ms':>8}{'p99 ms':>8}{'max ms':>8}{'plan s':>8}")
    print(head)
    for r in figures["rows"]:
        print(f"{r['pattern']:<14}{r['planner']:<14}{r['C_aw']:>8.3f}{r['C_adv']:>9.3f}"
              f"{r['C_delay']:>9.3f}{r['total']:>9.3f}{r['delayed_steps']:>8d}"
              f"{r['total_delay_s']:>8.2f}{r['max_abs_omega']:>8.2f}{r['max_abs_alpha']:>8.2f}"
              f"{r['min_f']:>7.3f}{r['fallbacks']:>4d}{r['step_ms_median']:>8.3f}"
              f"{r['step_ms_p99']:>8.3f}{r['step_ms_max']:>8.3f}{r['plan_s']:>8.3f}")
    write_json(args.json, figures)
    return 0
