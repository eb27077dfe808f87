"""``scand router`` and :mod:`scand.daemon.router`: the config it builds, and a real router.

The command runs as a subprocess (``python -m scand.cli router``) on a free loopback port;
two client sessions, which can only reach each other through a router, exchange a sample
through it, and a signal stops it with exit 0.
"""

from __future__ import annotations

import asyncio
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from linkutil import wait_until

from scand.cli import main
from scand.config import ConfigError, ZenohConfig
from scand.daemon.router import (
    DEFAULT_LISTEN,
    RouterError,
    listen_endpoints,
    router_config,
    serve_router,
)
from scand.daemon.zenoh_config import build_zenoh_config
from scand.daemon.zenoh_config import free_loopback_port as free_port

WAIT_S = 20.0  # s, longest any step may take before the test fails
ROOT = Path(__file__).resolve().parent.parent


def _get(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


def client(endpoint: str) -> zenoh.Session:
    """A client session: it talks to nobody but the router it connects to."""
    return zenoh.open(build_zenoh_config(ZenohConfig(mode="client", listen=(),
                                                     connect=(endpoint,))))


# ------------------------------------------------------------------ the config


def test_default_router_is_loopback_without_scouting() -> None:
    config = router_config()
    assert _get(config, "mode") == "router"
    assert listen_endpoints(config) == list(DEFAULT_LISTEN) == ["tcp/127.0.0.1:7447"]
    assert _get(config, "connect/endpoints") == []
    assert _get(config, "scouting/multicast/enabled") is False
    assert _get(config, "scouting/gossip/enabled") is False
    assert _get(config, "scouting/delay") == 0


def test_listen_and_connect_endpoints_are_used_as_given() -> None:
    config = router_config(["tcp/127.0.0.1:7001", "tcp/[::1]:7002"],
                           connect=["tcp/10.0.0.2:7447"])
    assert listen_endpoints(config) == ["tcp/127.0.0.1:7001", "tcp/[::1]:7002"]
    assert _get(config, "connect/endpoints") == ["tcp/10.0.0.2:7447"]


def test_a_config_file_keeps_its_settings_and_endpoints_replace_its_own(tmp_path: Path) -> None:
    path = tmp_path / "router.json5"
    path.write_text("""{
  // a plant router: every interface, multicast scouting on, mTLS
  listen: { endpoints: ["tcp/0.0.0.0:7447"] },
  scouting: { multicast: { enabled: true } },
  transport: { link: { tls: { enable_mtls: true } } },
}""")
    config = router_config(config_file=path)
    assert _get(config, "mode") == "router"
    assert listen_endpoints(config) == ["tcp/0.0.0.0:7447"]  # the file's
    assert _get(config, "scouting/multicast/enabled") is True  # the file's
    assert _get(config, "scouting/gossip/enabled") is False  # unset there: scand's
    assert _get(config, "transport/link/tls/enable_mtls") is True
    given = router_config(["tcp/127.0.0.1:7003"], config_file=path)
    assert listen_endpoints(given) == ["tcp/127.0.0.1:7003"]
    assert _get(given, "scouting/multicast/enabled") is True


@pytest.mark.parametrize(("text", "key", "reason"), [
    ('{mode: "peer"}', "mode", "the file says 'peer'"),
    ("{foo: 1}", "json5", "unknown field `foo`"),
    ("{listen: {endpoints: 3}}", "json5", "invalid type"),
])
def test_a_bad_config_file_names_the_file_and_what_is_wrong(tmp_path: Path, text: str, key: str,
                                                            reason: str) -> None:
    path = tmp_path / "router.json5"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        router_config(config_file=path)
    assert (info.value.source, info.value.key) == (str(path), key)
    assert reason in info.value.reason
    assert " at /" not in str(info.value)  # no Rust source location


def test_a_missing_file_or_a_bad_endpoint_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file: no such file"):
        router_config(config_file=tmp_path / "nope.json5")
    with pytest.raises(ConfigError, match=r"--listen\[1\]: .*got 'tcp/127.0.0.1:99999'"):
        router_config(["tcp/127.0.0.1:7447", "tcp/127.0.0.1:99999"])
    with pytest.raises(ConfigError, match=r"--connect\[0\]: .*got 'router-host'"):
        router_config(connect=["router-host"])


def test_command_refuses_a_bad_config_with_exit_78(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "router.json5"
    path.write_text('{mode: "client"}')
    assert main(["router", "--config", str(path)]) == 78
    assert f"scand: {path}: mode:" in capsys.readouterr().err


# ------------------------------------------------------------------ a real router


async def test_a_second_router_on_a_taken_port_fails_clearly() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = asyncio.Event()
    up = asyncio.Event()
    first = asyncio.create_task(serve_router(router_config([endpoint]), stop,
                                             on_ready=lambda _s, _st: up.set()))
    try:
        await asyncio.wait_for(up.wait(), WAIT_S)
        with pytest.raises(RouterError, match=rf"listen {endpoint}\)"):
            await serve_router(router_config([endpoint]), asyncio.Event())
    finally:
        stop.set()
        await asyncio.wait_for(first, WAIT_S)


class Command:
    """``scand router`` as a subprocess, its stderr's JSON log lines read by a thread."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "scand.cli", "router", "--log-format", "json", *args],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: queue.Queue[dict[str, Any] | str] = queue.Queue()
        self.seen: list[dict[str, Any] | str] = []
        self._reader = threading.Thread(target=self._read, name="test-router-stderr",
                                        daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                self.lines.put(json.loads(line))
            except json.JSONDecodeError:
                self.lines.put(line.rstrip("\n"))

    def wait_for(self, event: str, **fields: Any) -> dict[str, Any]:
        """The next log record with ``event`` (and ``fields``); fail after ``WAIT_S``."""
        deadline = time.monotonic() + WAIT_S
        while (left := deadline - time.monotonic()) > 0:
            try:
                item = self.lines.get(timeout=left)
            except queue.Empty:
                break
            self.seen.append(item)
            if (isinstance(item, dict) and item.get("event") == event
                    and all(item.get(k) == v for k, v in fields.items())):
                return item
        pytest.fail(f"no log line {event!r} {fields} within {WAIT_S} s; saw {self.seen}, "
                    f"exit {self.proc.poll()}")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(WAIT_S)
        self._reader.join(WAIT_S)


@pytest.fixture
def command() -> Iterator[list[Command]]:
    started: list[Command] = []
    yield started
    for c in started:
        c.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
async def test_scand_router_carries_clients_and_stops_on_a_signal(
        command: list[Command], sig: signal.Signals) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Command("--listen", endpoint)
    command.append(router)
    opened = router.wait_for("zenoh router open")
    assert opened["listen"] == [endpoint]
    assert opened["logger"] == "scand.router"
    zid = opened["zid"]

    got: list[bytes] = []
    sub_side, pub_side = client(endpoint), client(endpoint)
    try:
        assert [str(z) for z in sub_side.info.routers_zid()] == [zid]
        sub = sub_side.declare_subscriber("scand/cell-x/state",
                                          lambda s: got.append(s.payload.to_bytes()))
        pub = pub_side.declare_publisher("scand/cell-x/state")
        await wait_until(lambda: bool(pub.matching_status.matching),  # type: ignore[attr-defined]
                         "the subscriber, through the router", WAIT_S, poll_s=0.01)
        pub.put(b'{"tick": 1}')
        await wait_until(lambda: got == [b'{"tick": 1}'], "the sample, through the router",
                         WAIT_S, poll_s=0.01)
        connected = router.wait_for("node connected", whatami="client")
        assert connected["zid"] in {str(sub_side.info.zid()), str(pub_side.info.zid())}
        pub.undeclare()
        sub.undeclare()
    finally:
        sub_side.close()
        pub_side.close()

    router.proc.send_signal(sig)
    stopped = router.wait_for("zenoh router stopped")
    assert stopped["zid"] == zid
    assert stopped["connected"] == 2
    assert router.proc.wait(WAIT_S) == 0
