"""``scand bench ik``: closed-form IK throughput (batched) and single-pose latency.

Targets (issue "Foundation"): one configuration ≥ 3 M poses/s from batches of 10^4 up, all
eight configurations ≥ 1 M poses/s, one single-pose call < 10 µs, on one core.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from scand.bench.timing import (
    machine_line,
    median_time,
    per_call_times,
    pin_to_one_core,
    write_json,
)
from scand.kinematics import fk, ik, ik_all, ik_one, viper_s650

NAME = "ik"
HELP = "closed-form IK solutions per second (batches 1e3..1e6) and single-pose latency"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats per batch size")
    parser.add_argument(
        "--sizes", type=lambda s: [int(float(x)) for x in s.split(",")],
        default=[10**3, 10**4, 10**5, 10**6], help="comma-separated batch sizes",
    )
    parser.add_argument("--seed", type=int, default=0)


def measure(sizes: list[int], repeats: int, seed: int = 0) -> dict:
    """Figures of the IK benchmark: poses/s per batch size and single-pose latency (µs)."""
    arm = viper_s650()
    rng = np.random.default_rng(seed)
    n_max = max(sizes)
    q = rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (n_max, 6))
    poses = fk(arm, q)
    rows = []
    for n in sizes:
        T = np.ascontiguousarray(poses[:n])
        reps = max(3, repeats if n <= 10**5 else repeats // 2)
        t_one = median_time(lambda T=T: ik(arm, T), reps)
        t_all = median_time(lambda T=T: ik_all(arm, T), reps)
        rows.append({"batch": n, "one_config_poses_per_s": n / t_one,
                     "all_eight_poses_per_s": n / t_all})
    single = poses[:2000]
    lists = [T.tolist() for T in single]
    i = iter(range(10**9))

    def one_call() -> None:
        ik_one(arm, lists[next(i) % len(lists)])

    times = per_call_times(one_call, 20000)
    arr = poses[0]
    times_nd = per_call_times(lambda: ik_one(arm, arr), 20000)
    return {
        "machine": machine_line(),
        "batched": rows,
        "single_pose_us": {
            "median": statistics.median(times) * 1e6,
            "p99": float(np.percentile(times, 99)) * 1e6,
            "median_from_ndarray": statistics.median(times_nd) * 1e6,
        },
    }


def run(args: argparse.Namespace) -> int:
    cpu = pin_to_one_core(args.cpu)
    figures = measure(args.sizes, args.repeats, args.seed)
    figures["cpu"] = cpu
    print(f"scand bench ik — {figures['machine']}, pinned to CPU {cpu}")
    print(f"{'batch':>10} {'1 config [M poses/s]':>22} {'all 8 [M poses/s]':>19}")
    for row in figures["batched"]:
        print(f"{row['batch']:>10} {row['one_config_poses_per_s'] / 1e6:>22.2f}"
              f" {row['all_eight_poses_per_s'] / 1e6:>19.2f}")
    s = figures["single_pose_us"]
    print(f"single pose (math): median {s['median']:.2f} µs, p99 {s['p99']:.2f} µs"
          f" (from a 4x4 ndarray: median {s['median_from_ndarray']:.2f} µs)")
    write_json(args.json, figures)
    return 0
