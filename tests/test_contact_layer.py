"""The admittance controller against the analytic mass-spring-damper response, the contact detector's
hysteresis, and E44's pseudo-inverse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control.admittance import AdmittanceConfig, AdmittanceController, ContactDetector, joint_offsets


def _analytic_step(t: np.ndarray, force: float, m: float, b: float, k: float) -> np.ndarray:
    """x(t) of m x'' + b x' + k x = F from rest (overdamped), written out independently."""
    root = math.sqrt(b * b - 4 * m * k)
    s1, s2 = (-b + root) / (2 * m), (-b - root) / (2 * m)
    x_eq = force / k
    return x_eq * (1 - (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s2 - s1))


@pytest.mark.parametrize("preload", [0.0, 0.5])
@pytest.mark.parametrize("dt", [0.002, 0.01, 0.05])
def test_admittance_matches_the_mass_spring_damper(dt: float, preload: float) -> None:
    """Table 5 (m 1, b 30, k 1), force filter off, driven by f - preload: exact at any step size."""
    config = AdmittanceConfig(force_filter_time_constant_s=0.0, max_yield_m=10.0, contact_preload_n=preload)
    controller = AdmittanceController(config)
    t = np.arange(1, 401) * dt
    x = np.array([controller.step(dt, 1.5) for _ in t])
    np.testing.assert_allclose(x, _analytic_step(t, 1.5 - preload, 1.0, 30.0, 1.0), rtol=1e-9, atol=1e-12)


def test_preload_holds_its_force_against_a_wall() -> None:
    """f = k (c - x), the wall c = 2 cm behind the planned tool: the yield settles where f = preload + k_d x
    (Table 5's k_d = 1 N/m), about the preload, instead of fading to k_d x. k = 200 N/m: a yield moving
    a tool rigidly against a 2000 N/m wall rings with Table 5's b_d behind the 50 ms filter (loop gain
    k / b_d = 67 1/s); in flight the arm's own compliance stands in series with the wall."""
    controller = AdmittanceController(AdmittanceConfig(contact_preload_n=0.5))
    k_wall, depth = 200.0, 0.02
    x = 0.0
    for _ in range(10_000):  # 20 s at 500 Hz
        x = controller.step(0.002, max(0.0, k_wall * (depth - x)))
    x_eq = (k_wall * depth - 0.5) / (k_wall + 1.0)
    assert x == pytest.approx(x_eq, abs=1e-6)
    assert k_wall * (depth - x) == pytest.approx(0.5 + x_eq, abs=1e-3)


@pytest.mark.parametrize("setpoint", [None, 1.0])
def test_out_of_contact_the_yield_never_reaches_out(setpoint: float | None) -> None:
    """Neither the preload nor a force set-point drives the yield without contact: at rest it stays at
    rest, and a yield left from a contact only relaxes (towards zero, never further into the wall)."""
    controller = AdmittanceController(AdmittanceConfig(force_setpoint_n=setpoint))
    for _ in range(2500):
        controller.step(0.002, 0.0, in_contact=False)
    assert controller.yield_m == 0.0
    controller.yield_m = -0.01  # 1 cm into the wall when the contact was lost
    yields = [controller.step(0.002, 0.0, in_contact=False) for _ in range(2500)]
    assert min(yields) >= -0.01 and yields[-1] > -0.01


def test_force_filter_is_first_order_with_the_table5_time_constant() -> None:
    controller = AdmittanceController()
    for _ in range(25):  # 0.05 s at 500 Hz: one time constant
        controller.step(0.002, 1.0)
    assert controller.filtered_force_n == pytest.approx(1 - math.exp(-1), rel=1e-9)


def test_force_setpoint_mode_integrates_the_force_error() -> None:
    """Against a stiff wall f = k_w (c - x): the yield settles where the force equals the set-point."""
    config = AdmittanceConfig(force_setpoint_n=1.0)
    controller = AdmittanceController(config)
    k_wall, depth = 2000.0, 0.02
    x = 0.0
    for _ in range(5000):  # 10 s at 500 Hz
        force = max(0.0, k_wall * (depth - x))
        x = controller.step(0.002, force)
    assert k_wall * (depth - x) == pytest.approx(1.0, abs=1e-3)


def test_yield_is_bounded() -> None:
    controller = AdmittanceController(AdmittanceConfig(max_yield_m=0.05))
    for _ in range(10_000):
        controller.step(0.002, 50.0)
    assert controller.yield_m == pytest.approx(0.05)


def test_contact_detector_hysteresis() -> None:
    detector = ContactDetector(on_n=0.2, off_n=0.05, on_s=0.004, off_s=0.05)
    t = 0.0
    states = []
    for force, duration in [(0.1, 0.1), (0.3, 0.002), (0.3, 0.01), (0.1, 0.2), (0.02, 0.03), (0.1, 0.01), (0.02, 0.1)]:
        for _ in range(round(duration / 0.002)):
            t += 0.002
            states.append((round(t, 3), detector.update(t, force)))
    on = [s for _, s in states]
    assert not any(on[:50])  # 0.1 N: below the contact threshold
    assert on[56]  # 0.3 N held for more than 4 ms
    assert on[60 + 100 - 1]  # 0.1 N: above the release threshold, still in contact
    assert on[160 + 14 - 1]  # 28 ms below 0.05 N: not yet released, then back above it
    assert not on[-1]  # 100 ms below 0.05 N: released


def test_contact_detector_on_the_filtered_force_counts_a_graze_but_not_noise() -> None:
    """The control core's detector (0.05 N on, 0.02 N off, judged on the force low-passed with D(s)'s
    50 ms): a 0.1 N graze of 80 ms is a contact, the raw 0.1 N for 10 ms test missed it; 20 s of S5's
    sensor noise (0.05 N, 1 sigma, 500 Hz) with no force is never one; a contact ends after the force
    goes."""
    rng = np.random.default_rng(0)
    noisy = ContactDetector(on_n=0.05, off_n=0.02, on_s=0.004, off_s=0.05, filter_time_constant_s=0.05)
    assert not any(noisy.update(k * 0.002, float(rng.normal(0.0, 0.05))) for k in range(10_000))
    graze = ContactDetector(on_n=0.05, off_n=0.02, on_s=0.004, off_s=0.05, filter_time_constant_s=0.05)
    raw = ContactDetector(on_n=0.1, off_n=0.05, on_s=0.01, off_s=0.05)
    force = [0.1 * math.sin(math.pi * k / 40) if k < 40 else 0.0 for k in range(200)]  # 80 ms half-sine
    seen = [graze.update(k * 0.002, f) for k, f in enumerate(force)]
    assert any(seen) and not seen[-1]
    assert not any(raw.update(k * 0.002, f) for k, f in enumerate(force))


def test_joint_offsets_are_the_minimum_norm_solutions() -> None:
    rng = np.random.default_rng(0)
    J = rng.normal(size=(3, 4))
    n = np.array([-1.0, 0.2, 0.1])
    n /= np.linalg.norm(n)
    # E44 as the paper writes it: the normal row's pseudo-inverse.
    dq = joint_offsets(J, n, 0.03, paper_row=True)
    assert float(n @ J @ dq) == pytest.approx(0.03)
    np.testing.assert_allclose(dq, np.linalg.pinv((n @ J)[None, :]) @ np.array([0.03]), atol=1e-12)
    # The default: the tool moves along the normal only.
    dq = joint_offsets(J, n, 0.03)
    np.testing.assert_allclose(J @ dq, 0.03 * n, atol=1e-12)
    np.testing.assert_allclose(dq, np.linalg.pinv(J) @ (0.03 * n), atol=1e-12)
