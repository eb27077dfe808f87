"""Asking the planner within a deadline: one worker thread, misses, late answers, cut-off.

:class:`PlannerRunner` runs ``planner.step(ctx)`` in ONE dedicated worker thread (a daemon
thread, so a planner that never returns cannot keep the process alive) and waits for the
answer at most the budget, blocking the calling thread (:meth:`PlannerRunner.ask`):

- the answer came in time: ``Answer(result, missed=False, error=None)``;
- the budget passed: a *miss*, ``Answer(None, True, None)``; the planner goes on computing in
  its thread and its answer, when it comes, is discarded (counted as a late answer);
- the previous step is still running (it ran late: a stall of the machine, a slow step):
  the new step is queued behind it and waited for within its own budget as usual, so a step
  that overran by a few ms costs one tick, not two; a queued step that has not started when
  its budget passes is cancelled (it never runs) and counts as a miss, "still computing an
  earlier step". A hung planner thus misses every tick (the wait is the budget, as for any
  slow step) until it is cut off — exactly one miss per tick;
- the loop's thread itself did not run for a stretch while it waited (the machine froze
  both threads, or something else held the loop's CPU: a round of the wait, a blocking
  wait of at most ``POLL_S`` and the poll after it, ended more than ``FREEZE_S`` late): the
  wait goes on after that stretch for what was left of the budget when that round began,
  ``freeze_grace_s`` at most per step (0
  unless the caller gives it; the daemon gives 0.1·Δt). A planner frozen together with the
  loop, its step interrupted, so gets a moment to answer once it runs again, and its answer
  is used instead of a fallback (``after_freeze`` counts those that came past the budget).
  A planner that is merely slow is not helped while the loop runs: its waits come back on
  time, and it misses as before;
- the planner raised: ``Answer(None, False, "raised TypeError: …")``;
- after ``cutoff_after`` consecutive misses the planner is *cut off*: one ``cut_off`` event,
  and every later tick answers ``Answer(None, False, "cut off …")`` at once, so the caller uses
  the fallback; :meth:`PlannerRunner.reset` (a new path) asks the planner again.

The caller (:class:`~scand.daemon.cycle.Cycle`) turns every answer that is not a result into
``rotate_oor`` for that tick.

Maps. The loop's :class:`~scand.maps.MapCache` is extended, read and released by the loop
thread; a planner that overruns its deadline would go on reading it in the worker thread at
the same time. So the planner is given its own mirror of the path's map: the loop thread hands
the new locations' poses over (a copy, through a lock-protected list), with copies of the
columns the loop has computed since (the loop computes the coming columns ahead, between
ticks, so a planner's step finds them ready instead of computing them inside its budget), and
the worker thread extends the mirror, adopts those columns and releases old ones before each
step. The mirror holds the same values (the same cell, the same poses: a column the loop has
not computed yet is computed by the mirror when the planner reads it), and no map object is
ever touched by two threads. A context whose maps
is not a MapCache (a hand-made map in a test) is passed through as is.

``planner.reset`` also runs in the worker thread, in order with the steps.

Units: seconds.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import structlog
from numpy.typing import NDArray

from scand.daemon import realtime
from scand.maps import ColumnBlock, MapCache
from scand.planning.interface import Planner, StepContext, StepResult, TableState

__all__ = ["DEFAULT_CUTOFF_AFTER", "Answer", "PlannerRunner"]

FloatArray = NDArray[np.float64]

DEFAULT_CUTOFF_AFTER = 20
"""Consecutive misses after which the planner is cut off for the rest of the path."""

#: Columns the planner's mirror keeps behind the step it is asked about (as the loop's map).
KEEP_BEHIND = 8

_COMPUTE_SAMPLES = 10_000  # planner compute times kept (a ring)

HANDOVER_MAX = 4096
"""Locations handed to the planner's mirror at one ask, at most."""

POLL_S = 5e-4
"""s, longest wait for the planner's answer between two calls of the caller's ``poll``."""

FREEZE_S = 2e-3
"""s, a round of the wait for the planner (a blocking wait and the poll after it) that ends
this much later than its wait was given means the waiting thread did not run meanwhile
(:func:`_wait`): more than the interpreter lock's switch interval (0.5 ms), a poll (~0.5 ms)
and most of a scheduler slice leave it waiting in normal operation."""


class Answer(NamedTuple):
    """The planner's answer for one tick: ``(answer, missed, error)``.

    ``answer`` is what ``step`` returned (not yet checked) or None; ``missed``: the deadline
    passed (or the planner was still busy); ``error``: why there is no answer otherwise (the
    planner raised, or it is cut off), else None.
    """

    answer: StepResult | None
    missed: bool
    error: str | None


class _Worker:
    """One daemon thread running submitted callables in order."""

    def __init__(self, name: str) -> None:
        self._jobs: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future[Any]:
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self._jobs.put((fut, fn, args))
        return fut

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fut, fn, args = job
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:  # handed to whoever awaits the future
                fut.set_exception(exc)

    def close(self, timeout_s: float) -> bool:
        """Stop after the queued jobs; wait up to ``timeout_s``; True when the thread ended.
        Idempotent: a second call waits again."""
        if not self._stopping:
            self._stopping = True
            self._jobs.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    @property
    def thread_id(self) -> int | None:
        return self._thread.native_id


class _Mirror:
    """The worker thread's copy of the current path's map (see the module docstring)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        # (path generation, poses (k, 4, 4) or None, computed columns or None)
        self._inbox: list[tuple[int, FloatArray | None, ColumnBlock | None]] = []
        self.gen = -1  # worker side: generation of ``maps``
        self.maps: MapCache | None = None  # worker side

    def hand_over(self, gen: int, poses: FloatArray | None,
                  block: ColumnBlock | None = None) -> None:
        """Loop thread: queue poses (a copy) and computed columns (copies) for the mirror of
        path generation ``gen``."""
        with self._lock:
            self._inbox.append((gen, poses, block))

    def update(self, gen: int, cell: Any) -> MapCache:
        """Worker thread: take the handed-over poses and columns; the mirror of ``gen``."""
        with self._lock:
            inbox, self._inbox = self._inbox, []
        for g, poses, block in inbox:
            if g > self.gen:
                self.gen, self.maps = g, MapCache(cell, store_q=False)
            if g != self.gen or self.maps is None:
                continue
            if poses is not None:
                self.maps.extend(poses)
            if block is not None:
                self.maps.adopt(block)
        if self.maps is None or self.gen != gen:  # nothing handed over for it (cannot happen)
            self.gen, self.maps = gen, MapCache(cell, store_q=False)
        return self.maps


class _Waited(NamedTuple):
    """How a wait for the planner's answer ended: ``done``; ``frozen_s`` (s), the time the
    waiting thread was seen not to run (0: none seen); ``past_budget``: the answer came
    after the original deadline, in the time the freeze grace gave."""

    done: bool
    frozen_s: float
    past_budget: bool


def _wait(fut: concurrent.futures.Future[Any], timeout_s: float,
          poll: Callable[[], None] | None, grace_s: float = 0.0) -> _Waited:
    """Block until ``fut`` is done or ``timeout_s`` passed, calling ``poll()`` every
    ``POLL_S``.

    A round (one blocking wait of at most ``POLL_S``, and the ``poll`` after it, which the
    loop bounds to about 0.5 ms) that ends more than ``FREEZE_S`` after its wait should
    have is a stretch in which this thread did not run (the machine froze it, or it was
    kept off its CPU). The planner's thread was most likely frozen with it, its step
    interrupted, so after such a stretch the wait goes on for what was left of the budget
    when that round began (the stretch may have begun with it), ``grace_s`` (s) at most over
    the whole wait: a planner frozen with the loop gets a moment to answer once it runs
    again, instead of being charged for the freeze."""
    began = due = time.perf_counter()  # when the current round began, when it should end
    deadline = end = due + timeout_s
    frozen_s = 0.0
    while True:
        now = time.perf_counter()
        if (over := now - due) > FREEZE_S:
            frozen_s += over
            if grace_s > 0.0:
                owed = min(end - began, grace_s)
                grace_s -= owed
                end = max(end, now + owed)
        remaining = end - now
        if remaining <= 0.0:
            done = fut.done()  # once: the answer may come between two calls
            return _Waited(done, frozen_s, done and now > deadline)
        given = min(remaining, POLL_S) if poll else remaining
        began, due = now, now + given
        if concurrent.futures.wait([fut], given)[0]:
            return _Waited(True, frozen_s, time.perf_counter() > deadline)
        if poll is not None:
            poll()


def _retrieve(fut: asyncio.Future[Any]) -> None:
    """Mark a future's exception as retrieved (it is reported elsewhere)."""
    if not fut.cancelled():
        fut.exception()


class PlannerRunner:
    """Asks ``planner`` for each step within ``budget_s`` (see the module docstring).

    ``cutoff_after``: consecutive misses that cut the planner off until the next path
    (0: never). ``name`` is the planner's name in events and messages. ``isolate_maps``:
    give the planner its own mirror of a :class:`MapCache` (default; see the module
    docstring). Call :meth:`close` when done.
    """

    def __init__(self, planner: Planner, budget_s: float | None, *,
                 cutoff_after: int = DEFAULT_CUTOFF_AFTER, name: str | None = None,
                 isolate_maps: bool = True, first_budget_s: float | None = None,
                 freeze_grace_s: float = 0.0) -> None:
        if budget_s is not None and not (math.isfinite(budget_s) and budget_s > 0.0):
            raise ValueError(f"budget_s must be a finite number > 0 s, got {budget_s!r}")
        if not (math.isfinite(freeze_grace_s) and freeze_grace_s >= 0.0):
            raise ValueError(f"freeze_grace_s must be a finite number ≥ 0 s, "
                             f"got {freeze_grace_s!r}")
        if cutoff_after < 0:
            raise ValueError(f"cutoff_after must be ≥ 0, got {cutoff_after}")
        self.planner = planner
        # s, the time one step may take; None: no deadline, every answer is waited for (a
        # replay on a virtual clock, where the same inputs must give the same commands)
        self.budget_s = None if budget_s is None else float(budget_s)
        # s, the budget of a path's first step (its planner builds its tables then: e.g.
        # ray_shooting's whole cost-to-go); at least budget_s
        self.first_budget_s = (None if self.budget_s is None else
                               max(self.budget_s, float(first_budget_s or 0.0)))
        self._first = True  # the next step asked is a path's first
        # s, most a step's wait is extended by for stretches the waiting thread did not run
        self.freeze_grace_s = float(freeze_grace_s)
        self.cutoff_after = cutoff_after
        self.name = name or str(getattr(planner, "name", type(planner).__name__))
        self.isolate_maps = isolate_maps
        self.asked = 0  # steps asked for (queued to the planner; cancelled ones included)
        self.answered = 0  # answers in time
        self.partial = 0  # of those: the planner's best when its time ran out (partial)
        self.after_freeze = 0  # of those: came past the budget, in a freeze's grace (_wait)
        self.misses = 0  # ticks missed (deadline passed or still busy)
        self.busy_misses = 0  # of those: the planner was still busy with an earlier step
        self.errors = 0  # steps that raised
        self.cut_offs = 0  # times the planner was cut off
        self.consecutive_misses = 0
        self.cut_off = False
        self.compute_s: deque[float] = deque(maxlen=_COMPUTE_SAMPLES)  # s, finished steps
        self._late_lock = threading.Lock()
        self._late_answers = 0
        self._events: list[dict[str, Any]] = []
        self._worker = _Worker(f"scand-planner-{self.name}")
        self._last: concurrent.futures.Future[Any] | None = None  # the last job of any kind
        self._last_step: concurrent.futures.Future[Any] | None = None  # the last step job
        self._mirror = _Mirror()
        self._gen = 0  # path generation (+1 at every reset)
        self._source: object = None  # the loop's maps the mirror follows
        self._handed = 0  # locations of ``_source`` handed over to the mirror
        self._cols_handed = 0  # computed columns of ``_source`` handed over before this one
        self._closed = False
        self._log = structlog.get_logger("scand.daemon.deadline").bind(planner=self.name)

    # ------------------------------------------------------------------ state

    @property
    def busy(self) -> bool:
        """True while the planner is still computing (or has queued) an earlier step. A
        queued ``reset`` does not count: the next step simply runs after it."""
        return self._last_step is not None and not self._last_step.done()

    @property
    def late_answers(self) -> int:
        """Answers that came after their deadline (and were discarded)."""
        with self._late_lock:
            return self._late_answers

    def take_events(self) -> list[dict[str, Any]]:
        """The runner's events since the last call (``cut_off``, ``planner_restored``)."""
        events, self._events = self._events, []
        return events

    @property
    def thread_id(self) -> int | None:
        """The native id of the planner's thread (None before it started)."""
        return self._worker.thread_id

    def promote(self, priority: int, cpu: int, timeout_s: float = 1.0) -> realtime.Promotion:
        """Schedule the planner's thread with :func:`scand.daemon.realtime.promote` (run in
        that thread, after the jobs queued before). Its answer, or a refusal when the thread
        did not take the job within ``timeout_s`` (a planner still busy)."""
        fut = self._worker.submit(realtime.promote, priority, cpu)
        try:
            return fut.result(timeout_s)
        except concurrent.futures.TimeoutError:
            return realtime.Promotion(refused=[f"the planner's thread was busy for "
                                               f"{timeout_s:g} s: left as it was"])

    async def idle(self, timeout_s: float | None = None) -> bool:
        """Wait until the worker has finished every job (at most ``timeout_s``); True if so."""
        last = self._last
        if last is None or last.done():
            return True
        waiter = asyncio.wrap_future(last)
        waiter.add_done_callback(_retrieve)
        try:  # shielded: a timeout here must not cancel a job still queued
            await asyncio.wait_for(asyncio.shield(waiter), timeout_s)
        except TimeoutError:
            return False
        except Exception:  # the job's own failure is not this wait's business
            return True
        return True

    # ------------------------------------------------------------------ the calls

    def reset(self, state: TableState) -> None:
        """A new path starts with the table at ``state``: the planner is asked again (after a
        cut-off) and its ``reset`` runs in the worker thread before its next step."""
        self._source = None  # the next ask starts a new mirror
        self._first = True
        self.consecutive_misses = 0
        if self.cut_off:
            self.cut_off = False
            self._events.append({"kind": "planner_restored", "seq": None,
                                 "reason": f"new path: asking {self.name} again"})
        self._last = self._worker.submit(self._reset_job, state)

    def _reset_job(self, state: TableState) -> None:
        try:
            self.planner.reset(state)
        except Exception:  # a plugin's bug: its steps will tell
            self._log.exception("planner reset failed")

    async def ask(self, ctx: StepContext, poll: Callable[[], None] | None = None) -> Answer:
        """The planner's answer for ``ctx`` within the budget (see the module docstring).

        The calling thread waits for the answer *blocking* (the event loop does not run
        meanwhile, for at most the budget): the planner's thread then has the interpreter
        to itself instead of sharing it, slice by slice, with whatever the event loop would
        run, so its step takes its own time and no more. ``poll()`` is called every
        ``POLL_S`` meanwhile (the loop takes arriving samples). The method is a coroutine so
        that the caller's code reads as the wait it is.
        """
        if self._closed:
            raise RuntimeError("PlannerRunner is closed")
        if self.cut_off:
            return Answer(None, False, f"{self.name} cut off after {self.cutoff_after} "
                                       "consecutive misses (until the path ends)")
        # a step still running (late) or queued: this one is queued behind it, and waited for
        # within its own budget (cancelled below if it never started)
        budget_s = self.first_budget_s if self._first else self.budget_s
        self._first = False
        job_ctx, gen = self._prepare(ctx, budget_s)
        before = self._last, self._last_step
        fut = self._worker.submit(self._step_job, job_ctx, gen)
        self._last = self._last_step = fut
        self.asked += 1
        waited = _Waited(True, 0.0, False)
        if budget_s is None:
            concurrent.futures.wait([fut])
        elif not (waited := _wait(fut, budget_s, poll, self.freeze_grace_s)).done:
            if fut.cancel():  # it never started: an earlier step held the thread throughout
                self._last, self._last_step = before  # that one is still what runs
                self.busy_misses += 1
                return self._missed(ctx, "still computing an earlier step")
            fut.add_done_callback(self._late)
            frozen = (f" (the loop did not run for {waited.frozen_s * 1e3:.1f} ms of it)"
                      if waited.frozen_s else "")
            return self._missed(ctx, f"no answer within {budget_s * 1e3:.1f} ms{frozen}")
        if (exc := fut.exception()) is not None:
            self.errors += 1
            self.consecutive_misses = 0
            return Answer(None, False, f"raised {type(exc).__name__}: {exc}")
        self.answered += 1
        if waited.past_budget:
            self.after_freeze += 1
        self.consecutive_misses = 0
        result = fut.result()
        if getattr(result, "partial", False):
            self.partial += 1
        return Answer(result, False, None)

    def _missed(self, ctx: StepContext, why: str) -> Answer:
        self.misses += 1
        self.consecutive_misses += 1
        if self.cutoff_after and self.consecutive_misses >= self.cutoff_after:
            self.cut_off = True
            self.cut_offs += 1
            reason = (f"{self.name} cut off after {self.consecutive_misses} consecutive "
                      f"deadline misses (last: {why}): rotate_oor until the path ends")
            self._events.append({"kind": "cut_off", "seq": ctx.k + 1, "reason": reason})
            self._log.warning("planner cut off", misses=self.consecutive_misses, last=why)
        return Answer(None, True, None)

    def _late(self, fut: concurrent.futures.Future[Any]) -> None:
        """Worker thread (or the loop, if already done): a discarded answer came in."""
        if fut.cancelled():  # it never started: nothing came
            return
        with self._late_lock:
            self._late_answers += 1
        if fut.exception() is not None:
            self._log.info("late planner step raised", error=repr(fut.exception()))

    def _prepare(self, ctx: StepContext, budget_s: float | None
                 ) -> tuple[StepContext, int]:
        """Loop thread: the context the planner gets (its budget, and the instant its answer
        is needed) and the path generation it belongs to."""
        if budget_s is None:
            ctx = dataclasses.replace(ctx, deadline_s=math.inf, answer_by=math.inf)
        else:
            ctx = dataclasses.replace(ctx, deadline_s=budget_s,
                                      answer_by=time.perf_counter() + budget_s)
        maps = ctx.maps
        if not (self.isolate_maps and isinstance(maps, MapCache)):
            return ctx, -1
        if maps is not self._source:  # a path the mirror has not followed yet
            self._source = maps
            self._handed = 0
            self._cols_handed = 0
            self._gen += 1
        n = len(maps)
        poses = None
        # at most HANDOVER_MAX new locations an ask: a batch of 100 000 reaches the mirror
        # over a few ticks instead of one long copy (the planner sees the path as not
        # complete meanwhile)
        end = min(n, max(self._handed, maps.first_retained) + HANDOVER_MAX)
        if end > self._handed:
            first = max(self._handed, maps.first_retained)
            poses = maps.locations(first, end)
            if first > self._handed:  # released before it was handed over: hold the first
                poses = np.concatenate([np.repeat(poses[:1], first - self._handed, axis=0),
                                        poses])
            self._handed = end
        if self._handed < n and ctx.path_complete:
            ctx = dataclasses.replace(ctx, path_complete=False)
        n = self._handed
        # the loop's computed columns from the last handed one (or the next step) on, as far
        # as they run on without a gap (columns behind the step are left to the mirror)
        j0 = min(n, max(self._cols_handed, maps.first_retained, ctx.k + 1))
        j1 = maps.first_missing(j0, n) if j0 < n else j0
        block = maps.computed_block(j0, j1) if j1 > j0 else None
        self._cols_handed = max(self._cols_handed, j1)
        if poses is not None or block is not None:
            self._mirror.hand_over(self._gen, poses, block)
        return ctx, self._gen

    def _step_job(self, ctx: StepContext, gen: int) -> StepResult:
        """Worker thread: bring the mirror up to date, then ask the planner."""
        if gen >= 0:
            mirror = self._mirror.update(gen, ctx.cell)
            mirror.release_before(max(0, ctx.k - KEEP_BEHIND))
            ctx = dataclasses.replace(ctx, maps=mirror)
        t0 = time.perf_counter()
        try:
            return self.planner.step(ctx)
        finally:
            self.compute_s.append(time.perf_counter() - t0)

    # ------------------------------------------------------------------ closing

    def close(self, timeout_s: float = 1.0) -> bool:
        """Stop the worker thread after its queued jobs, waiting up to ``timeout_s``.

        Returns False when the planner is still computing (a hung planner): its thread is a
        daemon thread and is left behind (it cannot keep the process alive). Idempotent (a
        second call waits again).
        """
        first = not self._closed
        self._closed = True
        ended = self._worker.close(timeout_s)
        if not ended and first:
            self._log.warning("planner thread still running at close; left behind",
                              timeout_s=timeout_s)
        return ended
