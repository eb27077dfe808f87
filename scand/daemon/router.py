"""A Zenoh router in this process: the hub of a plant network with many cells (``scand router``).

eclipse-zenoh's Python package ships no ``zenohd`` binary, but a session opened in mode
``router`` is a router: clients and peers that connect to it reach each other through it.
:func:`router_config` builds its ``zenoh.Config``, :func:`open_router` opens it (blocking),
and :func:`serve_router` runs one until an ``asyncio.Event`` is set, logging every node that
connects or leaves (structlog, logger ``scand.router``).

The config is explicit, like the daemon's (:mod:`scand.daemon.zenoh_config`): mode
``router``, listening on the given endpoints (default ``tcp/127.0.0.1:7447``, loopback
only), connecting to the given endpoints (another router, for a mesh of routers; default
none), multicast and gossip scouting off, and ``scouting/delay`` 0 (the session opens at once
instead of waiting 500 ms for scouting answers). A Zenoh JSON5 config file may come first:
its settings stand (TLS, access control, timeouts …), except that the mode is always
``router``, the endpoints given here replace the file's, and what it leaves unset among the
listen endpoints, the scouting switches and ``scouting/delay`` takes the values above.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import structlog
import zenoh

from scand.config import ConfigError, ZenohConfig, _endpoint_problem
from scand.daemon.zenoh_config import _zenoh_reason, zenoh_config_entries

__all__ = [
    "DEFAULT_LISTEN",
    "RouterError",
    "RouterStats",
    "listen_endpoints",
    "open_router",
    "router_config",
    "serve_router",
]

T = TypeVar("T")

DEFAULT_LISTEN: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
"""Where the router listens when neither ``--listen`` nor the config file says: loopback
only, on Zenoh's usual router port."""

_SOURCE = "scand router"  # names the command line in errors


class RouterError(RuntimeError):
    """The router's session does not open (an endpoint in use, an address not on this host)."""


def _check_endpoints(endpoints: Sequence[str], flag: str) -> None:
    for i, endpoint in enumerate(endpoints):
        if (why := _endpoint_problem(endpoint)) is not None:
            raise ConfigError(_SOURCE, f"{flag}[{i}]", why)


def _insert(config: zenoh.Config, key: str, value: Any, source: str, name: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        raise ConfigError(source, name, f"Zenoh refused {key} = {json.dumps(value)}: "
                                        f"{_zenoh_reason(err)}") from None


def _load_file(path: str | os.PathLike[str]) -> zenoh.Config:
    source = os.fspath(path)
    if not os.path.isfile(source):
        raise ConfigError(source, "file", "no such file")
    try:
        return zenoh.Config.from_file(source)
    except zenoh.ZError as err:
        raise ConfigError(source, "json5", _zenoh_reason(err)) from None


def router_config(listen: Sequence[str] = (), *, connect: Sequence[str] = (),
                  config_file: str | os.PathLike[str] | None = None) -> zenoh.Config:
    """The ``zenoh.Config`` of a router (see the module docstring).

    ``listen``: endpoints ``proto/address`` to accept connections on (empty: the file's, else
    :data:`DEFAULT_LISTEN`); ``connect``: endpoints of other routers (empty: the file's, else
    none); ``config_file``: a Zenoh JSON5 config to start from. Raises
    :class:`~scand.config.ConfigError`: a malformed endpoint (key ``--listen[i]``,
    ``--connect[i]``), a file that cannot be read or that Zenoh refuses (key ``file`` or
    ``json5``), or a file whose ``mode`` is not ``router``. No I/O but reading the file.
    """
    _check_endpoints(listen, "--listen")
    _check_endpoints(connect, "--connect")
    if config_file is None:
        config, source, given = zenoh.Config(), _SOURCE, False
    else:
        config, source, given = _load_file(config_file), os.fspath(config_file), True
    mode = json.loads(config.get_json("mode"))
    if mode not in (None, "router"):
        raise ConfigError(source, "mode", f"scand router runs a router, the file says {mode!r}; "
                                          f"leave mode out or set it to \"router\"")
    zcfg = ZenohConfig(mode="router", listen=tuple(listen) or DEFAULT_LISTEN,
                       connect=tuple(connect))
    flags = {"zenoh.mode": "mode", "zenoh.listen": "--listen", "zenoh.connect": "--connect"}
    forced = {"mode": True, "listen/endpoints": bool(listen), "connect/endpoints": bool(connect)}
    entries = [(e.zenoh_key, e.value, flags.get(e.scand_key, e.scand_key))
               for e in zenoh_config_entries(zcfg)]
    for key, value, name in [*entries, ("scouting/delay", 0, "scouting/delay")]:
        if given and not forced.get(key, False) and _set_by_file(config, key):
            continue  # the file's own value stands
        _insert(config, key, value, source, name)
    return config


def _set_by_file(config: zenoh.Config, key: str) -> bool:
    """Whether ``config`` (loaded from a file) holds a value other than Zenoh's default."""
    return json.loads(config.get_json(key)) != json.loads(zenoh.Config().get_json(key))


def listen_endpoints(config: zenoh.Config) -> list[str]:
    """The endpoints a router opened with ``config`` listens on (as the config says)."""
    value = json.loads(config.get_json("listen/endpoints"))
    if isinstance(value, dict):  # Zenoh's per-mode default
        value = value.get("router", [])
    return [str(v) for v in value]


def open_router(config: zenoh.Config) -> zenoh.Session:
    """Open the router's session (blocks, typically a few ms with scouting off). Raises
    :class:`RouterError` naming the endpoints when Zenoh refuses (a port already in use)."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        raise RouterError(f"cannot open the Zenoh router (listen "
                          f"{', '.join(listen_endpoints(config)) or 'nowhere'}): "
                          f"{_zenoh_reason(err)}") from None


@dataclass
class RouterStats:
    """What a router saw, counted from its transport events (safe to read from any thread)."""

    zid: str = ""  # the router's Zenoh id (hex)
    connected: int = 0  # transports opened (clients, peers, routers) since the start
    disconnected: int = 0  # transports closed since the start
    nodes: dict[str, str] = field(default_factory=dict)  # zid → "client" | "peer" | "router", now
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def on_event(self, event: zenoh.TransportEvent) -> tuple[bool, str, str]:
        """Count one transport event; ``(opened, zid, whatami)``."""
        transport = event.transport
        zid, whatami = str(transport.zid), str(transport.whatami)
        opened = event.kind == zenoh.SampleKind.PUT
        with self._lock:
            if opened:
                self.connected += 1
                self.nodes[zid] = whatami
            else:
                self.disconnected += 1
                self.nodes.pop(zid, None)
        return opened, zid, whatami


async def _in_thread(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a thread of its own, ended before this returns (no pool left over)."""
    with ThreadPoolExecutor(1, thread_name_prefix="scand-router") as pool:
        return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)


async def serve_router(config: zenoh.Config, stop: asyncio.Event, *,
                       on_ready: Callable[[zenoh.Session, RouterStats], None] | None = None,
                       ) -> RouterStats:
    """Run a router with ``config`` until ``stop`` is set; return what it saw.

    Logs ``zenoh router open`` (zid, listen, connect) once it accepts connections, ``node
    connected`` / ``node disconnected`` (zid, whatami) for each transport, and ``zenoh router
    stopped`` at the end. ``on_ready(session, stats)`` is called once it is open. Raises
    :class:`RouterError` when it does not open. The session is closed whatever happens.
    """
    log = structlog.get_logger("scand.router")
    stats = RouterStats()

    def on_event(event: zenoh.TransportEvent) -> None:  # on a Zenoh thread
        opened, zid, whatami = stats.on_event(event)
        log.info("node connected" if opened else "node disconnected", zid=zid, whatami=whatami)

    session = await _in_thread(open_router, config)
    listener = None
    try:
        stats.zid = str(session.info.zid())
        listener = session.info.declare_transport_events_listener(on_event, history=True)
        log.info("zenoh router open", zid=stats.zid, listen=listen_endpoints(config),
                 connect=json.loads(config.get_json("connect/endpoints")))
        if on_ready is not None:
            on_ready(session, stats)
        await stop.wait()
    finally:
        if listener is not None:
            with contextlib.suppress(zenoh.ZError):
                listener.undeclare()
        await _in_thread(session.close)
    log.info("zenoh router stopped", zid=stats.zid, connected=stats.connected,
             disconnected=stats.disconnected)
    return stats
