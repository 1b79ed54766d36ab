"""The systemd unit, its udev rule and CAN network file, and the install script.

The unit is checked twice: parsed here for the directives the robot depends on, and, when systemd's own
tools are on the machine, loaded by `systemd-analyze verify` (every warning about the unit fails the test)
and scored by `systemd-analyze security --offline`. The install script runs with `--dry-run` and into a
temporary `--root`, with stand-ins on PATH that fail the test if a command that changes the live system
(useradd, systemctl, udevadm, ...) is ever executed.
"""

from __future__ import annotations

import configparser
import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SYSTEMD = REPO / "systemd"
UNIT = SYSTEMD / "companion.service"
VISION_UNIT = SYSTEMD / "companion-vision.service"
INSTALL = SYSTEMD / "install.sh"
SHIPPED = ("install.sh", "companion.service", "companion-vision.service", "99-u2d2-latency.rules", "80-can0.network")
UNITS = ("companion.service", "companion-vision.service")
# Commands that change the live system: in the tests they must never run (in --root mode) or only be printed
# (in --dry-run mode).
LIVE_COMMANDS = ("useradd", "usermod", "groupadd", "systemctl", "udevadm", "networkctl")
FILE_COMMANDS = ("install", "cp", "chmod", "chown")


def _parse(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    parser.read(path, encoding="utf-8")
    return parser


def _values(path: Path, key: str) -> list[str]:
    """Every value of a directive that systemd accumulates (DeviceAllow=, SystemCallFilter=)."""
    return [line.split("=", 1)[1] for line in path.read_text().splitlines() if line.startswith(f"{key}=")]


# --- the unit ----------------------------------------------------------------------------------------------


def test_unit_has_the_service_contract() -> None:
    unit = _parse(UNIT)
    assert unit.sections() == ["Unit", "Service", "Install"]
    service = unit["Service"]
    assert service["Type"] == "notify" and service["NotifyAccess"] == "main"
    assert service["Restart"] == "on-failure" and float(service["RestartSec"]) > 0
    watchdog_s = float(service["WatchdogSec"])
    assert 0 < watchdog_s < float(service["TimeoutStartSec"])
    assert int(unit["Unit"]["StartLimitBurst"]) >= 1 and int(unit["Unit"]["StartLimitIntervalSec"]) > 0
    assert re.fullmatch(r"/\S+/companion run --config /etc/companion/companion\.yaml", service["ExecStart"])
    assert service["EnvironmentFile"] == "-/etc/companion/companion.env"
    assert service["User"] == service["Group"] == "companion"
    assert "dialout" in service["SupplementaryGroups"].split()
    assert unit["Install"]["WantedBy"] == "multi-user.target"
    assert "network-online.target" in unit["Unit"]["After"]


def test_unit_is_hardened_but_keeps_devices_sockets_and_scheduling() -> None:
    service = _parse(UNIT)["Service"]
    expected = {
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "NoNewPrivileges": "yes",
        "CapabilityBoundingSet": "",
        "AmbientCapabilities": "",
        "DevicePolicy": "closed",
        "LogsDirectory": "companion",
        "StateDirectory": "companion",
        "RestrictRealtime": "no",  # the runtime may opt a thread into SCHED_FIFO
        "SystemCallArchitectures": "native",
    }
    assert {key: service.get(key) for key in expected} == expected
    assert service.get("PrivateDevices", "no") == "no"  # would hide /dev/ttyUSB*
    families = set(service["RestrictAddressFamilies"].split())
    assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"} <= families
    assert {"char-ttyUSB rw", "char-ttyACM rw", "char-ttyAMA rw"} <= set(_values(UNIT, "DeviceAllow"))
    assert int(service["LimitRTPRIO"]) > 0 and int(service["Nice"]) < 0
    assert "CPUSchedulingPolicy" not in service  # fails the unit on CONFIG_RT_GROUP_SCHED kernels
    assert "@system-service" in _values(UNIT, "SystemCallFilter")


def test_every_non_obvious_line_has_a_comment_above_it() -> None:
    lines = UNIT.read_text().splitlines()
    needs_reason = (
        "NotifyAccess", "WatchdogSec", "KillSignal", "Nice", "DevicePolicy", "RestrictRealtime",
        "RestrictAddressFamilies", "CapabilityBoundingSet", "SupplementaryGroups", "StartLimitIntervalSec",
    )  # fmt: skip
    for key in needs_reason:
        index = next(i for i, line in enumerate(lines) if line.startswith(f"{key}="))
        assert lines[index - 1].startswith("#"), f"{key}= has no comment saying why"


def test_vision_unit_always_comes_back_with_its_own_watchdog_and_the_same_hardening() -> None:
    unit = _parse(VISION_UNIT)
    assert unit.sections() == ["Unit", "Service", "Install"]
    service, companion = unit["Service"], _parse(UNIT)["Service"]
    assert service["Type"] == "notify" and service["NotifyAccess"] == "main"
    assert service["Restart"] == "always" and float(service["RestartSec"]) > 0
    assert service["RestartPreventExitStatus"] == "2"  # a configuration mistake: a restart would not fix it
    assert unit["Unit"]["StartLimitIntervalSec"] == "0"  # the vision stream never gives up
    assert 0 < float(service["WatchdogSec"]) < float(companion["WatchdogSec"])
    command = "/opt/companion/venv/bin/companion vision-bridge --config /etc/companion/companion.yaml"
    assert service["ExecStart"] == command and service["ExecCondition"] == command + " --check"
    assert "companion.service" not in unit["Unit"].get("Requires", "") + unit["Unit"].get("BindsTo", "")
    shared = ("User", "Group", "SupplementaryGroups", "EnvironmentFile", "NoNewPrivileges", "CapabilityBoundingSet",
              "ProtectSystem", "ProtectHome", "PrivateTmp", "DevicePolicy", "ProtectKernelTunables", "ProtectProc",
              "RestrictNamespaces", "PrivateIPC", "SystemCallArchitectures", "SystemCallErrorNumber")  # fmt: skip
    assert {key: service.get(key) for key in shared} == {key: companion.get(key) for key in shared}
    assert set(_values(VISION_UNIT, "DeviceAllow")) == {"char-ttyACM rw", "char-ttyAMA rw", "char-ttyUSB rw"}
    assert "AF_CAN" not in service["RestrictAddressFamilies"] and service["RestrictRealtime"] == "yes"
    assert _values(VISION_UNIT, "SystemCallFilter") == _values(UNIT, "SystemCallFilter")
    assert unit["Install"]["WantedBy"] == "multi-user.target"
    lines = VISION_UNIT.read_text().splitlines()
    for key in ("NotifyAccess", "WatchdogSec", "Restart", "StartLimitIntervalSec", "ExecCondition", "DevicePolicy"):
        index = next(i for i, line in enumerate(lines) if line.startswith(f"{key}="))
        assert lines[index - 1].startswith("#"), f"{key}= has no comment saying why"


@pytest.fixture
def verify_root(tmp_path: Path) -> Path:
    """A root holding systemd's own units, the unit as install.sh installs it, and a stand-in executable."""
    system_units = next((p for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")) if p.is_dir()), None)
    if system_units is None:
        pytest.skip("no systemd unit directory on this machine")
    root = tmp_path / "root"
    shutil.copytree(system_units, root / "usr/lib/systemd/system", symlinks=True)
    done = _install("--root", str(root), "--prefix", "/opt/companion")
    assert done.returncode == 0, done.stderr
    executable = root / "opt/companion/venv/bin/companion"
    executable.parent.mkdir(parents=True)
    executable.write_text("#!/bin/sh\n")
    executable.chmod(0o755)
    return root


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze missing: apt-get install systemd")
@pytest.mark.parametrize("unit", UNITS)
def test_systemd_analyze_verify_accepts_the_unit(verify_root: Path, unit: str) -> None:
    done = subprocess.run(
        ["systemd-analyze", "verify", f"--root={verify_root}", "--man=no", "--generators=no", unit],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    complaints = [line for line in (done.stdout + done.stderr).splitlines() if "companion" in line]
    assert done.returncode == 0 and complaints == [], done.stdout + done.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze missing: apt-get install systemd")
@pytest.mark.parametrize("unit", UNITS)
def test_systemd_analyze_security_scores_the_unit_ok(verify_root: Path, unit: str) -> None:
    done = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", f"--root={verify_root}", "--no-pager", unit],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    score = re.search(rf"Overall exposure level for {re.escape(unit)}: ([0-9.]+)", done.stdout)
    if score is None:
        pytest.skip(f"this systemd-analyze cannot score offline (needs systemd >= 250): {done.stderr.strip()}")
    # 0 = fully locked down, 10 = unprotected; systemd calls below 4 "OK". The unit scores 1.9 on systemd 252:
    # what remains is what the robot needs (network, serial devices, netlink, RT scheduling).
    assert float(score.group(1)) <= 3.0, done.stdout


def test_udev_rule_sets_the_ftdi_latency_timer_to_1_ms() -> None:
    rules = [line for line in (SYSTEMD / "99-u2d2-latency.rules").read_text().splitlines() if line and line[0] != "#"]
    # protocols.md b.9
    assert rules == ['ACTION=="add", SUBSYSTEM=="usb-serial", DRIVERS=="ftdi_sio", ATTR{latency_timer}="1"']


def test_can_network_brings_can0_up_at_1_mbit_without_delaying_boot() -> None:
    network = _parse(SYSTEMD / "80-can0.network")
    assert network["Match"]["Name"] == "can0"
    assert network["CAN"]["BitRate"] == "1M"
    assert network["Link"]["RequiredForOnline"] == "no"


# --- the install script ------------------------------------------------------------------------------------


def test_install_script_is_valid_bash() -> None:
    done = subprocess.run(["bash", "-n", str(INSTALL)], capture_output=True, text=True, timeout=10, check=False)
    assert done.returncode == 0, done.stderr
    assert (
        INSTALL.read_text().splitlines()[:1] == ["#!/usr/bin/env bash"] and "set -euo pipefail" in INSTALL.read_text()
    )
    assert os.access(INSTALL, os.X_OK)


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed (apt-get install shellcheck)")
def test_install_script_passes_shellcheck() -> None:
    done = subprocess.run(["shellcheck", str(INSTALL)], capture_output=True, text=True, timeout=30, check=False)
    assert done.returncode == 0, done.stdout


@pytest.fixture
def guard(tmp_path: Path) -> tuple[dict[str, str], Path]:
    """PATH stand-ins that log and fail: (environment, log file). `getent` reports no `companion` user."""
    shims, log = tmp_path / "shims", tmp_path / "shims.log"
    shims.mkdir()
    for name in (*LIVE_COMMANDS, *FILE_COMMANDS, "getent"):
        body = f'echo "{name} $*" >> "{log}"\nexit 1\n'
        if name == "getent":  # read-only: answers so that the live path can be exercised
            body = 'if [ "$1 $2" = "group dialout" ]; then echo "dialout:x:20:"; exit 0; fi\nexit 2\n'
        (shims / name).write_text("#!/bin/sh\n" + body)
        (shims / name).chmod(0o755)
    return {**os.environ, "PATH": f"{shims}:{os.environ['PATH']}"}, log


def _install(*args: str, env: dict[str, str] | None = None, script: Path = INSTALL) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(script), *args], capture_output=True, text=True, timeout=30, check=False, env=env
    )


def _guard_restricted_to(guard: tuple[dict[str, str], Path], names: tuple[str, ...]) -> dict[str, str]:
    """An environment whose PATH stand-ins cover only `names` (the rest run for real)."""
    env, _ = guard
    shims = Path(env["PATH"].split(":", 1)[0])
    for shim in shims.iterdir():
        if shim.name not in names and shim.name != "getent":
            shim.unlink()
    return env


def test_dry_run_changes_nothing_and_says_what_it_would_do(tmp_path: Path, guard: tuple[dict[str, str], Path]) -> None:
    env, log = guard
    root = tmp_path / "root"
    root.mkdir()
    key = tmp_path / "mavlink.key"
    key.write_text("secret\n")
    done = _install("--dry-run", "--root", str(root), "--with-can", "--key", str(key), env=env)
    assert done.returncode == 0, done.stderr
    assert list(root.iterdir()) == [] and not log.exists()
    printed = done.stdout
    assert f"+ install -m 0644 {SYSTEMD}/99-u2d2-latency.rules {root}/etc/udev/rules.d/99-u2d2-latency.rules" in printed
    assert f"+ install -d -m 0750 {root}/etc/companion" in printed
    assert f"+ install -m 0600 {key} {root}/etc/companion/mavlink.key" in printed
    assert f"{root}/etc/systemd/network/80-can0.network" in printed
    assert "+ useradd" not in printed and "+ systemctl" not in printed and "+ udevadm" not in printed


def test_dry_run_on_the_live_system_prints_user_creation_and_runs_nothing(guard: tuple[dict[str, str], Path]) -> None:
    env, log = guard
    done = _install("--dry-run", env=env)
    assert done.returncode == 0, done.stderr
    assert not log.exists(), log.read_text()  # no stand-in was executed
    printed = done.stdout
    assert "+ useradd --system --user-group --home-dir /var/lib/companion" in printed
    assert "+ usermod --append --groups dialout companion" in printed
    assert "+ install -d -m 0750 -o root -g companion /etc/companion" in printed
    assert "+ install -m 0644 -o root -g root " in printed and " /etc/systemd/system/companion.service" in printed
    assert " /etc/systemd/system/companion-vision.service" in printed


def _shipped_copy(tmp_path: Path, *, with_example: bool) -> Path:
    source = tmp_path / "src"
    source.mkdir()
    for name in SHIPPED:
        shutil.copy2(SYSTEMD / name, source / name)
    if with_example:  # the lead's configuration schema, here a stand-in
        (source / "companion.yaml.example").write_text("type: companion-config\nversion: 1\n")
    return source


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("with_example", [True, False], ids=["with-example", "without-example"])
def test_install_into_a_root_is_complete_idempotent_and_keeps_local_files(
    tmp_path: Path, guard: tuple[dict[str, str], Path], with_example: bool
) -> None:
    env = _guard_restricted_to(guard, LIVE_COMMANDS)
    _, log = guard
    script = _shipped_copy(tmp_path, with_example=with_example) / "install.sh"
    root = tmp_path / "root"
    root.mkdir()
    key = tmp_path / "mavlink.key"
    key.write_text("secret\n")
    args = ("--root", str(root), "--prefix", "/srv/companion", "--with-can")
    first = _install(*args, "--key", str(key), env=env, script=script)
    assert first.returncode == 0, first.stderr
    etc = root / "etc"
    modes = {
        "companion": 0o750,
        "companion/companion.env": 0o640,
        "companion/mavlink.key": 0o600,
        "systemd/system/companion.service": 0o644,
        "systemd/system/companion-vision.service": 0o644,
        "udev/rules.d/99-u2d2-latency.rules": 0o644,
        "systemd/network/80-can0.network": 0o644,
    }
    if with_example:
        modes["companion/companion.yaml"] = 0o640
    assert {name: _mode(etc / name) for name in modes} == modes
    assert (etc / "companion/companion.yaml").exists() == with_example
    unit = (etc / "systemd/system/companion.service").read_text()
    assert "ExecStart=/srv/companion/venv/bin/companion run --config /etc/companion/companion.yaml\n" in unit
    assert unit.replace("/srv/companion/", "/opt/companion/") == UNIT.read_text()
    vision = (etc / "systemd/system/companion-vision.service").read_text()
    assert (
        "ExecStart=/srv/companion/venv/bin/companion vision-bridge --config /etc/companion/companion.yaml\n" in vision
    )
    assert vision.replace("/srv/companion/", "/opt/companion/") == VISION_UNIT.read_text()
    assert (etc / "udev/rules.d/99-u2d2-latency.rules").read_bytes() == (SYSTEMD / "99-u2d2-latency.rules").read_bytes()

    # Local edits to configuration survive; a key left world-readable is tightened; nothing is duplicated.
    (etc / "companion/companion.env").write_text("COMPANION_LOG_LEVEL=debug\n")
    (etc / "companion/other.key").write_text("x")
    (etc / "companion/other.key").chmod(0o644)
    tree_before = sorted(p.relative_to(root) for p in root.rglob("*"))
    second = _install(*args, env=env, script=script)
    assert second.returncode == 0, second.stderr
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == tree_before
    assert (etc / "companion/companion.env").read_text() == "COMPANION_LOG_LEVEL=debug\n"
    assert _mode(etc / "companion/other.key") == 0o600
    assert "unchanged:" in second.stdout

    # A unit edited in place is replaced, and the edit kept aside.
    (etc / "systemd/system/companion.service").write_text("[Service]\nExecStart=/bin/false\n")
    third = _install(*args, env=env, script=script)
    assert third.returncode == 0, third.stderr
    assert (etc / "systemd/system/companion.service").read_text() == unit
    assert (etc / "systemd/system/companion.service.bak").read_text() == "[Service]\nExecStart=/bin/false\n"
    assert not log.exists(), log.read_text()  # no useradd/systemctl/udevadm under --root


def test_install_rejects_bad_arguments(tmp_path: Path) -> None:
    for args in (["--root", str(tmp_path / "missing")], ["--root", str(tmp_path), "--prefix", "relative"],
                 ["--root", str(tmp_path), "--prefix", "/a#b"], ["--root", str(tmp_path), "--key", "/nonexistent"],
                 ["--bogus"]):  # fmt: skip
        done = _install(*args)
        assert done.returncode != 0 and "error" in done.stderr, args
    assert list(tmp_path.iterdir()) == []
    assert _install("--help").returncode == 0
