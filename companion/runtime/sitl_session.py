"""`companion sitl --mission FILE`: fly a mission end to end over the wire against the SITL world.

Starts `sitl up` as a separate process (the world and the companion then share nothing but sockets and
pseudo-terminals), waits for its endpoints, runs the companion runtime configured for them, and stops
the world again, bounded in time. The companion is the same runtime that flies the robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import importlib.util
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from companion.control.planning import IndependentState, PlannerStep, PlanStatus, RatePlanner, TargetTrajectory
from companion.errors import CompanionError
from companion.mission.schema import Mission
from companion.runtime.app import CompanionRuntime, RuntimeReport
from companion.runtime.config import (
    ForceSensorLinkConfig,
    LinksConfig,
    RuntimeConfig,
    ServoLinkConfig,
    VisionBridgeConfig,
)
from drivers.mavlink import FlightControllerLinkConfig
from drivers.natnet import NatNetClientConfig

# The world needs a few seconds to build the plant and compile nothing; it must be up within this (s).
WORLD_START_TIMEOUT_S = 60.0
WORLD_STOP_TIMEOUT_S = 10.0
# prctl(2) option: the signal the kernel sends the child when the thread that forked it exits.
PR_SET_PDEATHSIG = 1
# Fault kinds the companion applies itself (sitl.faults.COMPANION_KINDS; the world only records them).
COMPANION_FAULT_KINDS = frozenset({"nmpc_failure"})


class SitlWorldError(CompanionError, RuntimeError):
    """The SITL world did not come up, or died."""


@dataclass(frozen=True)
class SitlFlight:
    exit_code: int
    report: RuntimeReport
    endpoints: dict[str, Any]
    world_log: str
    run_dir: Path
    """The run's folder: log.mcap, metrics.json, timing.json."""


def runtime_config(endpoints: dict[str, Any], log_dir: Path, base: RuntimeConfig | None = None) -> RuntimeConfig:
    """The companion's configuration for a SITL world's endpoints."""
    base = base if base is not None else RuntimeConfig(kind="companion_config", schema_version=1)
    links = LinksConfig(
        mavlink=FlightControllerLinkConfig(endpoint=endpoints["mavlink_offboard_url"]),
        natnet=NatNetClientConfig(
            server_address=endpoints["natnet_server"], command_port=endpoints["natnet_command_port"],
            rigid_body_name=endpoints["natnet_rigid_body"],
        ),
        servos=ServoLinkConfig(port=endpoints["servo_port"], baud_rate=endpoints["servo_baud"]),
        force_sensor=ForceSensorLinkConfig(interface=endpoints["can_interface"], channel=endpoints["can_channel"]),
        vision_bridge=_vision_bridge(endpoints, base.links.vision_bridge),
    )  # fmt: skip
    flight_log = base.flight_log.model_copy(update={"source": "sitl"})
    return base.model_copy(update={"links": links, "log_dir": log_dir, "flight_log": flight_log})


def _vision_bridge(endpoints: dict[str, Any], base: VisionBridgeConfig) -> VisionBridgeConfig:
    """The base's bridge settings on the world's vision link, when the world has one (`sitl up --vision-port`)."""
    url = endpoints.get("mavlink_vision_url")
    if url is None:
        return base
    return base.model_copy(update={"mavlink": base.mavlink.model_copy(update={"endpoint": url})})


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing holds now (for a world's MAVLink ports)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SitlWorldHandle(NamedTuple):
    endpoints: dict[str, Any]
    """What `sitl up` wrote: the companion's links (`runtime_config`)."""
    log_file: Path
    """The world's stdout and stderr."""
    started_s: float
    """Monotonic time at which the endpoints appeared: the world's clock (zero of a `world` fault clock)
    started at most one poll (0.1 s) before."""
    pid: int


def die_with_parent() -> Callable[[], None]:
    """A `preexec_fn` that has the kernel send the child SIGTERM when its parent dies (even by SIGKILL), so
    a killed companion or test runner leaves no world behind. The library is loaded before the fork: the
    child only makes two system calls. Caveat of PR_SET_PDEATHSIG: it fires when the *thread* that forked
    exits, so start the world from a thread that outlives it (the main thread here)."""
    libc = ctypes.CDLL(None, use_errno=True)
    parent = os.getpid()

    def preexec() -> None:
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the parent died before the prctl took effect
            os._exit(1)

    return preexec


@contextlib.contextmanager
def sitl_world(
    offboard_port: int,
    gcs_port: int,
    seed: int = 0,
    scenario: str | None = None,
    faults: str | None = None,
    mission_path: Path | None = None,
) -> Iterator[SitlWorldHandle]:
    """Run `sitl up` in its own process (which dies with this one); yields its handle; stops it (SIGINT,
    then SIGKILL)."""
    with tempfile.TemporaryDirectory(prefix="sitl-") as folder:
        endpoints_file = Path(folder) / "endpoints.json"
        log_file = Path(folder) / "world.log"
        command = [sys.executable, "-m", "sitl.cli", "up", "--endpoints", str(endpoints_file), "--seed", str(seed),
                   "--offboard-port", str(offboard_port), "--gcs-port", str(gcs_port)]  # fmt: skip
        if scenario is not None:
            command += ["--scenario", scenario]
        if faults is not None:
            command += ["--faults", str(faults)]
        if mission_path is not None:
            command += ["--mission", str(mission_path)]
        with open(log_file, "w", encoding="utf-8") as log:
            process = subprocess.Popen(  # preexec_fn: see die_with_parent
                command, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy(), preexec_fn=die_with_parent()
            )
        try:
            deadline = time.monotonic() + WORLD_START_TIMEOUT_S
            while not endpoints_file.exists() or not endpoints_file.read_text(encoding="utf-8").strip().endswith("}"):
                if process.poll() is not None:
                    raise SitlWorldError(f"sitl up exited ({process.returncode}): {log_file.read_text()[-2000:]}")
                if time.monotonic() > deadline:
                    raise SitlWorldError(f"sitl up gave no endpoints within {WORLD_START_TIMEOUT_S:.0f} s")
                time.sleep(0.1)
            endpoints, started_s = json.loads(endpoints_file.read_text(encoding="utf-8")), time.monotonic()
            yield SitlWorldHandle(endpoints, log_file, started_s, process.pid)
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(WORLD_STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(WORLD_STOP_TIMEOUT_S)


def fly_mission(
    mission: Mission,
    mission_path: Path,
    log_dir: Path,
    *,
    offboard_port: int = 14540,
    gcs_port: int = 14550,
    seed: int = 0,
    base: RuntimeConfig | None = None,
    faults: str | None = None,
) -> SitlFlight:
    """Fly `mission` over the wire against a fresh SITL world; the run folder goes under `log_dir`. The
    schedule's companion-side faults (nmpc_failure) are applied to the runtime's NMPC."""
    schedule = companion_faults(faults) if faults is not None else None
    with sitl_world(offboard_port, gcs_port, seed, faults=faults, mission_path=mission_path) as world:
        config = runtime_config(world.endpoints, log_dir, base)
        runtime = CompanionRuntime(config, mission)
        if schedule is not None and schedule.windows:
            inject_nmpc_failures(runtime, schedule, world.started_s)
        code = asyncio.run(runtime.run())
        world_log = world.log_file.read_text(encoding="utf-8")[-4000:]
        return SitlFlight(code, runtime.report, world.endpoints, world_log, runtime.run_dir)


# --- the companion's side of a fault schedule (a test hook) ------------------------------------------


def fault_schedule_path(faults: str | Path) -> Path:
    """The schedule file `sitl up --faults` reads: a path, or the name of a shipped schedule (located in the
    `sitl` package's folder without importing it: the companion never imports the world)."""
    path = Path(faults)
    if path.suffix in (".yaml", ".yml") or path.exists():
        return path
    spec = importlib.util.find_spec("sitl")
    if spec is None or spec.origin is None:
        raise SitlWorldError(f"fault schedule {faults!r}: not a file, and the sitl package is not installed")
    return Path(spec.origin).parent / "faults" / f"{faults}.yaml"


class CompanionFaults(NamedTuple):
    """The part of a fault schedule the companion applies itself."""

    clock: str
    """What the windows' times count from: "world", "first_arming" or "first_contact" (sitl.faults)."""
    windows: list[tuple[float, float]]
    """(start, end) of the nmpc_failure entries on that clock (s; end inf for no duration)."""


def companion_faults(faults: str | Path) -> CompanionFaults:
    """The schedule's nmpc_failure entries. Read without the world's schema: `sitl up` validates the same
    file and refuses a bad one."""
    try:
        data = yaml.safe_load(fault_schedule_path(faults).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise SitlWorldError(f"fault schedule {faults!r}: {exc}") from None
    data = data if isinstance(data, dict) else {}
    entries = data.get("faults", [])
    windows = []
    for entry in entries if isinstance(entries, list) else []:
        if isinstance(entry, dict) and entry.get("kind") in COMPANION_FAULT_KINDS:
            start = float(entry.get("at_s", 0.0))
            duration = entry.get("duration_s")
            windows.append((start, math.inf if duration is None else start + float(duration)))
    return CompanionFaults(str(data.get("clock", "world")), windows)


def schedule_origin(runtime: CompanionRuntime, clock: str, world_started_s: float) -> Callable[[], float | None]:
    """The runtime time (s since its t0) at which the schedule's clock reads 0, or None while it has not
    started: the world's start (both clocks monotonic), or the first arming or contact the runtime saw."""
    if clock == "first_arming":
        return lambda: runtime.first_armed_s
    if clock == "first_contact":
        return lambda: runtime.first_contact_s
    offset = world_started_s - runtime.t0
    return lambda: offset


class InjectedNmpcFailures:
    """TEST HOOK, never configured on the robot: wraps the control core's rate planner so that inside the
    given windows (schedule seconds, counted from `origin_s()`, a runtime time) every planner step fails the
    way the NMPC's own last resort does (FALLBACK_HOLD: hold the measured state, u = 0) instead of solving,
    and `last_result` is None (no solver verdict, so the failure is not taken for a deadline miss). Outside
    them the real planner runs."""

    def __init__(
        self, planner: RatePlanner, windows: Sequence[tuple[float, float]], origin_s: Callable[[], float | None]
    ) -> None:
        self.planner = planner
        self.windows = tuple(windows)
        self.origin_s = origin_s
        self.name = planner.name
        self.period_s = planner.period_s
        self.failed_steps = 0
        self._failing = False

    def failing(self, t_s: float) -> bool:
        origin = self.origin_s()
        return origin is not None and any(start <= t_s - origin < end for start, end in self.windows)

    @property
    def last_result(self) -> Any:
        return None if self._failing else getattr(self.planner, "last_result", None)

    def step(
        self, t_s: float, state: IndependentState, targets: TargetTrajectory, u_previous: np.ndarray
    ) -> PlannerStep:
        self._failing = self.failing(t_s)
        if not self._failing:
            return self.planner.step(t_s, state, targets, u_previous)
        self.failed_steps += 1
        return PlannerStep(u=np.zeros_like(u_previous), status=PlanStatus.FALLBACK_HOLD)


def inject_nmpc_failures(
    runtime: CompanionRuntime, schedule: CompanionFaults, world_started_s: float
) -> InjectedNmpcFailures:
    """Install `InjectedNmpcFailures` on `runtime`'s control core (before `runtime.run()`)."""
    planner = runtime.core.rate_planner
    if planner is None:
        raise SitlWorldError("nmpc_failure needs a rate planner (planner: nmpc or clik)")
    origin = schedule_origin(runtime, schedule.clock, world_started_s)
    hook = InjectedNmpcFailures(planner, schedule.windows, origin)
    runtime.core.rate_planner = hook
    return hook
