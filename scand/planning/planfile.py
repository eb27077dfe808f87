"""The plan file (SPEC section 3): writing, reading and re-checking it.

A plan file is one JSON object, self-describing: the whole cell in its header, the initial
state, every step (interface units: deg, deg/s, deg/s², s), the cost and the timing. Numbers
are written at full precision (msgspec writes the shortest form that round-trips).
:func:`verify_plan` re-checks a plan from the file alone (plus, optionally, its toolpath):
the dynamics, the limits, the delays and that every reachable step's joints reach the
location.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import IO, Any

import msgspec
import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.motion import feasible_duration
from scand.planning.runner import Plan

FORMAT = "scand.plan/1"

#: Tolerances of :func:`verify_plan`: dynamics (deg, deg/s), limits (relative), pose (mm, rad).
DYNAMICS_TOL = 1e-6
LIMIT_RTOL = 1e-9
POSE_TOL_MM = 1e-6
POSE_TOL_RAD = 1e-9


class InitialDoc(msgspec.Struct, forbid_unknown_fields=True):
    theta: float
    omega: float


class StepDoc(msgspec.Struct, forbid_unknown_fields=True):
    k: int
    theta: float
    omega: float
    alpha: float
    delay: float
    q: list[float] | None
    f_joints: float
    f: float
    reachable: bool


class CostDoc(msgspec.Struct, forbid_unknown_fields=True):
    aw: float
    adv: float
    delay: float
    total: float


class StepTimesDoc(msgspec.Struct, forbid_unknown_fields=True):
    median: float
    p99: float
    max: float


class TimingDoc(msgspec.Struct, forbid_unknown_fields=True):
    plan_s: float
    step_ms: StepTimesDoc


class PlanDoc(msgspec.Struct, forbid_unknown_fields=True):
    """The plan file's top-level object (SPEC section 3)."""

    format: str
    planner: str
    cell: dict[str, Any]
    initial: InitialDoc
    steps: list[StepDoc]
    cost: CostDoc
    timing: TimingDoc


def _step_ms(plan: Plan) -> StepTimesDoc:
    times = plan.step_times() * 1e3
    if times.size == 0:
        return StepTimesDoc(0.0, 0.0, 0.0)
    return StepTimesDoc(float(np.median(times)), float(np.percentile(times, 99)),
                        float(times.max()))


def plan_document(plan: Plan) -> PlanDoc:
    """The plan file of ``plan`` (its cell must come from a config: the header needs it)."""
    steps = [
        StepDoc(
            k=s.k,
            theta=math.degrees(s.theta),
            omega=math.degrees(s.omega),
            alpha=math.degrees(s.alpha),
            delay=s.delay,
            q=None if s.q is None else np.rad2deg(s.q).tolist(),
            f_joints=s.f_joints,
            f=s.f,
            reachable=s.reachable,
        )
        for s in plan.steps
    ]
    c = plan.cost
    return PlanDoc(
        format=FORMAT,
        planner=plan.planner,
        cell=plan.cell.header(),
        initial=InitialDoc(math.degrees(plan.initial.theta), math.degrees(plan.initial.omega)),
        steps=steps,
        cost=CostDoc(c.aw, c.adv, c.delay, c.total),
        timing=TimingDoc(plan.plan_s, _step_ms(plan)),
    )


def encode_plan(plan: Plan | PlanDoc) -> bytes:
    """The plan file's bytes (compact JSON, one trailing newline)."""
    doc = plan if isinstance(plan, PlanDoc) else plan_document(plan)
    return msgspec.json.encode(doc) + b"\n"


def write_plan(target: str | os.PathLike[str] | IO[bytes], plan: Plan | PlanDoc) -> None:
    """Write the plan file to a path (replaced atomically) or a binary file object."""
    data = encode_plan(plan)
    if hasattr(target, "write"):
        target.write(data)  # type: ignore[union-attr]
        return
    path = Path(target)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def decode_plan(data: bytes | str) -> PlanDoc:
    """Parse a plan file; msgspec's error names the field that is wrong."""
    doc = msgspec.json.decode(data, type=PlanDoc)
    if doc.format != FORMAT:
        raise ValueError(f"not a {FORMAT} plan file (format {doc.format!r})")
    return doc


def read_plan(path: str | os.PathLike[str]) -> PlanDoc:
    """Read and parse a plan file."""
    return decode_plan(Path(path).read_bytes())


def _cell_of(doc: PlanDoc) -> Cell:
    from scand.config import cell_from_header

    return Cell.from_config(cell_from_header(doc.cell))


def verify_plan(doc: PlanDoc, poses: NDArray[np.float64] | None = None) -> list[str]:
    """Every way ``doc`` breaks SPEC section 3, as one line each; empty when it is sound.

    Checks, from the file alone: step numbering; |ω| ≤ ω_max and |α| ≤ α_max; consecutive
    steps without a delay obey eqs. 34–35 (to 1e-6); a delayed step has α[k−1] = 0 and a
    feasible move in Δt + delay (step 0: in the delay, from ``initial``); joints inside their
    limits, with no jump of a turn between steps; ``f_joints`` is eq. 10 at ``q``. With the
    toolpath's ``poses`` (W, mm), also that ``FK(q)·T_T = T_R(θ)·T_L`` at every reachable step.
    """
    from scand.kinematics import fk_tool
    from scand.maps import value_joints

    cell = _cell_of(doc)
    problems: list[str] = []
    dt = cell.dt
    w_max = math.degrees(cell.omega_max) * (1 + LIMIT_RTOL)
    a_max = math.degrees(cell.alpha_max) * (1 + LIMIT_RTOL)
    lo, hi = np.rad2deg(cell.arm.limits[:, 0]), np.rad2deg(cell.arm.limits[:, 1])
    prev = None
    for i, s in enumerate(doc.steps):
        where = f"step {i}"
        if s.k != i:
            problems.append(f"{where}: k is {s.k}")
        if abs(s.omega) > w_max:
            problems.append(f"{where}: |omega| {abs(s.omega):g} deg/s > omega_max")
        if abs(s.alpha) > a_max:
            problems.append(f"{where}: |alpha| {abs(s.alpha):g} deg/s² > alpha_max")
        if s.delay < 0 or not math.isfinite(s.delay):
            problems.append(f"{where}: bad delay {s.delay!r}")
        src = (doc.initial.theta, doc.initial.omega) if prev is None else (prev.theta, prev.omega)
        span = (0.0 if prev is None else dt) + s.delay
        if s.delay > 0.0:
            if prev is not None and prev.alpha != 0.0:
                problems.append(f"{where}: delayed, but alpha of step {i - 1} is not 0")
            if not feasible_duration(src[0], src[1], s.theta, s.omega, math.degrees(cell.omega_max),
                                     math.degrees(cell.alpha_max), span):
                problems.append(f"{where}: the delayed move cannot be made in {span:g} s")
        elif prev is None:
            if abs(s.theta - src[0]) > DYNAMICS_TOL or abs(s.omega - src[1]) > DYNAMICS_TOL:
                problems.append(f"{where}: not at the initial state, and no delay")
        else:
            theta = prev.theta + prev.omega * dt + 0.5 * prev.alpha * dt * dt
            omega = prev.omega + prev.alpha * dt
            if abs(theta - s.theta) > DYNAMICS_TOL or abs(omega - s.omega) > DYNAMICS_TOL:
                problems.append(f"{where}: breaks eqs. 34–35 (θ off by {s.theta - theta:.3g} deg,"
                                f" ω by {s.omega - omega:.3g} deg/s)")
        if s.q is not None:
            q = np.array(s.q, dtype=float)
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                problems.append(f"{where}: q is not 6 finite numbers")
            else:
                if np.any(q < lo - 1e-9) or np.any(q > hi + 1e-9):
                    problems.append(f"{where}: q outside the joint limits")
                f_j = float(value_joints(np.deg2rad(q), cell.arm.limits, cell.exponents))
                if abs(f_j - s.f_joints) > 1e-9:
                    problems.append(f"{where}: f_joints {s.f_joints:g} is not eq. 10 at q "
                                    f"({f_j:g})")
                if prev is not None and prev.q is not None and np.any(
                        np.abs(q - np.array(prev.q)) > 180.0):
                    problems.append(f"{where}: q jumps by half a turn or more")
                if poses is not None and s.reachable and i < len(poses):
                    T_probe = fk_tool(cell.arm, np.deg2rad(q))
                    T_want = cell.table.transform(math.radians(s.theta)) @ poses[i]
                    dp = float(np.linalg.norm(T_probe[:3, 3] - T_want[:3, 3]))
                    dr = float(np.max(np.abs(T_probe[:3, :3] - T_want[:3, :3])))
                    if dp > POSE_TOL_MM or dr > POSE_TOL_RAD:
                        problems.append(f"{where}: q does not reach the location "
                                        f"({dp:.3g} mm, {dr:.3g} off)")
        elif s.reachable and poses is not None:
            problems.append(f"{where}: reachable but has no q")
        prev = s
    return problems
