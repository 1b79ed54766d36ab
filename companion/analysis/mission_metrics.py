"""Metrics of a mission, step by step: how each reach arrived and held, how each contact pressed.

The scenario metrics (`companion.analysis.metrics`) cut a run at target changes; a mission's steps have
their own start and end in the runner's events ("step 2:goto_ee" ... "step 2:goto_ee done"), and that
is how a lockstep dry-run and a flight of the same mission are compared step for step (the over-the-wire
integration test does exactly that). Only signals both kinds of log carry are used: the end-effector
position (`truth`: simulated, or from the mocap pose and the servo angles), the planner's target
(`plan`) and the force sensor (`contact`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from companion.analysis.contact_losses import contact_losses
from companion.analysis.recording import Recording

ARRIVAL_BAND_M = 0.02
"""A reach has arrived when the tool is this close to its target (the default goto tolerance)."""
_STEP_EVENT = re.compile(r"^step (\d+):(\w+)( done)?$")
REACH_KINDS = ("goto_ee", "goto_platform", "follow", "approach_wall", "retract", "return_home")


@dataclass(frozen=True)
class StepWindow:
    index: int
    kind: str
    start_s: float
    end_s: float | None
    """None: the step never finished (the mission aborted or the log ends in it)."""


@dataclass(frozen=True)
class ReachMetrics:
    index: int
    kind: str
    duration_s: float
    arrival_s: float | None
    """From the step's start to the first time within `ARRIVAL_BAND_M` of the target (None: never)."""
    overshoot_pct: float
    """Largest travel past the target along the step's direction, in % of the step length."""
    hold_fluctuation_m: tuple[float, float, float] | None
    """Peak-to-peak of the tool's position per axis after arrival (None: never arrived)."""
    hold_rms_error_m: float | None


@dataclass(frozen=True)
class ContactMetrics:
    index: int
    duration_s: float
    mean_force_n: float
    std_force_n: float
    peak_force_n: float
    contact_losses: int
    """Times the force was zero for a whole `contact_losses.CONTACT_LOSS_S` once touching."""


def step_windows(events: Sequence[tuple[float, str]]) -> list[StepWindow]:
    """The mission steps in a run's events, in order."""
    starts: dict[int, tuple[str, float]] = {}
    ends: dict[int, float] = {}
    for t_s, text in sorted(events):
        match = _STEP_EVENT.match(text.strip())
        if match is None:
            continue
        index, kind, done = int(match.group(1)), match.group(2), match.group(3)
        if done:
            ends.setdefault(index, t_s)
        else:
            starts.setdefault(index, (kind, t_s))
    return [StepWindow(i, kind, start, ends.get(i)) for i, (kind, start) in sorted(starts.items())]


def mission_metrics(recording: Recording, events: Sequence[tuple[float, str]]) -> dict[str, Any]:
    """Per step: reach and contact metrics; over the flight: peak force, closest duct-wall distance."""
    t = recording.time("truth")
    ee = recording.vector("truth", "ee_position_m")
    reaches, contacts = [], []
    for window in step_windows(events):
        end = window.end_s if window.end_s is not None else float(t[-1])
        if window.kind in REACH_KINDS:
            reach = _reach(recording, t, ee, window, end)
            if reach is not None:
                reaches.append(asdict(reach))
        elif window.kind == "contact":
            contacts.append(asdict(_contact(recording, window, end)))
    d_we = recording.vector("truth", "duct_wall_distance_m")
    force = recording.column("contact", "normal_force_n") if recording.has("contact") else np.zeros(1)
    return {
        "steps": [asdict(w) for w in step_windows(events)],
        "reaches": reaches,
        "contacts": contacts,
        "peak_force_n": float(np.nanmax(force)) if force.size else 0.0,
        "min_duct_wall_distance_m": float(np.nanmin(d_we)) if np.isfinite(d_we).any() else None,
    }


def _reach(recording: Recording, t: np.ndarray, ee: np.ndarray, w: StepWindow, end_s: float) -> ReachMetrics | None:
    inside = (t >= w.start_s) & (t <= end_s)
    target = _target_at(recording, end_s)
    if inside.sum() < 2 or target is None:
        return None
    times, points = t[inside], ee[inside]
    error = np.linalg.norm(points - target, axis=1)
    step = target - points[0]
    length = float(np.linalg.norm(step))
    overshoot = 0.0
    if length > ARRIVAL_BAND_M:
        past = (points - target) @ (step / length)
        overshoot = max(0.0, 100.0 * float(np.max(past)) / length)
    arrived = np.flatnonzero(error <= ARRIVAL_BAND_M)
    if arrived.size == 0:
        return ReachMetrics(w.index, w.kind, end_s - w.start_s, None, overshoot, None, None)
    after = slice(int(arrived[0]), None)
    spread = np.ptp(points[after], axis=0)
    return ReachMetrics(
        w.index,
        w.kind,
        end_s - w.start_s,
        float(times[arrived[0]] - w.start_s),
        overshoot,
        (float(spread[0]), float(spread[1]), float(spread[2])),
        float(np.sqrt(np.mean(error[after] ** 2))),
    )


def _target_at(recording: Recording, t_s: float) -> np.ndarray | None:
    """The planner's end-effector target at the end of a step (the last plan at or before `t_s`)."""
    if not recording.has("plan"):
        return None
    tp = recording.time("plan")
    k = int(np.searchsorted(tp, t_s, side="right")) - 1
    if k < 0:
        return None
    target = recording.vector("plan", "ee_target_m")[k]
    return target if np.isfinite(target).all() else None


def _contact(recording: Recording, w: StepWindow, end_s: float) -> ContactMetrics:
    if not recording.has("contact"):
        return ContactMetrics(w.index, end_s - w.start_s, 0.0, 0.0, 0.0, 0)
    t = recording.time("contact")
    inside = (t >= w.start_s) & (t <= end_s)
    times, force = t[inside], recording.column("contact", "normal_force_n")[inside]
    if force.size == 0:
        return ContactMetrics(w.index, end_s - w.start_s, 0.0, 0.0, 0.0, 0)
    return ContactMetrics(
        w.index,
        end_s - w.start_s,
        float(force.mean()),
        float(force.std()),
        float(force.max()),
        contact_losses(times, force).losses,
    )
