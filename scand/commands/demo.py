"""``scand demo``: a first look at the built-in cell (until the daemon's ``scand run --sim``).

Shows the closed-form kinematics on the paper's eq. 12 pose: at which table angles the arm
reaches it, and the joint values there.
"""

from __future__ import annotations

import argparse

import numpy as np

from scand.commands.common import add_config_argument
from scand.geometry import rot_y, rot_z, transform, translation
from scand.kinematics import Arm, Table, flange_targets, ik_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="show the built-in cell's kinematics on the paper's eq. 12 pose"
    )
    add_config_argument(p)
    p.set_defaults(func=run)


def eq12_pose() -> np.ndarray:
    """The paper's eq. 12 probe location in W: T(0,0,50)·Ry(100°)·Rz(90°)·T(0,0,-250) (mm)."""
    R = rot_y(np.deg2rad(100.0)) @ rot_z(np.deg2rad(90.0))
    return transform(R, [0.0, 0.0, 50.0]) @ translation(0.0, 0.0, -250.0)


def cell_arm_table(config_path: str | None) -> tuple[Arm, Table, str]:
    """The arm, table and configuration name of the configured cell."""
    from scand.config import load_config

    cell = load_config(config_path).cell
    arm = Arm.from_dh(cell.dh, cell.joint_offsets, cell.joint_limits,
                      cell.joint_speed_limits, cell.tool)
    return arm, Table(cell.table.a_R, cell.table.d_R), cell.configuration


def run(args: argparse.Namespace) -> int:
    arm, table, configuration = cell_arm_table(args.config)
    theta = np.deg2rad(np.arange(-180.0, 180.0, 1.0))
    q, valid = ik_table(arm, table, theta, flange_targets(arm, eq12_pose())[None], configuration)
    valid = valid[:, 0]
    print(f"eq. 12 pose, {configuration}: reachable at {int(valid.sum())} of 360 table angles")
    line = "".join("#" if v else "." for v in valid[::4])
    print(f"  θ -180° {line} +176°  (# reachable, one mark per 4°)")
    for deg in range(-180, 180, 30):
        i = deg + 180
        joints = " ".join(f"{v:7.1f}" for v in np.rad2deg(q[i, 0])) if valid[i] else "out of range"
        print(f"  θ = {deg:+4d}°  q = {joints}")
    return 0
