"""`companion run`, `companion sitl` and `companion bench loops`: the runtime from the command line.

- `companion run --config FILE [--mission FILE]`: the robot's entry point (systemd's ExecStart): bring the
  links up, fly the mission if one is given (else hold the arm and wait for a stop), exit with a status.
- `companion sitl --mission FILE`: the same runtime against a SITL world it starts in its own process,
  over the wire (MAVLink, NatNet, Dynamixel, CAN); leaves the run folder (log.mcap, metrics.json,
  timing.json) under `--out`.
- `companion bench loops`: a SITL flight of a short mission, reported as the runtime's timing (arm loop
  rate and jitter, setpoint gaps, mocap-to-ODOMETRY latency, NMPC solve time inside the runtime).

Exit codes: 0 mission done; 1 mission aborted; 2 usage or configuration mistake; 3 a device fault.
"""

from __future__ import annotations

import argparse
import asyncio
import json
from pathlib import Path
from typing import Any

from companion.runtime.app import CompanionRuntime, configure_process
from companion.runtime.config import RuntimeConfig, load_runtime_config

DEFAULT_SITL_OUT = Path("out") / "sitl"
BENCH_MISSION = "S1-step"
"""The shipped mission `bench loops` flies (take-off, one reach, landing)."""


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, help="companion.yaml (kind: companion_config)")
    parser.add_argument("--mission", type=Path, default=None, help="mission file (overrides the config's)")
    parser.add_argument("--check", action="store_true", help="validate the configuration and mission, then exit")


def add_sitl_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", type=Path, required=True, help="mission file (mission_scripts/*.yaml)")
    parser.add_argument("--config", type=Path, default=None, help="companion.yaml; links are set to the world's")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the world (default 0)")
    parser.add_argument("--out", type=Path, default=DEFAULT_SITL_OUT, help="run folders go here (default out/sitl)")
    parser.add_argument("--faults", default=None, help="fault schedule for the world (name or YAML file)")
    parser.add_argument("--live-view", type=int, default=None, metavar="PORT", help="Foxglove WebSocket port")
    _add_ports(parser)


def add_bench_loops_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", type=Path, default=None, help=f"mission to fly (default {BENCH_MISSION})")
    parser.add_argument("--out", type=Path, default=Path("out") / "bench-loops")
    _add_ports(parser)


def _add_ports(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--offboard-port", type=int, default=14540, help="offboard MAVLink port (PX4: 14540)")
    parser.add_argument("--gcs-port", type=int, default=14550, help="ground-station MAVLink port (PX4: 14550)")


def run_main(args: argparse.Namespace) -> int:
    from companion.mission.schema import load_mission

    config = load_runtime_config(args.config)
    mission_path = args.mission if args.mission is not None else config.mission
    mission = load_mission(mission_path)[0] if mission_path is not None else None
    if args.check:
        what = f"mission {mission.name} ({len(mission.steps)} steps)" if mission is not None else "no mission"
        print(f"{args.config}: valid; {what}")
        return 0
    configure_process()
    return asyncio.run(CompanionRuntime(config, mission).run())


def sitl_main(args: argparse.Namespace) -> int:
    flight = _fly(args.mission, args, args.config, faults=args.faults, live_view=args.live_view)
    print(_flight_summary(flight))
    return flight.exit_code


def bench_loops_main(args: argparse.Namespace) -> int:
    mission = args.mission if args.mission is not None else _shipped_mission(BENCH_MISSION)
    flight = _fly(mission, args)
    timing = flight.report.timing()
    print(json.dumps(timing, indent=2))
    print(_timing_line(timing))
    return flight.exit_code


def _fly(mission_path: Path, args: argparse.Namespace, config_path: Path | None = None, **options: Any) -> Any:
    from companion.mission.schema import load_mission
    from companion.runtime.sitl_session import fly_mission

    mission = load_mission(mission_path)[0]
    base = load_runtime_config(config_path) if config_path is not None else None
    if options.get("live_view") is not None:
        base = base if base is not None else RuntimeConfig(kind="companion_config", schema_version=1)
        log_config = base.flight_log.model_copy(update={"live_view_port": options["live_view"]})
        base = base.model_copy(update={"flight_log": log_config})
    configure_process()
    return fly_mission(
        mission,
        mission_path,
        args.out,
        offboard_port=args.offboard_port,
        gcs_port=args.gcs_port,
        seed=getattr(args, "seed", 0),
        base=base,
        faults=options.get("faults"),
    )


def _shipped_mission(name: str) -> Path:
    path = Path(__file__).resolve().parents[2] / "mission_scripts" / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"shipped mission {name!r} not found at {path}: pass --mission FILE")
    return path


def _flight_summary(flight: Any) -> str:
    report = flight.report
    lines = [
        f"mission {report.mission_outcome or 'not finished'} (exit {flight.exit_code}); run folder {flight.run_dir}"
    ]
    lines.append(_timing_line(report.timing()))
    lines += [f"  {t:8.2f} s  {text}" for t, text in report.events]
    return "\n".join(lines)


def _timing_line(timing: dict[str, Any]) -> str:
    arm, sp = timing.get("arm_loop", {}), timing.get("setpoint_gap_ms", {})
    vision, solve = timing.get("vision_latency_ms", {}), timing.get("planner_solve_ms", {})

    def num(d: dict[str, Any], key: str, digits: int = 1) -> str:
        return "-" if key not in d else f"{d[key]:.{digits}f}"

    return (
        f"arm loop {num(arm, 'rate_hz')} Hz (p99 jitter {num(arm, 'jitter_p99_ms')} ms); setpoint max gap "
        f"{num(sp, 'max')} ms; mocap->ODOMETRY latency p50 {num(vision, 'p50')} / p99 {num(vision, 'p99')} ms; "
        f"NMPC solve p50 {num(solve, 'p50', 2)} / p99 {num(solve, 'p99')} ms"
    )
