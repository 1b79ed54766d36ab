"""`companion sitl --mission FILE`: fly a mission end to end over the wire against the SITL world.

Starts `sitl up` as a separate process (the world and the companion then share nothing but sockets and
pseudo-terminals), waits for its endpoints, runs the companion runtime configured for them, and stops
the world again, bounded in time. The companion is the same runtime that flies the robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import CompanionError
from companion.mission.schema import Mission
from companion.runtime.app import CompanionRuntime, RuntimeReport
from companion.runtime.config import (
    ForceSensorLinkConfig,
    LinksConfig,
    RuntimeConfig,
    ServoLinkConfig,
)
from drivers.mavlink import FlightControllerLinkConfig
from drivers.natnet import NatNetClientConfig

# The world needs a few seconds to build the plant and compile nothing; it must be up within this (s).
WORLD_START_TIMEOUT_S = 60.0
WORLD_STOP_TIMEOUT_S = 10.0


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
    )  # fmt: skip
    flight_log = base.flight_log.model_copy(update={"source": "sitl"})
    return base.model_copy(update={"links": links, "log_dir": log_dir, "flight_log": flight_log})


@contextlib.contextmanager
def sitl_world(  # type: ignore[no-untyped-def]
    offboard_port: int,
    gcs_port: int,
    seed: int = 0,
    scenario: str | None = None,
    faults: str | None = None,
    mission_path: Path | None = None,
):
    """Run `sitl up` in its own process; yields its endpoints; stops it (SIGINT, then SIGKILL)."""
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
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy())
        try:
            deadline = time.monotonic() + WORLD_START_TIMEOUT_S
            while not endpoints_file.exists() or not endpoints_file.read_text(encoding="utf-8").strip().endswith("}"):
                if process.poll() is not None:
                    raise SitlWorldError(f"sitl up exited ({process.returncode}): {log_file.read_text()[-2000:]}")
                if time.monotonic() > deadline:
                    raise SitlWorldError(f"sitl up gave no endpoints within {WORLD_START_TIMEOUT_S:.0f} s")
                time.sleep(0.1)
            yield json.loads(endpoints_file.read_text(encoding="utf-8")), log_file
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
    """Fly `mission` over the wire against a fresh SITL world; the run folder goes under `log_dir`."""
    with sitl_world(offboard_port, gcs_port, seed, faults=faults, mission_path=mission_path) as (endpoints, world_log):
        config = runtime_config(endpoints, log_dir, base)
        runtime = CompanionRuntime(config, mission)
        code = asyncio.run(runtime.run())
        world = world_log.read_text(encoding="utf-8")[-4000:]
        return SitlFlight(code, runtime.report, endpoints, world, runtime.run_dir)
