"""``systemd/scand.service``: what it says, that systemd accepts it without a single warning,
and that its ``MemoryDenyWriteExecute=yes`` suits the libraries installed here.

``systemd-analyze verify`` runs offline (systemd need not be PID 1). It exits 0 on an unknown
key and only warns on stderr, so the check fails on any line on stderr. It checks that
``ExecStart`` exists, so the unit is rendered into ``tmp_path`` with the path of the
``scand`` console script installed with this interpreter (or a wrapper script running
``python -m scand.cli``) in place of ``/usr/local/bin/scand``. The user ``scand`` and the
group ``dialout`` need not exist on a development machine: where they do not, the rendered
copy names the user and group running the test instead (the installed unit keeps
``User=scand``), so the check is about the unit, not about this machine's users.
"""

from __future__ import annotations

import grp
import os
import pwd
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scand.commands.common import EXIT_CONFIG
from scand.commands.run import EXIT_USAGE, SYSTEM_CONFIG

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "scand.service"
UDEV_RULE = ROOT / "systemd" / "60-scand-cpu-latency.rules"
INSTALLED_SCRIPT = "/usr/local/bin/scand"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
WAIT_S = 20.0  # s, longest a subprocess may take

#: stderr lines of ``systemd-analyze verify`` about this machine, not about the unit. The
#: rendering below avoids them (existing user and group); they are listed so that a machine
#: whose systemd resolves users during verification does not fail the unit for it.
ENVIRONMENT_LINES = (
    re.compile(r"Failed to resolve (user|group) "),
)


def directives(text: str) -> dict[str, list[tuple[str, str]]]:
    """``{section: [(key, value), …]}`` of a unit file, in order (keys may repeat)."""
    out: dict[str, list[tuple[str, str]]] = {}
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            out.setdefault(section, [])
            continue
        key, _, value = line.partition("=")
        out[section].append((key.strip(), value.strip()))
    return out


def values(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [v for k, v in unit[section] if k == key]


def one(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> str:
    found = values(unit, section, key)
    assert len(found) == 1, (section, key, found)
    return found[0]


UNIT_TEXT = UNIT.read_text()
SERVICE = directives(UNIT_TEXT)


def scand_executable(tmp_path: Path) -> str:
    """The ``scand`` console script of this interpreter, else the one on PATH, else a
    wrapper script in ``tmp_path`` that runs ``python -m scand.cli``."""
    beside = Path(sys.executable).with_name("scand")
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    found = shutil.which("scand")
    if found:
        return found
    wrapper = tmp_path / "scand"
    wrapper.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m scand.cli "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


def render(tmp_path: Path, text: str = UNIT_TEXT) -> Path:
    """The unit with a real ExecStart (and this machine's user where ``scand`` is missing)
    as ``tmp_path/scand.service``."""
    text = text.replace(f"ExecStart={INSTALLED_SCRIPT} ",
                        f"ExecStart={scand_executable(tmp_path)} ")
    try:
        pwd.getpwnam("scand")
    except KeyError:
        user = pwd.getpwuid(os.getuid()).pw_name
        group = grp.getgrgid(os.getgid()).gr_name
        text = text.replace("\nUser=scand\n", f"\nUser={user}\n")
        text = text.replace("\nGroup=scand\n", f"\nGroup={group}\n")
    try:
        grp.getgrnam("dialout")
    except KeyError:
        text = text.replace("\nSupplementaryGroups=dialout\n",
                            f"\nSupplementaryGroups={grp.getgrgid(os.getgid()).gr_name}\n")
    path = tmp_path / "scand.service"
    path.write_text(text)
    return path


def verify(unit: Path) -> tuple[int, list[str]]:
    """``systemd-analyze verify unit``: its exit code and its stderr lines about the unit."""
    assert SYSTEMD_ANALYZE is not None
    result = subprocess.run([SYSTEMD_ANALYZE, "verify", str(unit)], cwd=unit.parent,
                            capture_output=True, text=True, timeout=WAIT_S, check=False)
    lines = [line for line in (result.stderr + result.stdout).splitlines() if line.strip()]
    return result.returncode, [line for line in lines
                               if not any(p.search(line) for p in ENVIRONMENT_LINES)]


needs_systemd_analyze = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (apt-get install systemd)")


# ------------------------------------------------------------------------ what it says


def test_the_unit_is_a_notify_service_with_a_watchdog_and_restarts() -> None:
    assert one(SERVICE, "Service", "Type") == "notify"
    assert one(SERVICE, "Service", "NotifyAccess") == "main"
    assert one(SERVICE, "Service", "Restart") == "on-failure"
    assert float(one(SERVICE, "Service", "RestartSec")) > 0
    prevent = one(SERVICE, "Service", "RestartPreventExitStatus").split()
    assert str(EXIT_CONFIG) in prevent  # 78: a restart cannot fix the config
    assert str(EXIT_USAGE) in prevent
    assert int(one(SERVICE, "Unit", "StartLimitBurst")) >= 1
    assert int(one(SERVICE, "Unit", "StartLimitIntervalSec")) > 0
    from scand.config import default_config

    watchdog_s = float(one(SERVICE, "Service", "WatchdogSec"))
    assert watchdog_s == 2.0
    assert watchdog_s >= 4 * default_config().cell.dt  # the heartbeat pings every WatchdogSec/4
    assert float(one(SERVICE, "Service", "TimeoutStopSec")) >= 10
    assert one(SERVICE, "Install", "WantedBy") == "multi-user.target"


def test_exec_start_is_scand_run_with_the_system_config() -> None:
    from scand.cli import build_parser
    from scand.commands import run

    argv = shlex.split(one(SERVICE, "Service", "ExecStart"))
    assert argv[0] == INSTALLED_SCRIPT
    args = build_parser().parse_args(argv[1:])
    assert args.func is run.run
    assert not args.sim
    assert Path(args.config) == SYSTEM_CONFIG


def test_the_unit_runs_unprivileged_and_hardened() -> None:
    s = "Service"
    assert one(SERVICE, s, "User") == "scand"
    assert "dialout" in one(SERVICE, s, "SupplementaryGroups").split()
    assert one(SERVICE, s, "CapabilityBoundingSet") == ""
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "LockPersonality",
                "MemoryDenyWriteExecute", "RestrictRealtime", "RestrictSUIDSGID",
                "ProtectKernelTunables", "ProtectKernelModules", "ProtectKernelLogs",
                "ProtectControlGroups", "ProtectClock", "ProtectHostname"):
        assert one(SERVICE, s, key) == "yes", key
    assert one(SERVICE, s, "ProtectSystem") == "strict"
    assert one(SERVICE, s, "DevicePolicy") == "closed"
    allowed = [v.split()[0] for v in values(SERVICE, s, "DeviceAllow")]
    assert {"char-ttyS", "char-ttyUSB"} <= set(allowed)
    families = one(SERVICE, s, "RestrictAddressFamilies").split()
    assert {"AF_INET", "AF_INET6", "AF_UNIX"} <= set(families)
    assert "AF_PACKET" not in families
    assert values(SERVICE, s, "SystemCallFilter")[0] == "@system-service"
    # the optional real-time priority is there, commented out
    assert "#LimitRTPRIO=30" in UNIT_TEXT
    assert not values(SERVICE, s, "LimitRTPRIO")
    assert not values(SERVICE, s, "CPUSchedulingPolicy")  # scand sets its two threads' own


def test_the_service_may_hold_the_cpu_wakeup_latency_request_the_config_ships() -> None:
    """``daemon.wakeup_latency_us`` is on as shipped: the unit lets the service reach
    ``/dev/cpu_dma_latency`` (write only), and the udev rule shipped beside it gives the
    unit's group write access to the root-owned device, and nothing more."""
    from scand.config import default_config

    assert default_config().daemon.wakeup_latency_us == 0
    s = "Service"
    allowed = {v.split()[0]: v.split()[1] for v in values(SERVICE, s, "DeviceAllow")}
    assert allowed["/dev/cpu_dma_latency"] == "w"
    rules = [line for line in UDEV_RULE.read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    assert len(rules) == 1
    keys = dict(part.strip().split("==" if "==" in part else "=", 1)
                for part in rules[0].split(","))
    assert keys == {"KERNEL": '"cpu_dma_latency"', "GROUP": f'"{one(SERVICE, s, "Group")}"',
                    "MODE": '"0620"'}  # root writes, the group writes, nobody else


def test_every_group_of_directives_is_commented() -> None:
    previous = ""
    for number, raw in enumerate(UNIT_TEXT.splitlines(), 1):
        line = raw.strip()
        is_directive = bool(line) and not line.startswith(("#", "["))
        if is_directive and (not previous or previous.startswith("[")):
            pytest.fail(f"line {number} ({line}) starts a group without a comment above it")
        previous = line


# ------------------------------------------------------------------------ systemd's view


@needs_systemd_analyze
def test_systemd_analyze_verify_accepts_the_unit_without_a_warning(tmp_path: Path) -> None:
    code, lines = verify(render(tmp_path))
    assert code == 0, lines
    assert lines == []


@needs_systemd_analyze
def test_the_verification_catches_a_misspelt_key(tmp_path: Path) -> None:
    """The check itself works with this systemd: a typo is only a warning (exit 0)."""
    text = UNIT_TEXT.replace("\nWatchdogSec=", "\nWatchdogSecs=")
    code, lines = verify(render(tmp_path, text))
    assert any("WatchdogSecs" in line for line in lines), (code, lines)


@needs_systemd_analyze
def test_systemd_rates_the_unit_well_exposed_little(tmp_path: Path) -> None:
    assert SYSTEMD_ANALYZE is not None
    unit = render(tmp_path)
    result = subprocess.run([SYSTEMD_ANALYZE, "security", "--offline=yes", "--no-pager",
                             str(unit)], cwd=tmp_path, capture_output=True, text=True,
                            timeout=WAIT_S, check=False)
    found = re.search(r"Overall exposure level for scand\.service: ([0-9.]+)", result.stdout)
    if found is None:
        pytest.skip(f"systemd-analyze security --offline is not supported here: "
                    f"{result.stderr.strip()[:200]}")
    assert float(found.group(1)) <= 2.5, result.stdout  # 0 best, 10 worst; 1.8 when written


# ------------------------------------------------------------------------ MemoryDenyWriteExecute

_MDWE_CHILD = """
import ctypes, mmap, os, sys
PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
    print("no PR_SET_MDWE:", os.strerror(ctypes.get_errno()), file=sys.stderr)
    sys.exit(3)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
except OSError:
    pass
else:
    sys.exit(4)  # the refusal is not in force
import numpy as np
a = np.random.default_rng(0).random((300, 300))
np.linalg.solve(a + 300 * np.eye(300), a.sum(axis=1))  # OpenBLAS and its threads
from scand.cli import main
sys.exit(main(["run", "--config", sys.argv[1]]))
"""


def test_memory_deny_write_execute_suits_the_installed_libraries(tmp_path: Path) -> None:
    """The daemon as the unit runs it (the sim drivers of a default config) under the
    kernel's MDWE (``prctl(PR_SET_MDWE)``, Linux ≥ 6.3): the same refusal of writable and
    executable memory that ``MemoryDenyWriteExecute=yes`` sets up. A library that needs it
    (an executable stack, a JIT) fails here, at import or at start."""
    from test_daemon import free_port

    cfg = tmp_path / "scand.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    log = tmp_path / "stderr.log"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-c", _MDWE_CHILD, str(cfg)],
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + WAIT_S
        while '"event":"started"' not in log.read_text() and time.monotonic() < deadline:
            code = proc.poll()
            if code == 3:
                pytest.skip(f"this kernel has no PR_SET_MDWE: {log.read_text().strip()}")
            assert code is None, (code, log.read_text())
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(WAIT_S) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert '"event":"zenoh bus closed"' in log.read_text()
