"""Contact losses in a noisy force signal, against signals whose true contact is known by construction."""

from __future__ import annotations

import numpy as np
import pytest

from companion.analysis.contact_losses import contact_losses, force_noise_n

RATE_HZ = 500.0


def _signal(true_force: np.ndarray, sigma_n: float, seed: int = 0) -> np.ndarray:
    return true_force + np.random.default_rng(seed).normal(0.0, sigma_n, true_force.size)


def test_the_noise_estimate_sees_white_noise_and_not_a_slow_force() -> None:
    t = np.arange(0.0, 10.0, 1.0 / RATE_HZ)
    for sigma in (0.01, 0.05):
        force = _signal(0.5 + 0.3 * np.sin(2.0 * t), sigma)
        assert force_noise_n(force) == pytest.approx(sigma, rel=0.05)


# The default sensor (0.01 N noise) with a force settling at 0.03 N, below the 0.05 N a per-sample rule
# took for zero, and S5's (0.05 N), as noisy as that force is small, at 0.2 N: each 15-20 standard errors
# of a 50 ms mean above zero.
@pytest.mark.parametrize(("sigma_n", "settled_n"), [(0.01, 0.03), (0.05, 0.2)])
def test_a_small_steady_force_is_contact_and_only_true_gaps_are_losses(sigma_n: float, settled_n: float) -> None:
    t = np.arange(0.0, 12.0, 1.0 / RATE_HZ)
    # Free flight, then a touch at 3 s, with two true gaps of 0.2 s and 0.08 s and one of 0.03 s (under
    # the 50 ms of a loss).
    true = np.where(t >= 3.0, settled_n + 0.3 * np.exp(-(t - 3.0) / 0.2), 0.0)
    for start, length in ((6.0, 0.2), (8.0, 0.08), (10.0, 0.03)):
        true[(t >= start) & (t < start + length)] = 0.0
    found = contact_losses(t, _signal(true, sigma_n, seed=3))
    assert found.first_contact_index is not None
    assert t[found.first_contact_index] == pytest.approx(3.0, abs=0.01)
    assert found.losses == 2


def test_noise_alone_is_never_contact() -> None:
    t = np.arange(0.0, 20.0, 1.0 / RATE_HZ)
    for seed in range(5):
        found = contact_losses(t, _signal(np.zeros_like(t), 0.05, seed))
        assert found.first_contact_index is None
        assert found.losses == 0
