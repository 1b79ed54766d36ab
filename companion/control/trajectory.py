"""Smooth point-to-point motions: the minimum-jerk (quintic) profile with its derivatives."""

from __future__ import annotations

import numpy as np


def min_jerk(
    start: np.ndarray, goal: np.ndarray, elapsed_s: float, duration_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration of a rest-to-rest minimum-jerk move.

    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 with tau = elapsed / duration, clamped to [0, 1]; a zero
    duration is a step.
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    if duration_s <= 0.0 or elapsed_s >= duration_s:
        zero = np.zeros_like(goal)
        return goal.copy(), zero, zero.copy()
    tau = max(0.0, elapsed_s / duration_s)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    ds = 30.0 * tau * tau * (1.0 - tau) ** 2 / duration_s
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / duration_s**2
    delta = goal - start
    return start + s * delta, ds * delta, dds * delta
