"""The Zenoh bus and its session config, against real Zenoh sessions on loopback.

Every test that talks opens the bus (a peer listening on a free 127.0.0.1 port, scouting
off) and a second session (a peer that listens nowhere and connects to it) playing the
scan-path generator and the observers. Waits are on conditions — a publisher's or querier's
matching status, a counter, a received sample — with a deadline, never fixed sleeps. Every
session is closed; an autouse fixture fails a test that leaves a bus, plan or Zenoh callback
thread behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import statistics
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import linkutil
import msgspec
import numpy as np
import pytest
import zenoh

from scand.config import ConfigError, TlsConfig, ZenohConfig
from scand.daemon import realtime
from scand.daemon import zenoh_config as zc
from scand.daemon.bus import (
    MAX_PENDING_PLANS,
    QUEUE_FULL,
    Bus,
    BusError,
    BusKeys,
    PlanRequest,
    Received,
)
from scand.daemon.zenoh_config import free_loopback_port as free_port
from scand.toolpath import Event, Location, Rejection, encode_location, encode_payload

PREFIX = "scand/test"
KEYS = BusKeys.under(PREFIX)
WAIT_S = 5.0  # s, longest any condition may take before the test fails
JSON = "application/json"
MSGPACK = "application/msgpack"


# ------------------------------------------------------------------------ helpers


def loc(seq: int, **kw: Any) -> Location:
    return Location(seq=seq, xyz=[10.0, -40.0, 50.0 + seq], ypr=[0.0, 100.0, 90.0], **kw)


def _bus_threads() -> set[threading.Thread]:
    """The bus's workers and zenoh-python's callback threads ("Thread-N (pyo3-closure)")."""
    return {t for t in threading.enumerate() if t.name.startswith("scand-") or "pyo3" in t.name}


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Fail a test that leaves a bus worker or a Zenoh callback thread running."""
    before = _bus_threads()
    yield
    deadline = time.monotonic() + WAIT_S
    while (left := _bus_threads() - before) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not left, f"threads left running: {sorted(t.name for t in left)}"


async def wait_until(cond: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    """Poll ``cond`` on the loop until it holds; fail after ``timeout`` s (this file's
    deadline for :func:`linkutil.wait_until`)."""
    await linkutil.wait_until(cond, what, timeout)


def other_session(port: int) -> zenoh.Session:
    """The second session: a peer that listens nowhere and connects to the bus.

    ``scouting/delay`` 0: a peer's ``zenoh.open`` otherwise often waits up to 500 ms for its
    peers before returning; the tests wait for matching status instead."""
    config = zc.build_zenoh_config(ZenohConfig(listen=(), connect=(f"tcp/127.0.0.1:{port}",)))
    config.insert_json5("scouting/delay", "0")
    return zenoh.open(config)


@contextlib.asynccontextmanager
async def bus_pair(
    *, encoding: str = "json", queue_size: int = 1000
) -> AsyncIterator[tuple[Bus, zenoh.Session]]:
    """An open bus and a second session connected to it; both closed afterwards."""
    port = free_port()
    zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",), encoding=encoding)  # type: ignore[arg-type]
    bus = Bus(zcfg, PREFIX, dt=0.1, queue_size=queue_size)
    await bus.open()
    try:
        other = other_session(port)
        try:
            yield bus, other
        finally:
            other.close()
    finally:
        await bus.close()


class Collector:
    """A subscriber callback of the second session: keeps (encoding, payload bytes)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.samples.append((str(sample.encoding), sample.payload.to_bytes()))


def matched(entity: zenoh.Publisher | zenoh.Querier) -> bool:
    """Whether ``entity`` has a remote match. zenoh-python 1.10 returns a ``MatchingStatus``
    object, always truthy, from ``matching_status`` (its stub says bool): read ``.matching``."""
    status: Any = entity.matching_status
    return bool(status.matching)


async def subscribe(other: zenoh.Session, key: str, bus: Bus) -> tuple[zenoh.Subscriber[None],
                                                                  Collector]:
    """A subscriber of the second session on the bus's state or events key, once the bus's
    publisher matches it."""
    collector = Collector()
    sub = other.declare_subscriber(key, collector)
    which = "state" if key == KEYS.state else "events"
    await wait_until(lambda: bus.has_subscribers(which), f"the {which} subscriber")
    return sub, collector


async def toolpath_publisher(other: zenoh.Session) -> zenoh.Publisher:
    """A publisher on the toolpath key, once the bus's subscriber matches it."""
    pub = other.declare_publisher(KEYS.toolpath)
    await wait_until(lambda: matched(pub), "the bus's toolpath subscriber")
    return pub


async def next_received(bus: Bus) -> Received:
    received = await bus.get(timeout=WAIT_S)
    assert received is not None, "no sample reached the loop"
    return received


async def plan_query(other: zenoh.Session, payload: bytes | None,
                     encoding: str | None = JSON) -> tuple[str, Any]:
    """One plan query; ``("ok", (encoding, bytes))`` or ``("err", decoded JSON)``."""
    querier = other.declare_querier(KEYS.plan, timeout=WAIT_S)
    try:
        await wait_until(lambda: matched(querier), "the bus's plan queryable")

        def ask() -> list[zenoh.Reply]:
            return list(querier.get(payload=payload, encoding=encoding))

        replies = await asyncio.to_thread(ask)
    finally:
        querier.undeclare()
    assert len(replies) == 1, replies
    reply = replies[0]
    if reply.ok is not None:
        return "ok", (str(reply.ok.encoding), reply.ok.payload.to_bytes())
    assert reply.err is not None
    assert str(reply.err.encoding) == JSON
    return "err", json.loads(reply.err.payload.to_bytes())


# ------------------------------------------------------------------ zenoh config


def _json(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


def test_default_config_is_loopback_peer_without_scouting() -> None:
    config = zc.build_zenoh_config(ZenohConfig())
    assert _json(config, "mode") == "peer"
    assert _json(config, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _json(config, "connect/endpoints") == []
    assert _json(config, "scouting/multicast/enabled") is False
    assert _json(config, "scouting/gossip/enabled") is False
    assert set(_json(config, "transport/link/tls").values()) == {None}
    keys = [e.zenoh_key for e in zc.zenoh_config_entries(ZenohConfig())]
    assert keys == ["mode", "listen/endpoints", "connect/endpoints",
                    "scouting/multicast/enabled", "scouting/gossip/enabled"]


def test_empty_listen_means_none_not_zenohs_default() -> None:
    config = zc.build_zenoh_config(ZenohConfig(listen=(), connect=("tcp/127.0.0.1:1",)))
    assert _json(config, "listen/endpoints") == []
    assert _json(config, "connect/endpoints") == ["tcp/127.0.0.1:1"]


def test_mode_and_scouting_follow_the_config() -> None:
    cfg = ZenohConfig(mode="router", multicast_scouting=True, gossip_scouting=True)
    config = zc.build_zenoh_config(cfg)
    assert _json(config, "mode") == "router"
    assert _json(config, "scouting/multicast/enabled") is True
    assert _json(config, "scouting/gossip/enabled") is True


def test_mutual_tls_settings() -> None:
    tls = TlsConfig(root_ca="/etc/scand/ca.pem", cert="/etc/scand/node.pem",
                    key="/etc/scand/node.key", mutual=True)
    cfg = ZenohConfig(listen=("tls/127.0.0.1:7448",), connect=("tls/127.0.0.1:7449",), tls=tls)
    section = _json(zc.build_zenoh_config(cfg), "transport/link/tls")
    assert section["root_ca_certificate"] == "/etc/scand/ca.pem"
    assert section["listen_certificate"] == "/etc/scand/node.pem"
    assert section["listen_private_key"] == "/etc/scand/node.key"
    assert section["connect_certificate"] == "/etc/scand/node.pem"
    assert section["connect_private_key"] == "/etc/scand/node.key"
    assert section["enable_mtls"] is True


def test_server_only_tls_settings() -> None:
    tls = TlsConfig(cert="/c.pem", key="/k.pem")
    section = _json(zc.build_zenoh_config(ZenohConfig(listen=("tls/127.0.0.1:7448",), tls=tls)),
                    "transport/link/tls")
    assert section["listen_certificate"] == "/c.pem"
    assert section["listen_private_key"] == "/k.pem"
    assert section["root_ca_certificate"] is None
    assert section["connect_certificate"] is None
    assert section["enable_mtls"] is False


def test_a_key_zenoh_refuses_names_the_scand_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(zc.TLS_KEYS, "root_ca", "transport/link/tls/root_ca")  # a typo
    with pytest.raises(ConfigError) as info:
        zc.build_zenoh_config(ZenohConfig(tls=TlsConfig(root_ca="/ca.pem")), source="x.toml")
    err = info.value
    assert err.key == "zenoh.tls.root_ca"
    assert "transport/link/tls/root_ca" in err.reason
    assert "unknown key" in err.reason
    assert str(err).startswith("x.toml: zenoh.tls.root_ca: ")


def test_a_value_zenoh_refuses_names_the_scand_key() -> None:
    cfg = msgspec.structs.replace(ZenohConfig(), listen=("nonsense",))  # bypasses validation
    with pytest.raises(ConfigError) as info:
        zc.build_zenoh_config(cfg)
    assert info.value.key == "zenoh.listen"
    assert "<protocol>/<address>" in info.value.reason


def test_missing_tls_file_names_the_key(tmp_path: Any) -> None:
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    zc.check_tls_files(ZenohConfig(tls=TlsConfig(root_ca=str(ca))))
    tls = TlsConfig(root_ca=str(ca), cert=str(tmp_path / "no.pem"), key=str(ca))
    with pytest.raises(ConfigError) as info:
        zc.check_tls_files(ZenohConfig(tls=tls))
    assert info.value.key == "zenoh.tls.cert"
    assert "no such file" in info.value.reason


# ------------------------------------------------------------------ construction


@pytest.mark.parametrize(
    ("prefix", "kw"),
    [("scand/*", {}), ("", {}), ("a//b", {}), (PREFIX, {"dt": 0.0}),
     (PREFIX, {"queue_size": 0}), (PREFIX, {"max_payload_bytes": 0})],
)
def test_bad_arguments_are_refused(prefix: str, kw: dict[str, Any]) -> None:
    args: dict[str, Any] = {"dt": 0.1, "queue_size": 10, **kw}
    with pytest.raises(ValueError):  # noqa: PT011 - each case has its own message
        Bus(ZenohConfig(), prefix, **args)


def test_keys_sit_under_the_prefix() -> None:
    assert Bus(ZenohConfig(), "scand/cell7", dt=0.1, queue_size=1).keys == BusKeys(
        "scand/cell7/toolpath", "scand/cell7/state", "scand/cell7/events", "scand/cell7/plan")


async def test_open_fails_clearly_when_the_port_is_taken() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        bus = Bus(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)), PREFIX, dt=0.1, queue_size=1)
        with pytest.raises(BusError, match="cannot open the Zenoh session"):
            await bus.open()
    assert not bus.is_open
    with pytest.raises(BusError):
        bus.publish_state({"tick": 0})


# ------------------------------------------------------------------ toolpath


async def test_locations_json_batch_and_msgpack_reach_the_loop() -> None:
    async with bus_pair() as (bus, other):
        pub = await toolpath_publisher(other)
        t0 = time.monotonic()
        pub.put(encode_location(loc(0)), encoding=JSON)
        pub.put(encode_payload([loc(1), loc(2, T=None)]), encoding=JSON)
        pub.put(encode_location(loc(3, end=True), "msgpack"), encoding=MSGPACK)

        one, batch, packed = [await next_received(bus) for _ in range(3)]
        assert one.items == [loc(0)]
        assert one.encoding == "json"
        assert one.key == KEYS.toolpath
        assert t0 <= one.t_received <= time.monotonic()
        assert batch.items == [loc(1), loc(2)]
        assert packed.items == [loc(3, end=True)]
        assert packed.encoding == "msgpack"
        stats = bus.stats()
        assert (stats.samples, stats.accepted, stats.rejections) == (3, 4, 0)
        assert stats.depth == 0
        assert bus.drain() == []


async def test_bad_samples_become_rejections_with_reasons() -> None:
    async with bus_pair() as (bus, other):
        pub = await toolpath_publisher(other)
        pub.put(b'{"seq": 0, "xyz": [1, 2', encoding=JSON)  # malformed
        pub.put(b'{"seq": 1, "xyz": [1, 2, 3], "ypr": [0, NaN, 0]}', encoding=JSON)
        pub.put(encode_location(loc(2)), encoding="text/plain")  # wrong encoding
        pub.put(encode_location(loc(3)))  # no encoding: zenoh/bytes
        good, bad = encode_location(loc(4)), b'{"seq": 5, "xyz": [1, 2, 3]}'
        pub.put(b"[" + good + b"," + bad + b"]", encoding=JSON)
        pub.delete()

        received = [await next_received(bus) for _ in range(6)]
        reasons = [[i.reason for i in r.items if isinstance(i, Rejection)] for r in received]
        assert "malformed JSON" in reasons[0][0]
        assert "NaN" in reasons[1][0]
        assert "text/plain" in reasons[2][0]
        assert received[2].encoding == "text/plain"
        assert "zenoh/bytes" in reasons[3][0]
        assert received[4].items[0] == loc(4)
        assert received[4].items[1] == Rejection(
            1, 5, "sample 5, element 1: xyz given without ypr; give both, or T")
        assert "DELETE" in reasons[5][0]
        stats = bus.stats()
        assert (stats.samples, stats.accepted, stats.rejections) == (6, 1, 6)


async def test_oversized_payload_is_rejected_before_decoding() -> None:
    port = free_port()
    bus = Bus(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)), PREFIX, dt=0.1, queue_size=10,
              max_payload_bytes=100)
    await bus.open()
    other = other_session(port)
    try:
        pub = await toolpath_publisher(other)
        pub.put(encode_payload([loc(i) for i in range(5)]), encoding=JSON)
        (rejection,) = (await next_received(bus)).items
        assert isinstance(rejection, Rejection)
        assert "over the 100-byte limit" in rejection.reason
    finally:
        other.close()
        await bus.close()


async def test_full_queue_rejects_whole_samples_and_counts() -> None:
    async with bus_pair(queue_size=2) as (bus, other):
        sub, events = await subscribe(other, KEYS.events, bus)
        try:
            pub = await toolpath_publisher(other)
            for seq in range(3):  # the loop takes nothing meanwhile
                pub.put(encode_location(loc(seq)), encoding=JSON)
            await wait_until(lambda: bus.stats().samples == 3, "three samples")
            await wait_until(lambda: len(events.samples) == 1, "the queue-full event")

            stats = bus.stats()
            assert (stats.accepted, stats.queue_full, stats.queue_full_locations) == (2, 1, 1)
            assert stats.depth == stats.max_depth == 2
            encoding, payload = events.samples[0]
            assert encoding == JSON
            event = json.loads(payload)
            assert event["kind"] == "rejected"
            assert event["seq"] == 2
            assert event["sample"] == 3
            assert event["reason"].startswith(QUEUE_FULL)

            # Nothing accepted is lost: both admitted samples are there, in order.
            assert [r.items for r in bus.drain()] == [[loc(0)], [loc(1)]]
            assert bus.stats().depth == 0
            pub.put(encode_payload([loc(3), loc(4), loc(5)]), encoding=JSON)  # 3 > 2 items
            pub.put(encode_location(loc(3)), encoding=JSON)
            assert (await next_received(bus)).items == [loc(3)]
            await wait_until(lambda: len(events.samples) == 2, "the second queue-full event")
            event = json.loads(events.samples[1][1])
            assert (event["seq"], event["seq_last"]) == (3, 5)
            assert "can never fit" in event["reason"]
            assert bus.stats().queue_full == 2
        finally:
            sub.undeclare()


async def test_get_times_out_with_none() -> None:
    async with bus_pair() as (bus, _other):
        t0 = time.monotonic()
        assert await bus.get(timeout=0.05) is None
        assert 0.04 <= time.monotonic() - t0 < 1.0


# ------------------------------------------------------------------ state and events


@pytest.mark.parametrize(("encoding", "mime", "decode"), [
    ("json", JSON, msgspec.json.decode),
    ("msgpack", MSGPACK, msgspec.msgpack.decode),
])
async def test_state_and_events_reach_a_subscriber(
    encoding: str, mime: str, decode: Callable[[bytes], Any]
) -> None:
    async with bus_pair(encoding=encoding) as (bus, other):
        (s_sub, state), (e_sub, events) = [await subscribe(other, key, bus)
                                           for key in (KEYS.state, KEYS.events)]
        published = bus.stats().published
        try:
            record = {"tick": 812, "t": 81.2, "seq": 57, "theta": 43.1, "omega": 4.2,
                      "alpha": -1.5, "theta_measured": None,
                      "q": np.array([1.0, -2.0, 3.0, 0.5, 45.0, 90.0]),
                      "planner": "ray_shooting", "fallback": False, "missed": np.False_}
            bus.publish_state(record)
            bus.publish_event({"kind": "fallback", "seq": 57, "reason": "deadline missed"})
            bus.publish_event(Event("not_measured", 7, "seqs 7–8 not measured", seq_last=8))
            await wait_until(lambda: state.samples and len(events.samples) == 2, "the records")
        finally:
            s_sub.undeclare()
            e_sub.undeclare()
        (s_enc, s_payload), (e_enc, e_payload) = state.samples[0], events.samples[0]
        assert s_enc == e_enc == mime
        got = decode(s_payload)
        assert got["q"] == [1.0, -2.0, 3.0, 0.5, 45.0, 90.0]
        assert got["tick"] == 812
        assert got["missed"] is False
        assert decode(e_payload) == {"kind": "fallback", "seq": 57, "reason": "deadline missed"}
        assert decode(events.samples[1][1]) == {"kind": "not_measured", "seq": 7, "path": None,
                                                "reason": "seqs 7–8 not measured", "seq_last": 8}
        assert bus.stats().published == published + 3
        with pytest.raises(ValueError, match="kind"):
            bus.publish_event({"seq": 1, "reason": "no kind"})


async def test_publishing_takes_microseconds() -> None:
    async with bus_pair() as (bus, other):
        sub, state = await subscribe(other, KEYS.state, bus)
        try:
            record = {"tick": 0, "theta": 1.0, "q": [0.0] * 6, "acks": {"table": True}}
            times = []
            for tick in range(200):
                record["tick"] = tick
                t0 = time.perf_counter()
                bus.publish_state(record)
                times.append(time.perf_counter() - t0)
            await wait_until(lambda: len(state.samples) == 200, "200 state records")
        finally:
            sub.undeclare()
        median_us = statistics.median(times) * 1e6
        print(f"\npublish_state: median {median_us:.1f} µs, max {max(times) * 1e6:.1f} µs")
        assert median_us < 5000


# ------------------------------------------------------------------ plan queryable


def _plan_body(**kw: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"planner": "ray_shooting",
                            "toolpath": [msgspec.to_builtins(loc(i)) for i in range(3)]}
    body.update(kw)
    return body


async def test_plan_query_answers_with_the_handlers_bytes() -> None:
    seen: list[tuple[PlanRequest, str]] = []

    def handler(request: PlanRequest) -> bytes:
        seen.append((request, threading.current_thread().name))
        return b'{"format": "scand.plan/1", "steps": []}'

    async with bus_pair() as (bus, other):
        bus.set_plan_handler(handler)
        body = _plan_body(theta0=10.0, omega0=-2.5)
        kind, (encoding, payload) = await plan_query(other, msgspec.json.encode(body))
        assert kind == "ok"
        assert encoding == JSON
        assert payload == b'{"format": "scand.plan/1", "steps": []}'
        request, thread = seen[0]
        assert request.planner == "ray_shooting"
        assert request.toolpath == (loc(0), loc(1), loc(2))
        assert (request.theta0, request.omega0, request.encoding) == (10.0, -2.5, "json")
        assert thread.startswith("scand-plan")  # a worker: neither Zenoh's thread nor the loop

        kind, _ = await plan_query(other, msgspec.msgpack.encode(_plan_body()), MSGPACK)
        assert kind == "ok"
        assert seen[1][0].encoding == "msgpack"
        assert (seen[1][0].theta0, seen[1][0].omega0) == (0.0, 0.0)
        assert bus.stats().plan_queries == 2


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two CPUs and Linux affinity calls")
async def test_a_plan_worker_started_after_keep_off_runs_off_the_loops_cpu() -> None:
    """The daemon moves Zenoh's threads off the loop's CPU (daemon.cpu): the plan worker,
    started by Zenoh's thread at the first query, then inherits their CPUs, not the loop's."""
    allowed = os.sched_getaffinity(0)
    cpu = max(allowed)
    seen: list[set[int]] = []

    def handler(request: PlanRequest) -> bytes:
        seen.append(os.sched_getaffinity(0))
        return b'{"format": "scand.plan/1", "steps": []}'

    async with bus_pair() as (bus, other):
        bus.set_plan_handler(handler)
        kept = realtime.keep_off(cpu, {threading.get_native_id()})  # the loop's thread stays
        try:
            kind, _ = await plan_query(other, msgspec.json.encode(_plan_body()))
        finally:
            realtime.give_back(kept)
    assert kind == "ok"
    assert seen == [allowed - {cpu}]


def _refuse(request: PlanRequest) -> bytes:
    raise ValueError(f"unknown planner {request.planner!r}")


@pytest.mark.parametrize(("payload", "encoding", "error", "words"), [
    (_plan_body(planner="os.path"), JSON, "bad_request", "plain identifier"),
    (_plan_body(planner="plugins.dijkstra:Dijkstra"), JSON, "bad_request", "plain identifier"),
    (b'{"planner": "x", "toolpath": [', JSON, "bad_request", "malformed json"),
    ({"planner": "ray_shooting"}, JSON, "bad_request", "missing required field toolpath"),
    (_plan_body(extra=1), JSON, "bad_request", "unknown field extra"),
    (_plan_body(toolpath=[]), JSON, "bad_request", "toolpath is empty"),
    (_plan_body(toolpath=[msgspec.to_builtins(loc(0)), msgspec.to_builtins(loc(2))]), JSON,
     "bad_request", "toolpath[1]: seq 2 jumps"),
    (_plan_body(toolpath=[{"seq": 0, "xyz": [1, 2, 3]}]), JSON, "bad_request", "toolpath[0]"),
    (_plan_body(), "text/plain", "bad_request", "unsupported encoding 'text/plain'"),
    (None, JSON, "bad_request", "empty plan query"),
    (_plan_body(planner="nope"), JSON, "refused", "unknown planner 'nope'"),
])
async def test_bad_plan_queries_get_an_error_reply(
    payload: Any, encoding: str, error: str, words: str
) -> None:
    async with bus_pair() as (bus, other):
        bus.set_plan_handler(_refuse if error == "refused" else lambda _r: b"{}")
        data = payload if payload is None or isinstance(payload, bytes) else (
            msgspec.json.encode(payload))
        kind, answer = await plan_query(other, data, encoding)
        assert kind == "err"
        assert answer["error"] == error
        assert words in answer["reason"]
        assert bus.stats().plan_errors == 1


async def test_plan_query_without_a_handler_is_refused() -> None:
    async with bus_pair() as (_bus, other):
        kind, answer = await plan_query(other, msgspec.json.encode(_plan_body()))
        assert (kind, answer["error"]) == ("err", "unavailable")


async def test_a_slow_plan_does_not_block_the_loop_or_the_toolpath() -> None:
    release = threading.Event()

    def slow(_request: PlanRequest) -> bytes:
        release.wait(WAIT_S)
        return b"{}"

    async with bus_pair() as (bus, other):
        bus.set_plan_handler(slow)
        query = asyncio.ensure_future(plan_query(other, msgspec.json.encode(_plan_body())))
        await wait_until(lambda: bus.stats().plan_queries == 1, "the plan query")
        pub = await toolpath_publisher(other)
        pub.put(encode_location(loc(0)), encoding=JSON)
        assert (await next_received(bus)).items == [loc(0)]  # while the planner works
        release.set()
        assert (await query)[0] == "ok"


async def test_too_many_pending_plan_queries_are_answered_busy() -> None:
    release = threading.Event()

    def slow(_request: PlanRequest) -> bytes:
        release.wait(WAIT_S)
        return b"{}"

    async with bus_pair() as (bus, other):
        bus.set_plan_handler(slow)
        body = msgspec.json.encode(_plan_body())
        n = MAX_PENDING_PLANS + 1
        queries = [asyncio.ensure_future(plan_query(other, body)) for _ in range(n)]
        await wait_until(lambda: bus.stats().plan_errors == 1, "the busy reply")
        release.set()
        answers = await asyncio.gather(*queries)
        busy = [a for kind, a in answers if kind == "err"]
        assert len(busy) == 1
        assert busy[0]["error"] == "busy"
        assert sum(kind == "ok" for kind, _ in answers) == MAX_PENDING_PLANS


async def test_close_lets_a_running_plan_reply_and_refuses_queued_ones() -> None:
    started, release = threading.Event(), threading.Event()

    def slow(_request: PlanRequest) -> bytes:
        started.set()
        release.wait(WAIT_S)
        return b'{"format": "scand.plan/1"}'

    port = free_port()
    bus = Bus(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)), PREFIX, dt=0.1, queue_size=10)
    await bus.open()
    other = other_session(port)
    try:
        bus.set_plan_handler(slow)
        body = msgspec.json.encode(_plan_body())
        running = asyncio.ensure_future(plan_query(other, body))
        await wait_until(started.is_set, "the first plan to start")
        queued = asyncio.ensure_future(plan_query(other, body))
        await wait_until(lambda: bus.stats().plan_queries == 2, "the second query")
        closing = asyncio.ensure_future(bus.close())
        await wait_until(lambda: not bus.is_open, "the bus to start closing")
        release.set()
        await closing
        assert (await running) == ("ok", (JSON, b'{"format": "scand.plan/1"}'))
        kind, answer = await queued
        assert (kind, answer["error"]) == ("err", "busy")
        assert "shutting down" in answer["reason"]
    finally:
        other.close()
        await bus.close()


# ------------------------------------------------------------------ latency and shutdown


async def test_latency_from_put_to_the_loop() -> None:
    async with bus_pair() as (bus, other):
        pub = await toolpath_publisher(other)
        payloads = [encode_location(loc(i)) for i in range(300)]
        latencies = []
        for data in payloads:
            t0 = time.perf_counter()
            pub.put(data, encoding=JSON)
            received = await bus.get(timeout=WAIT_S)
            latencies.append(time.perf_counter() - t0)
            assert received is not None
        latencies = sorted(latencies[20:])  # after warm-up
        median_ms = statistics.median(latencies) * 1e3
        p99_ms = latencies[int(0.99 * (len(latencies) - 1))] * 1e3
        print(f"\nput → loop latency: median {median_ms:.3f} ms, p99 {p99_ms:.3f} ms, "
              f"max {latencies[-1] * 1e3:.3f} ms (target: median < 1 ms, p99 < 3 ms)")
        assert median_ms < 50


def test_close_leaves_no_thread_writing_to_a_closed_loop(capfd: pytest.CaptureFixture[str]) -> None:
    """Samples keep coming while the bus closes and after its loop is gone: nothing logs
    "Event loop is closed", and no Zenoh callback thread survives."""
    port = free_port()
    stop = threading.Event()
    other = other_session(port)
    pub = other.declare_publisher(KEYS.toolpath)
    payload = encode_location(loc(0))

    def flood() -> None:
        while not stop.is_set():
            pub.put(payload, encoding=JSON)
            time.sleep(0.0002)

    async def scenario() -> None:
        bus = Bus(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)), PREFIX, dt=0.1,
                  queue_size=100)
        await bus.open()
        await wait_until(lambda: matched(pub), "the bus's toolpath subscriber")
        await wait_until(lambda: bus.stats().samples >= 20, "samples from the flood")
        await bus.close()
        assert not bus.is_open
        drained = bus.drain()  # everything admitted is still there after close
        assert sum(len(r.items) for r in drained) == bus.stats().accepted > 0
        assert await bus.get(timeout=1.0) is None

    flooder = threading.Thread(target=flood, name="flood")
    flooder.start()
    try:
        asyncio.run(scenario())
        deadline = time.monotonic() + WAIT_S
        while matched(pub) and time.monotonic() < deadline:
            time.sleep(0.001)
        assert not matched(pub)
        time.sleep(0.05)  # keep flooding after the loop is closed: nobody may react
    finally:
        stop.set()
        flooder.join()
        pub.undeclare()
        other.close()
    out, err = capfd.readouterr()
    assert "Event loop is closed" not in out + err
    assert "Traceback" not in out + err
