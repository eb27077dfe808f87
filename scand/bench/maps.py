"""``scand bench maps``: configuration-map speed (full grayscale map, one new column).

Targets (issue "Maps"): a full grayscale map of 360 angles × 200 steps with the obstacle and
singularity factors in < 50 ms, one new column of 360 angles in < 0.5 ms, on one core.

The path is a realistic spherical scan around the paper's eq. 12 pose: the probe looks at the
workpiece's axis from 250 mm, its yaw turning 0 → 90°, its pitch 95° → 125° and its target
height 80 → 20 mm over the 200 steps. The cell is the default one (its obstacles: the floor
guard, the fixture and the table disc).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from scand.bench.timing import machine_line, median_time, pin_to_one_core, write_json
from scand.cell import Cell, default_cell
from scand.geometry import rot_y, rot_z, transform, translation
from scand.kinematics import flange_targets, ik_table
from scand.maps import MapCache, evaluate, grid_angles

NAME = "maps"
HELP = "configuration maps: full grayscale map (360 × 200) and one new column, medians"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=25, help="timed repeats of the full map")
    parser.add_argument("--columns", type=int, default=1000,
                        help="timed new columns (each appended to a 200-column cache)")
    parser.add_argument("--steps", type=int, default=200, help="path length (map columns)")


def scan_path(n: int) -> np.ndarray:
    """``n`` probe locations in W (mm): the spherical scan described in the module docstring."""
    s = np.linspace(0.0, 1.0, n)
    yaw = np.deg2rad(90.0) * s
    pitch = np.deg2rad(95.0 + 30.0 * s)
    height = 80.0 - 60.0 * s
    R = rot_z(yaw) @ rot_y(pitch) @ rot_z(np.full(n, np.pi / 2))
    p = np.stack([np.zeros(n), np.zeros(n), height], axis=-1)
    return transform(R, p) @ translation(0.0, 0.0, -250.0)


def measure(cell: Cell, steps: int, repeats: int, columns: int) -> dict:
    """Figures of the maps benchmark (ms), with a description of the map measured."""
    T_L = scan_path(steps)
    theta = grid_angles(cell.n_angles)
    M = flange_targets(cell.arm, T_L)
    full = median_time(lambda: MapCache(cell, T_L).grayscale(), repeats)
    t_eval = median_time(lambda: evaluate(cell, theta, M), repeats)
    t_ik = median_time(lambda: ik_table(cell.arm, cell.table, theta, M, cell.configuration),
                       repeats)
    values = evaluate(cell, theta, M)
    cache = MapCache(cell, T_L)
    cache.grayscale()
    extra = scan_path(columns)
    times = []
    for k in range(columns):
        t0 = time.perf_counter()
        cache.extend(extra[k])
        cache.column(cache.n_locations - 1)
        times.append(time.perf_counter() - t0)
        if k % 100 == 99:
            cache.release_before(cache.n_locations - steps)
    col_ik = median_time(lambda: ik_table(cell.arm, cell.table, theta, M[:1],
                                          cell.configuration), columns)
    valid = values.valid
    return {
        "machine": machine_line(),
        "angles": cell.n_angles,
        "steps": steps,
        "obstacles": [o.name or type(o).__name__ for o in (cell.table_disc, *cell.obstacles)],
        "valid_fraction": float(valid.mean()),
        "obstacle_below_1_fraction": float((values.obstacle[valid] < 1.0).mean()),
        "singularity_below_1_fraction": float((values.singularity[valid] < 1.0).mean()),
        "full_map_ms": full * 1e3,
        "full_map_evaluate_ms": t_eval * 1e3,
        "full_map_ik_only_ms": t_ik * 1e3,
        "new_column_ms": statistics.median(times) * 1e3,
        "new_column_p90_ms": float(np.percentile(times, 90)) * 1e3,
        "new_column_ik_only_ms": col_ik * 1e3,
    }


def run(args: argparse.Namespace) -> int:
    cpu = pin_to_one_core(args.cpu)
    cell = default_cell()
    fig = measure(cell, args.steps, args.repeats, args.columns)
    fig["cpu"] = cpu
    print(f"scand bench maps — {fig['machine']}, pinned to CPU {cpu}")
    print(f"map {fig['angles']} angles × {fig['steps']} steps, obstacles "
          f"{', '.join(fig['obstacles'])}; valid {fig['valid_fraction']:.1%} of cells, "
          f"obstacle factor < 1 on {fig['obstacle_below_1_fraction']:.1%} and singularity "
          f"factor < 1 on {fig['singularity_below_1_fraction']:.1%} of them")
    print(f"full grayscale map (MapCache): median {fig['full_map_ms']:.2f} ms  (target < 50)"
          f"   [evaluate {fig['full_map_evaluate_ms']:.2f} ms, of which IK "
          f"{fig['full_map_ik_only_ms']:.2f} ms]")
    print(f"one new column (extend + column): median {fig['new_column_ms']:.3f} ms, "
          f"p90 {fig['new_column_p90_ms']:.3f} ms  (target < 0.5)   [IK alone "
          f"{fig['new_column_ik_only_ms']:.3f} ms]")
    write_json(args.json, fig)
    return 0
