"""One tick of the daemon as plain calls: no I/O, no clock, no asyncio.

:class:`Cycle` holds the scan's state between ticks: the growing path (a
:class:`~scand.toolpath.PathAssembler`), its :class:`~scand.maps.MapCache`, the step being
measured, the table's commanded state and the arm's last command. A tick is

1. :meth:`Cycle.begin` — take the samples that arrived, and say whether the planner must be
   asked (it returns the :class:`StepContext` to ask with, or None). Samples may also be
   taken between ticks, as they arrive, with :meth:`Cycle.accept` (the loop does, so a
   location is in the path and its map at once); its events come with the next tick's;
2. the caller asks the planner within its deadline (the loop does it in a worker thread);
3. :meth:`Cycle.finish` — check the answer (an invalid one, a miss or an exception means
   ``rotate_oor`` for this tick), pass it through the safety governor and return the
   commands of the next tick for the three links, the state record and the events.

:meth:`Cycle.step` does all three with a plain callable, for tests. Every command a tick
returns is for the same tick (``commands.tick``): the table's setpoint, the arm's joint target
(IK at the planned angle for the location measured then) and the probe pulse of that location.

Time in the daemon is counted in ticks of Δt; a delay is a whole number of ticks during which
the table follows the time-optimal profile and the arm waits. When the stream ends or stalls
the table brakes to rest within α_max and the arm holds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.daemon.governor import govern_arm, govern_table
from scand.kinematics import nearest_turn
from scand.maps import MapCache
from scand.motion import feasible_duration, profile
from scand.planning.check import step_error
from scand.planning.fallback import braking_alpha, initial_move, rotate_out_of_range
from scand.planning.interface import Planner, StepContext, StepResult, TableState
from scand.toolpath import PATH_CUT, PATH_START, Event, Location, PathAssembler, Rejection

FloatArray = NDArray[np.float64]

#: Columns of the map kept behind the step being measured (older ones are released).
KEEP_BEHIND = 8

#: rad, how far the table may be found from where scand commanded it (after its link
#: failed) before a path started meanwhile is cut (0.05°: a drive's tracking error)
REANCHOR_TOL_RAD = math.radians(0.05)


@dataclass(frozen=True)
class Commands:
    """What the three links are told for tick ``tick`` (radians inside).

    ``theta``, ``omega``: the table's setpoint at that tick (rad, rad/s); ``alpha`` (rad/s²):
    the acceleration of the tick that ends at this setpoint (the next one is not planned yet
    when it is issued; the loop's state record carries SPEC's "from this tick to the next"),
    0 for a setpoint at rest (the drive's feed-forward must not carry braking past it);
    ``q``: the arm's joint target (rad) or None to hold where it is; ``pulse_seq``: the
    location the probe measures then, or None.
    """

    tick: int
    theta: float
    omega: float
    alpha: float
    q: FloatArray | None
    pulse_seq: int | None


@dataclass
class TickOutput:
    """A tick's result: the commands, the state record (interface units) and the events."""

    commands: Commands
    record: dict[str, Any]
    events: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class _Move:
    """A delayed move in progress: setpoints of the coming ticks, then step ``k_next``."""

    setpoints: list[tuple[float, float, float]]
    k_next: int


def _event(kind: str, reason: str, seq: int | None = None, **extra: Any) -> dict[str, Any]:
    return {"kind": kind, "seq": seq, "reason": reason, **extra}


def _from_toolpath(e: Event) -> dict[str, Any]:
    out = {"kind": e.kind, "seq": e.seq, "reason": e.reason}
    if e.path is not None:
        out["path"] = e.path
    if e.seq_last is not None:
        out["seq_last"] = e.seq_last
    return out


class Cycle:
    """The daemon's scan state and its one-tick step (see the module docstring).

    ``planner_name`` is reported in every record; ``stall_ticks`` is how many ticks without
    the next location count as a stall worth an event.
    """

    def __init__(self, cell: Cell, planner_name: str, *, stall_ticks: int = 10,
                 initial: TableState = TableState(0.0, 0.0)) -> None:  # noqa: B008
        self.cell = cell
        self.planner_name = planner_name
        self.stall_ticks = stall_ticks
        self.assembler = PathAssembler(dt=cell.dt, keep_finished=0)  # nobody takes them
        self.maps: MapCache | None = None
        self.k = -1  # the step whose location was measured last (-1: none yet)
        self.table = initial
        self.q_cmd: FloatArray | None = None
        self.tick = 0
        self.move: _Move | None = None
        self.path_done = True
        self.stalled_for = 0
        self.misses = 0
        self.fallbacks = 0
        self.measured = 0
        self.not_measured = 0
        self._ctx: StepContext | None = None
        self._events: list[dict[str, Any]] = []  # of the tick being run, and accepted since
        self._reset_planner: Callable[[TableState], None] | None = None
        self._reserve = 0  # samples announced by reserve() and not fed yet
        self._cut = False  # the current path was cut (abort): its later slots are reported
        self.path_id: str | None = None  # the id of the path being run (None: unnamed)
        self._cut_through = -1  # the last slot of the cut path reported so far

    # ------------------------------------------------------------------ arrivals

    def bind_planner(self, planner: Planner) -> None:
        """The planner whose ``reset`` is called when a path starts."""
        self._reset_planner = planner.reset

    def _start_path(self) -> None:
        if self.maps is not None and not self.path_done:  # a new path replaces this one
            self._events.append(_event(PATH_CUT, f"path cut at step {self.k}: a new path "
                                       "started", self.k, **self._path_field()))
        self.path_id = self.assembler.path_id
        self.maps = MapCache(self.cell, store_q=False)  # the arm's targets are exact IK
        self.k = -1
        self.move = None
        self._ctx = None  # a step asked about on the previous path is not this path's
        self._cut = False
        self._apply_reserve()
        self.path_done = False
        self.stalled_for = 0
        if self._reset_planner is not None:
            self._reset_planner(self.table)

    def _feed(self, items: Iterable[Location | Rejection], checked: bool = False) -> None:
        for item in items:
            if self._reserve:
                self._reserve -= 1
            if isinstance(item, Rejection):
                events = self.assembler.feed_rejection(item)
            else:
                events = self.assembler.feed(item, checked=checked)
            for e in events:
                if e.kind == PATH_START:
                    self._start_path()
                if e.kind != PATH_CUT:  # the cycle reports cuts itself, with the step
                    self._events.append(_from_toolpath(e))
            if self.maps is None and self.assembler.started:
                self._start_path()
        self._extend_map()
        if self._cut:
            self._report_cut_rest()

    def _extend_map(self) -> None:
        """Add the path's final poses to the map: every slot up to the last measured one
        (later not-measured slots are still held and may change)."""
        if self.maps is None:
            return
        last = self.assembler.last_measured
        if last is None:
            return
        n = len(self.maps)
        if last + 1 > n:
            self.maps.extend(self.assembler.poses[n:last + 1])

    # ------------------------------------------------------------------ the tick

    def reserve(self, n: int) -> None:
        """``n`` more samples are on their way (a big batch the loop feeds in slices): make
        room for them in the path and its map now, and in those of a path that starts
        meanwhile."""
        self._reserve = max(0, int(n))
        self._apply_reserve()

    def _apply_reserve(self) -> None:
        if self._reserve and self.assembler.started:
            total = len(self.assembler) + self._reserve
            self.assembler.reserve(total)
            if self.maps is not None:
                self.maps.reserve(total)

    def accept(self, arrivals: Iterable[Location | Rejection], *,
               checked: bool = False) -> None:
        """Take samples now, between ticks or while the planner is being asked: they join the
        path and its map at once; their events (path start, gaps, rejections …) come out
        with the next :meth:`finish`. A path that starts here drops the step being asked
        about (its answer is ignored). ``checked``: the locations are
        :func:`~scand.toolpath.decode_payload`'s, decoded with the cell's Δt, so already
        validated (:meth:`PathAssembler.feed <scand.toolpath.PathAssembler.feed>`)."""
        self._feed(arrivals, checked)

    def begin(self, arrivals: Iterable[Location | Rejection] = ()) -> StepContext | None:
        """Take the arrived samples; the context to ask the planner with, or None."""
        self._ctx = None
        self._feed(arrivals)
        maps = self.maps
        if maps is None or self.path_done or self.move is not None or self.k < 0:
            return None
        if self.k + 1 < len(maps):
            self._ctx = StepContext(self.cell, maps, self.k, self.table,
                                    path_complete=self.assembler.ended)
        return self._ctx

    def finish(self, answer: object = None, *, missed: bool = False,
               error: str | None = None) -> TickOutput:
        """The next tick's commands from the planner's ``answer`` (ignored unless
        :meth:`begin` asked for one). ``missed``: the deadline passed; ``error``: the planner
        raised. Either means rotate_oor for this tick."""
        self.tick += 1
        self._report_cut_rest()
        fallback = False
        if self.move is not None:
            out = self._continue_move()
        elif self.maps is not None and not self.path_done and self.k < 0 and len(self.maps):
            out = self._first_step()
        elif self._ctx is not None:
            ctx = self._ctx
            reason = error or ("deadline missed" if missed else
                               step_error(self.cell, ctx.maps, ctx.k, ctx.state, answer))
            if reason is not None:
                fallback = True
                self.fallbacks += 1
                self.misses += missed
                self._events.append(_event("fallback", f"{self.planner_name}: {reason}; "
                                                       "rotate_oor for this tick", ctx.k + 1,
                                           missed=missed))
                answer = rotate_out_of_range(ctx)
            assert isinstance(answer, StepResult)
            out = self._advance(answer)
        else:
            out = self._idle()
        record = self._record(out, fallback, missed)
        events, self._events = self._events, []
        return TickOutput(out, record, events)

    def take_events(self) -> list[dict[str, Any]]:
        """The events gathered since the last :meth:`finish` (samples accepted between
        ticks: a path start, gaps …), now; they are then not repeated by ``finish``."""
        events, self._events = self._events, []
        return events

    def abort(self, reason: str) -> dict[str, Any] | None:
        """End the current path now, as cut (a device link failed, the daemon stops): from
        the next tick on the table brakes to rest within α_max and the arm holds (no joint
        targets, no pulses), as after the path's end. Later samples of the same path are
        assembled but not run; the next path starts as usual. Returns the ``path_cut``
        event (``reason`` in it), or None when no path was running."""
        if self.maps is None or self.path_done:
            return None
        self.path_done = True
        self.move = None
        self._ctx = None
        self._cut = True
        self._cut_through = self.k  # the slots after it: reported with the next tick's events
        return _event(PATH_CUT, f"path cut at step {self.k}: {reason}", self.k,
                      **self._path_field())

    def reanchor_table(self, found: TableState) -> dict[str, Any] | None:
        """The table is at ``found`` (rad, rad/s: its encoder, read after its link failed):
        the commanded state becomes that, so the next setpoint holds it there (or brakes it
        within α_max) instead of driving it back to where it was last commanded. A path
        running since (started while the table was not followed) is cut when the table is
        more than ``REANCHOR_TOL_RAD`` off: its steps were planned for a table that was not
        there. Returns that ``path_cut`` event, or None."""
        off = abs(found.theta - self.table.theta) > REANCHOR_TOL_RAD
        cut = self.abort("the table link came back with the table elsewhere") if off else None
        self.table = found
        return cut

    def _path_field(self) -> dict[str, Any]:
        """``{"path": id}`` of the path being run, or nothing for an unnamed one."""
        return {} if self.path_id is None else {"path": self.path_id}

    def _report_cut_rest(self) -> None:
        """The slots of a cut path after its last step, known now or arriving later, are
        not measured: one event per stretch, counted in ``not_measured``."""
        last = self.assembler.last_seq
        if not self._cut or last is None or last <= self._cut_through:
            return
        first, self._cut_through = self._cut_through + 1, last
        self.not_measured += last - first + 1
        seqs = f"seq {first}" if first == last else f"seqs {first}–{last}"
        extra = {"seq_last": last} if last > first else {}
        if self.assembler.path_id is not None:
            extra["path"] = self.assembler.path_id
        self._events.append(_event("not_measured", f"{seqs} not measured (the path was cut)",
                                   first, **extra))

    def step(self, arrivals: Iterable[Location | Rejection] = (),
             decide: Callable[[StepContext], StepResult] | None = None) -> TickOutput:
        """One whole tick with a plain callable as the planner (tests; no deadline)."""
        ctx = self.begin(arrivals)
        if ctx is None or decide is None:
            return self.finish(None)
        try:
            answer = decide(ctx)
        except Exception as exc:  # a planner's bug is this tick's fallback
            return self.finish(None, error=f"raised {type(exc).__name__}: {exc}")
        return self.finish(answer)

    # ------------------------------------------------------------------ motions

    def _table_only(self, alpha: float) -> Commands:
        cmd = govern_table(self.cell, self.table, alpha)
        self.table = cmd.state
        # A setpoint at rest carries no feed-forward acceleration: the drive extrapolates
        # from it until the next one comes, and the braking that led here must not go on
        # (turn the table back) if the next one is late.
        alpha_ff = 0.0 if cmd.state.omega == 0.0 else cmd.alpha
        return Commands(self.tick, cmd.state.theta, cmd.state.omega, alpha_ff, None, None)

    def _idle(self) -> Commands:
        """No next location: brake to rest, the arm holds. A stall is reported once."""
        maps = self.maps
        if maps is not None and not self.path_done and self.move is None:
            if self.assembler.ended and self.k + 1 >= len(maps) and self.k >= 0:
                self.path_done = True
                self._events.append(_event("path_done", f"path done: {self.measured} measured, "
                                                     f"{self.not_measured} not measured",
                                           self.k))
            else:
                self.stalled_for += 1
                if self.stalled_for == self.stall_ticks:
                    self._events.append(_event("stalled", "no next location for "
                                               f"{self.stall_ticks} ticks: the table brakes "
                                               "to rest and the arm holds", self.k + 1))
        return self._table_only(braking_alpha(self.table.omega, self.cell.dt,
                                              self.cell.alpha_max))

    def _first_step(self) -> Commands:
        """Reach location 0 from wherever the table is (a delayed move if out of range)."""
        assert self.maps is not None
        target, delay = initial_move(self.cell, self.maps, self.table)
        if delay > 0.0 or target != self.table:
            self._plan_move(target, delay, 0)
            return self._continue_move()
        return self._arrive(0, self.table, 0.0)

    def _advance(self, answer: StepResult) -> Commands:
        self.stalled_for = 0
        k_next = self.k + 1
        if answer.target is not None:
            self._plan_move(answer.target, answer.delay, k_next)
            return self._continue_move()
        cmd = govern_table(self.cell, self.table, float(answer.alpha))
        if cmd.clamped:
            self._events.append(_event("governor", "table command clamped to the limits",
                                       k_next))
        return self._arrive(k_next, cmd.state, cmd.alpha)

    def _plan_move(self, target: TableState, delay: float, k_next: int) -> None:
        """Setpoints, one a tick, of the time-optimal move to ``target`` in whole ticks."""
        dt, w_max, a_max = self.cell.dt, self.cell.omega_max, self.cell.alpha_max
        start = self.table
        n = max(1, math.ceil((dt + delay) / dt - 1e-9))
        while not feasible_duration(start.theta, start.omega, target.theta, target.omega,
                                    w_max, a_max, n * dt):
            n += 1
        prof = profile(start.theta, start.omega, target.theta, target.omega, w_max, a_max,
                       duration=n * dt)
        times = np.arange(1, n + 1) * dt
        x, v, a = prof.sample(times)
        points = [(float(xi), float(vi), float(ai)) for xi, vi, ai in
                  zip(np.atleast_1d(x), np.atleast_1d(v), np.atleast_1d(a), strict=True)]
        points[-1] = (target.theta, target.omega, 0.0)
        self.move = _Move(points, k_next)
        turn = math.degrees(target.theta - start.theta)
        self._events.append(_event("delay", f"table turns {turn:.3f} deg in {n} ticks; the arm "
                                            "waits", k_next, delay_s=n * dt - dt))

    def _continue_move(self) -> Commands:
        assert self.move is not None
        theta, omega, alpha = self.move.setpoints.pop(0)
        if self.move.setpoints:
            self.table = TableState(theta, omega)
            return Commands(self.tick, theta, omega, alpha, None, None)
        k_next = self.move.k_next
        self.move = None
        return self._arrive(k_next, TableState(theta, omega), 0.0)

    def _arrive(self, k: int, table: TableState, alpha: float) -> Commands:
        """Step ``k`` is measured at this tick with the table at ``table``."""
        assert self.maps is not None
        self.table = table
        self.k = k
        value = self.maps.value_at(table.theta, k)
        location = self.assembler.location(k) if k < len(self.assembler) else None
        q = None
        pulse = None
        if value.valid and value.q is not None:
            target = nearest_turn(value.q, self.q_cmd, self.cell.arm) if self.q_cmd is not None \
                else np.asarray(value.q, dtype=float)
            arm = govern_arm(self.cell, target, self.q_cmd, self.cell.dt)
            q = arm.q
            if arm.clamped:
                self._events.append(_event("not_measured", "arm target clamped to its joint "
                                                           "speed limits", k))
            elif location is not None:
                pulse = k
        elif location is not None:
            self._events.append(_event("not_measured", "out of range at the planned angle", k))
        if pulse is None:
            self.not_measured += 1
        else:
            self.measured += 1
        if q is not None:
            self.q_cmd = q
        if self.maps is not None and k > KEEP_BEHIND:
            self.maps.release_before(k - KEEP_BEHIND)
        return Commands(self.tick, table.theta, table.omega, alpha, q, pulse)

    # ------------------------------------------------------------------ reporting

    def _record(self, c: Commands, fallback: bool, missed: bool) -> dict[str, Any]:
        return {
            "tick": c.tick,
            "t": c.tick * self.cell.dt,
            "seq": c.pulse_seq,
            "theta": math.degrees(c.theta),
            "omega": math.degrees(c.omega),
            "alpha": math.degrees(c.alpha),
            "q": None if self.q_cmd is None else np.rad2deg(self.q_cmd).tolist(),
            "planner": self.planner_name,
            "fallback": fallback,
            "missed": missed,
            "step": self.k,
        }
