"""The approach_wall step of the mission runner (companion.mission.runner), driven by hand-made
observations: it creeps only once the tool has settled at its standoff point, and a contact felt far
from the known wall (the tool's inertia, a knock) does not end the approach; one at the wall does."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from companion.mission.runner import (
    CONTACT_MAX_GAP_M,
    STANDOFF_SETTLE_S,
    MissionInputs,
    MissionRunner,
)
from companion.mission.schema import load_mission

MISSION = """\
kind: mission
schema_version: 1
name: approach
wall: {point_m: [0.55, 0.0, 0.0], normal: [-1.0, 0.0, 0.0]}
steps:
  - approach_wall: {position_m: [0.55, 0.0, 0.9], standoff_m: 0.05, creep_speed_mps: 0.02}
"""
WALL_X_M = 0.55


class RecordingCore:
    """What the runner asks of the control core: the targets it sets; the arm is deployed already (also
    the take-off step's fake, tests/test_mission_takeoff.py)."""

    def __init__(self) -> None:
        self.targets: list[tuple[float, ...]] = []

    def set_targets(self, trajectory: Any) -> None:
        self.targets.append(tuple(trajectory.points_m[-1]))

    def set_force_setpoint(self, force_n: float | None) -> None:
        pass

    def deploy_arm(self, t_s: float) -> bool:
        return True


def runner(tmp_path: Path) -> tuple[MissionRunner, RecordingCore]:
    path = tmp_path / "approach.yaml"
    path.write_text(MISSION, encoding="utf-8")
    core = RecordingCore()
    start_ee = np.array([0.3, 0.0, 0.9])
    return MissionRunner(load_mission(path)[0], core, start_ee, np.array([0.0, 0.0, 0.8])), core  # type: ignore[arg-type]


def obs(t_s: float, ee_x_m: float, in_contact: bool = False) -> MissionInputs:
    return MissionInputs(
        t_s=t_s, armed=True, mode="OFFBOARD", landed=False, platform_position_m=np.array([0.0, 0.0, 0.8]),
        yaw_rad=0.0, ee_position_m=np.array([ee_x_m, 0.0, 0.9]), in_contact=in_contact, normal_force_n=0.0,
    )  # fmt: skip


def step_until(r: MissionRunner, t0: float, t1: float, ee_x_m: float, dt: float = 0.02) -> float:
    t = t0
    while t < t1:
        r.step(obs(t, ee_x_m))
        t += dt
    return t


def test_the_creep_waits_for_the_tool_to_settle_at_the_standoff(tmp_path: Path) -> None:
    r, core = runner(tmp_path)
    standoff_x = WALL_X_M - 0.05
    t = step_until(r, 0.0, 3.0, standoff_x + 0.02)  # still 2 cm away: no creep, however long
    assert {round(x[0], 6) for x in core.targets} == {standoff_x}
    t = step_until(r, t, t + 0.8 * STANDOFF_SETTLE_S, standoff_x)  # arrived, not yet settled
    assert round(core.targets[-1][0], 6) == standoff_x
    step_until(r, t, t + 1.0, standoff_x)  # settled: the creep's target moves towards the wall
    assert core.targets[-1][0] > standoff_x + 0.005


def test_a_contact_far_from_the_wall_does_not_end_the_approach(tmp_path: Path) -> None:
    r, _ = runner(tmp_path)
    far_x = WALL_X_M - 0.2
    r.step(obs(0.0, far_x))
    r.step(obs(0.02, far_x, in_contact=True))  # the tool's inertia read as a touch, 0.2 m out
    assert r.index == 0
    assert any("not the wall" in text for _, text in r.events), r.events
    near_x = WALL_X_M - 0.5 * CONTACT_MAX_GAP_M
    r.step(obs(0.04, near_x, in_contact=True))  # at the wall: the approach is done
    assert r.index == 1
