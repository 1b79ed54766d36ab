"""Paper-style figures of a run (the style of Figs. 7-14): end-effector position against its reference
per axis, state references against responses, contact force, rotors and wind. PNG files, Agg backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from companion.analysis.recording import AXES, Recording

REFERENCE_STYLE: dict[str, Any] = {"color": "tab:red", "linestyle": "--", "linewidth": 1.2, "label": "reference"}
RESPONSE_STYLE: dict[str, Any] = {"color": "tab:blue", "linewidth": 1.2, "label": "response"}


def _step(ax: plt.Axes, t: np.ndarray, y: np.ndarray, style: dict[str, Any]) -> None:
    ax.step(t, y, where="post", **style)


def ee_position_figure(rec: Recording, path: Path, title: str) -> Path:
    t, ee = rec.time("truth"), rec.vector("truth", "ee_position_m")
    tp, target = rec.time("plan"), rec.vector("plan", "ee_target_m")
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for a, ax in enumerate(axes):
        _step(ax, tp, target[:, a], REFERENCE_STYLE)
        ax.plot(t, ee[:, a], **RESPONSE_STYLE)
        ax.set_ylabel(f"{AXES[a]}_e (m)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(f"{title}: end-effector position")
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


def states_figure(rec: Recording, path: Path, title: str) -> Path:
    t = rec.time("truth")
    tp = rec.time("plan")
    position = rec.vector("truth", "platform_position_m")
    setpoint = rec.vector("plan", "platform_setpoint_m")
    quat = rec.vector("truth", "platform_quaternion_wxyz")
    w, x, y, z = quat.T
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    joints = rec.vector("truth", "joints_rad")
    joints_ref = rec.vector("plan", "joints_ref_rad")
    fig, axes = plt.subplots(4, 2, figsize=(10, 8), sharex=True)
    labels = ["x_a (m)", "y_a (m)", "z_a (m)", "psi_a (deg)"]
    for i in range(3):
        _step(axes[i, 0], tp, setpoint[:, i], REFERENCE_STYLE)
        axes[i, 0].plot(t, position[:, i], **RESPONSE_STYLE)
    _step(axes[3, 0], tp, np.degrees(rec.column("plan", "yaw_setpoint_rad")), REFERENCE_STYLE)
    axes[3, 0].plot(t, np.degrees(yaw), **RESPONSE_STYLE)
    for i in range(4):
        axes[i, 0].set_ylabel(labels[i])
        _step(axes[i, 1], tp, np.degrees(joints_ref[:, i]), REFERENCE_STYLE)
        axes[i, 1].plot(t, np.degrees(joints[:, i]), **RESPONSE_STYLE)
        axes[i, 1].set_ylabel(f"q{i + 1} (deg)")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[0, 0].set_title(f"{title}: platform")
    axes[0, 1].set_title("arm joints")
    axes[-1, 0].set_xlabel("time (s)")
    axes[-1, 1].set_xlabel("time (s)")
    return _save(fig, path)


def contact_figure(rec: Recording, path: Path, title: str, wall_normal: np.ndarray) -> Path:
    fig, ax = plt.subplots(figsize=(7, 3.2))
    if rec.has("contact"):
        ax.plot(rec.time("contact"), rec.column("contact", "normal_force_n"), label="force sensor", linewidth=1.0)
    true_force = rec.vector("truth", "contact_force_n") @ wall_normal
    ax.plot(rec.time("truth"), true_force, label="true contact force", linewidth=1.0, alpha=0.7)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("contact force (N)")
    ax.set_title(f"{title}: contact force along the wall normal")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def rotors_wind_figure(rec: Recording, path: Path, title: str) -> Path:
    t = rec.time("truth")
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axes[0].plot(t, rec.vector("truth", "rotor_speed_radps"), linewidth=0.8)
    axes[0].set_ylabel("rotor speed (rad/s)")
    axes[0].set_title(f"{title}: rotors and wind")
    axes[1].plot(t, rec.vector("truth", "wind_mps"), linewidth=0.8)
    axes[1].legend(["wind x", "wind y", "wind z"], fontsize=8)
    axes[1].set_ylabel("wind (m/s)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return _save(fig, path)


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(rec: Recording, folder: Path, title: str, wall_normal: np.ndarray | None) -> list[Path]:
    """All figures of a run into `folder`; returns their paths."""
    paths = [
        ee_position_figure(rec, folder / "ee_position.png", title),
        states_figure(rec, folder / "states.png", title),
        rotors_wind_figure(rec, folder / "rotors_wind.png", title),
    ]
    if wall_normal is not None:
        paths.append(contact_figure(rec, folder / "contact_force.png", title, wall_normal))
    return paths
