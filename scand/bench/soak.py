"""``scand bench soak``: the daemon under load, and over a long session.

Two parts; each runs when its option is given (neither given: both, with their defaults).

**Load** (``--load-seconds S``, default 60). The real daemon
(:func:`~scand.daemon.daemon.run_daemon` with the three device simulators) at ``--rate`` Hz
(100) with ``--planner`` (``rotate_oor``), and ten publishers: ten Zenoh sessions in a child
process, each connected to the daemon's listen endpoint on loopback, putting ``--load-rate``
locations a second in total (1000) on the one toolpath key for S seconds.

What ten publishers on one key mean. The daemon runs one path at a time and a new path id
cuts the running one (SPEC section 2), so ten generators each publishing a path of their own
would only cut each other's. The load is one real generator and nine that hammer:

- publisher 0, the generator, publishes successive paths (``gen-0000``, ``gen-0001`` …,
  ``--path-steps`` locations each, built-in patterns in turn), one location a Δt, three
  ahead (as the demo's generator), with congestion control BLOCK, and starts the next path
  when the daemon reports the previous one done (``path_done``);
- publishers 1–9 put the rest of the rate (100 locations a second each by default) as samples
  the daemon must refuse without disturbing the running path: valid locations whose seq no
  path can take (10^12 and up, beyond the 10 000-slot jump limit: refused whether a path runs,
  has ended or none has started, with no path id or a foreign one, and never cutting), and
  invalid ones (a T that is not rigid, NaN, ``t`` against seq·Δt, an unknown field, malformed
  JSON, a payload without an encoding), as single locations and arrays of 10, in JSON and
  msgpack. Every seq is unique, so each refusal is matched to the event naming it.

This loads the whole intake — Zenoh's thread decoding and admitting, the loop taking each
sample as it arrives, the path assembler, the events — at ten times what the path needs,
while the path must run as if it were alone.

Accounting. The bus's ``drain`` is wrapped (an instance attribute, the class untouched) so
that every sample the loop takes is seen; :class:`Accountant` keeps each location and
rejection item it took until an outcome names it: a state record with its seq (measured), a
``not_measured`` event over its seq, a ``rejected`` event with its seq (or, for an item
whose seq could not be read, its sample number, which the bus writes into the reason), or a
``path_cut`` after its step. A sample of a path that a failing link has cut already needs
its own event too (a ``not_measured``: the path was cut). Records and events without a path
id are attributed to the path that had started by their tick. At the end nothing may be
pending, and the items taken must equal the bus's ``accepted`` and ``rejections`` counters.
The accountant keeps only what is pending (a few ticks' worth), so the measurement does not
grow with the run.

Memory. The resident set (``/proc/self/statm``) when the first path starts, after a warm-up
(``--warmup-s``), at the end of the load and its maximum (sampled every 0.25 s); Python's
allocated blocks (``sys.getallocatedblocks``) and how many of them are values of the
bounded rings filling (the loop's statistics, the runner's compute times, the simulators'
logs: 10 000 each, full after 100 s at 100 Hz); the bus depth (``Bus.stats()``: its maximum
must stay within ``daemon.queue_size``).

**Soak** (``--hours H``, default 1). A replayed session on the virtual clock: the loop
(:class:`~scand.daemon.loop.Loop`, :class:`~scand.daemon.cycle.Cycle`,
:class:`~scand.daemon.deadline.PlannerRunner` waiting for every answer, as
``run_daemon(planner_deadline=False)`` does) at ``--soak-rate`` Hz (10) without devices, fed
through an in-memory bus at virtual times by :class:`SessionFeeder` (:class:`SessionPlan`):
paths of 100–600 locations, one location a Δt, with idle gaps of 20–120 s after each is done
(a workpiece change); a long path of ``--long-steps`` (an hour's worth by default) as the
10th and every ``--long-every`` after it; faults in some paths (a gap of a few seqs, a
rejected location, a stall longer than ``daemon.stall_timeout_s``, a path abandoned and cut
by the next). Every location is accounted as above. Each virtual minute the resident set and
Python's allocated blocks are sampled. After the warm-up (the first ``--soak-warmup`` of the
session) the blocks may grow only by the bounded rings' values, and the resident set by a few
MB; the end is also read once the C allocator has given its free memory back
(``malloc_trim``), which tells memory held from memory merely not returned. ``--trace`` also
runs :mod:`tracemalloc` (several times slower) and lists the source lines whose memory grew
most between the end of the warm-up and the end.

Units: s, ms, MB (2^20 bytes), Hz; locations a second.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import io
import math
import os
import queue
import random
import re
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import msgspec
import numpy as np

from scand.bench.timing import machine_line, pin_to_one_core, write_json
from scand.daemon.zenoh_config import free_loopback_port

NAME = "soak"
HELP = ("load and soak: ten Zenoh publishers at 1000 locations/s against the daemon at 100 Hz "
        "(--load-seconds), a long replayed session on the virtual clock (--hours): every "
        "accepted location accounted, misses, bus depth, memory")

DEFAULT_LOAD_SECONDS = 60.0
DEFAULT_LOAD_RATE = 1000.0  # locations/s, all publishers together
DEFAULT_PUBLISHERS = 10
DEFAULT_RATE_HZ = 100.0
DEFAULT_PATH_STEPS = 300
DEFAULT_PLANNER = "rotate_oor"
DEFAULT_HOURS = 1.0
DEFAULT_SOAK_RATE_HZ = 10.0
DEFAULT_LOAD_PATTERNS: Final = ("hold:40", "zigzag_tilted")
"""The generator's paths in turn: a built-in pattern, or ``hold:YAW`` (eq. 12 turned YAW deg
about the table axis, held: reachable at θ = 0 when YAW is 40)."""

HAMMER_SEQ0: Final = 10**12
"""The hammering publishers' seqs start here: far beyond any path's reach (the assembler's
jump limit is 10 000 slots), so each is refused, and unique, so each refusal is matched."""

_HAMMER_SPAN: Final = 10**9  # seqs per hammering publisher
_BATCH: Final = 10  # elements of a hammering batch
_LEAD: Final = 3  # locations the generator publishes ahead of its schedule
_SAMPLE_RE = re.compile(r"^sample (\d+)")
_MB: Final = float(2**20)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--load-seconds", type=float, default=None,
                        help=f"run the load part for this long, s (default "
                             f"{DEFAULT_LOAD_SECONDS:g} when neither part is named)")
    parser.add_argument("--load-rate", type=float, default=DEFAULT_LOAD_RATE,
                        help=f"locations a second put by all publishers together (default "
                             f"{DEFAULT_LOAD_RATE:g})")
    parser.add_argument("--publishers", type=int, default=DEFAULT_PUBLISHERS,
                        help=f"Zenoh sessions putting them: one generator, the rest hammering "
                             f"(default {DEFAULT_PUBLISHERS})")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                        help=f"the daemon's tick rate in the load part, Hz (default "
                             f"{DEFAULT_RATE_HZ:g})")
    parser.add_argument("--path-steps", type=int, default=DEFAULT_PATH_STEPS,
                        help=f"locations of each generator path (default {DEFAULT_PATH_STEPS})")
    parser.add_argument("--queue-size", type=int, default=None,
                        help="daemon.queue_size in the load part (default: the config's)")
    parser.add_argument("--warmup-s", type=float, default=None,
                        help="load seconds before the memory baseline (default: 10 %% of the "
                             "load, at least 1 s)")
    parser.add_argument("--hours", type=float, default=None,
                        help=f"run the soak part: a session of this many virtual hours "
                             f"(default {DEFAULT_HOURS:g} when neither part is named)")
    parser.add_argument("--soak-rate", type=float, default=DEFAULT_SOAK_RATE_HZ,
                        help=f"the loop's tick rate in the soak part, Hz (default "
                             f"{DEFAULT_SOAK_RATE_HZ:g})")
    parser.add_argument("--plan", choices=("default", "ci"), default="default",
                        help="the soak's session: the default one (paths of 100–600 locations, "
                             "idle 20–120 s, long paths of --long-steps), or the test suite's "
                             "shorter one (soak_plan_for_ci; --long-steps and --long-every "
                             "then do not apply)")
    parser.add_argument("--long-steps", type=int, default=None,
                        help="locations of the soak's long paths (default: one hour of them)")
    parser.add_argument("--long-every", type=int, default=100,
                        help="the 10th path of the soak and every this many after it are long "
                             "ones (default 100)")
    parser.add_argument("--soak-warmup", type=float, default=0.1,
                        help="share of the session before the memory baseline (default 0.1)")
    parser.add_argument("--seed", type=int, default=1, help="the session's random seed")
    parser.add_argument("--trace", action="store_true",
                        help="trace allocations (tracemalloc: slower) and list the source "
                             "lines whose memory grew most after the warm-up")
    parser.add_argument("--planner", default=DEFAULT_PLANNER,
                        help=f"planner plugin of both parts (default {DEFAULT_PLANNER})")
    parser.add_argument("--no-pin", action="store_true",
                        help="do not pin the daemon's process to one core")
    parser.add_argument("--config", default=None,
                        help="cell configuration (TOML); Zenoh listens on a free loopback port "
                             "whatever it says")


# ---------------------------------------------------------------------------- memory


def rss_bytes() -> int:
    """This process's resident set (bytes): ``/proc/self/statm``, else the peak from
    ``getrusage`` where there is no ``/proc``."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, IndexError, ValueError):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak) * (1 if sys.platform == "darwin" else 1024)


def _mb(n: float) -> float:
    return n / _MB


def _ms(values: Iterable[float]) -> dict[str, float | int | None]:
    """p50, p99, max (ms) and the count of ``values`` (s)."""
    a = np.fromiter(values, dtype=float) * 1e3
    if not a.size:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}


# ---------------------------------------------------------------------------- accounting


class Accountant:
    """Every location and rejection item the loop took from the bus, until an outcome names
    it (see the module docstring). Feed it the samples taken (:meth:`take`), the events
    (:meth:`event`) and the state records (:meth:`record`) in the order the loop publishes
    them. Holds only the items still pending."""

    def __init__(self) -> None:
        self.pending: dict[str | None, set[int]] = {}  # path id → seqs without an outcome yet
        self.pending_seq: set[int] = set()  # the hammering publishers' seqs (all unique)
        self.pending_samples: Counter[int] = Counter()  # seq-less rejections by sample number
        self.taken: Counter[str] = Counter()  # "locations", "rejections" taken by the loop
        self.outcomes: Counter[str] = Counter()  # measured, not_measured, rejected, cut
        self.extra: Counter[str] = Counter()  # outcomes naming nothing pending (repeats)
        self.events: Counter[str] = Counter()  # every event, by kind
        self.paths_done = 0  # path_done events
        self.paths_started = 0  # path_start events
        self.unacked_pulses = 0  # records with a seq whose probe ack was false, no event
        self.last_step = -1  # the step of the last state record (the cycle's k)
        self._starts: deque[tuple[int, str | None]] = deque(maxlen=64)  # (tick, path id)
        self._current: str | None = None  # the path of the last path_start
        self._pulse_lost: set[int] = set()  # seqs of "probe pulse not fired" events

    # -- intake -------------------------------------------------------------------------

    def take(self, received: Iterable[Any]) -> None:
        """Samples the loop took (``Received``); their items are pending from now on."""
        from scand.toolpath import Location

        for r in received:
            for item in r.items:
                is_location = isinstance(item, Location)
                self.taken["locations" if is_location else "rejections"] += 1
                seq = item.seq
                if seq is None:
                    self.pending_samples[int(r.sample)] += 1
                elif seq >= HAMMER_SEQ0:
                    self.pending_seq.add(seq)
                else:
                    self.pending.setdefault(item.path, set()).add(seq)

    # -- outcomes -------------------------------------------------------------------------

    def event(self, event: dict[str, Any]) -> None:
        """One event, in publication order."""
        kind = str(event.get("kind"))
        self.events[kind] += 1
        if kind == "path_start":
            self.paths_started += 1
            self._current = event.get("path")
            self._starts.append((int(event.get("tick", 0)), self._current))
        elif kind == "path_done":
            self.paths_done += 1
        elif kind == "rejected":
            self._rejected(event)
        elif kind == "not_measured":
            self._not_measured(event)
        elif kind == "path_cut":
            self._cut(event)

    def record(self, record: dict[str, Any]) -> None:
        """One state record, in publication order."""
        self.last_step = int(record.get("step", -1))
        seq = record.get("seq")
        if seq is None:
            return
        path = self._path_at(int(record["tick"]))
        if seq in self._pulse_lost:
            self._pulse_lost.discard(seq)
            self._settle(path, seq, "not_measured")
            return
        acks = record.get("acks") or {}
        if acks.get("probe") is False:
            self.unacked_pulses += 1
        self._settle(path, seq, "measured")

    def _path_at(self, tick: int) -> str | None:
        """The path that had started by ``tick``."""
        for start, path in reversed(self._starts):
            if start <= tick:
                return path
        return self._current

    def _settle(self, path: str | None, seq: int, outcome: str) -> None:
        seqs = self.pending.get(path)
        if seqs is not None and seq in seqs:
            seqs.discard(seq)
            if not seqs:
                del self.pending[path]
            self.outcomes[outcome] += 1
        else:
            self.extra[outcome] += 1

    def _rejected(self, event: dict[str, Any]) -> None:
        seq = event.get("seq")
        reason = str(event.get("reason", ""))
        if "arrived while scand is stopping" in reason:
            self.extra["refused_while_stopping"] += 1
            return
        if seq is None:
            m = _SAMPLE_RE.match(reason)
            n = int(m.group(1)) if m else -1
            if self.pending_samples.get(n, 0) > 0:
                self.pending_samples[n] -= 1
                if not self.pending_samples[n]:
                    del self.pending_samples[n]
                self.outcomes["rejected"] += 1
            else:
                self.extra["rejected"] += 1
            return
        if seq >= HAMMER_SEQ0:
            if seq in self.pending_seq:
                self.pending_seq.discard(seq)
                self.outcomes["rejected"] += 1
            else:
                self.extra["rejected"] += 1
            return
        path = event["path"] if "path" in event else self._path_at(int(event.get("tick", 0)))
        self._settle(path, int(seq), "rejected")

    def _not_measured(self, event: dict[str, Any]) -> None:
        seq = event.get("seq")
        if seq is None:
            return
        if str(event.get("reason", "")).startswith("probe pulse not fired"):
            self._pulse_lost.add(int(seq))  # settled with its record, which follows
            return
        last = event.get("seq_last")
        path = event["path"] if "path" in event else self._path_at(int(event.get("tick", 0)))
        for s in range(int(seq), int(seq if last is None else last) + 1):
            self._settle(path, s, "not_measured")

    def _cut(self, event: dict[str, Any]) -> None:
        """The running path was cut after step ``seq``: its later items are reported by it."""
        k = event.get("seq")
        k = -1 if k is None else int(k)
        path = self._current
        seqs = self.pending.get(path)
        if not seqs:
            return
        cut = {s for s in seqs if s > k}
        seqs -= cut
        if not seqs:
            del self.pending[path]
        self.outcomes["cut"] += len(cut)

    # -- the verdict ------------------------------------------------------------------------

    @property
    def unaccounted(self) -> int:
        """Items taken that no outcome has named yet."""
        return (sum(len(s) for s in self.pending.values()) + len(self.pending_seq)
                + sum(self.pending_samples.values()))

    def describe_pending(self, limit: int = 10) -> str:
        """A few of the pending items, for a failure message."""
        out = [f"{p}:{s}" for p, seqs in self.pending.items() for s in sorted(seqs)[:limit]]
        out += [f"seq {s}" for s in sorted(self.pending_seq)[:limit]]
        out += [f"sample {n}" for n in sorted(self.pending_samples)[:limit]]
        return ", ".join(out[:limit]) or "none"

    def figures(self) -> dict[str, Any]:
        """The counts as plain data."""
        return {"taken": dict(self.taken), "outcomes": dict(self.outcomes),
                "extra": dict(self.extra), "unaccounted": self.unaccounted,
                "pending": self.describe_pending(), "paths_started": self.paths_started,
                "paths_done": self.paths_done, "unacked_pulses": self.unacked_pulses,
                "events": dict(self.events)}


def watch_drain(bus: Any, on_taken: Callable[[list[Any]], None]) -> None:
    """Wrap ``bus.drain`` (an instance attribute; the class is untouched) so that
    ``on_taken(samples)`` sees every sample the loop takes, before the loop does."""
    drain = bus.drain

    def watched() -> list[Any]:
        out = drain()
        if out:
            on_taken(out)
        return out

    bus.drain = watched


class CountingSink(io.StringIO):
    """A log stream that counts lines and keeps none (the daemon's JSON log, discarded)."""

    def __init__(self) -> None:
        super().__init__()
        self.lines = 0

    def write(self, text: str) -> int:
        """Count the lines of ``text``; keep nothing."""
        self.lines += text.count("\n")
        return len(text)

    def isatty(self) -> bool:
        return False


# ---------------------------------------------------------------------------- load: publishers


class _LoadSpec(msgspec.Struct):
    """What the publishers' child process is told (one JSON line on its stdin)."""

    connect: list[str]  # Zenoh endpoints of the daemon
    prefix: str  # key prefix
    dt: float  # s, Δt
    seconds: float  # s, how long the hammering lasts
    rate: float  # locations/s, all publishers together
    publishers: int  # sessions: one generator, the rest hammering
    path_steps: int  # locations of a generator path
    patterns: list[str]  # the generator's patterns, in turn
    seed: int = 1


def _session_config(connect: Sequence[str]) -> Any:
    """A peer that listens nowhere and connects to ``connect``, scouting off and its scouting
    delay 0 (it waits for matching instead)."""
    from scand.config import ZenohConfig
    from scand.daemon.zenoh_config import build_zenoh_config

    config = build_zenoh_config(ZenohConfig(listen=(), connect=tuple(connect)))
    config.insert_json5("scouting/delay", "0")
    return config


def pattern_poses(spec: str, dt: float, steps: int) -> Any:
    """``(steps, 4, 4)`` poses (W, mm) of a pattern spec: a built-in path's name
    (:func:`scand.patterns.builtin_paths`) or ``hold:YAW`` (deg)."""
    from scand.patterns import builtin_paths, generate

    name, _, yaw = spec.partition(":")
    if yaw:
        return generate(name, dt=dt, steps=steps, yaw=float(yaw))
    paths = builtin_paths(dt, steps)
    if name not in paths:
        raise ValueError(f"unknown pattern {spec!r}; choose from {', '.join(paths)} or hold:YAW")
    return paths[name]


def _matching(pub: Any) -> bool:
    status: Any = pub.matching_status
    return bool(getattr(status, "matching", status))


_HOLD_T: Final = [[-0.6427876096865393, 0.13302222155948895, 0.7544065067354889,
                   -188.60162668387224],
                  [0.766044443118978, 0.11161889704894966, 0.633022221559489,
                   -158.25555538987223],
                  [-6.030208312509488e-17, 0.984807753012208, -0.1736481776669303,
                   93.41204441673258],
                  [0.0, 0.0, 0.0, 1.0]]
"""A rigid pose (eq. 12's, turned 40° about the table axis) for the hammering locations."""


def _element(kind: str, seq: int, dt: float, h: int) -> dict[str, Any]:
    """One hammering location of ``kind`` (valid but out of any path's reach, or invalid)."""
    if kind == "T":
        return {"seq": seq, "T": _HOLD_T}
    if kind == "ypr":
        return {"seq": seq, "xyz": [10.0, -40.0, 50.0], "ypr": [0.0, 100.0, 90.0]}
    if kind == "foreign":  # another path's id: would cut the running path if it could start
        return {"seq": seq, "xyz": [10.0, -40.0, 50.0], "ypr": [0.0, 100.0, 90.0],
                "path": f"noise-{h}"}
    if kind == "scaled":  # not rigid
        return {"seq": seq, "T": [[2.0 * v for v in row[:3]] + [row[3]] for row in _HOLD_T[:3]]
                + [_HOLD_T[3]]}
    if kind == "nan":  # msgpack only (JSON has no NaN)
        return {"seq": seq, "xyz": [math.nan, -40.0, 50.0], "ypr": [0.0, 100.0, 90.0]}
    if kind == "t":  # t is not seq·Δt
        return {"seq": seq, "xyz": [10.0, -40.0, 50.0], "ypr": [0.0, 100.0, 90.0], "t": dt}
    if kind == "field":
        return {"seq": seq, "xyz": [10.0, -40.0, 50.0], "ypr": [0.0, 100.0, 90.0],
                "colour": "red"}
    raise ValueError(kind)


#: What each hammering publisher puts: (encoding, elements per sample, element kinds in turn);
#: encoding "bad" alternates malformed JSON and a payload without an encoding.
_HAMMERS: Final[tuple[tuple[str, int, tuple[str, ...]], ...]] = (
    ("json", 1, ("T", "ypr")),
    ("json", 1, ("foreign",)),
    ("msgpack", 1, ("ypr", "foreign")),
    ("json", _BATCH, ("T", "ypr", "foreign")),
    ("msgpack", _BATCH, ("T", "ypr")),
    ("json", 1, ("scaled", "t")),
    ("msgpack", _BATCH, ("nan", "t", "ypr", "scaled")),
    ("bad", 1, ()),
    ("json", _BATCH, ("field", "scaled", "T")),
)


class _Hammer:
    """One hammering publisher's schedule and payloads (child process)."""

    def __init__(self, h: int, pub: Any, rate: float, dt: float, rng: random.Random) -> None:
        self.h = h
        self.pub = pub
        self.encoding, self.batch, self.kinds = _HAMMERS[(h - 1) % len(_HAMMERS)]
        self.period = self.batch / rate  # s between two puts
        self.phase = rng.random() * self.period
        self.dt = dt
        self.seq = HAMMER_SEQ0 + h * _HAMMER_SPAN
        self.puts = 0
        self.elements = 0
        self.late_skipped = 0  # puts given up because the schedule fell behind

    def payload(self) -> tuple[bytes, str | None]:
        """The next put's bytes and Zenoh encoding (None: none, i.e. ``zenoh/bytes``)."""
        if self.encoding == "bad":
            self.seq += 1
            if self.puts % 2:
                return b'{"seq": 12, "xyz": [1.0, 2.0', "application/json"
            return msgspec.json.encode({"seq": self.seq, "T": _HOLD_T}), None
        items = []
        for _ in range(self.batch):
            kind = self.kinds[(self.seq - HAMMER_SEQ0) % len(self.kinds)]
            items.append(_element(kind, self.seq, self.dt, self.h))
            self.seq += 1
        body: Any = items[0] if self.batch == 1 else items
        if self.encoding == "msgpack":
            return msgspec.msgpack.encode(body), "application/msgpack"
        return msgspec.json.encode(body), "application/json"

    def run(self, t0: float, t_end: float, stop: threading.Event) -> None:
        """Put on an absolute schedule from ``t0`` until ``t_end`` (``perf_counter`` s)."""
        i = 0
        while not stop.is_set():
            due = t0 + self.phase + i * self.period
            if due >= t_end:
                return
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:  # half a second behind: skip ahead, never burst
                skip = int(-delay / self.period)
                self.late_skipped += skip
                i += skip
                continue
            payload, encoding = self.payload()
            self.pub.put(payload, encoding=encoding)
            self.puts += 1
            self.elements += self.batch
            i += 1


def publishers_child() -> None:
    """The publishers' child process (see the module docstring): read its spec (one JSON line
    on stdin), open the sessions, say ``ready`` once every publisher matches, then obey
    ``go PATH_ID PATTERN`` (publish that path) and ``stop``; print its counts as one JSON
    line and exit."""
    from scand.ops.logging import configure_logging
    from scand.patterns import to_locations
    from scand.toolpath import encode_location

    configure_logging("console", level="error")  # stdout carries the answers
    if hasattr(os, "sched_setaffinity"):  # off the daemon's pinned core, as if elsewhere
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    spec = msgspec.json.decode(sys.stdin.buffer.readline(), type=_LoadSpec)
    import zenoh

    paths = {name: pattern_poses(name, spec.dt, spec.path_steps) for name in spec.patterns}
    with contextlib.ExitStack() as stack:
        from concurrent.futures import ThreadPoolExecutor

        config = _session_config(spec.connect)
        with ThreadPoolExecutor(spec.publishers) as pool:
            sessions = list(pool.map(lambda _: zenoh.open(config), range(spec.publishers)))
        for s in sessions:
            stack.callback(s.close)
        key = f"{spec.prefix}/toolpath"
        gen_pub = sessions[0].declare_publisher(
            key, encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK)
        pubs = [s.declare_publisher(key) for s in sessions[1:]]
        deadline = time.monotonic() + 30.0
        while not all(_matching(p) for p in [gen_pub, *pubs]):
            if time.monotonic() > deadline:
                print("no match", flush=True)
                return
            time.sleep(0.01)
        rng = random.Random(spec.seed)
        rate_each = max(1e-6, spec.rate - 1.0 / spec.dt) / max(1, len(pubs))
        hammers = [_Hammer(h + 1, p, rate_each, spec.dt, rng) for h, p in enumerate(pubs)]
        stop = threading.Event()
        gen_counts = {"puts": 0, "paths": 0}
        jobs: queue.SimpleQueue[tuple[str, str] | None] = queue.SimpleQueue()

        def generate() -> None:
            while (job := jobs.get()) is not None:
                path_id, pattern = job
                locations = to_locations(paths[pattern], path_id=path_id, dt=spec.dt)
                t0 = time.perf_counter()
                for i, loc in enumerate(locations):
                    delay = t0 + (i - _LEAD) * spec.dt - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    if stop.is_set():
                        return
                    gen_pub.put(encode_location(loc))
                    gen_counts["puts"] += 1
                gen_counts["paths"] += 1

        print("ready", flush=True)
        threads = [threading.Thread(target=generate, name="generator", daemon=True)]
        threads[0].start()
        t_start = t_end = math.nan
        for line in sys.stdin:
            words = line.split()
            if not words or words[0] == "stop":
                break
            if words[0] == "go":
                if math.isnan(t_start):  # the hammering starts with the first path
                    t_start = time.perf_counter()
                    t_end = t_start + spec.seconds
                    for hm in hammers:
                        th = threading.Thread(target=hm.run, args=(t_start, t_end, stop),
                                              name=f"hammer-{hm.h}", daemon=True)
                        th.start()
                        threads.append(th)
                jobs.put((words[1], words[2]))
        jobs.put(None)
        for th in threads[1:]:
            th.join()
        t_done = time.perf_counter()
        stop.set()
        threads[0].join(5.0)
        hammer_elements = sum(hm.elements for hm in hammers)
        window = min(t_done, t_end) - t_start if not math.isnan(t_start) else 0.0
        out = {
            "samples": gen_counts["puts"] + sum(hm.puts for hm in hammers),
            "generator_locations": gen_counts["puts"], "generator_paths": gen_counts["paths"],
            "hammer_samples": sum(hm.puts for hm in hammers),
            "hammer_elements": hammer_elements,
            "hammer_skipped": sum(hm.late_skipped for hm in hammers),
            "window_s": window,
            "per_publisher": [gen_counts["puts"]] + [hm.elements for hm in hammers],
        }
        gen_pub.undeclare()
        for p in pubs:
            p.undeclare()
    sys.stdout.write(msgspec.json.encode(out).decode() + "\n")
    sys.stdout.flush()


class _Publishers:
    """The parent's handle on the publishers' child process."""

    def __init__(self) -> None:
        self._proc: asyncio.subprocess.Process | None = None

    async def start(self, spec: _LoadSpec, timeout_s: float = 60.0) -> None:
        """Start the child and wait until every publisher matches the daemon's subscriber."""
        from scand.bench.child import start_child

        self._proc = await start_child("scand.bench.soak", "publishers_child")
        assert self._proc.stdin is not None
        assert self._proc.stdout is not None
        self._proc.stdin.write(msgspec.json.encode(spec) + b"\n")
        await self._proc.stdin.drain()
        try:
            line = await asyncio.wait_for(self._proc.stdout.readline(), timeout_s)
        except TimeoutError:
            line = b""
        if line.strip() != b"ready":
            await self.close()
            raise RuntimeError(f"the publishers did not start (said {line.strip()!r})")

    def go(self, path_id: str, pattern: str) -> None:
        """Tell the generator to publish the next path (callable from any loop callback)."""
        assert self._proc is not None
        assert self._proc.stdin is not None
        self._proc.stdin.write(f"go {path_id} {pattern}\n".encode())

    async def stop(self, timeout_s: float) -> dict[str, Any]:
        """End the load (the hammering ends on its own schedule); the child's counts."""
        assert self._proc is not None
        assert self._proc.stdin is not None
        assert self._proc.stdout is not None
        self._proc.stdin.write(b"stop\n")
        await self._proc.stdin.drain()
        line = await asyncio.wait_for(self._proc.stdout.readline(), timeout_s)
        counts: dict[str, Any] = msgspec.json.decode(line)
        await self.close()
        return counts

    async def close(self) -> None:
        """End the child (killed when it does not end by itself). Idempotent."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.stdin is not None:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                proc.stdin.close()
        try:
            await asyncio.wait_for(proc.wait(), 10.0)
        except TimeoutError:
            proc.kill()
            await proc.wait()


# ---------------------------------------------------------------------------- load: the run


def load_config(config: Any, *, rate_hz: float = DEFAULT_RATE_HZ,
                planner: str = DEFAULT_PLANNER, queue_size: int | None = None) -> Any:
    """``config`` at ``rate_hz`` with ``planner`` (and ``daemon.queue_size`` when given),
    Zenoh listening on a free loopback port."""
    from scand.daemon.demo import demo_config

    config = demo_config(config, rate_hz=rate_hz, planner=planner)
    zcfg = msgspec.structs.replace(config.zenoh, listen=(f"tcp/127.0.0.1:{free_loopback_port()}",),
                                   connect=())
    daemon = config.daemon
    if queue_size is not None:
        daemon = msgspec.structs.replace(daemon, queue_size=queue_size)
    return msgspec.structs.replace(config, zenoh=zcfg, daemon=daemon)


async def measure_load(config: Any, *, seconds: float, rate: float = DEFAULT_LOAD_RATE,
                       publishers: int = DEFAULT_PUBLISHERS,
                       path_steps: int = DEFAULT_PATH_STEPS,
                       patterns: Sequence[str] = DEFAULT_LOAD_PATTERNS,
                       warmup_s: float | None = None, seed: int = 1,
                       trace: bool = False) -> dict[str, Any]:
    """Run the load part (module docstring) on ``config`` (its Δt, planner, Zenoh listen
    endpoint, queue size) for ``seconds`` of hammering at ``rate`` locations a second;
    return its figures (s, MB, counts). The memory baseline is taken ``warmup_s`` s into the
    load (default 10 % of it, at least 1 s). ``trace``: also :mod:`tracemalloc` from the
    warm-up on, listing the lines whose memory grew most (slower). Raises ``RuntimeError``
    when the daemon or the publishers fail to start or a path does not end in time."""
    import tracemalloc

    from scand.cell import Cell
    from scand.daemon.daemon import run_daemon
    from scand.daemon.demo import client_zenoh_config, start_pose
    from scand.planning import registry

    if seconds <= 0 or rate <= 0 or publishers < 2 or path_steps < 2:
        raise ValueError("seconds and rate must be > 0, publishers ≥ 2, path_steps ≥ 2")
    cell = Cell.from_config(config.cell)
    warm_s = max(1.0, 0.1 * seconds) if warmup_s is None else warmup_s
    first = pattern_poses(patterns[0], cell.dt, path_steps)
    name = config.daemon.planner
    planner = registry.create(name, cell, config.planner_options(name))
    acct = Accountant()
    stop, ready, done = asyncio.Event(), asyncio.Event(), asyncio.Event()
    box: dict[str, Any] = {}
    marks: dict[str, Any] = {}

    def snapshot(traced: bool = False) -> dict[str, Any]:
        running = box["running"]
        if traced and trace:
            tracemalloc.start(1)
            marks["trace"] = tracemalloc.take_snapshot()
        st, runner = running.loop.stats, running.runner
        rings = (st.ring_values() + len(runner.compute_s)
                 + sum(len(getattr(sim, attr, ())) for sim, attr in (
                     (running.table_sim, "setpoints"), (running.robot_sim, "targets"))))
        return {"ticks": st.ticks, "late": st.late, "skipped": st.skipped, "rings": rings,
                "misses": st.misses, "fallbacks": st.fallbacks, "busy_misses":
                runner.busy_misses, "asked": runner.asked, "pulses_lost": st.pulses_lost,
                "rss": rss_bytes(), "blocks": sys.getallocatedblocks(),
                "wall": time.perf_counter(), "cpu": time.process_time(),
                "bus": running.bus.stats()._asdict(), "measured": acct.outcomes["measured"]}

    def on_ready(running: Any) -> None:
        box["running"] = running
        watch_drain(running.bus, acct.take)
        ready.set()

    def on_publish(kind: str, payload: dict[str, Any]) -> None:
        if kind == "state":
            acct.record(payload)
            return
        acct.event(payload)
        what = payload.get("kind")
        if what == "path_start" and "first_path" not in marks:
            marks["first_path"] = snapshot()
        elif what in ("path_done", "path_cut"):  # cut: a link failed (the log says why)
            marks["cuts"] = marks.get("cuts", 0) + (what == "path_cut")
            done.set()

    daemon = asyncio.create_task(run_daemon(
        config, sim=True, stop_event=stop, planner=planner,
        robot_q0_rad=start_pose(cell, first), on_publish=on_publish, on_ready=on_ready),
        name="scand-soak-daemon")
    pubs = _Publishers()
    rss_max = [0]
    depth_max = [0]

    series: list[float] = []  # MB, the resident set each second (a few hundred at most)

    async def sample() -> None:
        i = 0
        while True:
            rss = rss_bytes()
            rss_max[0] = max(rss_max[0], rss)
            if i % 4 == 0 and "first_path" in marks:
                series.append(round(_mb(rss), 2))
            i += 1
            if "running" in box:
                depth_max[0] = max(depth_max[0], box["running"].bus.stats().depth)
            await asyncio.sleep(0.25)

    sampler = asyncio.create_task(sample(), name="scand-soak-sampler")
    path_s = path_steps * cell.dt
    counts: dict[str, Any] = {}
    paths = 0
    try:
        waiter = asyncio.create_task(ready.wait())
        await asyncio.wait([waiter, daemon], return_when=asyncio.FIRST_COMPLETED)
        if not ready.is_set():
            waiter.cancel()
            await daemon  # raises what stopped it
            raise RuntimeError("the daemon ended before it was ready")
        endpoints = list(client_zenoh_config(config.zenoh).connect)
        await pubs.start(_LoadSpec(endpoints, config.key_prefix, cell.dt, seconds, rate,
                                   publishers, path_steps, list(patterns), seed))
        t_load = time.perf_counter()
        while True:
            done.clear()
            pubs.go(f"gen-{paths:04d}", patterns[paths % len(patterns)])
            paths += 1
            try:
                async with asyncio.timeout(20.0 * path_s + 30.0):
                    while not done.is_set():
                        await asyncio.sleep(0.05)
                        if "warm" not in marks and time.perf_counter() - t_load >= warm_s:
                            marks["warm"] = snapshot(traced=True)
                        if daemon.done():
                            raise RuntimeError("the daemon stopped during the load")
            except TimeoutError:
                raise RuntimeError(f"path gen-{paths - 1:04d} was not done in time "
                                   f"({acct.figures()})") from None
            if time.perf_counter() - t_load >= seconds:
                break
        if "warm" not in marks:
            marks["warm"] = snapshot(traced=True)
        counts = await pubs.stop(timeout_s=seconds + 30.0)
        bus = box["running"].bus
        try:  # every sample put has reached the bus
            async with asyncio.timeout(10.0):
                while bus.stats().samples < counts["samples"]:
                    await asyncio.sleep(0.02)
        except TimeoutError:
            pass
        try:  # ... and every item taken has its outcome (within a few ticks)
            async with asyncio.timeout(10.0):
                while acct.unaccounted or bus.stats().depth:
                    await asyncio.sleep(0.02)
        except TimeoutError:
            pass
        marks["end"] = snapshot()
        if "trace" in marks:
            marks["trace_top"] = _trace_top(marks.pop("trace"))
        stop.set()
        summary = await daemon
    finally:
        if tracemalloc.is_tracing():
            tracemalloc.stop()
        stop.set()
        sampler.cancel()
        await asyncio.gather(sampler, return_exceptions=True)
        await pubs.close()
        if not daemon.done():
            daemon.cancel()
        await asyncio.gather(daemon, return_exceptions=True)
    start, warm, end = marks["first_path"], marks["warm"], marks["end"]
    wall = end["wall"] - warm["wall"]
    window = float(counts.get("window_s") or 0.0)
    put = counts.get("generator_locations", 0) + counts.get("hammer_elements", 0)
    return {
        "rate_hz": 1.0 / cell.dt, "planner": name, "publishers": publishers,
        "queue_size": config.daemon.queue_size, "seconds": seconds,
        "target_rate": rate, "path_steps": path_steps, "patterns": list(patterns),
        "paths_published": paths, "paths_cut": marks.get("cuts", 0),
        "publishers_counts": counts,
        "locations_put": put,
        "rate_held": (counts.get("hammer_elements", 0)
                      + counts.get("generator_locations", 0)) / window if window else 0.0,
        "window_s": window,
        "ticks": end["ticks"] - start["ticks"],
        **{k: end[k] - start[k] for k in ("late", "skipped", "misses", "fallbacks",
                                         "busy_misses", "asked", "pulses_lost")},
        "bus": end["bus"], "max_depth_sampled": depth_max[0],
        "accounting": acct.figures(),
        "rss_mb": {"first_path": _mb(start["rss"]), "warm": _mb(warm["rss"]),
                   "end": _mb(end["rss"]), "max": _mb(rss_max[0]),
                   "growth_after_warmup": _mb(end["rss"] - warm["rss"]),
                   "each_second": series},
        "blocks": {"warm": warm["blocks"], "end": end["blocks"],
                   "growth_after_warmup": end["blocks"] - warm["blocks"],
                   "ring_values_growth": end["rings"] - warm["rings"]},
        "trace_top": marks.get("trace_top", []),
        "warmup_s": warm_s,
        "cpu_percent": 100.0 * (end["cpu"] - warm["cpu"]) / wall if wall > 0 else math.nan,
        "summary": {"steps": summary.steps, "measured": summary.measured,
                    "not_measured": summary.not_measured, "cut_offs": summary.cut_offs,
                    "late_answers": summary.late_answers},
    }


# ---------------------------------------------------------------------------- soak


@dataclass(frozen=True)
class SessionPlan:
    """The shape of a replayed session (counts, locations, s).

    Paths have ``short`` (min, max) locations; path ``long_offset`` and every
    ``long_every``-th after it has ``long_steps``. Between two paths, an idle gap drawn from
    ``idle_s`` (s, from the daemon's ``path_done``: a workpiece change). Faults, each with
    its probability a path (never in the first): a gap of 1–3 seqs, one rejected location
    (its slot kept not measured), a stall of ``stall_s`` mid-path (from when the daemon has
    caught up with the generator, so that it waits), a path abandoned before its end (cut by
    the next, which starts at once; never a long one). No long path starts after
    ``long_until`` of the session, so that it ends as it runs most of the time."""

    hours: float = DEFAULT_HOURS  # virtual hours
    short: tuple[int, int] = (100, 600)  # locations
    long_steps: int = 36_000  # locations (an hour at 10 Hz)
    long_every: int = 100  # paths
    long_offset: int = 9  # the first long path's index
    idle_s: tuple[float, float] = (20.0, 120.0)
    p_gap: float = 0.2
    p_reject: float = 0.15
    p_stall: float = 0.1
    p_cut: float = 0.08
    stall_s: float = 3.0  # s, longer than the daemon's stall timeout
    long_until: float = 0.8  # share of the session after which no long path starts
    patterns: tuple[str, ...] = ("cylindrical", "spherical", "zigzag", "zigzag_tilted",
                                 "hold")
    seed: int = 1

    def is_long(self, k: int) -> bool:
        """Whether path ``k`` (0, 1, …) is a long one."""
        return (self.long_every > 0 and k >= self.long_offset
                and (k - self.long_offset) % self.long_every == 0)


def soak_plan_for_ci(hours: float = 1.0, seed: int = 1) -> SessionPlan:
    """A shortened session for the test suite: paths of 40–150 locations with idle gaps of
    90–180 s, long paths of 1000 locations as the 3rd and every 10th after it (about 4000
    steps in a virtual hour at 10 Hz)."""
    return SessionPlan(hours=hours, short=(40, 150), long_steps=1000, long_every=10,
                       long_offset=2, idle_s=(90.0, 180.0), seed=seed)


@dataclass
class _PathRun:
    """One path of the session, from its first location until the daemon is done with it."""

    path_id: str
    n: int  # locations
    pattern: str
    offset: int  # index into the pattern's ping-pong
    t0: float  # s, virtual: location i is due at t0 + (i − lead)·Δt (+ the stall)
    gaps: frozenset[int] = frozenset()
    reject: int | None = None
    stall_at: int | None = None
    cut_at: int | None = None  # the last seq fed before the path is abandoned
    long: bool = False
    i: int = 0  # next seq to feed
    stalled: bool = False  # the pause at stall_at has begun
    resume_at: float | None = None  # s, virtual: when the paused generator goes on
    rss_before: float = 0.0  # bytes, when it started
    rss_peak: float = 0.0  # bytes, the largest memory sample while it ran


@dataclass
class _Window:
    """The real cost of a virtual 10 minutes of the session."""

    t_virtual: float  # s, virtual, when it began
    steps0: int  # steps run before it
    real_s: float = 0.0  # s, real time its ticks took
    ticks: int = 0
    steps: int = 0  # steps run in it


class SessionFeeder:
    """Feeds a :class:`SessionPlan`'s paths into an in-memory bus at virtual times, one
    location a Δt, three ahead, whatever the daemon's progress (a path that runs slower, with
    delays, is known further ahead), and samples memory each virtual minute (preallocated
    arrays: the sampling does not grow). Location objects are made as they are fed, from a
    small library of patterns run forth and back, so the feeder holds no path of its own."""

    def __init__(self, plan: SessionPlan, cell: Any, acct: Accountant, *,
                 t0: float = 0.0, t_warm: float = math.inf,
                 on_warm: Callable[[], None] | None = None) -> None:
        """``t0`` (s, virtual): the session's start; ``on_warm()`` is called once, at the
        first memory sample from ``t_warm`` (s, virtual) on."""
        from scand.patterns import builtin_paths

        self.plan = plan
        self.dt = float(cell.dt)
        self.acct = acct
        self.rng = random.Random(plan.seed)
        lib = builtin_paths(self.dt, 200)
        self.library = {name: lib[name] for name in plan.patterns}
        self.t0 = t0
        self.t_end = t0 + plan.hours * 3600.0
        self.feeding: _PathRun | None = None  # the path whose locations are being fed
        self.active: _PathRun | None = None  # the path the daemon is running
        self.next_start = t0 + 1.0  # s, virtual
        self.paths = 0
        self.long_paths = 0
        self.cuts = 0
        self.stalls = 0
        self.stuck = 0  # paths never done (the next cut them)
        self.fed = 0  # locations and rejections fed
        self.samples = 0  # in-memory samples numbered so far
        self.finished = False
        self.long_runs: list[tuple[int, float, float]] = []  # (locations, rss before, peak)
        self._done_before = 0  # acct.paths_done when the active path was fed in full
        self._fed_at: float | None = None  # s, virtual: when the active path was fed in full
        minutes = int(plan.hours * 60) + 600
        self.mem_t = np.full(minutes, np.nan)  # s, virtual
        self.mem_rss = np.zeros(minutes)  # bytes
        self.mem_blocks = np.zeros(minutes)  # pymalloc blocks
        self.mem_in_long = np.zeros(minutes, dtype=bool)  # sampled while a long path ran
        self._mem_i = 0
        self._next_mem = t0
        self.t_warm = t_warm
        self.warm_at: float | None = None  # s, virtual: the first sample after the warm-up
        self._on_warm = on_warm

    # -- the session ----------------------------------------------------------------------

    def _new_path(self, t: float) -> _PathRun:
        plan, rng = self.plan, self.rng
        k = self.paths
        self.paths += 1
        long = plan.is_long(k) and t < self.t0 + plan.long_until * (self.t_end - self.t0)
        n = plan.long_steps if long else rng.randint(*plan.short)
        turn = (self.long_paths + 2) if long else k  # long paths take the patterns in turn too
        pattern = plan.patterns[turn % len(plan.patterns)]
        run = _PathRun(f"s-{k:05d}", n, pattern, rng.randrange(400), t, long=long)
        if k and n > 20:
            if rng.random() < plan.p_gap:
                at = rng.randrange(5, n - 5)
                run.gaps = frozenset(range(at, at + rng.randint(1, 3)))
            if rng.random() < plan.p_reject:
                run.reject = rng.randrange(5, n - 5)
            if rng.random() < plan.p_stall:
                run.stall_at = rng.randrange(5, n - 5)
            if not long and rng.random() < plan.p_cut:
                run.cut_at = rng.randrange(5, n - 5)
        self.long_paths += long
        run.rss_before = run.rss_peak = float(rss_bytes())
        self._end_active()
        self.active = run
        return run

    def _end_active(self) -> None:
        """The active path is over (done, or about to be cut by the next one)."""
        run, self.active = self.active, None
        if run is not None and run.long:
            self.long_runs.append((run.n, run.rss_before, run.rss_peak))

    def _pose(self, run: _PathRun, i: int) -> Any:
        lib = self.library[run.pattern]
        span = 2 * len(lib) - 2
        j = (run.offset + i) % span
        return lib[j if j < len(lib) else span - j]

    def feed(self, t: float, bus: Any) -> None:
        """Put every sample due by virtual time ``t`` (s) into ``bus`` (``arrive(received)``)."""
        from scand.daemon.bus import Received
        from scand.toolpath import Location, Rejection

        self._sample_memory(t)
        if self.finished:
            return
        run = self.feeding
        if run is None:
            if self._fed_at is not None:  # the active path was fed in full: wait for its end
                active = self.active
                patience = 10.0 * (active.n if active else 0) * self.dt + 600.0
                if self.acct.paths_done > self._done_before:
                    lo, hi = self.plan.idle_s
                    self.next_start = t + self.rng.uniform(lo, hi)
                    self._end_active()
                elif t - self._fed_at < patience:
                    return
                else:  # never done (cannot happen with these patterns): the next cuts it
                    self.stuck += 1
                    self.next_start = t
                self._fed_at = None
            if t >= self.t_end:
                self._end_active()
                self.finished = True
                return
            if t < self.next_start:
                return
            run = self.feeding = self._new_path(t)
        dt = self.dt
        while run.i < run.n:
            i = run.i
            if run.stall_at == i:  # the generator pauses here once the daemon caught up
                if not run.stalled:
                    run.stalled = True
                    self.stalls += 1
                if run.resume_at is None and self.acct.last_step >= i - 1:
                    run.resume_at = t + self.plan.stall_s
                if run.resume_at is None or t < run.resume_at:
                    break
                run.t0 = run.resume_at - i * dt  # then on again, three ahead
                run.stall_at = None
            if t < run.t0 + (i - _LEAD) * dt:
                break
            run.i += 1
            if i in run.gaps:
                continue
            self.samples += 1
            self.fed += 1
            if i == run.reject:
                item: Any = Rejection(0, i, f"sample {self.samples}: replayed bad location",
                                      run.path_id)
            else:
                item = Location(seq=i, T=self._pose(run, i).tolist(), path=run.path_id,
                                end=i == run.n - 1, t=i * dt)
            bus.arrive(Received([item], t, "replay/toolpath", "json", self.samples))
            if run.cut_at == i:  # abandoned: the next path starts at once and cuts it
                self.cuts += 1
                self.feeding = None
                self.next_start = t
                return
        if run.i >= run.n:
            self.feeding = None
            self._fed_at = t
            self._done_before = self.acct.paths_done

    def _sample_memory(self, t: float) -> None:
        if t < self._next_mem or self._mem_i >= len(self.mem_t):
            return
        self._next_mem = t + 60.0
        i = self._mem_i
        self._mem_i += 1
        rss = rss_bytes()
        self.mem_t[i] = t
        self.mem_rss[i] = rss
        self.mem_blocks[i] = sys.getallocatedblocks()
        active = self.active
        self.mem_in_long[i] = active is not None and active.long
        if active is not None:
            active.rss_peak = max(active.rss_peak, rss)
        if self.warm_at is None and t >= self.t_warm:
            self.warm_at = t
            if self._on_warm is not None:
                self._on_warm()

    def memory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(t s, rss bytes, blocks, in a long path)`` of the samples taken."""
        n = self._mem_i
        return self.mem_t[:n], self.mem_rss[:n], self.mem_blocks[:n], self.mem_in_long[:n]


class _SessionBus:
    """The loop's bus in memory: :meth:`arrive` queues a sample (the clock then lets the loop
    take it, as the real bus's wake-up does); records and events are counted, not kept."""

    def __init__(self) -> None:
        self.inbox: list[Any] = []
        self.listener: Callable[[], None] | None = None
        self.states = 0
        self.events = 0
        self.max_depth = 0

    def set_listener(self, listener: Callable[[], None] | None) -> None:
        self.listener = listener

    def arrive(self, received: Any) -> None:
        self.inbox.append(received)
        self.max_depth = max(self.max_depth, len(self.inbox))

    def drain(self) -> list[Any]:
        out, self.inbox = self.inbox, []
        return out

    def publish_state(self, record: Any) -> None:
        self.states += 1

    def publish_event(self, event: Any) -> None:
        self.events += 1


def _session_clock(feeder: SessionFeeder, bus: _SessionBus, stop: asyncio.Event,
                   windows: list[_Window], counter: Callable[[], int]) -> Any:
    """A :class:`~scand.daemon.loop.VirtualClock` that, at each deadline, feeds the samples
    due by then (taken at once through the loop's poll, as arrivals between ticks are), keeps
    the real cost per virtual 10 minutes, and sets ``stop`` once the session is over."""
    from scand.daemon.loop import VirtualClock

    class SessionClock(VirtualClock):
        def __init__(self) -> None:
            super().__init__(feeder.t0)
            self._real = time.perf_counter()

        async def wait_until(self, t: float, poll: Callable[[], None] | None = None) -> None:
            w = windows[-1]
            w.real_s += time.perf_counter() - self._real
            w.ticks += 1
            steps = counter()
            w.steps = steps - w.steps0
            await super().wait_until(t, poll)
            if self.t >= w.t_virtual + 600.0:
                windows.append(_Window(self.t, steps))
            feeder.feed(self.t, bus)
            if bus.inbox and poll is not None:
                poll()
            if feeder.finished:
                stop.set()
            self._real = time.perf_counter()

    return SessionClock()


def _malloc_trim() -> bool:
    """Give the C allocator's free memory back to the system (glibc ``malloc_trim``); False
    where there is no such call."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is None or not hasattr(libc, "malloc_trim"):
            return False
        libc.malloc_trim(0)
    except OSError:
        return False
    return True


def measure_soak(config: Any, plan: SessionPlan, *, rate_hz: float = DEFAULT_SOAK_RATE_HZ,
                 planner: str = DEFAULT_PLANNER, warmup: float = 0.1,
                 trace: bool = False) -> dict[str, Any]:
    """Replay ``plan`` through the loop on the virtual clock (module docstring) at
    ``rate_hz`` with ``planner``; return the figures (s, MB, counts). ``warmup``: share of
    the session before the memory baseline. ``trace``: also :mod:`tracemalloc` (slower)."""
    import tracemalloc

    from scand.cell import Cell
    from scand.daemon.cycle import Cycle
    from scand.daemon.deadline import PlannerRunner
    from scand.daemon.demo import demo_config
    from scand.daemon.loop import Links, Loop
    from scand.planning import registry
    from scand.planning.interface import TableState

    config = demo_config(config, rate_hz=rate_hz, planner=planner)
    cell = Cell.from_config(config.cell)
    planner_obj = registry.create(planner, cell, config.planner_options(planner))
    stall_ticks = max(1, math.ceil(config.daemon.stall_timeout_s / cell.dt - 1e-9))
    if plan.stall_s <= config.daemon.stall_timeout_s:
        raise ValueError("the plan's stall_s must exceed daemon.stall_timeout_s")
    acct = Accountant()
    box: dict[str, Any] = {}

    def rings() -> int:
        """Values in the bounded rings (LoopStats, the runner's compute times): one block
        each."""
        st, runner = box["loop"].stats, box["runner"]
        return st.ring_values() + len(runner.compute_s)

    def on_warm() -> None:
        box["warm_rings"] = rings()
        box["warm_types"] = _type_counts()
        if trace:
            box["snapshot"] = tracemalloc.take_snapshot()

    feeder = SessionFeeder(plan, cell, acct, t_warm=warmup * plan.hours * 3600.0,
                           on_warm=on_warm)
    bus = _SessionBus()
    watch_drain(bus, acct.take)
    stop = asyncio.Event()
    windows = [_Window(0.0, 0)]
    budget_s = config.daemon.deadline_fraction * cell.dt

    async def run() -> tuple[Any, Any, Any]:
        runner = PlannerRunner(planner_obj, None, name=planner)  # every answer waited for
        cycle = Cycle(cell, planner, stall_ticks=stall_ticks, initial=TableState(0.0, 0.0))
        cycle.bind_planner(runner)  # type: ignore[arg-type]

        def on_publish(kind: str, payload: dict[str, Any]) -> None:
            if kind == "state":
                acct.record(payload)
            else:
                acct.event(payload)

        clock = _session_clock(feeder, bus, stop, windows,
                               lambda: cycle.measured + cycle.not_measured)
        loop = Loop(cycle, runner, bus, Links(), clock=clock, on_publish=on_publish)
        box["loop"], box["runner"] = loop, runner
        try:
            stats = await loop.run(stop)
        finally:
            runner.close()
        return stats, runner, cycle

    switch = sys.getswitchinterval()
    sys.setswitchinterval(5e-4)  # as run_daemon sets it
    if trace:
        tracemalloc.start(1)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        stats, runner, cycle = asyncio.run(run())
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        end_rings = rings()
        end_types = _type_counts()
        top = _trace_top(box["snapshot"]) if trace and "snapshot" in box else []
    finally:
        if trace:
            tracemalloc.stop()
        sys.setswitchinterval(switch)
    t, rss, blocks, in_long = feeder.memory()
    end_blocks = sys.getallocatedblocks()
    rss_end = rss_bytes()
    trimmed = rss_bytes() if _malloc_trim() else None
    after = t >= (math.inf if feeder.warm_at is None else feeder.warm_at)
    steady = after & ~in_long
    warm_types = box.get("warm_types", {})
    growth_types = sorted(((n - warm_types.get(k, 0), k) for k, n in end_types.items()),
                          reverse=True)[:8]
    longs = [{"steps": n, "rss_before_mb": _mb(b), "rss_peak_mb": _mb(p),
              "bytes_per_location": (p - b) / n if n else math.nan}
             for n, b, p in feeder.long_runs]
    warm_blocks = int(blocks[after][0]) if after.any() else end_blocks
    ring_growth = end_rings - box.get("warm_rings", end_rings)
    scan_windows = [w for w in windows if w.steps > 0 and w.ticks > 0]
    return {
        "rate_hz": rate_hz, "planner": planner, "hours": plan.hours,
        "plan": dataclasses.asdict(plan),
        "virtual_s": float(t[-1] - t[0]) if t.size else 0.0,
        "wall_s": wall, "cpu_s": cpu,
        "ticks": stats.ticks, "late": stats.late, "skipped": stats.skipped,
        "misses": stats.misses, "fallbacks": stats.fallbacks,
        "cut_off_ticks": stats.cut_off_ticks,
        "steps": cycle.measured + cycle.not_measured, "measured": cycle.measured,
        "not_measured": cycle.not_measured,
        "paths": feeder.paths, "long_paths": feeder.long_paths, "cuts": feeder.cuts,
        "stalls": feeder.stalls, "stuck": feeder.stuck, "fed": feeder.fed,
        "accounting": acct.figures(),
        "planner_step_ms": _ms(runner.compute_s), "budget_ms": budget_s * 1e3,
        "max_bus_depth": bus.max_depth,
        "memory": {
            "samples": int(t.size),
            "warm_at_s": feeder.warm_at,
            "rss_mb_first": _mb(rss[0]) if rss.size else math.nan,
            "rss_mb_warm": _mb(rss[after][0]) if after.any() else math.nan,
            "rss_mb_end": _mb(rss_end),
            "rss_mb_end_trimmed": None if trimmed is None else _mb(trimmed),
            "rss_mb_max": _mb(rss.max()) if rss.size else math.nan,
            "rss_mb_steady_max": _mb(rss[steady].max()) if steady.any() else math.nan,
            "rss_mb_growth": _mb(rss_end - rss[after][0]) if after.any() else math.nan,
            "blocks_warm": warm_blocks, "blocks_end": end_blocks,
            "ring_values_growth": ring_growth,
            "blocks_growth_beyond_rings": end_blocks - warm_blocks - ring_growth,
            "long_paths": longs,
            "type_growth": [f"{k}: {n:+d}" for n, k in growth_types if n > 0],
            "trace_top": top,
            "rss_mb_by_10min": [round(_mb(v), 1) for v in rss[::10]],
            "blocks_by_10min": [int(v) for v in blocks[::10]],
        },
        "real_ms_per_tick_by_10min": [round(1e3 * w.real_s / w.ticks, 3) for w in windows
                                      if w.ticks],
        "real_ms_per_step_by_10min": [round(1e3 * w.real_s / w.steps, 3)
                                      for w in scan_windows],
    }


def _trace_top(before: Any, n: int = 12) -> list[str]:
    """The ``n`` source lines whose traced memory grew most since snapshot ``before``."""
    import tracemalloc

    diff = tracemalloc.take_snapshot().compare_to(before, "lineno")
    return [f"{d.traceback}: {d.size_diff / 1024:+.1f} KiB ({d.count_diff:+d} blocks)"
            for d in diff[:n]]


def _type_counts() -> dict[str, int]:
    """Objects the cyclic collector tracks, by type name (a whole heap walk: ~0.1–1 s)."""
    gc.collect()
    return dict(Counter(type(o).__name__ for o in gc.get_objects()))


# ---------------------------------------------------------------------------- the command


def _f(value: float | None, fmt: str = ".2f") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) \
        else format(value, fmt)


def _print_load(f: dict[str, Any]) -> None:
    a, b, m = f["accounting"], f["bus"], f["rss_mb"]
    c = f["publishers_counts"]
    o = a["outcomes"]
    print(f"load: {f['publishers']} publishers ({c.get('per_publisher')} locations each), "
          f"{f['rate_hz']:g} Hz, planner {f['planner']}, queue_size {f['queue_size']}")
    print(f"  locations/s held {f['rate_held']:.0f} (target {f['target_rate']:g}) over "
          f"{f['window_s']:.1f} s; {f['locations_put']} put in {c.get('samples')} samples; "
          f"the bus received {b['samples']} samples: {b['accepted']} locations accepted, "
          f"{b['rejections']} rejections, {b['queue_full']} samples queue-full")
    print(f"  ticks {f['ticks']}, misses {f['misses']} (busy {f['busy_misses']}), late "
          f"{f['late']}, skipped {f['skipped']}, fallbacks {f['fallbacks']}, pulses lost "
          f"{f['pulses_lost']}; CPU {f['cpu_percent']:.0f} % of one core (daemon process)")
    print(f"  max bus depth {b['max_depth']} items (≤ queue_size {f['queue_size']}); "
          f"memory (RSS) {m['first_path']:.1f} MB at the first path, {m['warm']:.1f} MB "
          f"after {f['warmup_s']:g} s, {m['end']:.1f} MB at the end (growth "
          f"{m['growth_after_warmup']:+.2f} MB), max {m['max']:.1f} MB; Python blocks "
          f"{f['blocks']['growth_after_warmup']:+d} after the warm-up, while "
          f"{f['blocks']['ring_values_growth']:+d} entries (of a few blocks each) filled the "
          f"bounded rings (the loop's and the simulators', 10 000 each)")
    print(f"  paths {a['paths_done']} done of {f['paths_published']}; items taken "
          f"{a['taken']}: measured {o.get('measured', 0)}, not measured "
          f"{o.get('not_measured', 0)}, rejected {o.get('rejected', 0)}, cut "
          f"{o.get('cut', 0)}; unaccounted {a['unaccounted']}"
          + ("" if not a["unaccounted"] else f" ({a['pending']})"))
    for line in f["trace_top"]:
        print(f"  {line}")


def _print_soak(f: dict[str, Any]) -> None:
    mem, a = f["memory"], f["accounting"]
    o = a["outcomes"]
    s = f["planner_step_ms"]
    print(f"soak: {f['hours']:g} virtual h at {f['rate_hz']:g} Hz, planner {f['planner']}, "
          f"took {f['wall_s']:.0f} s ({f['cpu_s']:.0f} s CPU)")
    print(f"  ticks {f['ticks']}, steps {f['steps']} ({f['measured']} measured), paths "
          f"{f['paths']} ({f['long_paths']} long, {f['cuts']} cut, {f['stalls']} stalled); "
          f"misses {f['misses']}, late {f['late']}, skipped {f['skipped']}, fallbacks "
          f"{f['fallbacks']}")
    print(f"  planner step p50 / p99 / max {_f(s['p50'], '.3f')} / {_f(s['p99'], '.3f')} / "
          f"{_f(s['max'], '.3f')} ms (budget {f['budget_ms']:g} ms; the last {s['n']})")
    print(f"  items taken {a['taken']}: measured {o.get('measured', 0)}, not measured "
          f"{o.get('not_measured', 0)}, rejected {o.get('rejected', 0)}, cut "
          f"{o.get('cut', 0)}; unaccounted {a['unaccounted']}")
    print(f"  memory (RSS) {_f(mem['rss_mb_first'], '.1f')} MB at the start, "
          f"{_f(mem['rss_mb_warm'], '.1f')} MB after the warm-up, {_f(mem['rss_mb_end'], '.1f')}"
          f" MB at the end ({_f(mem['rss_mb_end_trimmed'], '.1f')} MB once the allocator "
          f"gave its free memory back), max {_f(mem['rss_mb_max'], '.1f')} MB, outside long "
          f"paths {_f(mem['rss_mb_steady_max'], '.1f')} MB")
    print(f"  Python blocks {mem['blocks_warm']} → {mem['blocks_end']} after the warm-up: "
          f"{mem['ring_values_growth']:+d} in the bounded rings, "
          f"{mem['blocks_growth_beyond_rings']:+d} beyond them")
    for lp in mem["long_paths"]:
        print(f"  long path of {lp['steps']} locations: RSS {lp['rss_before_mb']:.1f} → peak "
              f"{lp['rss_peak_mb']:.1f} MB ({lp['bytes_per_location']:.0f} B a location)")
    if mem["type_growth"]:
        print(f"  objects grown after the warm-up: {', '.join(mem['type_growth'])}")
    for line in mem["trace_top"]:
        print(f"  {line}")
    ticks = f["real_ms_per_step_by_10min"]
    if ticks:
        print(f"  real ms a step, by virtual 10 min: first {ticks[0]}, median "
              f"{float(np.median(ticks)):.3f}, last {ticks[-1]}, max {max(ticks)}")


def run(args: argparse.Namespace) -> int:
    from scand.config import load_config as load_toml
    from scand.ops.logging import configure_logging

    load_s, hours = args.load_seconds, args.hours
    if load_s is None and hours is None:
        load_s, hours = DEFAULT_LOAD_SECONDS, DEFAULT_HOURS
    sink = CountingSink()
    configure_logging("json", level="info", stream=sink)  # the daemon logs as under journald
    cpu = None if args.no_pin else pin_to_one_core(args.cpu)
    base = load_toml(args.config)
    figures: dict[str, Any] = {"machine": machine_line(), "cpu": cpu}
    where = "not pinned" if cpu is None else f"pinned to CPU {cpu}"
    print(f"scand bench soak — {figures['machine']}, {where}")
    if load_s:
        config = load_config(base, rate_hz=args.rate, planner=args.planner,
                             queue_size=args.queue_size)
        lines0 = sink.lines
        f = asyncio.run(measure_load(config, seconds=load_s, rate=args.load_rate,
                                     publishers=args.publishers, path_steps=args.path_steps,
                                     warmup_s=args.warmup_s, seed=args.seed,
                                     trace=args.trace))
        f["log_lines"] = sink.lines - lines0
        figures["load"] = f
        _print_load(f)
        print(f"  log lines written {f['log_lines']} (JSON, level info)")
    if hours:
        if args.plan == "ci":
            plan = soak_plan_for_ci(hours, seed=args.seed)
        else:
            long_steps = args.long_steps or round(3600.0 * args.soak_rate)
            plan = SessionPlan(hours=hours, long_steps=long_steps, long_every=args.long_every,
                               long_offset=min(9, args.long_every - 1), seed=args.seed)
        configure_logging("json", level="warning", stream=sink)
        f = measure_soak(base, plan, rate_hz=args.soak_rate, planner=args.planner,
                         warmup=args.soak_warmup, trace=args.trace)
        figures["soak"] = f
        _print_soak(f)
    write_json(args.json, figures)
    bad = (figures.get("load", {}).get("accounting", {}).get("unaccounted", 0)
           or figures.get("soak", {}).get("accounting", {}).get("unaccounted", 0))
    return 1 if bad else 0


__all__ = [
    "HAMMER_SEQ0",
    "Accountant",
    "CountingSink",
    "SessionFeeder",
    "SessionPlan",
    "load_config",
    "measure_load",
    "measure_soak",
    "publishers_child",
    "rss_bytes",
    "soak_plan_for_ci",
    "watch_drain",
]
