"""The estimator's buffer of past states, for fusing delayed fixes against the state at their capture time.

Rows live in preallocated arrays: a delayed fix corrects every buffered state since its capture time,
and doing that on whole array slices costs a few numpy calls instead of a few per row (the mocap's
120 Hz fixes each touch the five or six IMU samples of their latency).
"""

from __future__ import annotations

import numpy as np

# Rows allocated; the live rows move back to the front when the end is reached. More than any history
# the estimator keeps (HISTORY_S at the IMU rate), so a row is dropped only by age.
CAPACITY = 512


class StateHistory:
    """Time-ordered (t, position, velocity, quaternion) rows."""

    def __init__(self, capacity: int = CAPACITY) -> None:
        self._t = np.zeros(capacity)
        self._p = np.zeros((capacity, 3))
        self._v = np.zeros((capacity, 3))
        self._q = np.zeros((capacity, 4))
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def clear(self) -> None:
        self._start = self._end = 0

    def append(self, t_s: float, position_m: np.ndarray, velocity_mps: np.ndarray, quat_wxyz: np.ndarray) -> None:
        if self._end == len(self._t):
            if self._start == 0:
                self._start = 1  # full of rows younger than the age limit: the oldest goes
            n = self._end - self._start
            for array in (self._t, self._p, self._v, self._q):
                array[:n] = array[self._start : self._end]
            self._start, self._end = 0, n
        k = self._end
        self._t[k] = t_s
        self._p[k] = position_m
        self._v[k] = velocity_mps
        self._q[k] = quat_wxyz
        self._end = k + 1

    def drop_before(self, t_s: float) -> None:
        """Forget the rows older than `t_s`."""
        if self._start < self._end and self._t[self._start] < t_s:
            self._start += int(np.searchsorted(self._t[self._start : self._end], t_s, side="left"))

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The last row not after `t_s`, its position moved on by its velocity to `t_s` (fixes and IMU
        samples are not on the same time grid); None if `t_s` predates every row.

        Fixes arrive in capture order, so the rows before that one are dropped: no later fix needs them.
        """
        live = self._t[self._start : self._end]
        k = int(np.searchsorted(live, t_s + 1e-9, side="right")) - 1
        if k < 0:
            return None
        self._start += k
        i = self._start
        t, v = self._t[i], self._v[i].copy()
        return self._p[i] + v * (t_s - t), v, self._q[i].copy()

    def correct(self, capture_time_s: float, dp: np.ndarray, dv: np.ndarray, da: np.ndarray) -> None:
        """Apply a correction made at `capture_time_s` to every row: a row taken tau later moves by
        dv tau + da tau^2 / 2 beyond dp and its velocity by da tau (exact: the prediction integrates
        a constant acceleration change exactly)."""
        rows = slice(self._start, self._end)
        tau = (self._t[rows] - capture_time_s)[:, None]
        # Added term by term, in the order the present state is corrected in (the same floats).
        self._p[rows] += dp
        self._p[rows] += (dv + (0.5 * tau) * da) * tau
        self._v[rows] += dv
        self._v[rows] += da * tau
