"""Failsafes: the supervisor that turns the robot's health into what to do now (pure logic, no I/O)."""

from companion.safety.failsafe import (
    FAILSAFE_MATRIX,
    HOLD_TIMEOUT_RESPONSE,
    Cause,
    Escalation,
    FailsafeDecision,
    FailsafeState,
    MatrixRow,
    Supervisor,
    Transition,
    matrix_markdown,
)
from companion.safety.triggers import FailsafeConfig, HealthSnapshot, Trigger, active_triggers, load_failsafe_config

__all__ = [
    "FAILSAFE_MATRIX",
    "HOLD_TIMEOUT_RESPONSE",
    "Cause",
    "Escalation",
    "FailsafeConfig",
    "FailsafeDecision",
    "FailsafeState",
    "HealthSnapshot",
    "MatrixRow",
    "Supervisor",
    "Transition",
    "Trigger",
    "active_triggers",
    "load_failsafe_config",
    "matrix_markdown",
]
