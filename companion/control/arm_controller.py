"""Arm joint controller (E39-E42): floating-base inverse-dynamics feed-forward plus PD feedback.

tau = u_ff + u_fb, with u_ff the joint torques that produce the reference joint motion on the measured
platform motion (Pinocchio's recursive Newton-Euler with the floating base, E40) and
u_fb = K_P (q_r - q) + K_D (qdot_r - qdot) (E41). The torque becomes a servo goal current through the
torque constant, clipped at the servo's current limit.

The PD gains are derived, not typed: a bandwidth and a damping ratio per joint, scaled by each joint's
own inertia at the home posture (the diagonal of the arm's mass matrix), so that every joint responds
alike although joint 2 carries ten times the inertia of joint 4.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
import pinocchio as pin
import pydantic

from companion.control.types import JointReference, JointState, ServoCommand
from companion.model.rigid_body import PlatformMotion, RobotModel
from companion.yamlconfig import StrictModel


class ArmControllerConfig(StrictModel):
    bandwidth_radps: Annotated[float, pydantic.Field(gt=0.0)] = 25.0
    """Closed-loop natural frequency of each joint's PD loop (rad/s)."""
    damping_ratio: Annotated[float, pydantic.Field(gt=0.0)] = 0.9
    use_feedforward: bool = True
    """False leaves only the PD feedback (for comparisons)."""


class ArmController:
    def __init__(self, model: RobotModel, config: ArmControllerConfig | None = None) -> None:
        self.model = model
        self.config = config if config is not None else ArmControllerConfig()
        servo = model.robot.servo
        self.torque_constant_nm_per_a = servo.torque_constant_nm_per_a
        self.current_limit_a = servo.current_limit_a
        home = model.configuration(np.zeros(3), np.eye(3), model.robot.arm.home_rad)
        joint_inertia = np.diag(pin.crba(model.model, model.data, home))[6:].copy()
        w, zeta = self.config.bandwidth_radps, self.config.damping_ratio
        self.kp_nm_per_rad = joint_inertia * w * w
        self.kd_nm_s_per_rad = joint_inertia * 2.0 * zeta * w
        self._kp, self._kd = self.kp_nm_per_rad.tolist(), self.kd_nm_s_per_rad.tolist()

    def step(self, reference: JointReference, joints: JointState, platform: PlatformMotion) -> ServoCommand:
        """Goal currents for the reference, given the measured joints and platform motion."""
        if self.config.use_feedforward:
            u_ff = self.model.joint_torques(platform, joints.q_rad, reference.qdot_radps, reference.qddot_radps2)
        else:
            u_ff = np.zeros(4)
        # Per joint on Python floats: numpy's per-call overhead on 4-vectors exceeds the arithmetic, and
        # this runs at the servo bus rate.
        k_t, limit = self.torque_constant_nm_per_a, self.current_limit_a
        current_list, saturated_list = [], []
        for kp, kd, q_ref, q, qd_ref, qd, ff in zip(
            self._kp, self._kd, reference.q_rad.tolist(), joints.q_rad.tolist(),
            reference.qdot_radps.tolist(), joints.qdot_radps.tolist(), u_ff.tolist(), strict=True,
        ):  # fmt: skip
            i = (ff + (kp * (q_ref - q) + kd * (qd_ref - qd))) / k_t  # as u_ff + u_fb, to the last bit
            saturated_list.append(abs(i) > limit)
            current_list.append(min(limit, max(-limit, i)))
        current, saturated = np.array(current_list), np.array(saturated_list)
        return ServoCommand(current, current * self.torque_constant_nm_per_a, u_ff, saturated)
