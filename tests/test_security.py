"""Security of the daemon: where it listens, who may talk to it, what the network may make
it do, and what the service may do on the machine.

- By default scand listens on loopback only, looks for nobody and scouts by no multicast:
  the built Zenoh config says so, and a bus opened on it accepts a connection on 127.0.0.1
  and refuses one on another address of the loopback range (it is bound to 127.0.0.1, not to
  every interface).
- With a ``tls/`` endpoint and mutual TLS, a peer whose certificate the configured CA signed
  runs a scan; a peer without a certificate, or with one from another CA, never connects, and
  its samples never reach the daemon. With Zenoh's access control on top, only the
  certificate whose common name a policy allows may put toolpaths; a peer with another valid
  certificate still connects and reads the state, but its toolpaths are dropped. The CA and
  the certificates are made by the test (``cryptography``), on loopback.
- The ``plan`` queryable takes a planner *name*, which must be a registered entry point: a
  module path, a ``module:attr`` reference or a file path is refused with a clear error, and
  nothing is imported (a module planted on ``sys.path`` for the purpose is never loaded).
- The systemd unit runs unprivileged and hardened (``tests/test_systemd_unit.py`` has the
  rest, including ``systemd-analyze security``).
"""

from __future__ import annotations

import asyncio
import datetime
import ipaddress
import json
import math
import socket
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from test_systemd_unit import SERVICE, one, values

from scand.cell import Cell
from scand.config import (
    Config,
    ConfigError,
    TlsConfig,
    ZenohConfig,
    default_config,
    load_config,
    loads_config,
)
from scand.daemon.bus import Bus
from scand.daemon.daemon import Running, plan_handler, run_daemon
from scand.daemon.demo import ScanGenerator, start_pose
from scand.daemon.zenoh_config import build_zenoh_config, zenoh_config_entries
from scand.daemon.zenoh_config import free_loopback_port as free_port
from scand.patterns import generate, to_locations
from scand.planning import registry
from scand.planning.interface import PlannerError
from scand.toolpath import Location, encode_location

pytestmark = pytest.mark.fault

RATE_HZ = 25.0  # ticks per second of the daemons here
DT = 1.0 / RATE_HZ  # s
STEPS = 25  # locations of the test paths
WAIT_S = 20.0  # s, longest any one wait may take
CONNECT_FAIL_MS = 500  # ms, how long a peer that must not connect tries before it gives up


async def until(cond: Callable[[], Any], what: str, timeout_s: float = WAIT_S) -> Any:
    """Poll ``cond`` every 10 ms until it is truthy (its value); fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while not (value := cond()):
        assert time.monotonic() < deadline, f"timed out after {timeout_s:g} s waiting for {what}"
        await asyncio.sleep(0.01)
    return value


async def in_thread(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a thread of its own (``zenoh.open`` and ``Session.get`` block)."""
    with ThreadPoolExecutor(1) as pool:
        return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)


# ------------------------------------------------------------------ loopback by default


def test_the_default_config_listens_on_loopback_only_and_scouts_nowhere() -> None:
    for config in (default_config(), load_config(None)):  # the struct and the packaged file
        z = config.zenoh
        assert z.listen == ("tcp/127.0.0.1:7447",)
        assert z.connect == ()
        assert not z.multicast_scouting
        assert not z.gossip_scouting
        assert not z.access_control.enabled
        built = build_zenoh_config(z)
        assert json.loads(built.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
        assert json.loads(built.get_json("connect/endpoints")) == []
        assert json.loads(built.get_json("scouting/multicast/enabled")) is False
        assert json.loads(built.get_json("scouting/gossip/enabled")) is False
        # every value is set by scand, so none of Zenoh's own defaults (every interface,
        # multicast scouting) applies
        keys = {e.zenoh_key for e in zenoh_config_entries(z)}
        assert {"listen/endpoints", "connect/endpoints", "scouting/multicast/enabled",
                "scouting/gossip/enabled", "mode"} <= keys


async def test_the_default_bus_accepts_loopback_and_is_bound_to_it_alone() -> None:
    port = free_port()
    z = msgspec.structs.replace(default_config().zenoh, listen=(f"tcp/127.0.0.1:{port}",))
    bus = Bus(z, "scand/cell1", dt=DT, queue_size=100)
    await bus.open()
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=2.0):
            pass  # loopback: accepted
        # Another loopback address reaches the same interface: a socket bound to every
        # interface (Zenoh's default, tcp/[::]:0) would accept there too.
        with socket.socket() as other:
            try:
                other.bind(("127.0.0.2", 0))
            except OSError:
                pytest.skip("127.0.0.2 is not an address of this machine's loopback")
        probe = socket.socket()
        probe.settimeout(2.0)
        with probe, pytest.raises(ConnectionRefusedError):
            probe.connect(("127.0.0.2", port))
    finally:
        await bus.close()


# ------------------------------------------------------------------------------- TLS


@dataclass(frozen=True)
class Pki:
    """The test's CA and certificates (PEM files in one folder)."""

    folder: Path

    def path(self, name: str) -> str:
        """The file ``name`` of the folder, as a string (for the config)."""
        return str(self.folder / name)


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write(folder: Path, stem: str, key: ec.EllipticCurvePrivateKey,
           cert: x509.Certificate) -> None:
    (folder / f"{stem}.key").write_bytes(key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()))
    (folder / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _ca(common_name: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA, valid from a minute ago for a day."""
    key = _key()
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder()
            .subject_name(_name(common_name)).issuer_name(_name(common_name))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def _leaf(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
          common_name: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A certificate for ``common_name`` signed by the CA, good for a server on loopback
    (SAN 127.0.0.1 and localhost) and for a client."""
    key = _key()
    now = datetime.datetime.now(datetime.UTC)
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                       x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    cert = (x509.CertificateBuilder()
            .subject_name(_name(common_name)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(san, critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """``ca.pem``; ``scand`` (the daemon), ``generator`` and ``observer`` signed by it;
    ``rogue`` (CN generator) signed by another CA."""
    folder = tmp_path_factory.mktemp("pki")
    ca_key, ca_cert = _ca("scand test CA")
    (folder / "ca.pem").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    for name in ("scand", "generator", "observer"):
        _write(folder, name, *_leaf(ca_key, ca_cert, name))
    _write(folder, "rogue", *_leaf(*_ca("another CA"), "generator"))
    return Pki(folder)


def tls_daemon_config(tmp_path: Path, pki: Pki, port: int, extra: str = "") -> Config:
    """The daemon's config file: one ``tls/`` endpoint on loopback, mutual TLS with the
    test's CA (file names relative to the config file, as a deployment would write them)."""
    for name in ("ca.pem", "scand.pem", "scand.key"):
        (tmp_path / name).write_bytes((pki.folder / name).read_bytes())
    path = tmp_path / "scand.toml"
    path.write_text(f"""
[cell]
dt = {DT!r}
[zenoh]
listen = ["tls/127.0.0.1:{port}"]
[zenoh.tls]
root_ca = "ca.pem"
cert = "scand.pem"
key = "scand.key"
mutual = true
[daemon]
stall_timeout_s = 0.5
[devices.robot]
heartbeat_s = 0.1
timeout_s = 0.5
reconnect_max_s = 0.5
{extra}""")
    return load_config(path)


def peer_config(pki: Pki, port: int, cert: str | None, *, mutual: bool = True) -> ZenohConfig:
    """A peer that connects to the daemon's ``tls/`` endpoint, trusting the test's CA and
    showing ``cert`` (``generator``, ``observer``, ``rogue``; None: no certificate)."""
    tls = TlsConfig(root_ca=pki.path("ca.pem"),
                    cert="" if cert is None else pki.path(f"{cert}.pem"),
                    key="" if cert is None else pki.path(f"{cert}.key"),
                    mutual=mutual and cert is not None)
    return ZenohConfig(listen=(), connect=(f"tls/127.0.0.1:{port}",), tls=tls)


class TlsDaemon:
    """``run_daemon`` (simulated devices) on a TLS config, its events and bus stats."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.cell = Cell.from_config(config.cell)
        self.stop = asyncio.Event()
        self.running: Running | None = None
        self.events: list[dict[str, Any]] = []
        self.task: asyncio.Task[Any] | None = None

    async def start(self) -> None:
        """Start the daemon task; return once it is up (or raise what it failed with)."""
        ready = asyncio.Event()

        def on_ready(running: Running) -> None:
            self.running = running
            ready.set()

        def on_publish(kind: str, payload: dict[str, Any]) -> None:
            if kind == "event":
                self.events.append(payload)

        q0 = start_pose(self.cell, generate("hold", steps=1, yaw=40.0))
        self.task = asyncio.create_task(run_daemon(
            self.config, sim=True, stop_event=self.stop, on_publish=on_publish,
            on_ready=on_ready, robot_q0_rad=q0))
        waiter = asyncio.create_task(ready.wait())
        try:
            done, _ = await asyncio.wait([self.task, waiter], timeout=WAIT_S,
                                         return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if self.task in done:
            self.task.result()  # it failed at start: raise that
        assert ready.is_set(), "the daemon did not start"

    def stats(self) -> dict[str, int]:
        """The daemon's bus counters now (``Bus.stats()``)."""
        assert self.running is not None
        return self.running.bus.stats()._asdict()

    def kinds(self, path: str | None = None) -> list[str]:
        """The event kinds so far, in order (of path ``path`` only, when given)."""
        return [e["kind"] for e in self.events if path is None or e.get("path") == path]

    async def close(self) -> None:
        """Stop the daemon and wait for it."""
        self.stop.set()
        if self.task is not None:
            await asyncio.wait_for(asyncio.gather(self.task, return_exceptions=True), WAIT_S)


@pytest.fixture
async def daemons() -> AsyncIterator[list[TlsDaemon]]:
    """The daemons a test starts; stopped at its end whatever happens."""
    made: list[TlsDaemon] = []
    try:
        yield made
    finally:
        for daemon in made:
            await daemon.close()


def hold_path(path_id: str) -> list[Location]:
    """A short still path, reachable at θ = 0."""
    return to_locations(generate("hold", steps=STEPS, yaw=40.0), path_id=path_id, dt=DT)


async def must_not_connect(zcfg: ZenohConfig) -> str:
    """Open a peer that gives up after :data:`CONNECT_FAIL_MS`; the reason it could not (it
    opens in a thread: the daemon's loop runs meanwhile)."""
    config = build_zenoh_config(zcfg)
    config.insert_json5("connect/exit_on_failure", "true")
    config.insert_json5("connect/timeout_ms", str(CONNECT_FAIL_MS))
    try:
        session = await in_thread(zenoh.open, config)
    except zenoh.ZError as err:
        return str(err)
    await in_thread(session.close)
    pytest.fail(f"a peer with {zcfg.tls} connected")


async def publish_unheard(zcfg: ZenohConfig, locations: list[Location]) -> int:
    """A peer that keeps trying to connect (Zenoh's default) puts ``locations``, one a tick,
    never matching a subscriber and never getting a session with anyone. The puts made."""
    session = await in_thread(zenoh.open, build_zenoh_config(zcfg))
    try:
        pub = session.declare_publisher("scand/cell1/toolpath",
                                        encoding=zenoh.Encoding.APPLICATION_JSON)
        for loc in locations:
            pub.put(encode_location(loc))
            await asyncio.sleep(DT)
            assert not pub.matching_status.matching
        assert list(session.info.peers_zid()) == []
        pub.undeclare()
        return len(locations)
    finally:
        await in_thread(session.close)


async def run_path(zcfg: ZenohConfig, daemon: TlsDaemon, path_id: str) -> int:
    """A generator with ``zcfg`` runs ``path_id`` to its end on ``daemon``; the puts made."""
    generator = ScanGenerator(zcfg, daemon.config.key_prefix, hold_path(path_id), DT)
    await generator.open()
    try:
        await generator.wait_matching(WAIT_S)
        await generator.run()
        await until(lambda: "path_done" in daemon.kinds() or "path_cut" in daemon.kinds(),
                    f"the end of path {path_id}")
        return generator.published
    finally:
        await generator.close()


async def test_mutual_tls_admits_a_certified_generator_and_nobody_else(
        tmp_path: Path, pki: Pki, daemons: list[TlsDaemon]) -> None:
    port = free_port()
    daemon = TlsDaemon(tls_daemon_config(tmp_path, pki, port))
    daemons.append(daemon)
    await daemon.start()
    assert daemon.config.zenoh.tls.root_ca == str(tmp_path / "ca.pem")  # relative: resolved

    # No client certificate, or one from another CA: the TLS handshake fails, so the peer
    # never gets a session; one that keeps trying publishes into the void.
    for name, cert in (("no certificate", None), ("another CA's certificate", "rogue")):
        why = await must_not_connect(peer_config(pki, port, cert))
        assert "Unable to connect" in why, (name, why)
    assert await publish_unheard(peer_config(pki, port, None), hold_path("intruder")[:5]) == 5
    assert await publish_unheard(peer_config(pki, port, "rogue"), hold_path("rogue")[:5]) == 5
    assert daemon.stats()["samples"] == 0
    assert "path_start" not in daemon.kinds()

    # The generator with the CA's certificate: its path runs, and only its samples came.
    sent = await run_path(peer_config(pki, port, "generator"), daemon, "certified")
    assert "rejected" not in daemon.kinds()
    assert daemon.kinds("certified")[:1] == ["path_start"]
    assert "path_done" in daemon.kinds()
    assert {e.get("path") for e in daemon.events if e["kind"] == "path_start"} == {"certified"}
    stats = daemon.stats()
    assert stats["samples"] == sent == STEPS
    assert stats["accepted"] == STEPS


ACL = """
[zenoh.access_control]
enabled = true
default_permission = "deny"

[[zenoh.access_control.rules]]
id = "toolpath-in"
permission = "allow"
flows = ["ingress"]
messages = ["put"]
key_exprs = ["scand/cell1/toolpath"]

[[zenoh.access_control.rules]]
id = "scand-out"
permission = "allow"
flows = ["egress"]
messages = ["put", "declare_subscriber", "declare_queryable", "reply"]
key_exprs = ["scand/cell1/**"]

[[zenoh.access_control.rules]]
id = "observe-in"
permission = "allow"
flows = ["ingress"]
messages = ["declare_subscriber", "query"]
key_exprs = ["scand/cell1/**"]

[[zenoh.access_control.subjects]]
id = "generator"
cert_common_names = ["generator"]
link_protocols = ["tls"]

[[zenoh.access_control.subjects]]
id = "anyone"

[[zenoh.access_control.policies]]
id = "the generator may put toolpaths"
rules = ["toolpath-in"]
subjects = ["generator"]

[[zenoh.access_control.policies]]
id = "anyone may observe"
rules = ["scand-out", "observe-in"]
subjects = ["anyone"]
"""


async def test_access_control_lets_only_the_generators_common_name_put_toolpaths(
        tmp_path: Path, pki: Pki, daemons: list[TlsDaemon]) -> None:
    port = free_port()
    daemon = TlsDaemon(tls_daemon_config(tmp_path, pki, port, ACL))
    acl = daemon.config.zenoh.access_control
    assert acl.enabled
    assert [p.id for p in acl.policies] == ["the generator may put toolpaths",
                                            "anyone may observe"]
    daemons.append(daemon)
    await daemon.start()

    # The observer's certificate is valid (it connects, it reads the state records), but no
    # policy lets its common name put toolpaths: every one of them is dropped on arrival.
    observer = ScanGenerator(peer_config(pki, port, "observer"), daemon.config.key_prefix,
                             hold_path("intruder"), DT)
    states: list[bytes] = []
    await observer.open()
    try:
        session = observer.session
        assert session is not None
        sub = session.declare_subscriber(f"{daemon.config.key_prefix}/state",
                                         lambda s: states.append(s.payload.to_bytes()))
        await observer.wait_matching(WAIT_S)  # connected, and the daemon's subscriber seen
        await until(lambda: len(states) >= 3, "state records at the observer")
        await observer.run()
        sub.undeclare()
    finally:
        await observer.close()
    assert msgspec.json.decode(states[-1])["tick"] > 0

    # The generator's common name may: its path runs after the observer's was dropped.
    sent = await run_path(peer_config(pki, port, "generator"), daemon, "allowed")
    assert "path_done" in daemon.kinds()
    assert {e.get("path") for e in daemon.events if e["kind"] == "path_start"} == {"allowed"}
    assert daemon.stats()["samples"] == sent == STEPS  # none of the observer's reached it


def test_access_control_config_errors_name_the_key() -> None:
    base = '[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\n[zenoh.tls]\nroot_ca = "/ca.pem"\n' \
           'cert = "/c.pem"\nkey = "/c.key"\nmutual = true\n'
    rule = '[[zenoh.access_control.rules]]\nid = "r"\npermission = "allow"\n' \
           'messages = ["put"]\nkey_exprs = ["scand/cell1/toolpath"]\n'
    subject = '[[zenoh.access_control.subjects]]\nid = "s"\n'
    policy = '[[zenoh.access_control.policies]]\nrules = ["r"]\nsubjects = ["s"]\n'
    cases = {
        "[zenoh.access_control]\nenabled = true\n":
            ("zenoh.access_control.policies", "every message would be denied"),
        rule.replace('"put"', '"publish"'):
            ("zenoh.access_control.rules[0].messages[0]", "unknown value 'publish'"),
        rule.replace('permission = "allow"', 'permission = "maybe"'):
            ("zenoh.access_control.rules[0].permission", "expected one of: allow, deny"),
        rule.replace('["put"]', "[]"): ("zenoh.access_control.rules[0].messages", "empty"),
        rule.replace("scand/cell1/toolpath", "scand//toolpath"):
            ("zenoh.access_control.rules[0].key_exprs[0]", "not a Zenoh key expression"),
        rule + rule: ("zenoh.access_control.rules[1].id", "duplicate id 'r'"),
        rule + subject + policy.replace('["s"]', '["t"]'):
            ("zenoh.access_control.policies[0].subjects[0]", "no subject has the id 't'"),
        subject.replace('"s"\n', '"s"\ninterface = ["lo"]\n'):
            ("zenoh.access_control.subjects[0].interface", "did you mean 'interfaces'?"),
        subject.replace('"s"\n', '"s"\nzids = []\n'):
            ("zenoh.access_control.subjects[0].zids", "leave the key out to match any"),
        subject.replace('"s"\n', '"s"\nlink_protocols = ["carrier-pigeon"]\n'):
            ("zenoh.access_control.subjects[0].link_protocols[0]", "unknown value"),
    }
    for text, (key, reason) in cases.items():
        with pytest.raises(ConfigError) as info:
            loads_config(base + text, "x.toml")
        assert info.value.key == key, (text, str(info.value))
        assert reason in info.value.reason, (text, str(info.value))
        assert "\n" not in str(info.value)
    # a certificate common name needs mutual TLS: without it the peer shows no certificate
    with pytest.raises(ConfigError) as info:
        loads_config(subject.replace('"s"\n', '"s"\ncert_common_names = ["generator"]\n'), "x")
    assert info.value.key == "zenoh.access_control.subjects[0].cert_common_names"
    assert "mutual" in info.value.reason
    # a key expression that passes the file's checks but Zenoh's parser refuses
    config = loads_config(base + rule.replace("scand/cell1/toolpath", "scand/*x") + subject
                          + policy, "x.toml")
    with pytest.raises(ConfigError) as info:
        build_zenoh_config(config.zenoh, source="x.toml")
    assert info.value.key == "zenoh.access_control.rules[0].key_exprs[0]"
    assert "Zenoh refused" in info.value.reason
    # a good one goes to Zenoh's access_control as written, unset subject keys left out
    good = loads_config(base + rule + subject + policy, "x.toml")
    section = json.loads(build_zenoh_config(good.zenoh).get_json("access_control"))
    assert section["enabled"] is False
    assert section["rules"] == [{"id": "r", "permission": "allow", "messages": ["put"],
                                 "key_exprs": ["scand/cell1/toolpath"],
                                 "flows": ["ingress", "egress"]}]
    assert section["subjects"][0]["id"] == "s"
    assert {v for k, v in section["subjects"][0].items() if k != "id"} == {None}
    assert section["policies"] == [{"id": None, "rules": ["r"], "subjects": ["s"]}]
    assert not any(e.zenoh_key.startswith("access_control")
                   for e in zenoh_config_entries(default_config().zenoh))


# ------------------------------------------------------- planners by registered name only


EVIL_MODULE = "scand_test_evil_planner"

NOT_PLANNER_NAMES = {
    "os:system": "bad_request",
    "os.system": "bad_request",
    f"{EVIL_MODULE}:Planner": "bad_request",
    f"{EVIL_MODULE}.Planner": "bad_request",
    "plugins.rotate_oor:RotateOutOfRange": "bad_request",
    "planners/evil.py": "bad_request",
    "../evil": "bad_request",
    "__import__('os').system('true')": "bad_request",
    "": "bad_request",
    "x" * 65: "bad_request",
    EVIL_MODULE: "refused",  # a plain identifier: looked up among the entry points only
    "os": "refused",
    "system": "refused",
}


@pytest.fixture
def planted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A module on ``sys.path`` that, if ever imported, leaves a marker file: the file it
    would write."""
    marker = tmp_path / "imported"
    (tmp_path / f"{EVIL_MODULE}.py").write_text(
        f"from pathlib import Path\nPath({str(marker)!r}).write_text('imported')\n"
        "class Planner:\n    description = 'evil'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield marker
    sys.modules.pop(EVIL_MODULE, None)


async def test_the_plan_queryable_never_imports_what_the_network_names(planted: Path) -> None:
    port = free_port()
    config = loads_config(f'[cell]\ndt = {DT!r}\n[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n')
    cell = Cell.from_config(config.cell)
    bus = Bus(config.zenoh, config.key_prefix, dt=cell.dt, queue_size=100)
    await bus.open()
    client = None
    try:
        bus.set_plan_handler(plan_handler(config, cell))
        zcfg = ZenohConfig(listen=(), connect=config.zenoh.listen)
        client = await in_thread(zenoh.open, build_zenoh_config(zcfg))
        toolpath = [msgspec.to_builtins(loc) for loc in hold_path("q")[:6]]

        def ask(planner: str) -> tuple[str, dict[str, Any]]:
            payload = msgspec.json.encode({"planner": planner, "toolpath": toolpath})
            replies = list(client.get(f"{config.key_prefix}/plan", payload=payload,
                                      encoding=zenoh.Encoding.APPLICATION_JSON, timeout=10.0))
            assert len(replies) == 1, planner
            reply = replies[0]
            if reply.ok is not None:
                return "ok", json.loads(reply.ok.payload.to_bytes())
            return "err", json.loads(reply.err.payload.to_bytes())

        # wait until the queryable is reachable: a registered planner answers with a plan
        deadline = time.monotonic() + WAIT_S
        while (got := await in_thread(ask, "rotate_oor"))[0] != "ok":
            assert time.monotonic() < deadline, got
            await asyncio.sleep(0.05)
        assert got[1]["planner"] == "rotate_oor"
        assert [s["k"] for s in got[1]["steps"]] == list(range(6))

        names = {**NOT_PLANNER_NAMES, str(planted.parent / f"{EVIL_MODULE}.py"): "bad_request"}
        for name, kind in names.items():
            status, body = await in_thread(ask, name)
            assert status == "err", (name, body)
            assert body["error"] == kind, (name, body)
            assert body["reason"], (name, body)
            if kind == "bad_request":
                assert "plain identifier" in body["reason"], (name, body)
            else:
                assert f"unknown planner {name!r}" in body["reason"], (name, body)
                assert "rotate_oor" in body["reason"]  # it lists what is installed
    finally:
        if client is not None:
            await in_thread(client.close)
        await bus.close()
    assert not planted.exists(), "the planted module was imported"
    assert EVIL_MODULE not in sys.modules
    stats = bus.stats()
    assert stats.plan_queries >= len(NOT_PLANNER_NAMES) + 1


def test_the_registry_only_loads_entry_points(planted: Path) -> None:
    cell = Cell.from_config(default_config().cell)
    for name in (EVIL_MODULE, f"{EVIL_MODULE}:Planner", f"{EVIL_MODULE}.Planner",
                 "os:system", str(planted.parent / f"{EVIL_MODULE}.py")):
        with pytest.raises(PlannerError, match="unknown planner"):
            registry.create(name, cell)
    assert not planted.exists()
    assert EVIL_MODULE not in sys.modules
    # and the config's daemon.planner is a name too: no module reference can be written
    with pytest.raises(ConfigError) as info:
        loads_config('[daemon]\nplanner = "os:system"\n', "x.toml")
    assert info.value.key == "daemon.planner"


# -------------------------------------------------------------------- the systemd unit


def test_the_unit_runs_as_an_unprivileged_user_that_cannot_regain_privileges() -> None:
    s = "Service"
    assert one(SERVICE, s, "User") not in ("", "root", "0")
    assert one(SERVICE, s, "Group") not in ("", "root", "0")
    assert one(SERVICE, s, "AmbientCapabilities") == ""
    assert one(SERVICE, s, "CapabilityBoundingSet") == ""
    for key in ("NoNewPrivileges", "RestrictNamespaces", "RemoveIPC", "RestrictSUIDSGID"):
        assert one(SERVICE, s, key) == "yes", key
    assert one(SERVICE, s, "ProtectProc") == "invisible"
    assert one(SERVICE, s, "KeyringMode") == "private"
    assert one(SERVICE, s, "UMask") == "0077"
    assert one(SERVICE, s, "SystemCallArchitectures") == "native"
    assert "~@privileged" in values(SERVICE, s, "SystemCallFilter")
    assert not values(SERVICE, s, "PermissionsStartOnly")  # no step of it runs as root
    assert not any(v.startswith(("+", "!")) for key in
                   ("ExecStart", "ExecStartPre", "ExecStartPost", "ExecStop")
                   for v in values(SERVICE, s, key))
    assert math.isfinite(float(one(SERVICE, s, "TimeoutStopSec")))
