"""The estimator's state buffer against a plain list of rows doing the same bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.autopilot.state_history import StateHistory


def _row(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = rng.normal(size=4)
    return rng.normal(size=3), rng.normal(size=3), q / np.linalg.norm(q)


def test_state_at_and_corrections_match_a_list_of_rows_through_compactions() -> None:
    rng = np.random.default_rng(4)
    history = StateHistory(capacity=16)  # small, so the run wraps round many times
    rows: list[list] = []  # the reference: [t, p, v, q]
    t = last_capture = 0.0
    for step in range(400):
        t += 0.004
        p, v, q = _row(rng)
        history.append(t, p, v, q)
        rows.append([t, p.copy(), v.copy(), q.copy()])
        history.drop_before(t - 0.03)
        rows = [r for r in rows if r[0] >= t - 0.03]
        assert len(history) == len(rows)
        if step % 3 == 0:  # a delayed fix: look up its capture time, then correct everything after it
            capture = last_capture = max(last_capture, t - rng.uniform(0.0, 0.025))  # fixes come in order
            got = history.state_at(capture)
            older = [i for i, r in enumerate(rows) if r[0] <= capture + 1e-9]
            if not older:
                assert got is None  # before the first row: nothing to fuse against
                continue
            k = older[-1]
            rows = rows[k:]
            t_k, p_k, v_k, q_k = rows[0]
            assert got is not None
            np.testing.assert_allclose(got[0], p_k + v_k * (capture - t_k), rtol=0, atol=1e-12)
            np.testing.assert_array_equal(got[1], v_k)
            np.testing.assert_array_equal(got[2], q_k)
            dp, dv, da = rng.normal(size=(3, 3)) * 1e-3
            history.correct(capture, dp, dv, da)
            for r in rows:
                tau = r[0] - capture
                r[1] = r[1] + dp + (dv + 0.5 * tau * da) * tau
                r[2] = r[2] + dv + da * tau
            assert len(history) == len(rows)
    # Every row read back through state_at at its own time, oldest first.
    for t_k, p_k, v_k, q_k in rows:
        got = history.state_at(t_k)
        assert got is not None
        np.testing.assert_allclose(got[0], p_k, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[1], v_k, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got[2], q_k)


def test_a_fix_older_than_the_history_finds_nothing_and_a_full_buffer_drops_its_oldest_row() -> None:
    history = StateHistory(capacity=4)
    assert history.state_at(1.0) is None
    for k in range(6):
        history.append(float(k), np.full(3, k), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    assert len(history) == 4
    assert history.state_at(1.5) is None  # rows 0 and 1 were pushed out
    got = history.state_at(2.0)
    assert got is not None and got[0] == pytest.approx([2.0, 2.0, 2.0])


def test_returned_arrays_do_not_change_when_the_buffer_is_corrected() -> None:
    history = StateHistory()
    history.append(0.0, np.zeros(3), np.ones(3), np.array([1.0, 0.0, 0.0, 0.0]))
    got = history.state_at(0.0)
    assert got is not None
    history.correct(0.0, np.ones(3), np.ones(3), np.ones(3))
    np.testing.assert_array_equal(got[0], np.zeros(3))
    np.testing.assert_array_equal(got[1], np.ones(3))
