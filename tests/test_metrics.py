"""Metrics on synthetic recordings whose figures are known by construction."""

from __future__ import annotations

import numpy as np
import pytest

from companion.analysis.metrics import SafetyLimits, contact_metrics, end_effector_metrics, safety_metrics
from companion.analysis.recording import Recorder, Recording, vector_columns


def _recording(t: np.ndarray, ee: np.ndarray, target: np.ndarray, force: np.ndarray | None = None) -> Recording:
    rec = Recorder()
    rec.declare(
        "truth",
        [
            *vector_columns("ee_position_m"),
            *vector_columns("contact_force_n"),
            *vector_columns("joints_rad", 4),
            *vector_columns("duct_wall_distance_m", 4),
            "ee_platform_distance_m",
        ],
    )
    rec.declare(
        "plan",
        [
            *vector_columns("ee_target_m"),
            *vector_columns("joints_ref_rad", 4),
            *vector_columns("joint_rate_ref_radps", 4),
            *vector_columns("platform_velocity_ff_mps"),
        ],
    )
    for i, ti in enumerate(t):
        f = np.zeros(3) if force is None else np.array([-force[i], 0.0, 0.0])
        rec.add("truth", ti, np.concatenate([ee[i], f, np.zeros(4), np.full(4, 0.3), [0.5]]))
        rec.add("plan", ti, np.concatenate([target[i], np.zeros(4), np.zeros(4), np.zeros(3)]))
    return rec.recording()


def test_step_response_figures() -> None:
    """A 0.5 m step along x at t = 1 s answered by a damped response with a known 8 % overshoot."""
    t = np.arange(0, 10, 0.01)
    target = np.zeros((len(t), 3))
    target[t >= 1.0, 0] = 0.5
    x = np.where(t < 1.0, 0.0, 0.5 * (1 - np.exp(-(t - 1.0) / 0.3) * np.cos(2 * (t - 1.0))))
    ee = np.column_stack([x, np.zeros_like(t), 0.01 * np.sin(t)])
    m = end_effector_metrics(_recording(t, ee, target))
    seg = t >= 1.0
    expected_overshoot = (x[seg].max() - 0.5) / 0.5 * 100
    assert m["x"]["overshoot_pct"] == pytest.approx(expected_overshoot, rel=1e-9)
    assert m["z"]["overshoot_pct"] is None  # no step along z
    error = np.linalg.norm(ee - target, axis=1)
    arrival = t[seg][np.argmax(error[seg] <= 0.05)] - 1.0
    assert m["arrival_time_s"][1] == pytest.approx(arrival)
    after = t >= 1.0 + arrival
    assert m["x"]["max_fluctuation_m"] == pytest.approx(x[after].max() - x[after].min())
    assert m["rms_error_m"] == pytest.approx(float(np.sqrt(np.mean(error**2))))
    outside = np.nonzero(error > 0.02)[0]
    assert m["settling_time_s"] == pytest.approx(t[outside[-1] + 1] - 1.0)


def test_contact_losses_and_last_window() -> None:
    t = np.arange(0, 10, 0.002)
    force = np.where(t > 2.0, 1.0 + 0.1 * np.sin(20 * t), 0.0)
    force[(t > 4.0) & (t < 4.2)] = 0.0  # one 200 ms loss
    force[(t > 5.0) & (t < 5.03)] = 0.0  # a 30 ms dip: not a loss (under 50 ms)
    ee = np.zeros((len(t), 3))
    rec = _recording(t, ee, ee, force)
    m = contact_metrics(rec, np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0]))
    assert m["contact_losses"] == 1
    assert m["first_contact_s"] == pytest.approx(t[np.argmax(force > 0.05)])
    last = t >= t[-1] - 3.0
    assert m["mean_force_last3s_n"] == pytest.approx(force[last].mean())
    assert m["peak_force_n"] == pytest.approx(force.max())


def test_safety_counts_limit_violations() -> None:
    t = np.arange(0, 1, 0.1)
    ee = np.zeros((len(t), 3))
    rec = _recording(t, ee, ee)
    rec.arrays["plan"][3, 4] = 2.0  # joint 1 reference beyond its 60 degree limit
    rec.arrays["truth"][5, -1] = 0.40  # end effector 0.40 m from the platform centre
    limits = SafetyLimits(np.radians([-60, 0, -150, -90]), np.radians([60, 180, -30, 90]), 4.8)
    rec.arrays["plan"][:, 5] = 1.5  # joint 2 at a legal angle
    rec.arrays["plan"][:, 6] = -1.5
    m = safety_metrics(rec, limits)
    assert m["violations"]["joint_limits"] == 1
    assert m["violations"]["self_collision"] == 1
    assert m["min_d_we_m"] == pytest.approx(0.3)
    assert m["violations"]["d_we"] == 0
