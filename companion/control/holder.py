"""Fixed-reference holder: the companion's stand-in planner before the real planners run.

It plays a timed program of platform poses and joint angles, each reached by a minimum-jerk ramp
(or a step, with a zero ramp), and reports the end-effector point that the referenced posture puts
the tool at, so that a run can be scored against it like a planner's run.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass

import numpy as np

from companion.control.trajectory import min_jerk
from companion.control.types import JointReference, PlatformSetpoint
from companion.model.rigid_body import RobotModel


@dataclass(frozen=True)
class HolderWaypoint:
    t_s: float
    """Time the ramp towards this waypoint starts (s)."""
    platform_position_m: np.ndarray
    yaw_rad: float
    joints_rad: np.ndarray
    ramp_s: float
    """Duration of the minimum-jerk ramp from the previous waypoint (s); 0 is a step."""


@dataclass(frozen=True)
class Plan:
    """What a planner hands on: platform setpoint, joint reference, and the end-effector target."""

    platform: PlatformSetpoint
    joints: JointReference
    ee_target_m: np.ndarray
    """End-effector target at this instant, world frame (m)."""


class FixedReferenceHolder:
    name = "holder"

    def __init__(self, model: RobotModel, program: list[HolderWaypoint]) -> None:
        if not program:
            raise ValueError("a fixed-reference program needs at least one waypoint")
        times = [w.t_s for w in program]
        if any(b < a for a, b in itertools.pairwise(times)):
            raise ValueError("fixed-reference waypoints must be in time order")
        self.model = model
        self.program = program
        self._times = times
        # The target is the posture being ramped to, so a move is scored from its start.
        self._ee_targets = [
            model.ee_position(np.concatenate([w.platform_position_m, [0.0, 0.0, w.yaw_rad], w.joints_rad]))
            for w in program
        ]
        self._held: tuple[int, Plan] | None = None

    def plan(self, t_s: float) -> Plan:
        k = max(0, bisect.bisect_right(self._times, t_s) - 1)
        goal = self.program[k]
        if t_s - goal.t_s >= goal.ramp_s:  # holding: the same plan until the next waypoint
            if self._held is None or self._held[0] != k:
                self._held = (k, self._ramp(k, goal, goal.ramp_s))
            return self._held[1]
        return self._ramp(k, goal, t_s - goal.t_s)

    def _ramp(self, k: int, goal: HolderWaypoint, elapsed: float) -> Plan:
        start = self.program[k - 1] if k > 0 else goal
        start_pose = np.concatenate([start.platform_position_m, [start.yaw_rad], start.joints_rad])
        goal_pose = np.concatenate([goal.platform_position_m, [goal.yaw_rad], goal.joints_rad])
        pose, rate, accel = min_jerk(start_pose, goal_pose, elapsed, goal.ramp_s)
        platform = PlatformSetpoint(pose[0:3], float(pose[3]), rate[0:3], accel[0:3], float(rate[3]))
        joints = JointReference(pose[4:8], rate[4:8], accel[4:8])
        return Plan(platform, joints, self._ee_targets[k].copy())


def waypoint(
    t_s: float,
    position_m: tuple[float, float, float],
    yaw_deg: float,
    joints_deg: tuple[float, ...],
    ramp_s: float = 0.0,
) -> HolderWaypoint:
    return HolderWaypoint(t_s, np.asarray(position_m, float), math.radians(yaw_deg), np.radians(joints_deg), ramp_s)
