"""The fault suite, bad input: the real daemon fed malformed, invalid, out-of-order, huge and
orphaned toolpath samples over a real Zenoh session on loopback.

Each scenario is one run of :func:`~scand.daemon.daemon.run_daemon` with the three device
simulators (robot on loopback TCP, table and probe on ptys) and a scan-path generator on a Zenoh
session of its own that puts raw payloads on ``{prefix}/toolpath`` (and subscribes to
``{prefix}/events``, as a user would). A scenario takes many bad samples in sequence, then a good
path; the tests check what the user sees (events: kind, seq and a reason that names the sample
and what was wrong, in process and over Zenoh), what the links received (the probe simulator's
requests, the acknowledgements in the state records, the table's limits) and that every
location scand accepted was either measured (its probe pulse went out) or reported not measured.

The scenarios run once per module (a fixture each, on a fresh event loop); the tests read their
results. docs/reliability.md ("Bad input") lists the cases and names the tests.
"""

from __future__ import annotations

import asyncio
import functools
import math
import threading
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any, ClassVar, NamedTuple

import msgspec
import numpy as np
import pytest
import zenoh

from scand.cell import Cell
from scand.config import Config, loads_config
from scand.daemon.bus import BusStats
from scand.daemon.daemon import DaemonSummary, Running, run_daemon
from scand.daemon.demo import RunTrace, ScanGenerator, client_zenoh_config, start_pose
from scand.daemon.zenoh_config import free_loopback_port as _free_port
from scand.patterns import generate, to_locations
from scand.planning.interface import StepContext, StepResult, TableState
from scand.toolpath import MAX_PAYLOAD_BYTES, Location, encode_location, make_location

pytestmark = pytest.mark.fault

RATE_HZ = 10.0  # ticks per second of these runs: the SPEC's Δt = 0.1 s
LEAD = 3  # locations the generator publishes ahead of the daemon's schedule
WAIT_S = 20.0  # s, longest any one wait may take before the scenario fails
JSON = "application/json"
MSGPACK = "application/msgpack"
BYTES = None  # a put without an encoding: Zenoh's zenoh/bytes

Payload = tuple[bytes, str | None]  # (bytes, Zenoh encoding or None)


# ------------------------------------------------------------------------------ the set-up


def _config() -> Config:
    """The default cell at ``RATE_HZ``, Zenoh on a free loopback port, a 0.5 s stall; link
    timeouts long enough for a busy test machine (the links are not what is tested here)."""
    return loads_config(f"""
[cell]
dt = {1.0 / RATE_HZ!r}
[zenoh]
listen = ["tcp/127.0.0.1:{_free_port()}"]
[daemon]
stall_timeout_s = 0.5
[devices.robot]
heartbeat_s = 0.1
timeout_s = 1.0
reconnect_max_s = 0.5
[devices.table]
timeout_s = 0.5
[devices.probe]
timeout_s = 0.5
""", "fault-input")


HOLD_YAW = 40.0  # deg: eq. 12's pose turned about the table axis, reachable at θ = 0


def hold_path(path_id: str, dt: float, steps: int) -> list[Location]:
    """``steps`` locations of eq. 12's pose held still (T form, with path id and t)."""
    return to_locations(generate("hold", steps=steps, yaw=HOLD_YAW), path_id=path_id, dt=dt)


def _as_dict(loc: Location) -> dict[str, Any]:
    """``loc`` as plain data (its wire form, defaults left out)."""
    return msgspec.to_builtins(loc)  # type: ignore[no-any-return]


def _json(obj: object) -> Payload:
    """``obj`` as a JSON payload."""
    return msgspec.json.encode(obj), JSON


def _msgpack(obj: object) -> Payload:
    """``obj`` as a msgpack payload."""
    return msgspec.msgpack.encode(obj), MSGPACK


def _good(loc: Location) -> Payload:
    """A valid location as a JSON payload."""
    return encode_location(loc), JSON


class Cruise:
    """A planner that turns the table at a steady ``omega_deg_s`` (within α_max), so that the
    table is moving when a path stalls."""

    name: ClassVar[str] = "cruise"
    description: ClassVar[str] = "turns the table at a steady speed (fault tests)"

    def __init__(self, omega_deg_s: float) -> None:
        self.omega = math.radians(omega_deg_s)  # rad/s

    def reset(self, state: TableState) -> None:
        """Nothing to reset."""

    def step(self, ctx: StepContext) -> StepResult:
        """The acceleration toward ``omega``, at most α_max."""
        a_max, dt = ctx.cell.alpha_max, ctx.cell.dt
        return StepResult(float(np.clip((self.omega - ctx.state.omega) / dt, -a_max, a_max)))


@dataclass
class Outcome:
    """What one scenario run left to check."""

    cell: Cell
    trace: RunTrace  # every record and event published, in process, in order
    zenoh_events: list[dict[str, Any]]  # the events as a subscriber of {prefix}/events saw them
    probe_requests: list[str]  # every request line body the probe simulator answered, in order
    bus: BusStats  # the bus's counters at the end
    summary: DaemonSummary
    notes: dict[str, Any] = field(default_factory=dict)  # what the scenario recorded on the way
    leaked: list[str] = field(default_factory=list)  # tasks or threads left behind

    @property
    def events(self) -> list[dict[str, Any]]:
        """Every event published, in order."""
        return self.trace.events

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        """The events of kind ``kind``, in order."""
        return [e for e in self.trace.events if e["kind"] == kind]

    def naming(self, sample: int) -> list[dict[str, Any]]:
        """The events whose reason names toolpath sample ``sample``."""
        heads = (f"sample {sample}: ", f"sample {sample}, ")
        return [e for e in self.trace.events if str(e.get("reason", "")).startswith(heads)]

    def probe_paths(self) -> list[tuple[str, list[int]]]:
        """``(ARM line, the seqs pulsed after it)`` for each time the probe was armed."""
        out: list[tuple[str, list[int]]] = []
        for body in self.probe_requests:
            if body.startswith("ARM "):
                out.append((body, []))
            elif body.startswith("PULSE ") and out:
                out[-1][1].append(int(body.split()[1]))
        return out

    def pulses_for(self, path_id: str) -> list[int]:
        """The seqs pulsed while the probe was armed for ``path_id`` (concatenated)."""
        return [s for arm, seqs in self.probe_paths() if arm.split()[1] == path_id for s in seqs]

    def window(self, path_id: str) -> tuple[int, int]:
        """``(tick of path_id's path_start, tick of the next path_start or the end)``."""
        starts = [(e["tick"], e.get("path")) for e in self.of_kind("path_start")]
        i = next(i for i, (_, p) in enumerate(starts) if p == path_id)
        end = starts[i + 1][0] if i + 1 < len(starts) else self.trace.records[-1]["tick"] + 1
        return starts[i][0], end

    def not_measured(self, path_id: str) -> dict[int, str]:
        """``{seq: reason}`` of every location of ``path_id``'s path reported not measured."""
        lo, hi = self.window(path_id)
        out: dict[int, str] = {}
        for e in self.of_kind("not_measured"):
            if lo <= e["tick"] <= hi and e["seq"] is not None:
                for seq in range(e["seq"], (e.get("seq_last") or e["seq"]) + 1):
                    assert seq not in out, f"seq {seq} reported not measured twice: {e}"
                    out[seq] = e["reason"]
        return out

    def pulses_lost(self, path_id: str) -> set[int]:
        """Seqs of ``path_id`` whose pulse the loop reported not fired (a busy probe link)."""
        lo, hi = self.window(path_id)
        return {e["seq"] for e in self.of_kind("not_measured")
                if lo <= e["tick"] <= hi and "probe pulse not fired" in e["reason"]}


class Scenario:
    """One daemon run: the daemon task, an observer session, the sources that feed it."""

    def __init__(self, planner: Any | None = None) -> None:
        self.config = _config()
        self.cell = Cell.from_config(self.config.cell)
        self.dt = self.cell.dt
        self.prefix = self.config.key_prefix
        self.planner = planner
        self.trace = RunTrace()
        self.zenoh_events: list[dict[str, Any]] = []
        self.probe_requests: list[str] = []
        self.notes: dict[str, Any] = {}
        self.samples = 0  # toolpath samples put so far: the bus numbers them 1, 2, 3, …
        self.running: Running | None = None
        self.stop = asyncio.Event()
        self._changed = asyncio.Event()
        self._ready = asyncio.Event()

    # -- what the daemon publishes ------------------------------------------------------

    def _on_publish(self, kind: str, payload: dict[str, Any]) -> None:
        self.trace.add(kind, payload)
        self._changed.set()

    def _on_ready(self, running: Running) -> None:
        self.running = running
        sim = running.probe_sim
        assert sim is not None
        answer = sim._answer  # a spy on what the probe trigger receives, in order
        requests = self.probe_requests

        def spy(body: str) -> Any:
            requests.append(body)
            return answer(body)

        sim._answer = spy  # type: ignore[method-assign]
        self._ready.set()

    def kinds(self) -> list[str]:
        """The kinds of the events published so far, in order."""
        return self.trace.kinds()

    async def wait(self, what: str, pred: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
        """Wait until ``pred()`` (checked on every record and event the daemon publishes: at
        least once a tick); fail naming ``what`` after ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s):
                while not pred():
                    self._changed.clear()
                    await self._changed.wait()
        except TimeoutError:
            tail = [(e["kind"], e.get("seq"), e.get("reason")) for e in self.trace.events[-8:]]
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}; last events: {tail}")

    def count(self, kind: str) -> int:
        """How many events of kind ``kind`` were published so far."""
        return self.kinds().count(kind)

    @property
    def bus_stats(self) -> BusStats:
        """The bus's counters now."""
        assert self.running is not None
        return self.running.bus.stats()

    # -- the run ---------------------------------------------------------------------------

    async def run(self, script: Callable[[Scenario, Source], Awaitable[None]],
                  robot_q0: np.ndarray) -> Outcome:
        """Run the daemon, open the observer, run ``script``, stop; the outcome."""
        daemon = asyncio.create_task(run_daemon(
            self.config, sim=True, stop_event=self.stop, on_publish=self._on_publish,
            on_ready=self._on_ready, planner=self.planner,
            robot_q0_rad=start_pose(self.cell, robot_q0)))
        observer = Source(self)
        sub: zenoh.Subscriber[None] | None = None
        try:
            ready = asyncio.create_task(self._ready.wait())
            await asyncio.wait({ready, daemon}, timeout=WAIT_S,
                               return_when=asyncio.FIRST_COMPLETED)
            ready.cancel()
            if daemon.done():
                daemon.result()  # raises why it did not start
            assert self.running is not None, "the daemon did not start"
            await observer.open()
            sub = observer.subscribe_events()
            bus = self.running.bus
            await self.wait("the daemon's events publisher to match the observer",
                            lambda: bus.has_subscribers("events"))
            await script(self, observer)
            self.stop.set()
            summary = await asyncio.wait_for(daemon, WAIT_S)
        finally:
            self.stop.set()
            if not daemon.done():
                await asyncio.wait_for(asyncio.gather(daemon, return_exceptions=True), WAIT_S)
            if sub is not None:
                sub.undeclare()
            await observer.close()
        return Outcome(self.cell, self.trace, self.zenoh_events, self.probe_requests,
                       bus.stats(), summary, self.notes)


class Source:
    """A scan-path generator's Zenoh session (:class:`ScanGenerator` for the session and the
    matching wait) that puts raw payloads on ``{prefix}/toolpath``."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.gen = ScanGenerator(client_zenoh_config(scenario.config.zenoh), scenario.prefix, [],
                                 scenario.dt)

    async def open(self) -> None:
        """Open the session and wait until the daemon's toolpath subscriber matches."""
        await self.gen.open()
        await self.gen.wait_matching()

    def subscribe_events(self) -> zenoh.Subscriber[None]:
        """Collect ``{prefix}/events`` as a user would (decoded JSON, on the loop)."""
        session = self.gen.session
        assert session is not None
        loop = asyncio.get_running_loop()
        scenario = self.scenario

        def arrived(event: dict[str, Any]) -> None:
            scenario.zenoh_events.append(event)
            scenario._changed.set()

        return session.declare_subscriber(
            f"{scenario.prefix}/events",
            lambda s: loop.call_soon_threadsafe(arrived, msgspec.json.decode(
                s.payload.to_bytes())))

    def put(self, payload: Payload) -> int:
        """Put one sample (reliably: congestion control BLOCK); its number at the bus."""
        session = self.gen.session
        assert session is not None
        data, encoding = payload
        kw: dict[str, Any] = {} if encoding is None else {"encoding": encoding}
        session.put(f"{self.scenario.prefix}/toolpath", data,
                    congestion_control=zenoh.CongestionControl.BLOCK, **kw)
        self.scenario.samples += 1
        return self.scenario.samples

    async def put_off_loop(self, payload: Payload) -> int:
        """:meth:`put` from a worker thread: for payloads of megabytes, whose put copies them
        for tens of ms (longer while congestion control blocks on a busy receiver). The
        daemon's loop runs on this test's event loop, where a generator, another program,
        never runs: a put made on it would stall the loop the test checks."""
        return await asyncio.to_thread(self.put, payload)

    async def schedule(self, steps: Sequence[Sequence[Payload]]) -> list[list[int]]:
        """Put ``steps[i]`` at ``t0 + (i − LEAD)·Δt``, as a generator keeping ``LEAD``
        locations ahead; the sample numbers, step by step."""
        numbers: list[list[int]] = []
        t0 = time.perf_counter()
        for i, step in enumerate(steps):
            delay = t0 + (i - LEAD) * self.scenario.dt - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            numbers.append([self.put(p) for p in step])
        return numbers

    async def close(self) -> None:
        """Close the session (idempotent)."""
        await self.gen.close()


def run_scenario(script: Callable[[Scenario, Source], Awaitable[None]], *,
                 planner: Any | None = None, robot_q0: np.ndarray | None = None) -> Outcome:
    """Run one scenario on a fresh event loop; the tasks and threads it leaves behind go to
    ``leaked`` (not file descriptors: Zenoh keeps its runtime's and shared memory's open)."""
    threads = set(threading.enumerate())
    q0 = robot_q0 if robot_q0 is not None else generate("hold", steps=1, yaw=HOLD_YAW)
    left: list[str] = []

    async def main() -> Outcome:
        outcome = await Scenario(planner).run(script, q0)
        await asyncio.sleep(0)
        me = asyncio.current_task()
        left.extend(repr(t) for t in asyncio.all_tasks() if t is not me and not t.done())
        return outcome

    outcome = asyncio.run(main())
    deadline = time.monotonic() + 2.0
    while (extra := set(threading.enumerate()) - threads) and time.monotonic() < deadline:
        time.sleep(0.02)  # Zenoh's and the executors' threads end shortly after close
    outcome.leaked = [*left, *(f"thread {t.name}" for t in extra)]
    return outcome


def _check_accounting(out: Outcome, path_id: str, slots: int) -> tuple[list[int], dict[int, str]]:
    """Every slot ``0 … slots−1`` of ``path_id`` was measured (pulsed once, in order) or
    reported not measured, never both; the pulsed seqs and the not-measured reasons."""
    pulsed = out.pulses_for(path_id)
    nm = out.not_measured(path_id)
    assert pulsed == sorted(set(pulsed)), f"{path_id}: pulses out of order or twice: {pulsed}"
    assert not set(pulsed) & set(nm) - out.pulses_lost(path_id), (pulsed, nm)
    assert set(pulsed) | set(nm) == set(range(slots)), (
        f"{path_id}: slots neither measured nor reported: "
        f"{sorted(set(range(slots)) - set(pulsed) - set(nm))}")
    return pulsed, nm


def _limits_ok(cell: Cell, records: list[dict[str, Any]]) -> None:
    """Every record's ω and α (deg/s, deg/s²) within the cell's limits."""
    w_max, a_max = math.degrees(cell.omega_max), math.degrees(cell.alpha_max)
    for r in records:
        assert abs(r["omega"]) <= w_max * (1 + 1e-9), r
        assert abs(r["alpha"]) <= a_max * (1 + 1e-6), r


# ---------------------------------------------------------- scenario 1: bad samples in sequence

_R0 = generate("hold", steps=1, yaw=HOLD_YAW)[0]  # the hold pose, 4x4, mm


def _with_matrix(loc: Location, T: np.ndarray | list[list[Any]]) -> dict[str, Any]:
    """``loc`` as plain data with its ``T`` replaced by ``T``."""
    d = _as_dict(loc)
    d["T"] = T.tolist() if isinstance(T, np.ndarray) else T
    return d


def _scaled(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation scaled by 1.01: no longer orthonormal."""
    out = T.copy()
    out[:3, :3] *= 1.01  # max|RᵀR − I| ≈ 0.02
    return out


def _mirrored(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation's first column negated: a reflection."""
    out = T.copy()
    out[:3, 0] *= -1.0  # orthonormal, det −1
    return out


def _bottom(T: np.ndarray) -> np.ndarray:
    """``T`` with a bottom row of ``0 0 0.5 1``."""
    out = T.copy()
    out[3, 2] = 0.5
    return out


def _nan_token(obj: dict[str, Any], token: bytes) -> Payload:
    """``obj`` as JSON with its first matrix entry written as a bare ``token``."""
    sentinel = 1234567.25
    d = dict(obj)
    T = [list(row) for row in d["T"]]
    T[0][3] = sentinel
    d["T"] = T
    data = msgspec.json.encode(d)
    assert data.count(b"1234567.25") == 1
    return data.replace(b"1234567.25", token), JSON


_XYZ = [round(v, 6) for v in _R0[:3, 3].tolist()]
_YPR = [40.0, 100.0, 90.0]
_BASE = {"seq": 0, "xyz": _XYZ, "ypr": _YPR}

# Before any path: (what, payload, what the reason must say, the seq the event names).
WHOLE_SAMPLE_CASES: list[tuple[str, Payload, str, int | None]] = [
    ("truncated JSON", (b'{"seq": 0, "xyz": [1, 2', JSON), "malformed JSON", None),
    ("bare NaN token", (b'{"seq": 0, "xyz": [1, 2, 3], "ypr": [0, NaN, 0]}', JSON),
     "bare NaN token at byte 40", None),
    ("bare -Infinity token", (b'{"seq": 0, "xyz": [-Infinity, 2, 3], "ypr": [0, 0, 0]}', JSON),
     "bare -Infinity token at byte 19", None),
    ("number beyond a double", (b'{"seq": 0, "xyz": [1e400, 2, 3], "ypr": [0, 0, 0]}', JSON),
     "field xyz[0]: number out of range (too large for a float)", None),
    ("malformed msgpack", (b"\xc1\x00", MSGPACK), "malformed msgpack", None),
    ("msgpack NaN", _msgpack({**_BASE, "xyz": [math.nan, 2.0, 3.0]}),
     "xyz[0] is nan; every number must be finite", 0),
    ("msgpack infinity", _msgpack({**_BASE, "ypr": [0.0, -math.inf, 0.0]}),
     "ypr[1] is -inf; every number must be finite", 0),
    ("seq a string", _json({**_BASE, "seq": "zero"}), "field seq: expected int, got str", None),
    ("seq a bool", _json({**_BASE, "seq": True}), "field seq: expected int, got bool", None),
    ("xyz entry a string", _json({**_BASE, "xyz": [1, "2", 3]}),
     "field xyz[1]: expected float, got str", 0),
    ("T not a list", _json({"seq": 0, "T": "identity"}),
     "field T: expected array | null, got str", 0),
    ("not an object", _json("a string"), "a location must be an object", None),
    ("seq missing", _json({"xyz": _XYZ, "ypr": _YPR}), "missing required field seq", None),
    ("pose missing", _json({"seq": 0}), "missing pose: give xyz (mm) and ypr (deg), or T", 0),
    ("ypr missing", _json({"seq": 0, "xyz": _XYZ}), "xyz given without ypr", 0),
    ("unknown field", _json({**_BASE, "colour": "red"}), "unknown field colour", 0),
    ("negative seq", _json({**_BASE, "seq": -1}), "seq -1 is negative", None),
    ("non-orthonormal rotation", _json({"seq": 0, "T": _scaled(_R0).tolist()}),
     "T is not a rigid transform: rotation is not orthonormal", 0),
    ("reflection", _json({"seq": 0, "T": _mirrored(_R0).tolist()}),
     "T is not a rigid transform: rotation has det < 0", 0),
    ("bad bottom row", _json({"seq": 0, "T": _bottom(_R0).tolist()}),
     "T is not a rigid transform: bottom row must be 0 0 0 1, got [0.0, 0.0, 0.5, 1.0]", 0),
    ("empty payload", (b"", JSON), "empty payload", None),
    ("no encoding", (encode_location(Location(**_BASE)), BYTES),
     "unsupported encoding 'zenoh/bytes'", None),
    ("text/plain", (encode_location(Location(**_BASE)), "text/plain"),
     "unsupported encoding 'text/plain'", None),
]

MIXED_STEPS = 40  # locations of the path with bad samples inside it
AFTER_STEPS = 12  # locations of the good path that follows


def _mixed_steps(locs: list[Location]) -> tuple[list[list[Payload]], dict[int, tuple[str, int]]]:
    """The puts of path ``mixed``, one list a step, and ``{(step, i): (reason part, seq)}`` of
    the bad ones. Slots 10, 20–21, 25, 27, 30, 32, 34, 36, 37 and 38 are never measured."""
    steps: list[list[Payload]] = [[_good(loc)] for loc in locs]
    bad: dict[int, tuple[str, int]] = {}  # keyed by step; the bad put is the step's last

    def pose_at(k: int) -> np.ndarray:
        return pose_of(locs[k])

    def nan_at(k: int) -> Payload:
        d = _as_dict(locs[k])
        d["T"][0][3] = math.nan
        return _msgpack(d)

    def inf_at(k: int) -> Payload:
        d = _as_dict(locs[k])
        d["T"][2][3] = math.inf
        return _msgpack(d)

    steps[10] = [nan_at(10)]
    bad[10] = ("T[0][3] is nan; every number must be finite", 10)
    steps[12] = [_good(locs[12]), _good(locs[12])]
    bad[12] = ("seq 12 repeats", 12)
    steps[14] = [_good(locs[14]), _good(locs[5])]
    bad[14] = ("seq 5 goes back after 14", 5)
    steps[20] = steps[21] = []  # a jump: 19, then 22
    jump = msgspec.structs.replace(locs[24], seq=50_000, t=None)
    steps[24] = [_good(locs[24]), _good(jump)]
    bad[24] = ("seq 50000 jumps 49975 slots after 24, over the 10000-slot limit", 50_000)
    steps[25] = [_json(_with_matrix(locs[25], _scaled(pose_at(25))))]
    bad[25] = ("rotation is not orthonormal", 25)
    half = {k: v for k, v in _as_dict(locs[27]).items() if k != "T"} | {"xyz": _XYZ}
    steps[26] = [_json([_as_dict(locs[26]), half, _as_dict(locs[28])])]
    steps[27] = steps[28] = []
    bad[26] = ("element 1: xyz given without ypr; give both, or T", 27)
    steps[30] = [_nan_token(_as_dict(locs[30]), b"NaN")]
    bad[30] = ("malformed JSON: bare NaN token", -1)  # its seq cannot be read
    steps[32] = [_json(_with_matrix(locs[32], _bottom(pose_at(32))))]
    bad[32] = ("bottom row must be 0 0 0 1", 32)
    wrong = _as_dict(locs[34])
    wrong["T"][1][1] = "one"
    steps[34] = [_json(wrong)]
    bad[34] = ("field T[1][1]: expected float, got str", 34)
    steps[36] = [inf_at(36)]
    bad[36] = ("T[2][3] is inf; every number must be finite", 36)
    steps[37] = [_json(_with_matrix(locs[37], _mirrored(pose_at(37))))]
    bad[37] = ("rotation has det < 0", 37)
    steps[38] = [(encode_location(locs[38]), BYTES)]
    bad[38] = ("unsupported encoding 'zenoh/bytes'", -1)
    return steps, bad


MIXED_NOT_MEASURED = {10: "rejected", 20: "jump from 19 to 22", 21: "jump from 19 to 22",
                      25: "rejected", 27: "rejected", 30: "jump from 29 to 31", 32: "rejected",
                      34: "rejected", 36: "rejected", 37: "rejected", 38: "jump from 37 to 39"}


def pose_of(loc: Location) -> np.ndarray:
    """The ``T`` of a T-form location as an array (mm)."""
    assert loc.T is not None
    return np.array(loc.T, dtype=float)


async def _bad_samples(sc: Scenario, src: Source) -> None:
    # 1. whole samples that are no location at all, before any path
    """Scenario 1: samples that are no location, a path with bad samples in it, a good path."""
    numbers = [src.put(payload) for _, payload, _, _ in WHOLE_SAMPLE_CASES]
    sc.notes["whole"] = numbers
    await sc.wait("a rejection of every bad sample",
                  lambda: sc.count("rejected") >= len(WHOLE_SAMPLE_CASES))
    sc.notes["stats_before_paths"] = sc.bus_stats
    # 2. a path with bad samples inside it
    locs = hold_path("mixed", sc.dt, MIXED_STEPS)
    steps, bad = _mixed_steps(locs)
    sc.notes["mixed_bad"] = bad
    sc.notes["mixed_numbers"] = await src.schedule(steps)
    await sc.wait("path 'mixed' done", lambda: sc.count("path_done") >= 1)
    # 3. a good path after all that
    sc.notes["after_numbers"] = await src.schedule(
        [[_good(loc)] for loc in hold_path("after", sc.dt, AFTER_STEPS)])
    await sc.wait("path 'after' done", lambda: sc.count("path_done") >= 2)


@pytest.fixture(scope="module")
def bad_samples() -> Outcome:
    """Scenario 1, run once for the module."""
    return run_scenario(_bad_samples)


def test_each_bad_sample_is_rejected_naming_the_sample_and_the_reason(
        bad_samples: Outcome) -> None:
    out = bad_samples
    for (what, _, reason, seq), number in zip(WHOLE_SAMPLE_CASES, out.notes["whole"],
                                              strict=True):
        events = out.naming(number)
        assert [e["kind"] for e in events] == ["rejected"], (what, events)
        (event,) = events
        assert reason in event["reason"], (what, event)
        assert event["seq"] == seq, (what, event)
        assert "\n" not in event["reason"]
    # nothing of them was taken for a location: no path, no pulse before path 'mixed'
    stats = out.notes["stats_before_paths"]
    assert (stats.samples, stats.accepted) == (len(WHOLE_SAMPLE_CASES), 0)
    assert stats.rejections == len(WHOLE_SAMPLE_CASES)
    first_start = out.of_kind("path_start")[0]
    assert first_start["path"] == "mixed"
    assert out.probe_paths()[0][0].startswith("ARM mixed ")


def test_rejections_reach_subscribers_of_the_events_key(bad_samples: Outcome) -> None:
    out = bad_samples
    local = out.of_kind("rejected")
    remote = [e for e in out.zenoh_events if e["kind"] == "rejected"]
    assert len(local) == len(WHOLE_SAMPLE_CASES) + len(out.notes["mixed_bad"])
    assert remote == local  # the same events, fields and order, as JSON on {prefix}/events


def test_bad_samples_inside_a_path_are_rejected_and_their_slots_reported(
        bad_samples: Outcome) -> None:
    out = bad_samples
    bad = out.notes["mixed_bad"]
    numbers = out.notes["mixed_numbers"]
    rejected = out.of_kind("rejected")
    for step, (reason, seq) in bad.items():
        number = numbers[step][-1]  # the step's bad put is its last
        by_number = out.naming(number)
        if by_number:  # decoding or validation: the reason names the sample
            (event,) = by_number
        else:  # sequencing (a repeat, a go-back, a jump too far): the reason names the seq
            matching = [e for e in rejected if e["reason"] == reason]
            assert len(matching) == 1, (step, reason, matching)
            (event,) = matching
        assert event["kind"] == "rejected"
        assert reason in event["reason"], (step, event)
        assert event["seq"] == (None if seq < 0 else seq), (step, event)
    pulsed, nm = _check_accounting(out, "mixed", MIXED_STEPS)
    assert {s: r.split("(")[-1].rstrip(")") for s, r in nm.items()} == MIXED_NOT_MEASURED
    lost = out.pulses_lost("mixed")
    assert set(pulsed) == set(range(MIXED_STEPS)) - set(MIXED_NOT_MEASURED) - lost
    assert len(lost) <= 1, f"pulses lost on an idle probe link: {lost}"
    (end,) = [e for e in out.of_kind("path_end") if e.get("path") == "mixed"]
    assert end["reason"] == "path 'mixed' ended at seq 39 (40 slots, 11 not measured)"


def test_a_good_path_after_bad_input_is_measured_completely(bad_samples: Outcome) -> None:
    out = bad_samples
    pulsed, nm = _check_accounting(out, "after", AFTER_STEPS)
    assert pulsed == list(range(AFTER_STEPS))
    assert nm == {}
    lo, hi = out.window("after")
    records = [r for r in out.trace.records if lo <= r["tick"] <= hi]
    measured = [r for r in records if r["seq"] is not None]
    assert [r["seq"] for r in measured] == list(range(AFTER_STEPS))
    assert all(r["acks"]["probe"] and r["acks"]["robot"] for r in measured)
    assert all(r["acks"]["table"] for r in records)
    _limits_ok(out.cell, out.trace.records)
    kinds = [e["kind"] for e in out.events]
    assert "link_down" not in kinds
    assert "path_cut" not in kinds
    assert kinds.count("path_done") == 2
    assert kinds[-1] == "stopped"


def test_the_bus_counts_match_what_was_put(bad_samples: Outcome) -> None:
    out = bad_samples
    decoded_bad = sum(1 for step, (_, seq) in out.notes["mixed_bad"].items()
                      if out.naming(out.notes["mixed_numbers"][step][-1]))
    good_mixed = MIXED_STEPS - len(MIXED_NOT_MEASURED) + 3  # + the repeat, go-back and jump
    assert out.bus.samples == out.notes["after_numbers"][-1][-1]
    assert out.bus.accepted == good_mixed + AFTER_STEPS
    assert out.bus.rejections == len(WHOLE_SAMPLE_CASES) + decoded_bad
    assert out.bus.queue_full == 0


def test_the_bad_samples_run_leaves_nothing_behind(bad_samples: Outcome) -> None:
    assert bad_samples.leaked == []


# ------------------------------------------------------ scenario 2: huge samples and batches

BIG = 100_000  # locations in one sample: exactly the default queue_size
AFTER_BIG_STEPS = 12


def _big_batch() -> bytes:
    """One JSON array of ``BIG`` locations of path ``big`` (xyz/ypr form, ~10 MB)."""
    first = make_location(0, _R0, path="big")
    head = msgspec.json.encode(first)
    rest = msgspec.json.encode([Location(seq=i, xyz=first.xyz, ypr=first.ypr)
                                for i in range(1, BIG)])
    return b"[" + head + b"," + rest[1:]


def _oversized() -> bytes:
    """A valid location padded with whitespace to 17 MB: over the 16 MiB limit by size alone."""
    loc = encode_location(make_location(0, _R0, path="huge"))
    return b" " * (17_000_000 - len(loc)) + loc


def _garbage_10mb() -> bytes:
    """10 MB of a JSON array that breaks only at its very end."""
    item = encode_location(make_location(1, _R0))
    n = 10_000_000 // (len(item) + 1)
    return b"[" + b",".join([item] * n) + b",}"


class _HugePayloads(NamedTuple):
    """Scenario 2's three payloads, made before the daemon starts (encoding 100 000
    locations holds the interpreter for ~0.1 s: a generator does that in its own process)."""

    big: bytes  # 100 000 locations, ~10 MB
    oversized: bytes  # 17 MB
    garbage: bytes  # 10 MB of malformed JSON

    @classmethod
    def make(cls) -> _HugePayloads:
        return cls(_big_batch(), _oversized(), _garbage_10mb())


async def _huge_samples(sc: Scenario, src: Source, payloads: _HugePayloads) -> None:
    """Scenario 2: 100 000 locations in one sample, 17 MB, 10 MB of bad JSON, a good path.
    The three are put from a worker thread (:meth:`Source.put_off_loop`)."""
    data = payloads.big
    sc.notes["big_bytes"] = len(data)
    t_put = time.perf_counter()
    sc.notes["big_number"] = await src.put_off_loop((data, JSON))
    await sc.wait("path 'big' to start",
                  lambda: any(e.get("path") == "big" for e in sc.trace.events))
    sc.notes["big_admitted_s"] = time.perf_counter() - t_put

    def measured_big() -> int:
        return sum(1 for r in sc.trace.records if r["seq"] is not None)

    await sc.wait("path 'big' measured for 10 steps, or cut",
                  lambda: measured_big() >= 10 or "path_cut" in sc.kinds())
    sc.notes["oversized_number"] = await src.put_off_loop((payloads.oversized, JSON))
    sc.notes["garbage_number"] = await src.put_off_loop((payloads.garbage, JSON))
    await sc.wait("both huge samples rejected", lambda: sc.count("rejected") >= 2)

    def links_up() -> bool:
        down: dict[str, bool] = {}
        for e in sc.trace.events:
            if e["kind"] in ("link_down", "link_up"):
                down[e["link"]] = e["kind"] == "link_down"
        return not any(down.values())

    await sc.wait("every link up", links_up)
    sc.notes["after_numbers"] = await src.schedule(
        [[_good(loc)] for loc in hold_path("after", sc.dt, AFTER_BIG_STEPS)])
    await sc.wait("path 'after' done", lambda: sc.count("path_done") >= 1)


@pytest.fixture(scope="module")
def huge_samples() -> Outcome:
    """Scenario 2, run once for the module."""
    return run_scenario(functools.partial(_huge_samples, payloads=_HugePayloads.make()))


def _big_cuts(out: Outcome) -> list[dict[str, Any]]:
    """The path_cut events of path ``big`` (the only path before ``after``)."""
    _, after = out.window("big")
    return [e for e in out.of_kind("path_cut") if e["tick"] <= after]


def test_a_sample_of_100000_locations_is_accepted_whole(huge_samples: Outcome) -> None:
    out = huge_samples
    assert 9_000_000 < out.notes["big_bytes"] < MAX_PAYLOAD_BYTES  # a 10 MB sample
    assert out.bus.accepted == BIG + AFTER_BIG_STEPS
    assert out.bus.queue_full == 0
    assert out.naming(out.notes["big_number"]) == []  # no element of it was rejected
    (start,) = [e for e in out.of_kind("path_start") if e.get("path") == "big"]
    assert start["seq"] == 0
    # It was cut (by a link failure, or by path 'after'): every step up to the cut was
    # measured or reported not measured, the rest is said by the cut. (A cut by a link
    # failure while the sample was being taken in comes out before big's path_start: step -1.)
    (cut,) = _big_cuts(out)
    k = cut["seq"]
    assert k >= -1
    assert cut["reason"].startswith(f"path cut at step {k}")
    _check_accounting(out, "big", k + 1)


def test_payloads_over_the_limit_or_malformed_are_rejected_and_the_daemon_goes_on(
        huge_samples: Outcome) -> None:
    out = huge_samples
    (over,) = out.naming(out.notes["oversized_number"])
    assert over["kind"] == "rejected"
    assert over["seq"] is None
    assert over["reason"] == (f"sample {out.notes['oversized_number']}: payload is 17000000 "
                              f"bytes, over the {MAX_PAYLOAD_BYTES}-byte limit")
    (garbage,) = out.naming(out.notes["garbage_number"])
    assert garbage["kind"] == "rejected"
    assert garbage["reason"].startswith(f"sample {out.notes['garbage_number']}: malformed JSON")
    assert out.bus.rejections == 2
    pulsed, nm = _check_accounting(out, "after", AFTER_BIG_STEPS)
    assert pulsed == list(range(AFTER_BIG_STEPS))
    assert nm == {}
    assert out.summary.path_done
    _limits_ok(out.cell, out.trace.records)


def test_a_sample_of_100000_locations_does_not_stall_the_loop(huge_samples: Outcome) -> None:
    out = huge_samples
    took = f"the sample took {out.notes['big_admitted_s']:.2f} s from put to path_start"
    assert [e for e in out.events if e["kind"] == "link_down"] == [], took
    cuts = _big_cuts(out)
    assert all("link down" not in e["reason"] for e in cuts), cuts
    # a loop stalled by the sample skipped seconds of deadlines; a machine busy elsewhere may
    # hold it past one 0.1 s deadline, never two
    skipping = [e["reason"] for e in out.of_kind("late") if e["skipped"] > 1]
    assert skipping == [], took


def test_the_huge_samples_run_leaves_nothing_behind(huge_samples: Outcome) -> None:
    assert huge_samples.leaked == []


# ------------------------------------------------------- scenario 3: a publisher dies mid-path

FIRST_STEPS = 30  # locations of the path whose publisher dies
FIRST_PUT = 15  # of which it puts these before its session is closed
SECOND_STEPS = 12
CRUISE_DEG_S = 8.0  # deg/s: the table turns while the path runs


async def _publisher_dies(sc: Scenario, src: Source) -> None:
    """Scenario 3: a generator dies mid-path, the daemon stalls, a new generator's path runs."""
    first = Source(sc)
    await first.open()
    locs = hold_path("first", sc.dt, FIRST_STEPS)
    await first.schedule([[_good(loc)] for loc in locs[:FIRST_PUT]])
    await first.close()  # the generator dies mid-path: its session is gone
    await sc.wait("the stall to be reported", lambda: "stalled" in sc.kinds())
    sc.notes["accepted_first"] = sc.bus_stats.accepted
    await sc.wait("the table at rest for 8 ticks", lambda: all(
        r["omega"] == 0.0 and r["seq"] is None for r in sc.trace.records[-8:]))
    second = Source(sc)  # a new generator, a new session
    await second.open()
    await second.schedule([[_good(loc)] for loc in hold_path("second", sc.dt, SECOND_STEPS)])
    await sc.wait("path 'second' done", lambda: sc.count("path_done") >= 1)
    await second.close()


@pytest.fixture(scope="module")
def publisher_dies() -> Outcome:
    """Scenario 3, run once for the module (the table cruising at 8 deg/s)."""
    return run_scenario(_publisher_dies, planner=Cruise(CRUISE_DEG_S))


def test_a_dead_publisher_stalls_the_path_and_the_table_brakes_to_rest(
        publisher_dies: Outcome) -> None:
    out = publisher_dies
    accepted = out.notes["accepted_first"]
    assert accepted == FIRST_PUT  # everything put before the session closed arrived
    _, nm = _check_accounting(out, "first", accepted)  # nothing accepted was lost
    assert nm == {}
    (stalled,) = out.of_kind("stalled")
    assert stalled["seq"] == accepted  # the location it waits for
    assert "the table brakes to rest and the arm holds" in stalled["reason"]
    lo, hi = out.window("first")
    records = [r for r in out.trace.records if lo <= r["tick"] < hi]
    last = max(i for i, r in enumerate(records) if r["seq"] is not None)
    assert records[last]["seq"] == accepted - 1
    moving = records[last]["omega"]
    assert moving > 0.9 * CRUISE_DEG_S  # deg/s: the table turned when the path stalled
    braking = records[last + 1:]
    assert all(r["seq"] is None and r["acks"]["robot"] is None for r in braking)  # arm holds
    speeds = [abs(r["omega"]) for r in braking]
    assert all(b <= a + 1e-9 for a, b in pairwise([moving, *speeds]))
    rest = speeds.index(0.0)  # within α_max: ω / α_max of braking, in whole ticks
    a_max = math.degrees(out.cell.alpha_max)
    assert rest <= math.ceil(moving / a_max / out.cell.dt) + 1
    assert all(s == 0.0 for s in speeds[rest:])
    stall_ticks = math.ceil(0.5 / out.cell.dt - 1e-9)  # daemon.stall_timeout_s = 0.5 s
    assert stall_ticks - 1 <= stalled["tick"] - records[last]["tick"] <= stall_ticks + 2
    thetas = [r["theta_measured"] for r in braking[rest + 2:] if r["theta_measured"] is not None]
    assert len(thetas) >= 5
    assert abs(thetas[-1] - braking[-1]["theta"]) < 0.01  # deg: the encoder settled there
    _limits_ok(out.cell, out.trace.records)


def test_a_new_path_after_a_dead_publisher_starts_cleanly(publisher_dies: Outcome) -> None:
    out = publisher_dies
    kinds = [e["kind"] for e in out.events]
    (cut,) = out.of_kind("path_cut")  # the orphan, cut by the new path, at its last step
    assert cut["seq"] == FIRST_PUT - 1
    assert kinds.index("stalled") < kinds.index("path_cut")
    (second,) = [e for e in out.of_kind("path_start") if e.get("path") == "second"]
    assert second["tick"] >= cut["tick"]
    pulsed, nm = _check_accounting(out, "second", SECOND_STEPS)
    assert pulsed == list(range(SECOND_STEPS))
    assert nm == {}
    assert out.summary.path_done
    assert out.bus.accepted == FIRST_PUT + SECOND_STEPS
    assert "link_down" not in kinds
    _limits_ok(out.cell, out.trace.records)


def test_the_dead_publisher_run_leaves_nothing_behind(publisher_dies: Outcome) -> None:
    assert publisher_dies.leaked == []
