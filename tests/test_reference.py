"""Compensation reference (29)-(33): derivative consistency, fixed earth point, oracle."""

import numpy as np
import pytest

from hil.control import oracle
from hil.control.reference import compensation_reference
from hil.core.kinematics import tool_point_earth
from hil.core.params import default_config

E = default_config().manipulator.base_offset_m
TARGET = (1.1, 0.6)  # earth-frame tool point (m)


def motion(t: float) -> tuple[float, float, float, float]:
    """Smooth synthetic vessel motion: (h m, h_dot m/s, phi rad, phi_dot rad/s)."""
    h = 0.08 * np.sin(0.8 * t) + 0.03 * np.sin(2.1 * t + 0.3)
    hd = 0.064 * np.cos(0.8 * t) + 0.063 * np.cos(2.1 * t + 0.3)
    phi = 0.05 * np.sin(0.6 * t + 1.0) + 0.02 * np.cos(1.7 * t)
    phid = 0.03 * np.cos(0.6 * t + 1.0) - 0.034 * np.sin(1.7 * t)
    return h, hd, phi, phid


def reference(t: float, e: float = E) -> np.ndarray:
    h, hd, phi, phid = motion(t)
    return np.array(compensation_reference(*TARGET, h, hd, phi, phid, e))


@pytest.mark.parametrize("e", [E, 0.0, -0.7])
def test_reference_rate_is_the_time_derivative_of_the_reference(e):
    dt = 1e-5
    for t in np.linspace(0.0, 20.0, 101):
        fd = (reference(t + dt, e)[:2] - reference(t - dt, e)[:2]) / (2 * dt)
        np.testing.assert_allclose(reference(t, e)[2:], fd, rtol=0, atol=1e-8)


def test_printed_sign_of_eq_33_fails_the_same_check():
    """docs/paper.md, departure 3: with (33)'s first component as printed, (30) is not d/dt of (29)."""
    t, dt = 1.3, 1e-5
    h, hd, phi, phid = motion(t)
    x_pa = np.asarray(TARGET) - [-E * np.cos(phi), h - E * np.sin(phi)]
    x_pa_dot_printed = -np.array([-E * np.sin(phi) * phid, hd - E * np.cos(phi) * phid])
    printed = phid * oracle.rotation_b(phi) @ x_pa + oracle.rotation_a(phi) @ x_pa_dot_printed
    fd = (reference(t + dt)[:2] - reference(t - dt)[:2]) / (2 * dt)
    assert np.max(np.abs(printed - fd)) > 1e-3
    np.testing.assert_allclose(reference(t)[2:], fd, atol=1e-8)


def test_reference_holds_the_earth_point():
    rng = np.random.default_rng(0)
    for h, hd, phi, phid in rng.uniform([-0.15, -0.5, -0.2, -0.5], [0.15, 0.5, 0.2, 0.5], size=(50, 4)):
        x1, x2, _, _ = compensation_reference(*TARGET, h, hd, phi, phid, E)
        np.testing.assert_allclose(tool_point_earth(x1, x2, h, phi, E), TARGET, rtol=0, atol=1e-14)


def test_a_is_a_rotation_and_b_its_derivative():
    dphi = 1e-6
    for phi in np.linspace(-0.5, 0.5, 11):
        a = oracle.rotation_a(phi)
        np.testing.assert_allclose(a @ a.T, np.eye(2), atol=1e-15)
        fd = (oracle.rotation_a(phi + dphi) - oracle.rotation_a(phi - dphi)) / (2 * dphi)
        np.testing.assert_allclose(oracle.rotation_b(phi), fd, atol=1e-9)


def test_closed_form_matches_oracle():
    rng = np.random.default_rng(0)
    for _ in range(50):
        target = rng.uniform([0.3, -0.5], [1.8, 1.5])
        h, hd, phi, phid = rng.uniform([-0.15, -0.5, -0.2, -0.5], [0.15, 0.5, 0.2, 0.5])
        got = compensation_reference(*target, h, hd, phi, phid, E)
        x_ref, xd_ref = oracle.compensation_reference(target, h, hd, phi, phid, E)
        np.testing.assert_allclose(got, np.concatenate([x_ref, xd_ref]), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(tool_point_earth(*got[:2], h, phi, E),
                                   oracle.tool_point_earth(got[:2], h, phi, E), rtol=1e-12, atol=1e-14)
