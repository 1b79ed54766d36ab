"""The NMPC as the control core's rate planner: the measured state and the mission's targets in, the
first planned input out (E19-E20), with the solve's status and statistics for the logs."""

from __future__ import annotations

import numpy as np

from companion.control.nmpc.config import NmpcConfig
from companion.control.nmpc.planner import NmpcPlanner, NmpcResult, NmpcStatus, WallPlane
from companion.control.planning import IndependentState, PlannerStep, PlanStatus, SurfacePlane, TargetTrajectory
from companion.model.rigid_body import RobotModel

_STATUS = {
    NmpcStatus.SOLVED: PlanStatus.SOLVED,
    NmpcStatus.SOLVED_INACCURATE: PlanStatus.INACCURATE,
    NmpcStatus.SOLVED_RELAXED: PlanStatus.INACCURATE,
    NmpcStatus.FAILED: PlanStatus.FAILED,
    NmpcStatus.DEADLINE_MISSED: PlanStatus.DEADLINE_MISSED,
    NmpcStatus.FALLBACK_SHIFTED: PlanStatus.FALLBACK_SHIFTED,
    NmpcStatus.FALLBACK_HOLD: PlanStatus.FALLBACK_HOLD,
}


class NmpcRatePlanner:
    name = "nmpc"

    def __init__(
        self, model: RobotModel, config: NmpcConfig, surface: SurfacePlane | None = None, target_preview: bool = True
    ) -> None:
        self.model = model
        self.planner = NmpcPlanner(model.robot, config)
        self.config = config
        self.period_s = config.sample_time_s
        self.target_preview = target_preview
        self.wall = None
        if surface is not None:
            self.wall = WallPlane(np.asarray(surface.point_m, float), np.asarray(surface.normal, float))
        self.last_result: NmpcResult | None = None

    def step(
        self, t_s: float, state: IndependentState, targets: TargetTrajectory, u_previous: np.ndarray
    ) -> PlannerStep:
        horizon = targets.horizon(t_s, self.config.prediction_horizon_steps, self.period_s, self.target_preview)
        distance = None
        if self.wall is not None:
            distance = float(self.wall.normal @ (self.model.ee_position(state.xi) - self.wall.point_m))
        result = self.planner.solve(
            state.x, state.roll_pitch_rad, horizon, u_previous, self.wall, ee_wall_distance_m=distance
        )
        self.last_result = result
        # A fallback is reported as such; the solver's own verdict (failed, deadline missed) is kept in
        # `last_result.solver_status`.
        status = _STATUS[result.status] if result.fallback_used else _STATUS[result.solver_status]
        return PlannerStep(
            u=result.u0.copy(),
            status=status,
            solve_time_s=result.solve_time_s,
            iterations=result.iterations,
            cost=result.cost,
            max_violation=result.max_violation,
            predicted_ee_m=result.predicted_ee_m,
            predicted_x=result.predicted_states,
        )
