"""The paper's NMPC trajectory optimiser (model-spec section 6): symbolic kinematics, the NLP, its solvers,
the planner with fallbacks, and a benchmark."""

from companion.control.nmpc.config import NmpcConfig
from companion.control.nmpc.planner import (
    ConstraintViolations,
    CostTerms,
    NmpcInputError,
    NmpcPlanner,
    NmpcResult,
    NmpcStatus,
    PlannerStats,
    WallPlane,
)

__all__ = [
    "ConstraintViolations",
    "CostTerms",
    "NmpcConfig",
    "NmpcInputError",
    "NmpcPlanner",
    "NmpcResult",
    "NmpcStatus",
    "PlannerStats",
    "WallPlane",
]
