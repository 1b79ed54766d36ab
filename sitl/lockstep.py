"""Lockstep simulation: plant, flight controller and companion control core stepped together in one
process, in simulated time, deterministic for a seed (design.md decision 2a).

Rates (the defaults; a scenario may change the companion's): physics 1 kHz; IMU, flight controller and
arm loop 250 Hz; mocap 120 Hz; force sensor 500 Hz; flight-controller telemetry to the companion
100 Hz; planner and offboard setpoint stream at the scenario's rates; recording 100 Hz. Within a tick,
sensors sample before the controllers that read them.

The companion side here is the same code that runs on the robot: the planner and the arm controller
get what the robot's drivers would give them (the flight controller's estimate, the servos' quantised
registers), never the plant's true state.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.analysis.recording import Recorder, Recording, vector_columns
from companion.control.arm_controller import ArmController
from companion.control.holder import FixedReferenceHolder, HolderWaypoint, Plan
from companion.control.types import JointState, PlatformSetpoint
from companion.geometry import quat_to_matrix, rpy_to_quat
from companion.model.rigid_body import PlatformMotion, RobotModel
from companion.robot.description import RobotDescription, load_robot_description
from sitl.autopilot.autopilot import Autopilot, FlightMode, Telemetry
from sitl.autopilot.position_control import TrajectorySetpoint
from sitl.plant.plant import Plant, StartState
from sitl.plant.sensors import JointSample, PlantSensors
from sitl.scenario import Scenario
from sitl.scheduler import MultiRateScheduler

AUTOPILOT_HZ = 250.0
TELEMETRY_HZ = 100.0
RECORD_HZ = 100.0


@dataclass(frozen=True)
class RunResult:
    scenario: Scenario
    seed: int
    recording: Recording
    wall_time_s: float
    events: list[tuple[float, str]]

    @property
    def real_time_factor(self) -> float:
        return self.scenario.duration_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


def holder_program(scenario: Scenario, robot: RobotDescription) -> list[HolderWaypoint]:
    start = scenario.start
    start_joints = np.radians(start.joints_deg) if start.joints_deg is not None else robot.arm.home_rad
    return [
        HolderWaypoint(
            t_s=w.t_s,
            platform_position_m=np.asarray(start.position_m) + np.asarray(w.platform_offset_m),
            yaw_rad=math.radians(start.yaw_deg + w.yaw_deg),
            joints_rad=np.radians(w.joints_deg) if w.joints_deg is not None else start_joints,
            ramp_s=w.ramp_s,
        )
        for w in scenario.companion.program
    ]


def platform_motion(telemetry: Telemetry) -> PlatformMotion:
    """The platform motion the companion knows: the flight controller's estimate."""
    est = telemetry.estimate
    return PlatformMotion(
        position_m=est.position_m,
        rotation=quat_to_matrix(est.quaternion_wxyz),
        velocity_mps=est.velocity_mps,
        angular_velocity_body_radps=est.body_rate_radps,
        acceleration_mps2=est.acceleration_mps2,
        angular_acceleration_body_radps2=np.zeros(3),
    )


class LockstepSimulation:
    def __init__(self, scenario: Scenario, seed: int = 0, robot: RobotDescription | None = None) -> None:
        self.scenario = scenario
        self.seed = seed
        self.robot = robot if robot is not None else load_robot_description()
        s = scenario.start
        start = StartState(
            s.position_m,
            math.radians(s.yaw_deg),
            None if s.joints_deg is None else tuple(math.radians(q) for q in s.joints_deg),  # type: ignore[arg-type]
            s.airborne,
        )
        self.plant = Plant(self.robot, scenario.world, start, seed)
        self.sensors = PlantSensors(self.plant, scenario.world.sensors, seed)
        self.autopilot = Autopilot(self.robot, scenario.autopilot)
        if s.airborne:
            quat = rpy_to_quat(np.array([0.0, 0.0, math.radians(s.yaw_deg)]))
            self.autopilot.start_in_flight(0.0, np.asarray(s.position_m), quat, FlightMode.OFFBOARD)
        self.model = RobotModel(self.robot)
        self.planner = FixedReferenceHolder(self.model, holder_program(scenario, self.robot))
        self.arm = ArmController(self.model, scenario.companion.arm)
        self.plan: Plan = self.planner.plan(0.0)
        self.telemetry = self.autopilot.telemetry()
        self.platform = platform_motion(self.telemetry)
        self.recorder = Recorder()
        self._declare_channels()
        self.scheduler = MultiRateScheduler(self.plant.dt_s)
        self._schedule()

    # --- wiring --------------------------------------------------------------------------------------

    def _schedule(self) -> None:
        rates = self.scenario.companion.rates
        sensors = self.scenario.world.sensors
        every = self.scheduler.every
        every("aero", self.scenario.world.aero_rate_hz, self.plant.update_aero)
        every("imu", sensors.imu.rate_hz, self.sensors.imu.capture)
        every("mocap", sensors.mocap.rate_hz, self.sensors.mocap.capture)
        every("force", sensors.force.rate_hz, self._force)
        every("joints", rates.arm_hz, self.sensors.joints.capture)
        every("planner", rates.planner_hz, self._plan)
        every("setpoints", rates.setpoint_hz, self._stream_setpoint)
        every("autopilot", AUTOPILOT_HZ, self._autopilot)
        every("telemetry", TELEMETRY_HZ, self._telemetry)
        every("arm", rates.arm_hz, self._arm)
        every("record", RECORD_HZ, self._record)

    def _plan(self, t: float) -> None:
        self.plan = p = self.planner.plan(t)
        self.recorder.add(
            "plan",
            t,
            np.concatenate(
                (
                    p.ee_target_m,
                    p.platform.position_m,
                    (p.platform.yaw_rad,),
                    p.platform.velocity_mps,
                    p.joints.q_rad,
                    p.joints.qdot_radps,
                    p.joints.qddot_radps2,
                )
            ),
        )

    def _stream_setpoint(self, t: float) -> None:
        sp: PlatformSetpoint = self.plan.platform
        self.autopilot.on_offboard_setpoint(
            t,
            TrajectorySetpoint(
                position_m=np.asarray(sp.position_m, float).copy(),
                velocity_mps=sp.velocity_mps.copy(),
                yaw_rad=sp.yaw_rad,
            ),
        )

    def _autopilot(self, t: float) -> None:
        ap = self.autopilot
        for imu in self.sensors.imu.ready(t):
            ap.on_imu(imu.capture_time_s, imu.gyro_radps, imu.accel_mps2)
        # The companion forwards each mocap frame as vision odometry with its capture time.
        for frame in self.sensors.mocap.ready(t):
            ap.on_vision(frame.capture_time_s, frame.position_m, frame.quaternion_wxyz)
        self.plant.command_rotor_speeds(ap.step(t))

    def _force(self, t: float) -> None:
        """Sample the force sensor and hand the delivered samples on (recorded against the wall normal)."""
        self.sensors.force.capture(t)
        samples = self.sensors.force.ready(t)
        if not samples or not self.scenario.world.wall.enabled:
            return
        wall = self.scenario.world.wall
        R_tool = self.plant.data.site_xmat[self.plant.ee_site].reshape(3, 3)
        penetration = -wall.signed_distance_m(self.plant.ee_position_m)
        for sample in samples:
            # The wall pushes along its outward normal: the force on the tool, in the world, along n.
            normal = float((R_tool @ sample.force_n) @ np.asarray(wall.normal))
            self.recorder.add("contact", sample.capture_time_s, np.array([normal, penetration]))

    def _telemetry(self, t: float) -> None:
        self.telemetry = self.autopilot.telemetry()
        self.platform = platform_motion(self.telemetry)

    def _arm(self, t: float) -> None:
        samples: list[JointSample] = self.sensors.joints.ready(t)
        if not samples:
            return  # a dropped sync read: the servos keep their last goal current
        joints = samples[-1]
        command = self.arm.step(self.plan.joints, JointState(joints.position_rad, joints.velocity_radps), self.platform)
        self.plant.command_servo_currents(command.current_a)
        self._last_servo = command

    # --- recording -----------------------------------------------------------------------------------

    def _declare_channels(self) -> None:
        r = self.recorder
        # The truth channel starts with MuJoCo's own state vectors, so a row is one concatenation.
        r.declare(
            "truth",
            [
                *vector_columns("platform_position_m"),
                *vector_columns("platform_quaternion_wxyz", 4),
                *vector_columns("joints_rad", 4),
                *vector_columns("platform_velocity_mps"),
                *vector_columns("body_rate_radps"),
                *vector_columns("joint_velocity_radps", 4),
                *vector_columns("ee_position_m"),
                *vector_columns("contact_force_n"),
                *vector_columns("wind_mps"),
                *vector_columns("rotor_speed_radps", 8),
                *vector_columns("servo_current_a", 4),
                *vector_columns("duct_wall_distance_m", 4),
                "ee_platform_distance_m",
            ],
        )
        r.declare(
            "plan",
            [
                *vector_columns("ee_target_m"),
                *vector_columns("platform_setpoint_m"),
                "yaw_setpoint_rad",
                *vector_columns("platform_velocity_ff_mps"),
                *vector_columns("joints_ref_rad", 4),
                *vector_columns("joint_rate_ref_radps", 4),
                *vector_columns("joint_accel_ref_radps2", 4),
            ],
        )
        r.declare(
            "servo",
            [
                *vector_columns("current_cmd_a", 4),
                *vector_columns("torque_nm", 4),
                *vector_columns("feedforward_nm", 4),
            ],
        )
        r.declare(
            "estimate", [*vector_columns("position_m"), *vector_columns("velocity_mps"), *vector_columns("rpy_rad")]
        )
        r.declare("contact", ["normal_force_n", "true_penetration_m"])
        self._last_servo = self.arm.step(
            self.plan.joints, JointState(self.robot.arm.home_rad, np.zeros(4)), self.platform
        )

    def _record(self, t: float) -> None:
        plant, d = self.plant, self.plant.data
        position, R = d.qpos[0:3], plant.rotation
        d_we = plant.wall_distances_m(position, R) if self.scenario.world.wall.enabled else np.full(4, np.nan)
        ee = plant.ee_position_m
        ee_distance = np.linalg.norm((ee - position) @ R)  # |R^T (p_e - p_a)|
        self.recorder.add(
            "truth",
            t,
            np.concatenate(
                (
                    d.qpos,
                    d.qvel,
                    ee,
                    plant.contact_force_n,
                    plant.wind_mps,
                    plant.rotor_speed_radps,
                    d.act[plant.servo_act],
                    d_we,
                    (ee_distance,),
                )
            ),
        )
        p = self.plan
        self.recorder.add(
            "plan",
            t,
            np.concatenate(
                (
                    p.ee_target_m,
                    p.platform.position_m,
                    (p.platform.yaw_rad,),
                    p.platform.velocity_mps,
                    p.joints.q_rad,
                    p.joints.qdot_radps,
                    p.joints.qddot_radps2,
                )
            ),
        )
        c = self._last_servo
        self.recorder.add("servo", t, np.concatenate((c.current_a, c.torque_nm, c.feedforward_nm)))
        est = self.telemetry.estimate
        self.recorder.add("estimate", t, np.concatenate((est.position_m, est.velocity_mps, self.telemetry.rpy_rad)))

    # --- running -------------------------------------------------------------------------------------

    def run(self, progress: Callable[[float], None] | None = None, chunk_s: float = 1.0) -> RunResult:
        """Run the whole scenario; `progress(t)` is called after every `chunk_s` of simulated time."""
        duration = self.scenario.duration_s
        started = time.perf_counter()
        t = 0.0
        while t < duration - 1e-9:
            t = min(duration, t + chunk_s)
            self.scheduler.run_until(t, self.plant.advance)
            if progress is not None:
                progress(t)
        wall = time.perf_counter() - started
        meta = {"scenario": self.scenario.name, "seed": str(self.seed), "planner": self.planner.name}
        return RunResult(self.scenario, self.seed, self.recorder.recording(meta), wall, list(self.autopilot.events))
