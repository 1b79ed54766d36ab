"""The take-off step of the mission runner (companion.mission.runner), driven by hand-made observations:
from the ground it arms and asks for a climb to altitude_m above the take-off point; a mission that
starts with the vehicle already flying (the companion restarted in the air, or a soak cycle after the
autopilot kept the vehicle) holds where it is instead of climbing altitude_m more."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.mission.runner import FcRequest, MissionInputs, MissionOutputs, MissionRunner
from companion.mission.schema import load_mission
from tests.test_mission_approach import RecordingCore

MISSION = """\
kind: mission
schema_version: 1
name: takeoff
limits: {geofence: {min_m: [-1.5, -1.5, 0.0], max_m: [1.5, 1.5, 2.0]}}
steps:
  - takeoff: {altitude_m: 0.8}
  - hold: {duration_s: 5.0}
"""
GROUND_Z_M = 0.34
"""The platform's height standing on its landing gear (m)."""
EE_OFFSET_M = np.array([0.3, 0.0, 0.1])


def runner(tmp_path: Path, platform_m: np.ndarray) -> tuple[MissionRunner, RecordingCore]:
    path = tmp_path / "takeoff.yaml"
    path.write_text(MISSION, encoding="utf-8")
    core = RecordingCore()
    return MissionRunner(load_mission(path)[0], core, platform_m + EE_OFFSET_M, platform_m), core  # type: ignore[arg-type]


def observe(t_s: float, platform_m: np.ndarray, *, armed: bool, landed: bool, mode: str) -> MissionInputs:
    return MissionInputs(
        t_s=t_s, armed=armed, mode=mode, landed=landed, platform_position_m=platform_m, yaw_rad=0.0,
        ee_position_m=platform_m + EE_OFFSET_M, in_contact=False, normal_force_n=0.0,
    )  # fmt: skip


def requests(out: MissionOutputs, kind: FcRequest) -> list[float | None]:
    return [argument for request, argument in out.requests if request == kind]


def test_from_the_ground_it_arms_then_climbs_to_the_altitude_above_the_take_off_point(tmp_path: Path) -> None:
    ground = np.array([0.1, 0.0, GROUND_Z_M])
    r, _ = runner(tmp_path, ground)
    out = r.step(observe(0.0, ground, armed=False, landed=True, mode="AUTO_LOITER"))
    assert requests(out, FcRequest.ARM) == [None]
    out = r.step(observe(0.5, ground, armed=True, landed=True, mode="AUTO_LOITER"))
    assert requests(out, FcRequest.TAKEOFF) == [GROUND_Z_M + 0.8]
    assert r.index == 0  # still taking off
    climbed = ground + np.array([0.0, 0.0, 0.8])
    r.step(observe(2.0, climbed, armed=True, landed=False, mode="AUTO_LOITER"))
    assert r.index == 1


def test_already_flying_it_holds_where_it_is_instead_of_climbing_further(tmp_path: Path) -> None:
    hovering = np.array([0.09, 0.0, 1.09])  # left in hold by the previous flight, 0.75 m above the ground
    r, core = runner(tmp_path, hovering)
    out = r.step(observe(0.0, hovering, armed=True, landed=False, mode="AUTO_LOITER"))
    assert requests(out, FcRequest.TAKEOFF) == []
    assert r.index == 1  # the take-off is done: the mission goes on from here
    assert np.allclose(core.targets[-1], hovering + EE_OFFSET_M)
    assert any("already airborne" in text for _, text in r.events)
    for k in range(1, 50):  # the hold step that follows asks for no climb either
        out = r.step(observe(0.1 * k, hovering, armed=True, landed=False, mode="AUTO_LOITER"))
        assert requests(out, FcRequest.TAKEOFF) == []
