"""The fixed-rate loop: ticks on absolute deadlines, the three links in step, state records.

Time. Tick n is due at ``t0 + n·Δt`` on a monotonic clock (:class:`RealClock`:
``time.perf_counter``), never drifting: :meth:`Loop.tick` returns its next wake time and the
loop waits until it (the schedule is data, as in Klipper's reactor). :class:`RealClock` sleeps
on asyncio until 3 ms before the deadline (asyncio's sleep wakes up to ~1 ms late), then in
the kernel until 0.3 ms before it, and spins the rest on ``perf_counter``. A tick that starts
more than ``late_after_s`` after its deadline is *late*: counted, and reported (how late, and
how long the previous tick's work took) at most once per ``report_every_s``. A loop that fell
a whole tick or more behind skips the missed deadlines (counted, reported) and runs the next
tick at once — it never bursts.
:class:`VirtualClock` advances instantly (tests).

One tick, at its deadline:

1. issue the commands computed by the previous tick *for this tick* — probe pulse, robot
   joint target, table setpoint — concurrently, one task per link, each stamped with the time
   it was handed to its link (the three within a fraction of a millisecond of each other,
   right at the deadline: the cheapest and most time-critical, the pulse, goes first). A
   link whose previous command is still in flight (a slow ack) gets nothing this tick and
   counts as not acknowledged; the loop never waits for a link;
2. publish the previous tick's state record, its acknowledgements and measured values now
   known (each link had a whole Δt to answer);
3. handle link events: a link that fails (``LinkDown``, a timeout, a refusal) is reported
   ``link_down`` with its cause and the path is cut (:meth:`Cycle.abort`): the table brakes to
   rest within α_max and the arm holds; ``link_up`` when it answers again (the robot link
   reconnects by itself, the serial links are reopened with back-off);
4. ``bus.drain()`` → :meth:`Cycle.begin` → :meth:`PlannerRunner.ask` within
   ``deadline_fraction·Δt`` → :meth:`Cycle.finish`: the next tick's commands and record; the
   tick's events are published at once;
5. with the time left before the next deadline (less ``prefetch_reserve_s``), compute the
   coming columns of the path's map (up to ``prefetch_ahead`` beyond the step, in batches of
   about ``prefetch_slice_s`` with a turn of the event loop between two), so the planner's
   next steps find them ready (they reach its mirror at the next ask) instead of computing
   them inside their budget. Columns within ``prefetch_urgent`` of the step are computed as
   soon as they are known; farther ones wait until ``prefetch_batch`` of them are missing
   (one column alone costs about three times its share of a batch).

Arrivals. Samples are taken into the cycle (:meth:`Cycle.accept`: the path and its map) as
they arrive, not once a tick: the bus calls the loop's listener for each sample, and while
the clock holds the thread before a deadline, or the loop waits for the planner, it polls
the bus. A location put on Zenoh is so in the planner's window within a fraction of a
millisecond, whatever the tick's phase. One that arrives while the loop waits for its next
deadline also has its map column computed then (the listener, :meth:`Loop._on_arrival`), off
the next tick's critical path. Each intake feeds the cycle for at most
``_POLL_FEED_S``, 16 items at a time; the rest waits in the loop's backlog and is fed with the
time left in the tick (step 5 comes after it). A sample of 100 000 locations is so taken in
over a few hundred ticks instead of holding the loop for seconds; the backlog takes more from
the bus only while it is short (``_BACKLOG_MAX``), so the bus's bound still bounds memory.

Stopping (``stop`` set): the path is cut, the table brakes to rest within α_max (one tick at
a time, on schedule), the last record goes out, then the arm holds, the table stops and the
probe is disarmed. Units: s, rad inside; records and events in interface units (deg).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np
import structlog

from scand.daemon.bus import BusError, Received
from scand.daemon.cycle import Commands, Cycle
from scand.daemon.deadline import PlannerRunner
from scand.daemon.warm import ArrivalWarmer
from scand.links.errors import LinkError
from scand.links.probe import ProbeLink
from scand.links.robot import RobotLink
from scand.links.table import EncoderReading, TableLink
from scand.planning.interface import TableState
from scand.toolpath import Location

__all__ = [
    "FALLBACK_NAME",
    "LINK_NAMES",
    "LinkEventQueue",
    "Links",
    "Loop",
    "LoopClock",
    "LoopOptions",
    "LoopStats",
    "RealClock",
    "TickHeartbeat",
    "VirtualClock",
    "percentile",
]

LinkName = Literal["table", "robot", "probe"]
LINK_NAMES: tuple[LinkName, ...] = ("table", "robot", "probe")
"""The three device links, in the order their commands are issued."""

FALLBACK_NAME = "rotate_oor"
"""The planner that answers every tick while the configured one is cut off."""

_PROBE_ID_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.:-")
_REOPEN_MIN_S = 0.1  # s, first wait before reopening a failed serial link
_REOPEN_MAX_S = 2.0  # s, longest wait between reopen attempts
_SETTLE_S = 0.5  # s, longest wait for the last commands' answers when the loop ends
_VIRTUAL_BATCH = 32  # columns a prefetch batch computes on a virtual clock
_FEED_CHUNK = 16  # items fed into the cycle at a time (~0.25 ms for 16 locations)
_POLL_FEED_S = 5e-4  # s, longest a poll (or the tick's own intake) feeds the cycle
_BACKLOG_MAX = 4096  # items taken from the bus ahead of the cycle; more wait in the bus

ISSUE_ORDER: tuple[LinkName, ...] = ("probe", "robot", "table")
"""The order a tick's commands are written in, back to back: the trigger first (the
measurement's instant), the table's setpoint last (its encoder is read after it)."""

#: ``acks.table`` false with this error: the table's encoder was read instead of a setpoint
#: (its link failed, and where the table is was not known)
TABLE_UNKNOWN = "no setpoint: reading where the table is, its link having failed"
_SETTLE_YIELDS = 4  # loop iterations a busy link gets at a deadline to finish (no waiting)


# ---------------------------------------------------------------------------- clocks


class LoopClock(Protocol):
    """The loop's time source: ``now()`` (s, monotonic) and ``await wait_until(t)``."""

    def now(self) -> float:
        """Seconds on a monotonic clock."""
        ...

    async def wait_until(self, t: float, poll: Callable[[], None] | None = None) -> None:
        """Return at ``t`` (s, this clock) or as soon after as possible. A clock that holds
        the thread before ``t`` (the event loop not running) calls ``poll()`` meanwhile, at
        least every few tenths of a millisecond."""
        ...


class RealClock:
    """``time.perf_counter``, waited on in three stages so a tick starts within microseconds
    of its deadline at little CPU cost:

    1. ``asyncio.sleep`` until ``early_s`` before the deadline (the loop serves everything
       else meanwhile; it wakes up to ~1 ms late: epoll rounds its timeout up to whole ms);
    2. blocking ``time.sleep`` slices of at most ``poll_s`` (a kernel high-resolution timer,
       ~0.1 ms late at worst) until ``spin_s`` before it, calling ``poll()`` (the loop takes
       the samples that arrived) after each;
    3. a spin on ``perf_counter`` for the rest.

    The event loop is held for at most ``early_s`` per tick (link answers that arrive
    meanwhile wait that long; nothing is lost, and arriving samples are polled); the CPU
    burns only the spin.
    """

    def __init__(self, early_s: float = 1.5e-3, spin_s: float = 2e-4,
                 poll_s: float = 2e-4) -> None:
        self.early_s = early_s  # s, the event loop is given back this long before a deadline
        self.spin_s = spin_s  # s, spun before each deadline
        self.poll_s = poll_s  # s, longest blocking sleep between two polls

    def now(self) -> float:
        """``time.perf_counter()`` (s)."""
        return time.perf_counter()

    async def wait_until(self, t: float, poll: Callable[[], None] | None = None) -> None:
        """Return at ``t`` (s, ``perf_counter``): asyncio sleep, polled sleeps, spin."""
        delay = t - time.perf_counter() - self.early_s
        await asyncio.sleep(delay if delay > 0.0 else 0.0)
        while (rest := t - time.perf_counter() - self.spin_s) > 0.0:
            time.sleep(min(rest, self.poll_s))
            if poll is not None:
                poll()
        while time.perf_counter() < t:
            pass


class VirtualClock:
    """A clock that jumps to each deadline at once (tests): ``wait_until`` only yields."""

    def __init__(self, t0: float = 0.0) -> None:
        self.t = t0  # s, virtual time

    def now(self) -> float:
        """The virtual time (s)."""
        return self.t

    async def wait_until(self, t: float, poll: Callable[[], None] | None = None) -> None:
        """Jump to ``t`` (never back) and let other tasks run once (``poll`` is not needed:
        the event loop runs)."""
        self.t = max(self.t, t)
        await asyncio.sleep(0)


# ---------------------------------------------------------------------------- options, stats


@dataclass(frozen=True)
class LoopOptions:
    """Tuning of the loop (s unless noted)."""

    late_after_s: float = 1e-3  # a tick starting later than this after its deadline is late
    report_every_s: float = 1.0  # least interval between two "late" events
    samples: int = 10_000  # size of each statistics ring (jitter, work, issue spread)
    settle_s: float = _SETTLE_S  # wait for the last answers when the loop ends
    prefetch_ahead: int = 512  # columns of the path's map computed ahead of the step
    prefetch_urgent: int = 320  # columns ahead that planners read soon: computed at once
    prefetch_batch: int = 8  # columns beyond those are computed once this many are missing
    prefetch_slice_s: float = 1e-3  # longest batch of columns between two event-loop turns
    prefetch_reserve_s: float = 2e-3  # no batch is started closer than this to a deadline
    # columns at most computed just before the planner is asked: the first missing ones
    # within prefetch_urgent of the step (locations that arrived since the last prefetch),
    # so that the step reads them instead of computing them in its budget; 0: none
    ask_prefetch: int = 4
    # a warm-up of the arrival path (scand.daemon.warm) every this long while the loop waits
    # for its next deadline, on a real clock; 0: none
    warm_every_s: float = 1e-2


def percentile(values: Iterable[float], q: float) -> float | None:
    """The ``q``-th percentile (0..100) of ``values``; None when there are none."""
    a = np.fromiter(values, dtype=float)
    return float(np.percentile(a, q)) if a.size else None


@dataclass
class LoopStats:
    """What the loop counted. Rings hold the last ``LoopOptions.samples`` values (s)."""

    samples: int = 10_000
    ticks: int = 0  # ticks run
    late: int = 0  # ticks that started more than late_after_s after their deadline
    skipped: int = 0  # deadlines skipped because the loop fell a whole tick behind
    misses: int = 0  # ticks whose planner answer missed its deadline
    fallbacks: int = 0  # ticks answered by rotate_oor (misses, errors, invalid, cut off)
    cut_off_ticks: int = 0  # ticks the planner was cut off
    pulses_lost: int = 0  # probe pulses not sent (link busy) or failed: not measured
    busy: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LINK_NAMES, 0))
    failures: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LINK_NAMES, 0))
    max_omega: float = 0.0  # rad/s, largest |ω| commanded
    max_alpha: float = 0.0  # rad/s², largest |α| commanded
    max_late_s: float = 0.0  # s, the latest tick start
    jitter_s: deque[float] = field(init=False)  # s, tick start − deadline
    work_s: deque[float] = field(init=False)  # s, a tick's work (start to return)
    spread_s: deque[float] = field(init=False)  # s, from the first write begun to the last done
    # s, from the tick's deadline to its last command handed to its link (a tick's commands
    # wait for the start of the tick and for a link still finishing the last one's answer)
    issued_after_s: deque[float] = field(init=False)

    def __post_init__(self) -> None:
        self.jitter_s = deque(maxlen=self.samples)
        self.work_s = deque(maxlen=self.samples)
        self.spread_s = deque(maxlen=self.samples)
        self.issued_after_s = deque(maxlen=self.samples)

    def ring_values(self) -> int:
        """Values held in the rings (each at most ``samples``)."""
        return (len(self.jitter_s) + len(self.work_s) + len(self.spread_s)
                + len(self.issued_after_s))

    def summary(self) -> dict[str, Any]:
        """Counters and percentiles (ms) as plain data."""
        def ms(values: Iterable[float], q: float) -> float | None:
            p = percentile(values, q)
            return None if p is None else p * 1e3

        return {
            "ticks": self.ticks, "late": self.late, "skipped": self.skipped,
            "misses": self.misses, "fallbacks": self.fallbacks,
            "cut_off_ticks": self.cut_off_ticks, "pulses_lost": self.pulses_lost,
            "busy": dict(self.busy),
            "failures": dict(self.failures),
            "max_omega_deg_s": math.degrees(self.max_omega),
            "max_alpha_deg_s2": math.degrees(self.max_alpha),
            "jitter_p50_ms": ms(self.jitter_s, 50), "jitter_p99_ms": ms(self.jitter_s, 99),
            "jitter_max_ms": self.max_late_s * 1e3,
            "work_p99_ms": ms(self.work_s, 99),
            "spread_p99_ms": ms(self.spread_s, 99),
            "spread_max_ms": (max(self.spread_s) * 1e3) if self.spread_s else None,
            "issued_after_p99_ms": ms(self.issued_after_s, 99),
        }


# ---------------------------------------------------------------------------- links


@dataclass
class Links:
    """The three device links; None for one the cell does not have (nothing is sent to it
    and its acknowledgement reads null)."""

    table: TableLink | None = None
    robot: RobotLink | None = None
    probe: ProbeLink | None = None


class LinkEventQueue:
    """Collects the links' ``on_event(kind, reason)`` calls for the loop (loop thread)."""

    def __init__(self) -> None:
        self._items: deque[tuple[str, str, str]] = deque()

    def callback(self, link: str) -> Callable[[str, str], None]:
        """The ``on_event`` callback to give link ``link``."""
        def on_event(kind: str, reason: str) -> None:
            self._items.append((link, kind, reason))
        return on_event

    def put(self, link: str, kind: str, reason: str) -> None:
        """Queue one event of ``link`` (the loop's own: ``failed``, ``answers``)."""
        self._items.append((link, kind, reason))

    def drain(self) -> list[tuple[str, str, str]]:
        """Every ``(link, kind, reason)`` collected since the last call."""
        out = list(self._items)
        self._items.clear()
        return out


class TickHeartbeat(Protocol):
    """What the loop tells a service manager (:class:`scand.ops.sdnotify.Heartbeat`)."""

    def tick(self, now: float, late_s: float) -> None:
        """A tick that started at ``now`` (s, loop clock), ``late_s`` (s) late, is done."""
        ...

    def stopping(self) -> None:
        """The loop was told to stop: the table is about to brake to rest."""
        ...


class BusLike(Protocol):
    """What the loop needs of :class:`~scand.daemon.bus.Bus`."""

    def drain(self) -> list[Received]:
        """The samples admitted since the last call, in order; their items are
        :func:`~scand.toolpath.decode_payload`'s with the cell's Δt (validated)."""
        ...

    def publish_state(self, record: Any) -> None: ...

    def publish_event(self, event: Any) -> None: ...


@dataclass
class _Sent:
    """One command to one link at one tick."""

    issued_s: float | None = None  # s, loop clock once written (None: not in the issue's call)
    ok: bool | None = None  # acknowledged; None while in flight (robot: until its ack)
    error: str | None = None  # why not: "busy", the link's error


@dataclass
class _Issue:
    """The commands of one tick as they were issued, and what came back."""

    commands: Commands
    record: dict[str, Any]
    due: float  # s (loop clock), the deadline of the tick they were issued at
    sent: dict[str, _Sent | None] = field(default_factory=dict)
    theta_measured: float | None = None  # rad, encoder after the setpoint
    tasks: list[asyncio.Task[None]] = field(default_factory=list)
    writes_began_s: float | None = None  # s, loop clock just before the first write


class _Lane:
    """One link's task: at most one command in flight."""

    def __init__(self) -> None:
        self.task: asyncio.Task[None] | None = None

    @property
    def busy(self) -> bool:
        return self.task is not None and not self.task.done()

    def start(self, coro: Any, name: str) -> asyncio.Task[None]:
        self.task = asyncio.create_task(coro, name=name)
        return self.task

    def chain(self, factory: Callable[[], Any], name: str) -> asyncio.Task[None]:
        """Run ``factory()`` after the command in flight (control jobs: arm, hold …)."""
        before = self.task

        async def job() -> None:
            if before is not None:
                with contextlib.suppress(BaseException):
                    await asyncio.shield(before)
            await factory()

        return self.start(job(), name)


# ---------------------------------------------------------------------------- the loop


class _Collector:
    """Python's cyclic garbage collector, run by the loop in its spare time instead of at
    whatever allocation crosses a threshold (a full collection can take 10+ ms: a late
    tick). ``take_over`` disables the automatic collector (if it was on); after each tick's
    work, before the prefetch (which takes whatever time is left), :meth:`spare_time`
    collects the young generations when they are due and their last cost fits in the time
    left before the next deadline (else at a later tick: a collection of the middle
    generation takes 1–3 ms at 100 Hz; a skipped one's expected cost shrinks by a tenth at
    every skip, and it runs after ``MAX_SKIPS`` skips whatever), and the whole heap while no path
    runs but not more often than every ``IDLE_FULL_EVERY_S``, and at the latest every
    ``FULL_EVERY_S`` whatever the time left (one slow tick in that while: cyclic garbage
    never piles up). A full collection walks every object made since the heap was frozen:
    tens of ms, hundreds just after a batch of 100 000 locations."""

    FULL_EVERY_S = 600.0  # s, longest between two full collections, path or not
    IDLE_FULL_EVERY_S = 60.0  # s, least between two full collections while idle
    MAX_SKIPS = 100  # ticks a due young collection waits at most for the time to fit

    def __init__(self) -> None:
        self._last_full = time.monotonic()
        self._skipped = 0  # ticks the due young collection has waited so far
        # s, the last cost of a collection of generation 0 and of 1 (up to it), guessed
        # high until measured
        self._cost_s = [1e-3, 3e-3]

    @classmethod
    def take_over(cls) -> _Collector | None:
        if not gc.isenabled():  # someone else runs it (or nobody): leave it alone
            return None
        gc.disable()
        return cls()

    def spare_time(self, idle: bool, left_s: float = math.inf) -> None:
        """Collect what is due (see the class docstring); ``left_s``: s until the next
        deadline less its reserve."""
        g0, g1, g2 = gc.get_threshold()
        c0, c1, c2 = gc.get_count()
        now = time.monotonic()
        since = now - self._last_full
        if c2 >= g2 and (since >= self.FULL_EVERY_S
                         or (idle and since >= self.IDLE_FULL_EVERY_S)):
            gc.collect(2)
            self._last_full = now
            return
        gen = 1 if c1 >= g1 else 0 if c0 >= g0 else None
        if gen is None:
            return
        if left_s < self._cost_s[gen] and self._skipped < self.MAX_SKIPS:
            # a cost inflated once (a stall of the machine) shrinks at every skip, and a
            # tick that never has the time (a Δt shorter than the reserve) collects after
            # MAX_SKIPS: what is due runs whatever
            self._cost_s[gen] *= 0.9
            self._skipped += 1
            return
        gc.collect(gen)
        self._cost_s[gen] = time.monotonic() - now
        self._skipped = 0

    def give_back(self) -> None:
        gc.enable()


def _probe_path_id(path: str | None, n: int) -> str:
    """A probe ``ARM`` path id (1–32 of ``A-Z a-z 0-9 _ . : -``) for path number ``n``."""
    if path and len(path) <= 32 and set(path) <= _PROBE_ID_CHARS:
        return path
    return f"path-{n}"


class Loop:
    """The daemon's fixed-rate loop (see the module docstring).

    ``cycle`` holds the scan state, ``runner`` asks the planner, ``bus`` carries samples in and
    records and events out, ``links`` are the devices and ``link_events`` their event queue.
    ``clock`` (default :class:`RealClock`) gives time and waits. ``on_publish(kind, payload)``
    sees every record (``"state"``) and event (``"event"``) published, in order.
    ``heartbeat`` (systemd's watchdog and status) is told of every tick that ran and of the
    stop; it must cost nothing per tick beyond the notifications it throttles.
    """

    def __init__(self, cycle: Cycle, runner: PlannerRunner, bus: BusLike, links: Links, *,
                 link_events: LinkEventQueue | None = None, clock: LoopClock | None = None,
                 options: LoopOptions | None = None,
                 on_publish: Callable[[str, dict[str, Any]], None] | None = None,
                 heartbeat: TickHeartbeat | None = None) -> None:
        self.cycle = cycle
        self.runner = runner
        self.bus = bus
        self.links = links
        self.link_events = link_events or LinkEventQueue()
        self.clock: LoopClock = clock or RealClock()
        self.options = options or LoopOptions()
        self.on_publish = on_publish
        self.heartbeat = heartbeat
        self.dt = cycle.cell.dt  # s, Δt
        self.stats = LoopStats(self.options.samples)
        self.up: dict[str, bool] = {name: getattr(links, name) is not None
                                    for name in LINK_NAMES}
        self._lanes: dict[str, _Lane] = {name: _Lane() for name in LINK_NAMES}
        self._control: set[asyncio.Task[None]] = set()
        self._reopen: dict[str, asyncio.Task[None]] = {}
        # the table link failed: where the table is is unknown until its encoder is read
        # again (no setpoint goes out meanwhile), and the reading is taken before a plan
        self._table_lost = False
        self._table_found: EncoderReading | None = None
        self._pending: tuple[Commands, dict[str, Any]] | None = None  # for the next tick
        self._inflight: _Issue | None = None  # issued, its record not yet published
        self._path_maps: object = None  # the cycle's map of the path being run
        self._path_id: str | None = None  # the id of the path being run
        self._probe_missing = 0  # pulses sent but not registered since the probe's ARM
        self._paths = 0  # paths started
        self._armed = False  # the probe is armed for the current path
        self._path_open = False  # a path is running (not done, not cut)
        self.last_path_end: str | None = None  # how the last path ended: "done" or "cut"
        self._stopping = False
        self._final = False  # the rest command is pending: the next tick is the last
        self._prev_work_s = 0.0
        self._late_unreported = 0
        self._last_late_report = -math.inf
        self._late_report: tuple[float, int, float] | None = None  # to publish this tick
        self._column_s = 5e-4  # s, running estimate of one prefetched column's cost
        self._backlog: deque[Any] = deque()  # items taken from the bus, not yet fed
        # s, longest one intake feeds the cycle; unbounded on a virtual clock, so that what
        # is fed when does not depend on the machine's speed
        self._feed_budget_s = math.inf if isinstance(self.clock, VirtualClock) else _POLL_FEED_S
        self._log = structlog.get_logger("scand.daemon.loop")
        self._collector: _Collector | None = None  # the cyclic GC, run by the loop (run())
        # s (loop clock): while the loop waits for its next deadline, the latest instant an
        # arrival's columns may still be computed in the bus's listener (None otherwise)
        self._idle_until: float | None = None
        self._warmer = (ArrivalWarmer(cycle.cell) if self.options.warm_every_s > 0.0
                        and not isinstance(self.clock, VirtualClock) else None)
        set_listener = getattr(bus, "set_listener", None)
        if set_listener is not None:
            set_listener(self._on_arrival)

    @property
    def links_idle(self) -> bool:
        """No command and no control job (arm, hold, disarm …) is in flight on any link."""
        return not self._control and not any(lane.busy for lane in self._lanes.values())

    # ------------------------------------------------------------------ running

    async def run(self, stop: asyncio.Event) -> LoopStats:
        """Tick until ``stop`` is set and the table is at rest; then hold, stop, disarm."""
        due: float | None = self.clock.now()
        self._collector = _Collector.take_over()
        warming = (None if self._warmer is None else
                   asyncio.create_task(self._keep_warm(self._warmer), name="scand-warm-up"))
        try:
            while due is not None:
                if not isinstance(self.clock, VirtualClock):  # the same columns every run
                    self._idle_until = due - self.options.prefetch_reserve_s
                try:
                    await self.clock.wait_until(due, self._accept_arrivals)
                finally:
                    self._idle_until = None
                due = await self.tick(due, stop)
        finally:
            if warming is not None:
                warming.cancel()
            set_listener = getattr(self.bus, "set_listener", None)
            if set_listener is not None:
                set_listener(None)
            if self._collector is not None:
                self._collector.give_back()
                self._collector = None
            await self._shutdown()
        return self.stats

    async def tick(self, due: float, stop: asyncio.Event | None = None) -> float | None:
        """Run the tick due at ``due`` (s); return the next one's deadline, None at the end."""
        start = self.clock.now()
        late_s = start - due  # s, before any skip: the heartbeat's measure of health
        self.stats.ticks += 1
        due = self._account_lateness(start, due)
        for _ in range(_SETTLE_YIELDS):  # an answer already read finishes its task first
            if not any(lane.busy for lane in self._lanes.values()):
                break
            await asyncio.sleep(0)
        issue = self._issue(due)  # the three commands are written by now
        if self._late_report is not None:  # said after the commands went out
            self._report_late(*self._late_report)
            self._late_report = None
        previous, self._inflight = self._inflight, issue
        if previous is not None:
            self._publish_record(previous, issue)
        self._handle_link_events()
        if self._final:
            await self._settle(issue)
            if issue is not None:
                self._inflight = None
                self._publish_record(issue, None)
            return None
        if stop is not None and stop.is_set() and not self._stopping:
            self._begin_stop()
        await self._plan()
        if self._stopping and self.cycle.table.omega == 0.0 and self.cycle.move is None:
            self._final = True
        elif not self._stopping:
            until = due + self.dt - self.options.prefetch_reserve_s
            await self._digest(until)
            if self._collector is not None:  # before the prefetch, which takes what is left
                self._collector.spare_time(idle=self.cycle.path_done and not self._backlog,
                                           left_s=until - self.clock.now())
            await self._prefetch(until)
        elif self._collector is not None:
            self._collector.spare_time(idle=False, left_s=due + self.dt - self.clock.now())
        self._prev_work_s = self.clock.now() - start
        self.stats.work_s.append(self._prev_work_s)
        if self.heartbeat is not None:
            self.heartbeat.tick(start, late_s)
        return due + self.dt

    def _account_lateness(self, start: float, due: float) -> float:
        """Count and report a late start; skip whole missed deadlines. The deadline run."""
        late = start - due
        skipped = 0
        if late >= self.dt:
            skipped = int(late // self.dt)
            due += skipped * self.dt
            late = start - due
            self.stats.skipped += skipped
        self.stats.jitter_s.append(late)
        self.stats.max_late_s = max(self.stats.max_late_s, late + skipped * self.dt)
        if late > self.options.late_after_s or skipped:
            self.stats.late += 1
            self._late_unreported += 1
            if skipped or start - self._last_late_report >= self.options.report_every_s:
                self._late_report = (late, skipped, start)
        return due

    def _report_late(self, late: float, skipped: int, now: float) -> None:
        n, self._late_unreported = self._late_unreported, 0
        self._last_late_report = now
        why = (f"loop tick {self.stats.ticks} started {late * 1e3:.2f} ms after its deadline; "
               f"the previous tick's work took {self._prev_work_s * 1e3:.2f} ms")
        if skipped:
            why += f"; {skipped} deadline{'s' if skipped > 1 else ''} skipped (fell behind)"
        if n > 1:
            why += f" ({n} late ticks since the last report)"
        self.publish_event({"kind": "late", "seq": None, "reason": why,
                             "late_ms": late * 1e3, "skipped": skipped})

    # ------------------------------------------------------------------ issuing

    def _issue(self, due: float) -> _Issue | None:
        """Issue the pending commands of the tick due at ``due`` (s).

        Each command is checked and encoded first; then the three are written back to back
        in :data:`ISSUE_ORDER`, nothing between the writes but the writes, each stamped
        (``_Sent.issued_s``) once its link has it; then one task per serial link waits for
        what comes back (the robot's ack comes on its own).
        """
        if self._pending is None:
            return None
        commands, record = self._pending
        self._pending = None
        issue = _Issue(commands, record, due)
        st = self.stats
        st.max_omega = max(st.max_omega, abs(commands.omega))
        st.max_alpha = max(st.max_alpha, abs(commands.alpha))
        table_lost = self._table_lost
        ready: list[tuple[str, _Sent, Any]] = []
        for name in ISSUE_ORDER:
            if not self._has_command(name, commands):
                issue.sent[name] = None
                continue
            sent = _Sent()
            issue.sent[name] = sent
            if self._lanes[name].busy:
                sent.ok, sent.error = False, "busy with an earlier command"
                st.busy[name] += 1
                continue
            try:
                ready.append((name, sent, self._prepare(name, commands, table_lost)))
            except ValueError as exc:
                self._lane_failed(name, sent, exc)
        now = self.clock.now
        issue.writes_began_s = now()
        for name, sent, command in ready:  # the writes, back to back
            if name == "robot":
                try:
                    command.send()
                except LinkError as exc:
                    self._lane_failed(name, sent, exc)
                    continue
            elif not command.send().written:  # the link was not free: it goes when it is
                continue
            sent.issued_s = now()
        for name, sent, command in ready:
            if name == "probe":
                job = self._probe_job(issue, sent, command)
            elif name == "table":
                job = self._table_job(issue, sent, command, reading_only=table_lost)
            else:
                continue  # the robot's target needs no task: its ack comes on its own
            issue.tasks.append(self._lanes[name].start(job, f"scand-{name}-{commands.tick}"))
        return issue

    def _has_command(self, name: str, c: Commands) -> bool:
        """Whether link ``name`` is configured and has a command this tick."""
        if name == "probe":
            return self.links.probe is not None and c.pulse_seq is not None
        if name == "robot":
            return self.links.robot is not None and c.q is not None
        return self.links.table is not None

    def _prepare(self, name: str, c: Commands, table_lost: bool) -> Any:
        """Link ``name``'s command of this tick (one :meth:`_has_command` said it has),
        checked and encoded (ValueError if it cannot go)."""
        if name == "probe":
            probe = self.links.probe
            assert probe is not None
            assert c.pulse_seq is not None
            return probe.prepare_pulse(c.pulse_seq, c.tick)
        if name == "robot":
            robot = self.links.robot
            assert robot is not None
            assert c.q is not None
            return robot.prepare_target(c.tick, c.q.tolist(), c.tick * self.dt)
        table = self.links.table
        assert table is not None
        if table_lost:
            # the link answers again (or is tried): read where the table is instead of
            # sending a setpoint planned from where scand last commanded it
            return table.prepare_encoder()
        # velocity feed-forward only: the α from this tick on is planned after the
        # setpoint goes out, and the one that led here, extrapolated by the drive until
        # the next setpoint, speeds the table up when setpoints stop coming
        return table.prepare_setpoint(c.tick, c.theta, c.omega, 0.0)

    async def _table_job(
        self,
        issue: _Issue,
        sent: _Sent,
        request: Awaitable[Any],
        *,
        reading_only: bool,
    ) -> None:
        """Wait for the table's answer to ``request`` (a setpoint, then read the encoder;
        ``reading_only``: the encoder reading that stood in for the setpoint)."""
        table = self.links.table
        assert table is not None
        try:
            answer = await request
        except (LinkError, ValueError) as exc:
            self._lane_failed("table", sent, exc)
            return
        if reading_only:
            sent.ok, sent.error = False, TABLE_UNKNOWN
            issue.theta_measured = answer.theta_rad
            if self._table_lost:
                self._table_found = answer
            self._lane_ok("table")
            return
        sent.ok = True
        try:
            issue.theta_measured = (await table.encoder()).theta_rad
        except (LinkError, ValueError) as exc:
            self._lane_failed("table", sent, exc)
            return
        self._lane_ok("table")

    async def _probe_job(self, issue: _Issue, sent: _Sent, request: Awaitable[Any]) -> None:
        """Wait for the probe's ack of the pulse ``request``; report a pulse not registered."""
        c = issue.commands
        try:
            result = await request
        except (LinkError, ValueError) as exc:
            self._lane_failed("probe", sent, exc)
            return
        sent.ok = True
        if result.missing > self._probe_missing:  # this pulse did not register
            lost, self._probe_missing = result.missing - self._probe_missing, result.missing
            self.stats.pulses_lost += lost
            self.publish_event({"kind": "not_measured", "seq": c.pulse_seq, "reason": (
                f"the probe did not register the pulse ({result.count} registered of "
                f"{result.sent} sent since ARM)")})
        self._lane_ok("probe")

    def _lane_failed(self, name: str, sent: _Sent, exc: Exception) -> None:
        sent.ok = False
        sent.error = f"{type(exc).__name__}: {exc}"
        self.stats.failures[name] += 1
        self.link_events.put(name, "failed", str(exc) or type(exc).__name__)

    def _lane_ok(self, name: str) -> None:
        if not self.up[name]:
            self.link_events.put(name, "answers", f"{name} link answers again")

    async def _settle(self, issue: _Issue | None) -> None:
        """Wait (at most ``settle_s``) for the answers to the last commands."""
        if issue is None or not issue.tasks:
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.gather(*issue.tasks, return_exceptions=True),
                                   self.options.settle_s)
        robot = self.links.robot
        if robot is not None and issue.commands.q is not None:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.options.settle_s):
                    while robot.connected and robot.ack_for(issue.commands.tick) is None:
                        await asyncio.sleep(0.001)

    # ------------------------------------------------------------------ records

    def _publish_record(self, issue: _Issue, following: _Issue | None) -> None:
        """The state record of ``issue``'s tick with what came back (SPEC section 4).

        ``alpha`` is the acceleration from this tick to the next, ``(ω[T+1] − ω[T]) / Δt``
        from the ``following`` tick's commands (the planned α on a planned step; the
        commands' own α is the one that led to the tick, as the table's feed-forward);
        0 after the last tick (the table rests).
        """
        record = dict(issue.record)
        c = issue.commands
        omega_next = c.omega if following is None else following.commands.omega
        record["alpha"] = math.degrees((omega_next - c.omega) / self.dt)
        acks: dict[str, bool | None] = {}
        for name in LINK_NAMES:
            sent = issue.sent.get(name)
            acks[name] = None if sent is None else bool(sent.ok)
        q_measured = None
        robot = self.links.robot
        if robot is not None:
            ack = robot.ack_for(c.tick) if c.q is not None else None
            sent = issue.sent.get("robot")
            if sent is not None and sent.ok is None:
                acks["robot"] = ack is not None and ack.ok
            if ack is not None:
                q_measured = ack.q_actual_rad
            elif (actual := robot.actual_q()) is not None and actual.age_s < 2.0 * self.dt:
                q_measured = actual.q_rad
        record["theta_measured"] = (None if issue.theta_measured is None
                                    else math.degrees(issue.theta_measured))
        record["q_measured"] = None if q_measured is None else [math.degrees(v)
                                                                for v in q_measured]
        record["acks"] = acks
        issued = [s.issued_s for s in issue.sent.values()
                  if s is not None and s.issued_s is not None]
        if len(issued) > 1 and issue.writes_began_s is not None:  # the writes' whole window
            self.stats.spread_s.append(max(issued) - issue.writes_began_s)
        if issued:
            self.stats.issued_after_s.append(max(issued) - issue.due)
        probe_sent = issue.sent.get("probe")
        if probe_sent is not None and probe_sent.error is not None:
            self.stats.pulses_lost += 1
            self.publish_event({"kind": "not_measured", "seq": c.pulse_seq,
                                "reason": f"probe pulse not fired: {probe_sent.error}"})
        if robot is not None and (ack := robot.ack_for(c.tick)) is not None and not ack.ok:
            self.publish_event({"kind": "nak", "link": "robot", "seq": c.pulse_seq,
                                 "reason": f"robot refused the target of tick {c.tick}: "
                                           f"{ack.reason}"})
        try:
            self.bus.publish_state(record)
        except BusError as exc:
            self._log.warning("state record not published", error=str(exc))
        if self.on_publish is not None:
            self.on_publish("state", record)

    def publish_event(self, event: dict[str, Any]) -> None:
        """Publish ``event`` (``kind``, ``reason``, ``seq`` …) on the bus with the tick."""
        event.setdefault("seq", None)
        event["tick"] = self.cycle.tick
        try:
            self.bus.publish_event(event)
        except BusError as exc:
            self._log.warning("event not published", kind=event.get("kind"), error=str(exc))
        if event["kind"] in ("link_down", "path_cut", "cut_off", "stalled", "late"):
            self._log.warning(event["kind"], **{k: v for k, v in event.items() if k != "kind"})
        else:
            self._log.info(event["kind"], **{k: v for k, v in event.items() if k != "kind"})
        if self.on_publish is not None:
            self.on_publish("event", event)

    # ------------------------------------------------------------------ link health

    def _handle_link_events(self) -> None:
        """Turn link events and lane failures, in the order they happened, into events,
        cuts and reconnects."""
        for name, kind, reason in self.link_events.drain():
            if kind in ("link_down", "failed"):
                self._link_down(name, reason)
            elif kind in ("link_up", "answers"):
                self._link_up(name, reason)
            else:
                self.publish_event({"kind": kind, "link": name, "reason": reason})

    def _link_down(self, name: str, reason: str) -> None:
        link = getattr(self.links, name)
        if name == "table":
            # whether the last setpoints reached the table or not (its drive extrapolates the
            # last one it got, then its watchdog stops it), where it is is read, not assumed,
            # once it answers again
            self._table_lost, self._table_found = True, None
        if self.up.get(name):
            self.up[name] = False
            self.publish_event({"kind": "link_down", "link": name, "reason": reason})
        cut = self.cycle.abort(f"{name} link down: {reason}")
        if cut is not None:
            self._path_ended(cut)
        if name != "robot" and link is not None and not link.is_open and not self._stopping:
            task = self._reopen.get(name)
            if task is None or task.done():
                self._reopen[name] = asyncio.create_task(self._reopen_link(name, link),
                                                         name=f"scand-reopen-{name}")

    def _link_up(self, name: str, reason: str) -> None:
        if self.up.get(name) or getattr(self.links, name) is None:
            return
        self.up[name] = True
        self.publish_event({"kind": "link_up", "link": name, "reason": reason})
        robot = self.links.robot
        if name == "robot" and robot is not None and (actual := robot.actual_q()) is not None:
            self.cycle.q_cmd = np.array(actual.q_rad, dtype=float)  # the arm held there

    async def _reopen_link(self, name: str, link: Any) -> None:
        """Reopen a failed serial link with back-off until it answers (it reports link_up)."""
        wait_s = _REOPEN_MIN_S
        while not link.is_open and not self._stopping:
            await asyncio.sleep(wait_s)
            try:
                await link.open()
            except LinkError as exc:
                self._log.info("reopen failed", link=name, error=str(exc))
                wait_s = min(_REOPEN_MAX_S, 2.0 * wait_s)

    async def _keep_warm(self, warmer: ArrivalWarmer) -> None:
        """While the loop waits for its next deadline (the event loop running, more than
        ``prefetch_reserve_s`` before it): one warm-up of the arrival path every
        ``warm_every_s``, so that a location arriving after a long wait finds its code in
        the caches (:mod:`scand.daemon.warm`)."""
        every = self.options.warm_every_s
        while True:
            await asyncio.sleep(every)
            until = self._idle_until
            if until is not None and self.clock.now() < until:
                try:
                    warmer()
                except Exception:  # a bug there must cost the warm-ups, nothing else
                    self._log.exception("arrival warm-up failed: no more warm-ups")
                    return

    # ------------------------------------------------------------------ planning

    def _accept_arrivals(self) -> None:
        """Take the samples that arrived into the cycle now, for at most ``_POLL_FEED_S``
        (the bus's listener, the clock's poll, the wait for the planner): see
        :meth:`_feed`."""
        self._take_from_bus()
        if self._backlog:
            self._feed(self._feed_budget_s)

    def _on_arrival(self) -> None:
        """The bus's listener (on the event loop, when a sample came): take the samples;
        while the loop waits for its next deadline, also compute the columns of the path's
        map that the next step will read and are still missing (those of the locations that
        just came): one batch (:meth:`_batch`: about ``prefetch_slice_s``), and only one that
        ends before ``_idle_until`` by the estimate of a column's cost. The
        next tick's ask then finds them ready instead of computing them on its critical path
        (:meth:`_prefetch_for_ask`)."""
        self._accept_arrivals()
        until = self._idle_until
        if until is None or self._stopping:
            return
        found = self._first_missing_ahead(self.options.prefetch_urgent)
        maps = self.cycle.maps
        if maps is None or found is None:
            return
        _, j, end = found
        n = self._batch(end - j, until)
        if n >= 1:
            self._compute_columns(maps, j, j + n)

    def _batch(self, missing: int, until: float) -> int:
        """Columns of the next batch: at most ``missing``, about ``prefetch_slice_s`` of
        them (at least one), and as many as end before ``until`` (s, loop clock) by the
        running estimate of one column's cost (0: not even one)."""
        col = self._column_s
        return min(missing, max(1, int(self.options.prefetch_slice_s / col)),
                   int((until - self.clock.now()) / col))

    def _compute_columns(self, maps: Any, j0: int, j1: int) -> None:
        """Compute the map's columns ``[j0, j1)`` now, learning what one costs
        (``_column_s``, which sizes the batches that must end before a deadline)."""
        t0 = time.perf_counter()
        done = maps.prefetch(j0, j1)
        if done:
            per = (time.perf_counter() - t0) / done
            self._column_s = max(1e-5, 0.7 * self._column_s + 0.3 * per)

    def _take_from_bus(self) -> None:
        """Move what the bus holds into the loop's backlog, unless the backlog is long
        already (then the samples wait in the bus, whose bound is what admits them)."""
        if len(self._backlog) < _BACKLOG_MAX:
            for received in self.bus.drain():
                self._backlog.extend(received.items)
                if len(received.items) > _BACKLOG_MAX:  # a big batch: make room at once
                    self.cycle.reserve(len(self._backlog))

    def _feed(self, budget_s: float) -> None:
        """Feed the backlog into the cycle, ``_FEED_CHUNK`` items at a time, until it is
        empty or ``budget_s`` (s, real time) is spent: a sample of 100 000 locations is so
        taken in over many turns of the loop, never holding it for seconds. While stopping,
        the items are refused with an event (no path runs any more)."""
        backlog = self._backlog
        t0 = time.perf_counter()
        while backlog:
            items = [backlog.popleft() for _ in range(min(_FEED_CHUNK, len(backlog)))]
            if self._stopping:
                self._refuse(items)
            else:
                self.cycle.accept(items, checked=True)  # the bus's: decoded and validated
                self._track_path_start()
            if time.perf_counter() - t0 >= budget_s:
                return

    async def _digest(self, until: float) -> None:
        """Feed the backlog with the time left before ``until`` (s, loop clock), a turn of
        the event loop between two slices; all of it on a virtual clock (the same on every
        run)."""
        while True:
            self._take_from_bus()
            if not self._backlog:
                return
            if self.clock.now() + _POLL_FEED_S > until:
                return
            self._feed(self._feed_budget_s)
            await asyncio.sleep(0)

    def _refuse(self, items: list[Any]) -> None:
        """Report locations that arrived while scand stops: not run, not measured."""
        seqs = [item.seq for item in items if isinstance(item, Location)]
        if seqs:
            self.publish_event({"kind": "rejected", "seq": seqs[0],
                                "seq_last": seqs[-1] if len(seqs) > 1 else None,
                                "reason": f"{len(seqs)} location{'s' if len(seqs) > 1 else ''}"
                                          " arrived while scand is stopping: not measured"})

    async def _prefetch(self, until: float) -> None:
        """Compute the coming columns of the path's map until ``until`` (s, loop clock; see
        the module docstring). Deterministic in what it computes when the clock stands
        still (a virtual clock: everything up to ``prefetch_ahead``)."""
        opts = self.options
        while True:
            maps = self.cycle.maps
            found = self._first_missing_ahead(opts.prefetch_ahead)
            if maps is None or found is None:
                return
            j0, j, end = found
            if j >= j0 + opts.prefetch_urgent and end - j < opts.prefetch_batch:
                return  # not needed soon: wait until a whole (cheaper) batch is missing
            if isinstance(self.clock, VirtualClock):  # the same batches on every run
                n = min(end - j, _VIRTUAL_BATCH)
            else:
                n = self._batch(end - j, until)
            if n < 1:
                return
            self._compute_columns(maps, j, j + n)
            await asyncio.sleep(0)  # link answers and arrivals between two batches

    def _prefetch_for_ask(self) -> None:
        """Compute, before the ask, up to ``ask_prefetch`` columns the planner's step would
        otherwise compute itself: the first missing ones within ``prefetch_urgent`` of the
        step (the locations that arrived since the last prefetch). They reach the planner's
        mirror with this ask; the loop spends their time before the budget starts (the
        commands of this tick are out already, and the answer is needed at the next
        deadline). Deterministic: what is computed depends on the path only."""
        n_max = self.options.ask_prefetch
        maps = self.cycle.maps
        found = self._first_missing_ahead(self.options.prefetch_urgent) if n_max >= 1 else None
        if maps is None or found is None:
            return
        _, j, end = found
        maps.prefetch(j, min(end, j + n_max))

    def _first_missing_ahead(self, ahead: int) -> tuple[int, int, int] | None:
        """``(j0, j, end)``: the columns ``[j0, end)`` of the path's map from the next step
        on, at most ``ahead`` of them, and ``j`` the first of them not computed yet; None
        when no path runs or all of them are computed."""
        cycle = self.cycle
        maps = cycle.maps
        if maps is None or cycle.path_done:
            return None
        j0 = max(cycle.k + 1, maps.first_retained)
        end = min(len(maps), j0 + ahead)
        if j0 >= end:
            return None
        j = maps.first_missing(j0, end)
        return (j0, j, end) if j < end else None

    def _take_table_reading(self) -> None:
        """The table was found (its encoder read after its link failed): plan on from
        there (:meth:`Cycle.reanchor_table`), with a ``table_found`` event."""
        reading, self._table_found = self._table_found, None
        if reading is None:
            return
        self._table_lost = False
        cell = self.cycle.cell
        omega = min(cell.omega_max, max(-cell.omega_max, reading.omega_rad_s))
        # where it is now (this tick's deadline just passed): the reading carried on at its
        # speed for its age (at most two ticks: an older reading is taken as it is)
        age = min(2.0 * cell.dt, max(0.0, reading.age_at(asyncio.get_running_loop().time())))
        found = TableState(reading.theta_rad + reading.omega_rad_s * age, omega)
        was = self.cycle.table
        cut = self.cycle.reanchor_table(found)
        self.publish_event({"kind": "table_found", "seq": None, "reason": (
            f"the table is at {math.degrees(found.theta):.3f} deg, "
            f"{math.degrees(found.omega):.3f} deg/s (commanded: {math.degrees(was.theta):.3f} "
            f"deg, {math.degrees(was.omega):.3f} deg/s): its commands go on from there"),
            "theta": math.degrees(found.theta), "omega": math.degrees(found.omega)})
        if cut is not None:
            self._path_ended(cut)

    async def _plan(self) -> None:
        """drain → begin → ask → finish: the next tick's commands; this tick's events."""
        cycle = self.cycle
        self._take_table_reading()
        self._take_from_bus()
        self._feed(self._feed_budget_s)
        ctx = cycle.begin(())
        self._track_path_start()
        cut_off = False
        if ctx is None:
            out = cycle.finish(None)
        else:
            cut_off = self.runner.cut_off
            if not cut_off:
                self._prefetch_for_ask()
                self._accept_arrivals()  # what came while the columns were computed
            answer = await self.runner.ask(ctx, self._accept_arrivals)
            self._accept_arrivals()  # what came since the last poll of the wait
            out = cycle.finish(answer.answer, missed=answer.missed, error=answer.error)
        self._accept_arrivals()  # what came while the commands were finished
        record = out.record
        if record["fallback"]:
            self.stats.fallbacks += 1
        if record["missed"]:
            self.stats.misses += 1
        if cut_off:
            self.stats.cut_off_ticks += 1
            record["planner"] = FALLBACK_NAME
        record["cut_off"] = cut_off
        self._pending = (out.commands, record)
        for event in self.runner.take_events():
            self.publish_event(event)
        for event in out.events:
            if cut_off and event.get("kind") == "fallback":
                continue  # said once by the cut_off event; every record says fallback
            self.publish_event(dict(event))
        if self._path_open and cycle.path_done:
            self._path_ended(None)

    def _track_path_start(self) -> None:
        """A new path: arm the probe for it."""
        maps = self.cycle.maps
        if maps is None or maps is self._path_maps:
            return
        self._path_maps = maps
        self._paths += 1
        self._path_open = True
        self._drop_pending_pulse()
        self._path_id = self.cycle.assembler.path_id
        robot = self.links.robot
        if robot is not None and self.up["robot"] and (actual := robot.actual_q()) is not None:
            self.cycle.q_cmd = np.array(actual.q_rad, dtype=float)  # where the arm stands
        probe = self.links.probe
        if probe is None:
            return
        assembler = self.cycle.assembler
        path_id = _probe_path_id(assembler.path_id, self._paths)
        expected = len(assembler)  # the slots known now (a live path may grow)

        async def arm() -> None:
            try:
                if self._armed:
                    await probe.disarm()
                await probe.arm(path_id, expected)
                self._armed = True
                self._probe_missing = 0
            except LinkError as exc:
                self.link_events.put("probe", "failed", f"ARM {path_id}: {exc}")

        self._control_job("probe", arm)

    def _drop_pending_pulse(self) -> None:
        """A new path replaced the one whose next location was about to be measured: its
        pulse is not fired (the probe is re-armed for the new path first, and would count it
        there), and the location is reported not measured. The table's and the arm's
        commands go out as planned (the motion stays continuous)."""
        if self._pending is None or self._pending[0].pulse_seq is None:
            return
        commands, record = self._pending
        seq = commands.pulse_seq
        self._pending = (replace(commands, pulse_seq=None), {**record, "seq": None})
        self.stats.pulses_lost += 1
        event: dict[str, Any] = {"kind": "not_measured", "seq": seq,
                                 "reason": "its path was replaced by a new one before it was "
                                           "measured"}
        if self._path_id is not None:
            event["path"] = self._path_id
        self.publish_event(event)

    def _path_ended(self, cut: dict[str, Any] | None) -> None:
        """The path is done or cut: report the cut, hold the arm, disarm the probe."""
        self._path_open = False
        self.last_path_end = "done" if cut is None else "cut"
        if cut is not None:
            for event in self.cycle.take_events():  # what led up to the cut goes out first
                self.publish_event(event)
            self.publish_event(cut)
            robot = self.links.robot
            if robot is not None and self.up["robot"]:
                reason = cut["reason"]

                async def hold() -> None:
                    with contextlib.suppress(LinkError):
                        await robot.hold(reason)

                self._control_job("robot", hold)
        probe = self.links.probe
        if probe is not None and self._armed and self.up["probe"]:
            async def disarm() -> None:
                try:
                    result = await probe.disarm()
                except LinkError as exc:
                    self.link_events.put("probe", "failed", f"DISARM: {exc}")
                    return
                self._armed = False
                self.publish_event({
                    "kind": "probe_count", "count": result.count, "sent": result.sent,
                    "reason": f"probe registered {result.count} of {result.sent} pulses sent",
                })

            self._control_job("probe", disarm)

    def _control_job(self, name: str, factory: Callable[[], Any]) -> None:
        task = self._lanes[name].chain(factory, f"scand-{name}-control")
        self._control.add(task)
        task.add_done_callback(self._control_done)

    def _control_done(self, task: asyncio.Task[None]) -> None:
        self._control.discard(task)
        if not task.cancelled() and (exc := task.exception()) is not None:
            self._log.warning("link control job failed", task=task.get_name(), error=repr(exc))

    # ------------------------------------------------------------------ stopping

    def _begin_stop(self) -> None:
        if self.heartbeat is not None:
            self.heartbeat.stopping()  # STOPPING=1 before the table brakes
        self._stopping = True
        cut = self.cycle.abort("scand is stopping")
        if cut is not None:
            self._path_ended(cut)

    async def _shutdown(self) -> None:
        """After the last tick: hold the arm, stop the table, disarm; end every task."""
        self._stopping = True
        for task in self._reopen.values():
            task.cancel()
        robot, table, probe = self.links.robot, self.links.table, self.links.probe
        if robot is not None and self.up["robot"]:
            self._control_job("robot", lambda: robot.hold("scand stopped"))
        if table is not None and self.up["table"]:
            self._control_job("table", table.stop)
        if probe is not None and self._armed and self.up["probe"]:
            self._control_job("probe", probe.disarm)
        tasks = [*self._control, *self._reopen.values(),
                 *(lane.task for lane in self._lanes.values() if lane.task is not None)]
        if tasks:
            _, pending = await asyncio.wait(tasks, timeout=self.options.settle_s + 0.5)
            for task in pending:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        self._handle_shutdown_events()

    def _handle_shutdown_events(self) -> None:
        for name, kind, reason in self.link_events.drain():
            self._log.info("link event at shutdown", link=name, kind=kind, reason=reason)
