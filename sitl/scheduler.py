"""Multi-rate scheduler in simulated time.

Tasks run at their own rates on the physics tick grid: a task due at time t runs on the first tick
at or after t, by their `order` and then in the order they were added (so sensors sample before the
controllers that read them). Due times are computed from the task's count, never accumulated, so a
120 Hz task on a 1 kHz grid stays on its schedule over any run length. Nothing here reads a clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

# Tolerance on due times (s), far below any physics step, against float round-off.
_EPS_S = 1e-9


@dataclass
class _Task:
    name: str
    period_s: float
    phase_s: float
    callback: Callable[[float], None]
    order: int
    runs: int = 0
    next_tick: int = 0


class MultiRateScheduler:
    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.tick = 0
        self._tasks: list[_Task] = []

    @property
    def t_s(self) -> float:
        return self.tick * self.dt_s

    def every(
        self, name: str, rate_hz: float, callback: Callable[[float], None], phase_s: float = 0.0, order: int = 50
    ) -> None:
        """Run `callback(t)` at `rate_hz`, first at `phase_s`. Tasks due on the same tick run by `order`
        (lower first), then in the order they were added."""
        task = _Task(name, 1.0 / rate_hz, phase_s, callback, order)
        task.next_tick = self._tick_at(phase_s)
        self._tasks.append(task)
        self._tasks.sort(key=lambda t: t.order)  # stable: insertion order within an order

    def _tick_at(self, t_s: float) -> int:
        return max(self.tick, math.ceil((t_s - _EPS_S) / self.dt_s))

    def run_until(self, t_end_s: float, physics: Callable[[int], None]) -> None:
        """Run tasks and physics up to (not including) the tick at `t_end_s`.

        `physics(n)` advances the physics by n steps; it is called with the number of steps until the
        next task is due, so the physics can run those steps without coming back to Python.
        """
        end_tick = round(t_end_s / self.dt_s)
        tasks, dt = self._tasks, self.dt_s
        next_tick = min((task.next_tick for task in tasks), default=end_tick)
        tick = self.tick
        while tick < end_tick:
            if tick >= next_tick:
                t = tick * dt
                next_tick = end_tick
                for task in tasks:
                    if task.next_tick <= tick:
                        task.callback(t)
                        task.runs += 1
                        # _tick_at inlined: this loop runs some 2,000 times per simulated second.
                        due = math.ceil((task.phase_s + task.runs * task.period_s - _EPS_S) / dt)
                        task.next_tick = due if due > tick else tick
                    if task.next_tick < next_tick:
                        next_tick = task.next_tick
            steps = max(1, min(next_tick, end_tick) - tick)
            physics(steps)
            tick += steps
            self.tick = tick

    def runs(self) -> dict[str, int]:
        return {task.name: task.runs for task in self._tasks}
