"""Body-rate PID, PX4 style: normalised torque = P e + I int(e) - D d(omega)/dt, integrator bounded."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sitl.autopilot.params import AutopilotParams

# The D term differentiates the gyro; this low-pass (Hz) keeps its noise out of the rotors (PX4's
# IMU_DGYRO_CUTOFF default is 30 Hz).
GYRO_DERIVATIVE_CUTOFF_HZ = 30.0


class RateController:
    """Per-axis on Python floats, for the same reason as the attitude controller: it runs at full rate."""

    def __init__(self, params: AutopilotParams) -> None:
        p = params
        self.kp = (p.MC_ROLLRATE_P, p.MC_PITCHRATE_P, p.MC_YAWRATE_P)
        self.ki = (p.MC_ROLLRATE_I, p.MC_PITCHRATE_I, p.MC_YAWRATE_I)
        self.kd = (p.MC_ROLLRATE_D, p.MC_PITCHRATE_D, p.MC_YAWRATE_D)
        self.integral_limit = (p.MC_RR_INT_LIM, p.MC_PR_INT_LIM, p.MC_YR_INT_LIM)
        self.integral = [0.0, 0.0, 0.0]
        self._last_rate: list[float] | None = None
        self._rate_derivative = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._last_rate = None
        self._rate_derivative = [0.0, 0.0, 0.0]

    def update(self, dt_s: float, rate_sp: Sequence[float], rate: np.ndarray, integrate: bool = True) -> list[float]:
        """Normalised torque (u_roll, u_pitch, u_yaw) for the body-rate setpoint (rad/s)."""
        omega = rate.tolist()
        if self._last_rate is not None and dt_s > 0.0:
            alpha = 1.0 - math.exp(-2.0 * math.pi * GYRO_DERIVATIVE_CUTOFF_HZ * dt_s)
            self._rate_derivative = [
                d + alpha * ((w - w0) / dt_s - d)
                for d, w, w0 in zip(self._rate_derivative, omega, self._last_rate, strict=True)
            ]
        self._last_rate = omega
        torque, integral = [], []
        for sp, w, i, dw, kp, ki, kd, lim in zip(
            rate_sp, omega, self.integral, self._rate_derivative, self.kp, self.ki, self.kd,
            self.integral_limit, strict=True,
        ):  # fmt: skip
            error = sp - w
            torque.append(kp * error + i - kd * dw)
            integral.append(min(lim, max(-lim, i + ki * error * dt_s)) if integrate else i)
        self.integral = integral
        return torque
