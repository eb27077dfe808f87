"""The Zenoh session config of the daemon, built from ``[zenoh]`` (``scand.config.ZenohConfig``).

:func:`zenoh_config_entries` lists every Zenoh 1.10 key scand sets, as ``(zenoh key, JSON5
value, scand key)``; :func:`build_zenoh_config` inserts them into a fresh ``zenoh.Config``
with ``insert_json5``. Zenoh rejects an unknown key or a bad value; that becomes a
:class:`~scand.config.ConfigError` naming the scand key (``zenoh.tls.cert``) and the Zenoh key.

Every value is set explicitly, so nothing falls back to Zenoh's own defaults (which listen on
all interfaces and scout by UDP multicast): by default a peer listening on
``tcp/127.0.0.1:7447`` only, connecting nowhere, with multicast and gossip scouting off.

TLS (``tls/`` and ``quic/`` endpoints) goes to Zenoh's ``transport/link/tls`` section:

========================  ==============================================================
scand key                 Zenoh 1.10 key(s)
========================  ==============================================================
``zenoh.tls.root_ca``     ``root_ca_certificate`` (CA that signs the other side's cert)
``zenoh.tls.cert``        ``listen_certificate``; also ``connect_certificate`` when mutual
``zenoh.tls.key``         ``listen_private_key``; also ``connect_private_key`` when mutual
``zenoh.tls.mutual``      ``enable_mtls``
========================  ==============================================================

Access control (``[zenoh.access_control]``, off by default) goes to Zenoh's
``access_control`` section key by key (``enabled``, ``default_permission``, ``rules``,
``subjects``, ``policies``), with the same field names; a subject's key left out matches any
value. Each rule's key expressions are checked with Zenoh's own parser first, so a bad one is
a :class:`~scand.config.ConfigError` naming it (``zenoh.access_control.rules[0].key_exprs[1]``).

Building a config does no I/O; :func:`check_tls_files` checks that the named files can be
read (the bus calls it before opening the session).
"""

from __future__ import annotations

import json
import os
import re
import socket
from collections.abc import Iterator
from typing import Any, NamedTuple

import msgspec
import zenoh

from scand.config import ConfigError, ZenohConfig

__all__ = [
    "ACL_KEY",
    "TLS_KEYS",
    "ZenohEntry",
    "build_zenoh_config",
    "check_tls_files",
    "free_loopback_port",
    "zenoh_config_entries",
]

_TLS = "transport/link/tls"

TLS_KEYS: dict[str, str] = {
    "root_ca": f"{_TLS}/root_ca_certificate",
    "cert": f"{_TLS}/listen_certificate",
    "key": f"{_TLS}/listen_private_key",
    "connect_cert": f"{_TLS}/connect_certificate",
    "connect_key": f"{_TLS}/connect_private_key",
    "mutual": f"{_TLS}/enable_mtls",
}
"""The Zenoh 1.10 keys behind the ``[zenoh.tls]`` settings."""


ACL_KEY = "access_control"
"""The Zenoh 1.10 section behind ``[zenoh.access_control]``."""


class ZenohEntry(NamedTuple):
    """One value scand puts into the Zenoh config."""

    zenoh_key: str  # Zenoh config path, "scouting/multicast/enabled"
    value: Any  # plain JSON-able value (inserted as JSON, which is valid JSON5)
    scand_key: str  # the scand config key it comes from, "zenoh.multicast_scouting"


def free_loopback_port() -> int:
    """A TCP port nobody listens on at 127.0.0.1 right now (for the endpoints of the
    benchmarks, the replay harness and the tests; another process may take it later)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _tls_entries(z: ZenohConfig) -> Iterator[ZenohEntry]:
    tls = z.tls
    if not (tls.root_ca or tls.cert or tls.key or tls.mutual):
        return
    if tls.root_ca:
        yield ZenohEntry(TLS_KEYS["root_ca"], tls.root_ca, "zenoh.tls.root_ca")
    if tls.cert:
        yield ZenohEntry(TLS_KEYS["cert"], tls.cert, "zenoh.tls.cert")
    if tls.key:
        yield ZenohEntry(TLS_KEYS["key"], tls.key, "zenoh.tls.key")
    if tls.mutual:
        # The certificate this node shows when it connects (it is asked for one under mTLS).
        if tls.cert:
            yield ZenohEntry(TLS_KEYS["connect_cert"], tls.cert, "zenoh.tls.cert")
        if tls.key:
            yield ZenohEntry(TLS_KEYS["connect_key"], tls.key, "zenoh.tls.key")
    yield ZenohEntry(TLS_KEYS["mutual"], tls.mutual, "zenoh.tls.mutual")


def _acl_entries(z: ZenohConfig) -> Iterator[ZenohEntry]:
    """The ``access_control`` keys, when any access-control setting is given (else none: Zenoh's
    own default is off). Optional subject keys left out stay out (they match any value)."""
    acl = z.access_control
    if not (acl.enabled or acl.rules or acl.subjects or acl.policies):
        return
    p = "zenoh.access_control"
    yield ZenohEntry(f"{ACL_KEY}/enabled", acl.enabled, f"{p}.enabled")
    yield ZenohEntry(f"{ACL_KEY}/default_permission", acl.default_permission,
                     f"{p}.default_permission")
    for name in ("rules", "subjects", "policies"):
        items = [{k: v for k, v in msgspec.to_builtins(item).items() if v is not None and v != ""}
                 for item in getattr(acl, name)]
        yield ZenohEntry(f"{ACL_KEY}/{name}", items, f"{p}.{name}")


def zenoh_config_entries(z: ZenohConfig) -> list[ZenohEntry]:
    """Every Zenoh config value scand sets for ``z``, in insertion order.

    ``mode``, ``listen/endpoints`` and ``connect/endpoints`` (lists, possibly empty — an empty
    list means none, never Zenoh's default), ``scouting/multicast/enabled``,
    ``scouting/gossip/enabled``, then the TLS keys when any TLS setting is given, then the
    access-control keys when any access-control setting is given.
    """
    entries = [
        ZenohEntry("mode", z.mode, "zenoh.mode"),
        ZenohEntry("listen/endpoints", list(z.listen), "zenoh.listen"),
        ZenohEntry("connect/endpoints", list(z.connect), "zenoh.connect"),
        ZenohEntry("scouting/multicast/enabled", z.multicast_scouting, "zenoh.multicast_scouting"),
        ZenohEntry("scouting/gossip/enabled", z.gossip_scouting, "zenoh.gossip_scouting"),
    ]
    entries.extend(_tls_entries(z))
    entries.extend(_acl_entries(z))
    return entries


_MSG = re.compile(r'msg: "(?P<m>(?:[^"\\]|\\.)*)"|Str\("(?P<s>(?:[^"\\]|\\.)*)"\)')


def _zenoh_reason(err: Exception) -> str:
    """Zenoh's error message (``unknown key``, ``invalid type: …``) without the Rust debug
    wrapping and the source location it appends."""
    text = " ".join(str(err).split())
    m = _MSG.search(text)
    if m is not None:
        text = m["m"] if m["m"] is not None else m["s"]
    return text.split(" at /", 1)[0].rstrip(".") or type(err).__name__


def build_zenoh_config(z: ZenohConfig, *, source: str = "config") -> zenoh.Config:
    """A ``zenoh.Config`` holding :func:`zenoh_config_entries` of ``z``.

    ``source`` names the config file in errors. Raises :class:`~scand.config.ConfigError`
    (key = the scand key) when Zenoh refuses a key or a value. No I/O, no network.
    """
    _check_acl_key_exprs(z, source)
    config = zenoh.Config()
    for entry in zenoh_config_entries(z):
        try:
            config.insert_json5(entry.zenoh_key, json.dumps(entry.value))
        except zenoh.ZError as err:
            raise ConfigError(
                source,
                entry.scand_key,
                f"Zenoh refused {entry.zenoh_key} = {json.dumps(entry.value)}: "
                f"{_zenoh_reason(err)}",
            ) from None
    return config


def _check_acl_key_exprs(z: ZenohConfig, source: str) -> None:
    """Raise :class:`~scand.config.ConfigError` naming the first access-control key
    expression Zenoh's parser refuses (``a/*b``, ``a/$*``)."""
    for i, rule in enumerate(z.access_control.rules):
        for j, key in enumerate(rule.key_exprs):
            try:
                zenoh.KeyExpr(key)
            except (zenoh.ZError, ValueError, TypeError) as err:
                raise ConfigError(source, f"zenoh.access_control.rules[{i}].key_exprs[{j}]",
                                  f"Zenoh refused the key expression {key!r}: "
                                  f"{_zenoh_reason(err)}") from None


def check_tls_files(z: ZenohConfig, *, source: str = "config") -> None:
    """Raise :class:`~scand.config.ConfigError` naming the key when a TLS file given in
    ``z.tls`` (``root_ca``, ``cert``, ``key``) is not a readable file."""
    for name in ("root_ca", "cert", "key"):
        path = getattr(z.tls, name)
        if not path:
            continue
        if not os.path.isfile(path):
            raise ConfigError(source, f"zenoh.tls.{name}", f"no such file: {path}")
        if not os.access(path, os.R_OK):
            raise ConfigError(source, f"zenoh.tls.{name}", f"file not readable: {path}")
