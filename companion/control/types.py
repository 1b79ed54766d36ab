"""Values that flow between the control core and the world around it (drivers, or the lockstep
simulation). Frames: world x forward, y left, z up; units in the field names."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PlatformSetpoint:
    """What the companion streams to the flight controller (PX4 offboard position control)."""

    position_m: np.ndarray
    """Platform CoM position setpoint, world frame (m)."""
    yaw_rad: float
    velocity_mps: np.ndarray
    """Velocity feed-forward, world frame (m/s)."""
    acceleration_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Acceleration feed-forward, world frame (m/s^2): lets the flight controller tilt when the plan
    accelerates instead of waiting for a velocity error."""
    yaw_rate_radps: float = 0.0


@dataclass(frozen=True)
class JointReference:
    """Reference for the arm controller: angles, rates and accelerations of the four joints."""

    q_rad: np.ndarray
    qdot_radps: np.ndarray
    qddot_radps2: np.ndarray

    @staticmethod
    def hold(q_rad: np.ndarray) -> JointReference:
        return JointReference(np.asarray(q_rad, float).copy(), np.zeros(4), np.zeros(4))


@dataclass(frozen=True)
class JointState:
    """Measured joint angles and rates (servo Present Position and Present Velocity)."""

    q_rad: np.ndarray
    qdot_radps: np.ndarray


@dataclass(frozen=True)
class ServoCommand:
    """Goal currents for the four servos and the torques they stand for."""

    current_a: np.ndarray
    torque_nm: np.ndarray
    feedforward_nm: np.ndarray
    """u_ff of E40 (inverse dynamics)."""
    saturated: np.ndarray
    """Per joint: the torque asked for exceeded the current limit and was clipped."""
