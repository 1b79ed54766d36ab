"""What a mission changes in the NMPC: its speed cap as the platform's velocity bound, and a wider margin
on the duct-wall bound. One function, used by the runtime that flies a mission and by the lockstep
dry-run that checks it, so both plan under the same limits."""

from __future__ import annotations

from companion.control.nmpc.config import NmpcConfig
from companion.mission.schema import Mission

PLANNER_WALL_MARGIN_M = 0.02
"""A mission's plan keeps this margin over E33's 0.215 m (the scenarios' planner keeps 5 mm, for its
tracking error alone): a mission flies on a real robot, where a dead companion leaves the last setpoint
flown until the autopilot's offboard-loss hold while the arm goes limp (1.2-1.4 cm towards the wall in
SITL; at 1 cm of margin the ducts reached 0.208-0.212 m, at 2 cm 0.220-0.221 m; docs/design.md
decision 20). Without any margin the tracking error alone took the ducts 2 mm inside the bound on
S2-contact."""


def nmpc_for_mission(nmpc: NmpcConfig, mission: Mission) -> NmpcConfig:
    cap = mission.limits.max_speed_mps
    return nmpc.model_copy(
        update={
            "platform_velocity_min_mps": (-cap,) * 3,
            "platform_velocity_max_mps": (cap,) * 3,
            "duct_wall_margin_m": PLANNER_WALL_MARGIN_M,
        }
    )
