"""Multicopter position control, PX4 style: position P -> velocity PID with feed-forward -> thrust vector.

Project frame (z up). Each axis of the setpoint may be NaN: a NaN position leaves that axis to the
velocity setpoint alone (as PX4's trajectory_setpoint does), which is how takeoff and landing descend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl.autopilot.params import AutopilotParams

# The velocity derivative for the D term is low-passed at this cut-off (Hz): the raw difference of the
# estimated velocity carries the IMU noise.
VELOCITY_DERIVATIVE_CUTOFF_HZ = 5.0
# Largest horizontal acceleration the integrator may hold (m/s^2): enough for a 6 m/s gusty wind on the
# fuselage (about 0.3 m/s^2) and an arm reaction, small enough to unwind quickly after a saturation.
XY_INTEGRATOR_LIMIT_MPS2 = 3.0


@dataclass(frozen=True)
class TrajectorySetpoint:
    """What the position controller tracks (PX4's trajectory_setpoint in the project frame)."""

    position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Feed-forward where the position is set, the setpoint itself where it is NaN."""
    acceleration_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0
    yawspeed_radps: float = 0.0


@dataclass(frozen=True)
class ThrustAttitude:
    thrust_world: np.ndarray
    """Thrust vector as a fraction of the maximum collective thrust, world frame."""
    yaw_rad: float
    yawspeed_radps: float


class PositionController:
    """Written on Python floats, per axis: it runs at the flight controller's rate, where numpy's per-call
    overhead on 3-vectors would cost several times the arithmetic."""

    def __init__(self, params: AutopilotParams, hover_thrust: float, gravity_m_s2: float) -> None:
        p = params
        self.p = p
        self.hover_thrust = hover_thrust
        self.g = gravity_m_s2
        self._pos_gain = (p.MPC_XY_P, p.MPC_XY_P, p.MPC_Z_P)
        self._vel_p = (p.MPC_XY_VEL_P_ACC, p.MPC_XY_VEL_P_ACC, p.MPC_Z_VEL_P_ACC)
        self._vel_i = (p.MPC_XY_VEL_I_ACC, p.MPC_XY_VEL_I_ACC, p.MPC_Z_VEL_I_ACC)
        self._vel_d = (p.MPC_XY_VEL_D_ACC, p.MPC_XY_VEL_D_ACC, p.MPC_Z_VEL_D_ACC)
        self._max_tilt_rad = math.radians(p.MPC_TILTMAX_AIR)
        self.integral = [0.0, 0.0, 0.0]
        self._last_velocity: list[float] | None = None
        self._velocity_derivative = [0.0, 0.0, 0.0]
        self.velocity_setpoint = np.zeros(3)
        self.acceleration_setpoint = np.zeros(3)
        self._setpoint: TrajectorySetpoint | None = None
        self._setpoint_lists: tuple[list[float], list[float], list[float]] = ([], [], [])

    def _lists(self, sp: TrajectorySetpoint) -> tuple[list[float], list[float], list[float]]:
        """The setpoint as float lists, converted once per new setpoint (it changes at the stream rate)."""
        if sp is not self._setpoint:
            self._setpoint = sp
            self._setpoint_lists = (sp.position_m.tolist(), sp.velocity_mps.tolist(), sp.acceleration_mps2.tolist())
        return self._setpoint_lists

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._last_velocity = None
        self._velocity_derivative = [0.0, 0.0, 0.0]

    def update(
        self, dt_s: float, sp: TrajectorySetpoint, position_m: np.ndarray, velocity_mps: np.ndarray
    ) -> ThrustAttitude:
        p = self.p
        velocity = velocity_mps.tolist()
        sp_position, sp_velocity, sp_acceleration = self._lists(sp)
        # Velocity setpoint: P on the position error plus feed-forward; a NaN position axis is
        # velocity-controlled.
        vel_sp = [
            (k * (ps - pm) if ps == ps else 0.0) + vf
            for k, ps, pm, vf in zip(self._pos_gain, sp_position, position_m.tolist(), sp_velocity, strict=True)
        ]
        xy = math.hypot(vel_sp[0], vel_sp[1])
        if xy > p.MPC_XY_VEL_MAX:
            vel_sp[0] *= p.MPC_XY_VEL_MAX / xy
            vel_sp[1] *= p.MPC_XY_VEL_MAX / xy
        vel_sp[2] = min(p.MPC_Z_VEL_MAX_UP, max(-p.MPC_Z_VEL_MAX_DN, vel_sp[2]))

        if self._last_velocity is not None and dt_s > 0.0:
            alpha = 1.0 - math.exp(-2.0 * math.pi * VELOCITY_DERIVATIVE_CUTOFF_HZ * dt_s)
            self._velocity_derivative = [
                d + alpha * ((v - v0) / dt_s - d)
                for d, v, v0 in zip(self._velocity_derivative, velocity, self._last_velocity, strict=True)
            ]
        self._last_velocity = velocity

        error = [vs - v for vs, v in zip(vel_sp, velocity, strict=True)]
        acc_sp = [
            kp * e + i - kd * dv + af
            for kp, e, i, kd, dv, af in zip(
                self._vel_p, error, self.integral, self._vel_d, self._velocity_derivative, sp_acceleration, strict=True
            )
        ]
        thrust, saturated_z = self._thrust_vector(acc_sp)
        self._integrate(error, dt_s, saturated_z)
        self.velocity_setpoint = np.array(vel_sp)
        self.acceleration_setpoint = np.array(acc_sp)
        return ThrustAttitude(thrust, sp.yaw_rad, sp.yawspeed_radps)

    def _integrate(self, velocity_error: list[float], dt_s: float, saturated_z: int) -> None:
        """Anti-windup: the vertical integrator stops while the collective is saturated in the direction
        it would push; the horizontal one is bounded in magnitude."""
        step = [k * e * dt_s for k, e in zip(self._vel_i, velocity_error, strict=True)]
        if saturated_z != 0 and (step[2] > 0.0) == (saturated_z > 0):
            step[2] = 0.0
        ix, iy, iz = (i + s for i, s in zip(self.integral, step, strict=True))
        xy = math.hypot(ix, iy)
        if xy > XY_INTEGRATOR_LIMIT_MPS2:
            ix, iy = ix * XY_INTEGRATOR_LIMIT_MPS2 / xy, iy * XY_INTEGRATOR_LIMIT_MPS2 / xy
        self.integral = [ix, iy, min(self.g, max(-self.g, iz))]

    def _thrust_vector(self, acc_sp: list[float]) -> tuple[np.ndarray, int]:
        """Thrust vector for an acceleration setpoint; also which way the collective saturated (+1 up)."""
        p = self.p
        # Tilt from the horizontal demand against gravity alone, collective from the vertical demand
        # (PX4's split: a vertical error never tilts the vehicle).
        ax, ay, az = acc_sp
        horizontal = math.hypot(ax, ay)
        tilt = min(math.atan2(horizontal, self.g), self._max_tilt_rad)
        sin_t, cos_t = math.sin(tilt), math.cos(tilt)
        scale = sin_t / horizontal if horizontal > 1e-9 else 0.0
        collective = (az + self.g) * self.hover_thrust / self.g / cos_t
        saturated = 0
        if collective > p.MPC_THR_MAX:
            collective, saturated = p.MPC_THR_MAX, 1
        elif collective < p.MPC_THR_MIN:
            collective, saturated = p.MPC_THR_MIN, -1
        return np.array([ax * scale * collective, ay * scale * collective, cos_t * collective]), saturated
