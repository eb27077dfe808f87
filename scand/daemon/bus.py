"""The Zenoh bus: the daemon's one crossing point between Zenoh's threads and the asyncio loop.

Keys (SPEC section 4), under ``prefix`` (``Config.key_prefix``, default ``scand/<cell.id>``):

========================  =================  ==================================================
key                       entity             payload
========================  =================  ==================================================
``{prefix}/toolpath``     subscriber         one location or an array of them, JSON or msgpack
``{prefix}/state``        publisher          one state record a tick (``zenoh.encoding``)
``{prefix}/events``       publisher          events: ``kind``, ``seq``, ``reason``, …
``{prefix}/plan``         queryable          request ``{planner, toolpath, theta0?, omega0?}``,
                                             reply: a plan file (``application/json``)
========================  =================  ==================================================

Threads. Zenoh calls the subscriber and the queryable on its own threads (zenoh-python runs
one Python thread per callback object). The toolpath callback reads the payload, stamps the
receive time, decodes it with :func:`scand.toolpath.decode_payload` right there (cheap, and
it keeps the loop free), and admits the result: appended, under the bus's lock, to the inbox
the loop reads, with exactly one ``loop.call_soon_threadsafe`` per sample to wake the loop
(:meth:`Bus.get` waiters and the listener set by :meth:`Bus.set_listener`). The loop takes
results with :meth:`Bus.get` or :meth:`Bus.drain`; :meth:`Bus.drain` sees a sample the moment
it is admitted, so a loop that holds its thread before a deadline can still poll it.
A plan query is handed to one worker thread (``scand-plan``) that decodes it,
calls the plan handler (planning may take a second) and replies: neither Zenoh's thread
nor the loop ever waits on a planner. :meth:`Bus.publish_state` and
:meth:`Bus.publish_event` are called on the loop; a Zenoh put with congestion control DROP
never waits on the network (a few µs).

Backpressure. The queue between Zenoh and the loop is bounded by ``queue_size`` items (a
location or a rejection is one item; an empty sample counts as one), counted from admission
in the Zenoh thread, so samples still in flight to the loop count too. A sample that does not
fit is rejected whole, before anything of it is accepted: the bus publishes a ``rejected``
event whose reason starts with ``"queue full"`` on ``{prefix}/events`` (from the Zenoh
thread, so a stalled loop cannot hold it back) and counts it; the loop never sees that
sample (its seqs show up later as a gap, reported ``not_measured`` by the path assembler).
Nothing once accepted is ever dropped: every admitted sample reaches :meth:`Bus.get` /
:meth:`Bus.drain` in arrival order. Zenoh's own thread never blocks on the loop.

Lifecycle: ``await bus.open()`` (opens the session in a worker thread: ``zenoh.open``
blocks), … ``await bus.close()`` (undeclares everything, waits for a running plan, closes
the session) — always before the event loop closes.
"""

from __future__ import annotations

import asyncio
import collections
import io
import math
import re
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Final, Literal, NamedTuple

import msgspec
import numpy as np
import structlog
import zenoh

from scand.config import ZenohConfig
from scand.daemon.zenoh_config import build_zenoh_config, check_tls_files
from scand.toolpath import (
    MAX_PAYLOAD_BYTES,
    Location,
    LocationError,
    Rejection,
    ToolpathError,
    decode_location,
    decode_payload,
    normalize_encoding,
    write_toolpath,
)

__all__ = [
    "MAX_PENDING_PLANS",
    "PLANNER_NAME_RE",
    "QUEUE_FULL",
    "Bus",
    "BusError",
    "BusKeys",
    "BusStats",
    "PlanHandler",
    "PlanRequest",
    "Received",
]

QUEUE_FULL: Final = "queue full"
"""How the reason of a sample rejected for lack of queue space begins."""

MAX_PENDING_PLANS: Final = 4
"""Plan queries held at once (one planning, the others waiting); more are answered "busy"."""

PLANNER_NAME_RE: Final = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
"""A planner name in a plan query: a plain identifier (never a module path)."""

_LOG_EVERY_S: Final = 1.0  # s, at most one "queue full" log line per this interval

Item = Location | Rejection


class BusError(RuntimeError):
    """The bus cannot do what it was asked: the session does not open, or it is not open."""


class Received(NamedTuple):
    """One toolpath sample as the loop receives it."""

    # decode_payload's result with the bus's Δt: one Location or Rejection per element, the
    # locations validated (the loop does not check them again)
    items: list[Item]
    t_received: float  # s, the bus clock when Zenoh handed the sample over
    key: str  # the sample's key expression
    encoding: str  # "json" or "msgpack"; the sample's Zenoh encoding when unsupported
    sample: int = 0  # the bus's number of the sample: 1, 2, 3, … (0: not from a bus)


class BusStats(NamedTuple):
    """Counters of a bus since it was built (a snapshot)."""

    samples: int  # toolpath samples received (all of them)
    accepted: int  # locations handed to the loop
    rejections: int  # Rejection items handed to the loop (decoding and validation)
    queue_full: int  # samples rejected whole because the queue was full
    queue_full_locations: int  # valid locations inside those samples
    depth: int  # items queued now (admitted, not yet taken by get/drain)
    max_depth: int  # largest depth seen, items
    plan_queries: int  # plan queries received
    plan_errors: int  # plan queries answered with an error reply
    published: int  # state records and events published


class BusKeys(NamedTuple):
    """The four Zenoh keys of one bus."""

    toolpath: str
    state: str
    events: str
    plan: str

    @classmethod
    def under(cls, prefix: str) -> BusKeys:
        """The keys under ``prefix``."""
        return cls(*(f"{prefix}/{name}" for name in cls._fields))


@dataclass(frozen=True)
class PlanRequest:
    """A decoded, validated plan query (SPEC section 4, ``{prefix}/plan``).

    ``toolpath`` obeys the toolpath-file rules (SPEC section 2): seq 0, 1, 2, … without gaps,
    one path id, nothing after ``end: true``; ``t`` checked against the bus's Δt.
    """

    planner: str  # planner plugin name (a plain identifier, not yet checked against the registry)
    toolpath: tuple[Location, ...]  # the locations, seq = index
    theta0: float = 0.0  # deg, table angle at step 0
    omega0: float = 0.0  # deg/s, table speed at step 0
    encoding: str = "json"  # the request's encoding, "json" or "msgpack"


PlanHandler = Callable[[PlanRequest], bytes]
"""``handler(request) -> plan file bytes`` (JSON); raises ``ValueError(reason)`` to refuse."""


class _PlanQuery(msgspec.Struct, forbid_unknown_fields=True):
    """The wire form of a plan query."""

    planner: str
    toolpath: list[msgspec.Raw]
    theta0: float = 0.0  # deg
    omega0: float = 0.0  # deg/s


class _BadRequestError(ValueError):
    """A plan query that cannot be decoded; the message is the reason."""


def _enc_hook(obj: Any) -> Any:
    """numpy scalars and arrays as plain numbers and lists."""
    if isinstance(obj, np.generic | np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot encode {type(obj).__name__} in a bus record")


_EncoderT = msgspec.json.Encoder | msgspec.msgpack.Encoder


def _encoder(encoding: str) -> _EncoderT:
    if encoding == "msgpack":
        return msgspec.msgpack.Encoder(enc_hook=_enc_hook)
    return msgspec.json.Encoder(enc_hook=_enc_hook)


_ZENOH_ENCODINGS = {"json": "application/json", "msgpack": "application/msgpack"}
_PLAN_DECODERS = {
    "json": msgspec.json.Decoder(_PlanQuery),
    "msgpack": msgspec.msgpack.Decoder(_PlanQuery),
}
_BACKTICKS = re.compile(r"`([^`]*)`")


def _name_sample(items: list[Item], number: int) -> list[Item]:
    """``items`` with every rejection's reason naming its sample: ``"sample 7: …"``, and in a
    sample of several elements ``"sample 7, element 2: …"`` (its 0-based position in the
    array), so an event says which sample was bad even when its seq could not be read."""
    if not any(isinstance(item, Rejection) for item in items):
        return items
    several = len(items) > 1
    out: list[Item] = []
    for item in items:
        if isinstance(item, Rejection):
            where = (f"sample {number}, element {item.index}" if several and item.index is not None
                     else f"sample {number}")
            item = msgspec.structs.replace(item, reason=f"{where}: {item.reason}")
        out.append(item)
    return out


def _msgspec_reason(err: Exception) -> str:
    text = _BACKTICKS.sub(r"\1", " ".join(str(err).split()))
    return text.replace(" - at $.", " at ").replace(" - at $", "")[:300]


class Bus:
    """The daemon's Zenoh bus (see the module docstring for threads and backpressure)."""

    def __init__(
        self,
        zcfg: ZenohConfig,
        prefix: str,
        *,
        dt: float,
        queue_size: int,
        max_payload_bytes: int = MAX_PAYLOAD_BYTES,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``zcfg``: the ``[zenoh]`` section; ``prefix``: the key prefix (``Config.key_prefix``);
        ``dt`` (s): Δt that locations' ``t`` is checked against; ``queue_size`` (items): bound of
        the queue to the loop; ``max_payload_bytes`` (bytes): largest toolpath sample or plan
        query; ``clock`` (s): stamps ``Received.t_received``, called on Zenoh's thread."""
        if not prefix or any(c in prefix for c in "*$?#") or "" in prefix.split("/"):
            raise ValueError(f"prefix must be a Zenoh key without wildcards, got {prefix!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be ≥ 1 item, got {queue_size}")
        if max_payload_bytes < 1:
            raise ValueError(f"max_payload_bytes must be ≥ 1, got {max_payload_bytes}")
        self.keys = BusKeys.under(prefix)
        self._zcfg = zcfg
        self._dt = dt
        self._queue_size = queue_size
        self._max_bytes = max_payload_bytes
        self._clock = clock
        self._encoding = zcfg.encoding
        self._encode = _encoder(zcfg.encoding).encode  # the loop's
        self._encode_zthread = _encoder(zcfg.encoding).encode  # Zenoh's thread's (queue full)
        self._log = structlog.get_logger("scand.daemon.bus").bind(prefix=prefix)

        # Shared with Zenoh's threads, under _lock.
        self._lock = threading.Lock()
        self._closing = False
        self._depth = 0  # items admitted and not yet taken by the loop
        self._stats = dict.fromkeys(BusStats._fields, 0)
        self._last_full_log = -math.inf  # s, clock of the last "queue full" log line
        self._numbered = 0  # toolpath samples numbered so far (the next one is this + 1)
        self._plans_pending = 0
        self._plan_handler: PlanHandler | None = None

        # The loop's side.
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready: asyncio.Event | None = None
        self._listener: Callable[[], None] | None = None

        # The inbox: appended by Zenoh's thread and taken by the loop, both under _lock.
        self._queue: collections.deque[Received] = collections.deque()

        # Zenoh entities (set by _open_sync on the io thread, cleared by _close_sync).
        self._io: ThreadPoolExecutor | None = None
        self._plan_pool: ThreadPoolExecutor | None = None
        self._session: zenoh.Session | None = None
        self._state_pub: zenoh.Publisher | None = None
        self._events_pub: zenoh.Publisher | None = None
        self._subscriber: zenoh.Subscriber[None] | None = None
        self._queryable: zenoh.Queryable[None] | None = None

    # ------------------------------------------------------------------ lifecycle

    @property
    def is_open(self) -> bool:
        """Whether the session is open and the entities are declared."""
        return self._subscriber is not None and not self._closing

    async def open(self) -> None:
        """Open the Zenoh session (in a worker thread) and declare the four entities.

        Raises :class:`~scand.config.ConfigError` for an unusable ``[zenoh]`` section (a TLS
        file missing, a value Zenoh refuses) and :class:`BusError` when the session does not
        open (a port in use, a client that reaches no router). After a failure, or a
        cancellation, call :meth:`close`.
        """
        if self._io is not None or self._closing:
            raise BusError("the bus was already opened; build a new one")
        check_tls_files(self._zcfg)
        config = build_zenoh_config(self._zcfg)
        self._loop = asyncio.get_running_loop()
        self._ready = asyncio.Event()
        self._io = ThreadPoolExecutor(1, thread_name_prefix="scand-bus")
        self._plan_pool = ThreadPoolExecutor(1, thread_name_prefix="scand-plan")
        try:
            await self._loop.run_in_executor(self._io, self._open_sync, config)
        except BaseException:
            await self.close()
            raise
        self._log.info("zenoh bus open", mode=self._zcfg.mode, listen=list(self._zcfg.listen),
                       connect=list(self._zcfg.connect), keys=list(self.keys))

    def _open_sync(self, config: zenoh.Config) -> None:
        """On the io thread: open the session; publishers and queryable before the
        subscriber, so a queue-full event can go out from the first sample on."""
        z = self._zcfg
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as err:
            where = f"mode {z.mode}, listen {list(z.listen)}, connect {list(z.connect)}"
            raise BusError(f"cannot open the Zenoh session ({where}): {err}") from None
        session = self._session
        encoding = _ZENOH_ENCODINGS[self._encoding]
        self._state_pub = session.declare_publisher(
            self.keys.state, encoding=encoding,
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA,
        )
        self._events_pub = session.declare_publisher(
            self.keys.events, encoding=encoding,
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH,
        )
        self._queryable = session.declare_queryable(self.keys.plan, self._on_query)
        self._subscriber = session.declare_subscriber(self.keys.toolpath, self._on_sample)

    async def close(self) -> None:
        """Undeclare everything and close the session; call it before the loop closes.

        Stops taking samples at once (what is already queued stays readable by
        :meth:`drain`), lets a running plan finish and reply (queued plan queries are answered
        "shutting down"), then closes the session. Idempotent.
        """
        with self._lock:
            self._closing = True
        io_pool = self._io
        if io_pool is None:
            return
        try:
            await asyncio.get_running_loop().run_in_executor(io_pool, self._close_sync)
        finally:
            io_pool.shutdown(wait=True)  # the io thread is idle now: returns at once
            self._io = None
            if self._ready is not None:
                self._ready.set()  # wake a waiting get()
            self._log.info("zenoh bus closed", **self.stats()._asdict())

    def _close_sync(self) -> None:
        """On the io thread: undeclare the inputs, drain the plan worker, undeclare the
        outputs, close the session. Each step is guarded so that the next one runs."""
        for name in ("_subscriber", "_queryable"):
            self._undeclare(name)
        if self._plan_pool is not None:
            self._plan_pool.shutdown(wait=True)
            self._plan_pool = None
        for name in ("_state_pub", "_events_pub"):
            self._undeclare(name)
        session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except zenoh.ZError as err:
                self._log.warning("zenoh session close failed", error=str(err))

    def _undeclare(self, name: str) -> None:
        entity = getattr(self, name)
        setattr(self, name, None)
        if entity is None:
            return
        try:
            entity.undeclare()
        except zenoh.ZError as err:
            self._log.warning("zenoh undeclare failed", entity=name.lstrip("_"), error=str(err))

    async def __aenter__(self) -> Bus:
        await self.open()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ toolpath (Zenoh side)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: stamp, number, decode, admit. Never raises into Zenoh."""
        t_received = self._clock()
        try:
            with self._lock:
                self._numbered += 1
                number = self._numbered
            items, encoding = self._decode_sample(sample)
            self._admit(Received(_name_sample(items, number), t_received,
                                 str(sample.key_expr), encoding, number))
        except Exception:  # a bug here must not kill Zenoh's thread or spam its log
            self._log.exception("toolpath sample handling failed")

    def _decode_sample(self, sample: zenoh.Sample) -> tuple[list[Item], str]:
        zenc = str(sample.encoding)
        if sample.kind != zenoh.SampleKind.PUT:
            return [Rejection(None, None, "a DELETE sample carries no location")], zenc
        encoding = normalize_encoding(zenc)
        if encoding is None:
            why = (f"unsupported encoding {zenc!r}: publish locations as application/json or "
                   "application/msgpack")
            return [Rejection(None, None, why)], zenc
        size = len(sample.payload)
        if size > self._max_bytes:  # checked before copying the payload out of Zenoh
            why = f"payload is {size} bytes, over the {self._max_bytes}-byte limit"
            return [Rejection(None, None, why)], encoding
        data = sample.payload.to_bytes()
        return decode_payload(data, encoding, dt=self._dt, max_bytes=self._max_bytes), encoding

    def _admit(self, received: Received) -> None:
        """Zenoh's thread: queue ``received`` for the loop, or reject it whole when full."""
        items = received.items
        n_loc = sum(isinstance(item, Location) for item in items)
        weight = max(1, len(items))
        with self._lock:
            if self._closing:
                return
            stats = self._stats
            stats["samples"] += 1
            sample_no = received.sample or stats["samples"]
            depth = self._depth
            if depth + weight <= self._queue_size:
                assert self._loop is not None
                # into the inbox first (inside the lock: in admission order), then the
                # wake-up: a loop woken by it always finds the sample
                self._queue.append(received)
                try:
                    self._loop.call_soon_threadsafe(self._wake)
                except RuntimeError:  # the loop is closed: close() was not awaited
                    self._queue.pop()
                    return
                self._depth = depth + weight
                stats["max_depth"] = max(stats["max_depth"], self._depth)
                stats["accepted"] += n_loc
                stats["rejections"] += len(items) - n_loc
                return
            stats["queue_full"] += 1
            stats["queue_full_locations"] += n_loc
            log_now = received.t_received - self._last_full_log >= _LOG_EVERY_S
            if log_now:
                self._last_full_log = received.t_received
            n_full = stats["queue_full"]
        self._report_queue_full(received, sample_no, depth, weight)
        if log_now:
            self._log.warning("toolpath queue full: samples rejected", rejected_so_far=n_full,
                              depth=depth, queue_size=self._queue_size)

    def _report_queue_full(self, received: Received, sample_no: int, depth: int,
                           weight: int) -> None:
        """Zenoh's thread: publish the ``rejected`` event of a sample that did not fit."""
        locs = [item for item in received.items if isinstance(item, Location)]
        what = f"sample {sample_no} ({len(locs)} location{'s' if len(locs) != 1 else ''})"
        if weight > self._queue_size:
            why = (f"{QUEUE_FULL}: {what} rejected; its {weight} items can never fit the "
                   f"{self._queue_size}-item queue")
        else:
            why = (f"{QUEUE_FULL}: {what} rejected; {depth} of {self._queue_size} queue items "
                   "in use (the loop is behind)")
        event = {
            "kind": "rejected",
            "seq": locs[0].seq if locs else None,
            "seq_last": locs[-1].seq if len(locs) > 1 else None,
            "path": locs[0].path if locs else None,
            "sample": sample_no,
            "reason": why,
        }
        pub = self._events_pub
        if pub is None:
            return
        try:
            pub.put(self._encode_zthread(event))
        except zenoh.ZError:  # closing: the publisher is going away
            return
        with self._lock:
            self._stats["published"] += 1

    # ------------------------------------------------------------------ toolpath (loop side)

    def set_listener(self, listener: Callable[[], None] | None) -> None:
        """Call ``listener()`` on the loop soon after each sample is admitted (it may
        :meth:`drain` at once); None removes it. One listener; the loop's thread only."""
        self._listener = listener

    def _wake(self) -> None:
        """The loop: a sample was admitted (it is in the inbox already)."""
        if self._ready is not None:
            self._ready.set()
        if self._listener is not None:
            self._listener()

    async def get(self, timeout: float | None = None) -> Received | None:
        """The next sample (arrival order), waiting at most ``timeout`` s (``None``: no
        limit); ``None`` when the time passes first or the bus is closed and empty."""
        if self._ready is None:
            raise BusError("the bus was never opened")
        loop = asyncio.get_running_loop()
        deadline = None if timeout is None else loop.time() + timeout
        while not self._queue:
            if self._io is None:  # closed (or closing) and empty
                return None
            self._ready.clear()
            remaining = None if deadline is None else deadline - loop.time()
            if remaining is not None and remaining <= 0:
                return None
            try:
                await asyncio.wait_for(self._ready.wait(), remaining)
            except TimeoutError:
                return None
        with self._lock:
            received = self._queue.popleft()
            self._depth -= max(1, len(received.items))
        return received

    def drain(self) -> list[Received]:
        """Every sample admitted by now, in arrival order (``[]`` when none); never waits.
        The loop's thread only (any time: it needs no turn of the event loop)."""
        if not self._queue:
            return []
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
            self._depth -= sum(max(1, len(r.items)) for r in out)
        return out

    def stats(self) -> BusStats:
        """A snapshot of the counters (safe from any thread)."""
        with self._lock:
            return BusStats(**{**self._stats, "depth": self._depth})

    # ------------------------------------------------------------------ state and events

    def has_subscribers(self, which: Literal["state", "events"]) -> bool:
        """Whether some subscriber matches ``{prefix}/state`` or ``{prefix}/events`` now
        (Zenoh's matching status: a put before it turns true reaches nobody)."""
        pub = self._state_pub if which == "state" else self._events_pub
        if pub is None:
            return False
        # zenoh-python 1.10 returns a MatchingStatus object here (always truthy), though its
        # stub says bool: read .matching.
        status: Any = pub.matching_status
        return bool(getattr(status, "matching", status))

    def publish_state(self, record: Mapping[str, Any] | msgspec.Struct) -> None:
        """Publish one state record (SPEC section 4) on ``{prefix}/state``: JSON, or msgpack
        when ``zenoh.encoding = "msgpack"``, with the matching Zenoh encoding. numpy values
        are written as numbers and lists. Never waits on the network (congestion DROP)."""
        self._put(self._state_pub, record)

    def publish_event(self, event: Mapping[str, Any] | msgspec.Struct) -> None:
        """Publish one event (a mapping or a struct such as :class:`scand.toolpath.Event`)
        on ``{prefix}/events``; it must have a ``kind``. Encoding as :meth:`publish_state`."""
        kind = event.get("kind") if isinstance(event, Mapping) else getattr(event, "kind", None)
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"an event needs a non-empty string 'kind', got {kind!r}")
        self._put(self._events_pub, event)

    def _put(self, pub: zenoh.Publisher | None, record: Any) -> None:
        if pub is None or self._closing:
            raise BusError("the bus is not open")
        payload = self._encode(record)
        try:
            pub.put(payload)
        except zenoh.ZError as err:
            raise BusError(f"zenoh put on {pub.key_expr} failed: {err}") from None
        with self._lock:
            self._stats["published"] += 1

    # ------------------------------------------------------------------ plan queryable

    def set_plan_handler(self, handler: PlanHandler | None) -> None:
        """Serve ``{prefix}/plan`` with ``handler(request) -> plan bytes`` (``None``: refuse
        plan queries). The handler runs in the bus's one plan worker thread — not on Zenoh's
        thread, not on the loop — one query at a time; it may take seconds. It raises
        ``ValueError(reason)`` to refuse a request (an unknown planner, a bad initial state);
        the reason goes back in the error reply."""
        with self._lock:
            self._plan_handler = handler

    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh's thread: hand the query to the plan worker, or answer "busy" at once."""
        try:
            with self._lock:
                self._stats["plan_queries"] += 1
                busy = self._closing or self._plans_pending >= MAX_PENDING_PLANS
                if not busy:
                    self._plans_pending += 1
            if busy:
                why = ("scand is shutting down" if self._closing else
                       f"busy: {MAX_PENDING_PLANS} plan queries already pending; retry later")
                self._reply_error(query, "busy", why)
                query.drop()
                return
            pool = self._plan_pool
            try:
                if pool is None:
                    raise RuntimeError("no plan worker")
                pool.submit(self._serve_plan, query)
            except RuntimeError:  # the pool shut down between the check and the submit
                with self._lock:
                    self._plans_pending -= 1
                self._reply_error(query, "busy", "scand is shutting down")
                query.drop()
        except Exception:
            self._log.exception("plan query handling failed")

    def _serve_plan(self, query: zenoh.Query) -> None:
        """The plan worker: decode, plan, reply (always exactly one reply, then drop)."""
        try:
            with self._lock:
                handler = self._plan_handler
            if self._closing:
                self._reply_error(query, "busy", "scand is shutting down")
                return
            if handler is None:
                self._reply_error(query, "unavailable", "this scand serves no plans")
                return
            try:
                request = self._decode_plan_query(query)
            except _BadRequestError as err:
                self._reply_error(query, "bad_request", str(err))
                return
            try:
                plan = handler(request)
            except ValueError as err:
                self._reply_error(query, "refused", str(err) or type(err).__name__)
                return
            except Exception as err:
                self._log.exception("plan handler failed", planner=request.planner)
                self._reply_error(query, "internal", f"{type(err).__name__}: {err}")
                return
            if not isinstance(plan, bytes | bytearray | memoryview):
                why = f"the plan handler returned {type(plan).__name__}, not bytes"
                self._reply_error(query, "internal", why)
                return
            self._reply(query, bytes(plan))
        except Exception:
            self._log.exception("plan query failed")
        finally:
            with self._lock:
                self._plans_pending -= 1
            query.drop()

    def _reply(self, query: zenoh.Query, plan: bytes) -> None:
        try:
            query.reply(self.keys.plan, plan, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as err:  # the querier gave up, or the session is closing
            self._log.warning("plan reply failed", error=str(err))

    def _reply_error(self, query: zenoh.Query, kind: str, reason: str) -> None:
        """An error reply: ``{"error": kind, "reason": reason}`` as JSON."""
        with self._lock:
            self._stats["plan_errors"] += 1
        payload = msgspec.json.encode({"error": kind, "reason": reason})
        try:
            query.reply_err(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as err:
            self._log.warning("plan error reply failed", error=str(err))

    def _decode_plan_query(self, query: zenoh.Query) -> PlanRequest:
        """The plan worker: the query's payload as a :class:`PlanRequest`; raises
        :class:`_BadRequestError` naming the first problem."""
        payload = query.payload
        usage = "send an object {planner, toolpath, theta0?, omega0?} as JSON or msgpack"
        if payload is None or len(payload) == 0:
            raise _BadRequestError(f"empty plan query: {usage}")
        zenc = str(query.encoding) if query.encoding is not None else "none"
        encoding = normalize_encoding(zenc)
        if encoding is None:
            raise _BadRequestError(f"unsupported encoding {zenc!r}: {usage}")
        if len(payload) > self._max_bytes:
            raise _BadRequestError(f"plan query is {len(payload)} bytes, over the "
                              f"{self._max_bytes}-byte limit")
        try:
            msg = _PLAN_DECODERS[encoding].decode(payload.to_bytes())
        except msgspec.ValidationError as err:
            raise _BadRequestError(f"invalid plan query: {_msgspec_reason(err)}") from None
        except (msgspec.DecodeError, RecursionError) as err:
            raise _BadRequestError(f"malformed {encoding}: {_msgspec_reason(err)}") from None
        if not PLANNER_NAME_RE.match(msg.planner):
            raise _BadRequestError(f"planner must be a plain identifier (a registered planner "
                              f"name, at most 64 characters), got {msg.planner[:80]!r}")
        for name, unit in (("theta0", "deg"), ("omega0", "deg/s")):
            if not math.isfinite(getattr(msg, name)):
                raise _BadRequestError(f"{name} must be a finite number of {unit}")
        locations = []
        for i, raw in enumerate(msg.toolpath):
            try:
                locations.append(decode_location(raw, encoding=encoding, dt=self._dt))
            except LocationError as err:
                raise _BadRequestError(f"toolpath[{i}]: {err.reason}") from None
        if not locations:
            raise _BadRequestError("toolpath is empty: give at least one location")
        try:  # the toolpath-file rules (seq 0, 1, 2 …, one path id, nothing after the end),
            # from their one implementation; the written bytes are thrown away
            write_toolpath(io.BytesIO(), locations, dt=self._dt)
        except ToolpathError as err:
            raise _BadRequestError(f"toolpath[{err.line - 1}]: {err.reason}") from None
        return PlanRequest(msg.planner, tuple(locations), msg.theta0, msg.omega0, encoding)
