"""The estimator's buffer of past states, for fusing delayed fixes against the state at their capture time.

Rows are lists of Python floats (t, px, py, pz, vx, vy, vz, qw, qx, qy, qz) in a deque: a fix drops the
rows older than its capture time, so the live rows are the few IMU samples of the mocap's latency, and
on those plain float arithmetic costs less than numpy's per-call overhead (measured: appending a row
0.4 against 3.8 us, a correction 3 against 10 us).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

# Rows kept at most; more than any history the estimator keeps (HISTORY_S at the IMU rate), so a row is
# dropped only by age.
CAPACITY = 512

Vector3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]


class StateHistory:
    """Time-ordered (t, position, velocity, quaternion) rows."""

    def __init__(self, capacity: int = CAPACITY) -> None:
        self._rows: deque[list[float]] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._rows)

    def clear(self) -> None:
        self._rows.clear()

    def append(
        self, t_s: float, position_m: Sequence[float], velocity_mps: Sequence[float], quat_wxyz: Sequence[float]
    ) -> None:
        """A new row (the oldest goes when the buffer is full)."""
        px, py, pz = position_m
        vx, vy, vz = velocity_mps
        qw, qx, qy, qz = quat_wxyz
        self._rows.append([t_s, float(px), float(py), float(pz), float(vx), float(vy), float(vz),
                           float(qw), float(qx), float(qy), float(qz)])  # fmt: skip

    def drop_before(self, t_s: float) -> None:
        """Forget the rows older than `t_s`."""
        rows = self._rows
        while rows and rows[0][0] < t_s:
            rows.popleft()

    def state_at(self, t_s: float) -> tuple[Vector3, Vector3, Quaternion] | None:
        """The last row not after `t_s`, its position moved on by its velocity to `t_s` (fixes and IMU
        samples are not on the same time grid); None if `t_s` predates every row.

        Fixes arrive in capture order, so the rows before that one are dropped: no later fix needs them.
        """
        rows, limit = self._rows, t_s + 1e-9
        if not rows or rows[0][0] > limit:
            return None
        while len(rows) > 1 and rows[1][0] <= limit:
            rows.popleft()
        t, px, py, pz, vx, vy, vz, qw, qx, qy, qz = rows[0]
        dt = t_s - t
        return (px + vx * dt, py + vy * dt, pz + vz * dt), (vx, vy, vz), (qw, qx, qy, qz)

    def correct(self, capture_time_s: float, dp: Vector3, dv: Vector3, da: Vector3) -> None:
        """Apply a correction made at `capture_time_s` to every row: a row taken tau later moves by
        dv tau + da tau^2 / 2 beyond dp and its velocity by da tau (exact: the prediction integrates
        a constant acceleration change exactly)."""
        dpx, dpy, dpz = dp
        dvx, dvy, dvz = dv
        dax, day, daz = da
        for row in self._rows:
            tau = row[0] - capture_time_s
            h = 0.5 * tau
            # Added term by term, in the order the present state is corrected in (the same floats).
            row[1] = row[1] + dpx + (dvx + h * dax) * tau
            row[2] = row[2] + dpy + (dvy + h * day) * tau
            row[3] = row[3] + dpz + (dvz + h * daz) * tau
            row[4] = row[4] + dvx + dax * tau
            row[5] = row[5] + dvy + day * tau
            row[6] = row[6] + dvz + daz * tau
