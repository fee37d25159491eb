"""Stewart-platform motion (section 3.1): heave and pitch from the wave series, the
ramp-in, and the earth-frame acceleration of joint 1, x_A = [-e cos phi, h - e sin phi] (32).
"""

import dataclasses

import numpy as np
import pytest

from hil.core.params import default_config
from simulated_bus.platform import PlatformMotion
from simulated_bus.waves import WaveSeries, spectrum_for

CFG = default_config()
SEA = CFG.sea
E = CFG.manipulator.base_offset_m
RAMP = SEA.ramp_s
assert RAMP > 0.0

# Central differences of step H (s), evaluated away from t = 0 and t = ramp_s
# (the raised cosine's second derivative jumps there).
H = 1e-3
T_INSIDE = np.linspace(0.3, RAMP - 0.3, 37)
T_AFTER = np.linspace(RAMP + 0.3, RAMP + 300.0, 211)
T_ALL = np.concatenate([T_INSIDE, T_AFTER])


@pytest.fixture(scope="module")
def motion() -> PlatformMotion:
    return PlatformMotion(SEA, E, seed=4)


def fd1(f, t):
    return (f(t + H) - f(t - H)) / (2 * H)


def fd2(f, t):
    return (f(t + H) - 2 * f(t) + f(t - H)) / H**2


def close(a, b, rel=1e-4):
    """max |a - b| within rel of the signal's magnitude."""
    scale = max(np.max(np.abs(b)), 1e-12)
    return np.max(np.abs(a - b)) <= rel * scale


def test_heave_and_pitch_rates_and_accelerations_match_finite_differences(motion):
    s = motion.sample(T_ALL)

    def heave(t):
        return motion.sample(t).heave_m

    def pitch(t):
        return motion.sample(t).pitch_rad

    def heave_rate(t):
        return motion.sample(t).heave_rate_m_s

    def pitch_rate(t):
        return motion.sample(t).pitch_rate_rad_s

    assert close(s.heave_rate_m_s, fd1(heave, T_ALL))
    assert close(s.heave_acc_m_s2, fd2(heave, T_ALL), rel=1e-3)
    assert close(s.heave_acc_m_s2, fd1(heave_rate, T_ALL))
    assert close(s.pitch_rate_rad_s, fd1(pitch, T_ALL))
    assert close(s.pitch_acc_rad_s2, fd2(pitch, T_ALL), rel=1e-3)
    assert close(s.pitch_acc_rad_s2, fd1(pitch_rate, T_ALL))


def test_motion_is_the_scaled_wave_and_its_derivative_after_the_ramp(motion):
    """h = s_h zeta, phi = s_phi zeta_dot once the ramp is over."""
    z = motion.series.derivatives(T_AFTER, 1)
    s = motion.sample(T_AFTER)
    assert np.allclose(s.heave_m, SEA.heave_scale * z[0], rtol=0.0, atol=1e-14)
    assert np.allclose(s.pitch_rad, SEA.pitch_scale_rad_s_m * z[1], rtol=0.0, atol=1e-14)
    # the down-scaled sea state of docs/paper.md: heave of about +-0.1 m, a few degrees of pitch
    long = motion.sample(np.arange(RAMP, RAMP + 1800.0, 0.5))
    assert 0.03 < 4 * np.std(long.heave_m) < 0.5
    assert 0.005 < np.max(np.abs(long.pitch_rad)) < 0.2


def test_series_is_the_seeded_wave_series(motion):
    spec = spectrum_for(SEA.spectrum, SEA.significant_height_m, SEA.mean_period_s, SEA.jonswap_gamma)
    ref = WaveSeries.from_spectrum(spec, SEA.omega_min_rad_s, SEA.omega_max_rad_s, SEA.components, 4)
    assert np.array_equal(motion.series.omega_rad_s, ref.omega_rad_s)
    assert np.array_equal(motion.series.phase_rad, ref.phase_rad)
    other = PlatformMotion(SEA, E, seed=5)
    assert not np.allclose(other.sample(T_AFTER).heave_m, motion.sample(T_AFTER).heave_m)


def test_ramp_in_starts_at_rest(motion):
    s = motion.sample(np.array([0.0]))
    for name in ("heave_m", "heave_rate_m_s", "pitch_rad", "pitch_rate_rad_s"):
        assert getattr(s, name)[0] == pytest.approx(0.0, abs=1e-15), name
    # and grows smoothly: O(t^2) in position just after the start
    unramped = PlatformMotion(dataclasses.replace(SEA, ramp_s=0.0), E, seed=4)
    t = np.array([1e-2])
    a, b = motion.sample(t), unramped.sample(t)
    w = 0.5 * (1 - np.cos(np.pi * t[0] / RAMP))
    assert a.heave_m[0] == pytest.approx(w * b.heave_m[0], rel=1e-9, abs=1e-18)
    assert a.pitch_rad[0] == pytest.approx(w * b.pitch_rad[0], rel=1e-9, abs=1e-18)
    assert abs(a.heave_m[0]) < 1e-3 * abs(b.heave_m[0])


def test_ramp_in_equals_the_unramped_motion_after_ramp_s(motion):
    unramped = PlatformMotion(dataclasses.replace(SEA, ramp_s=0.0), E, seed=4)
    t = np.concatenate([[RAMP], T_AFTER])
    a, b = motion.sample(t), unramped.sample(t)
    for name in ("heave_m", "heave_rate_m_s", "heave_acc_m_s2", "pitch_rad", "pitch_rate_rad_s",
                 "pitch_acc_rad_s2", "base_acc_x_m_s2", "base_acc_y_m_s2"):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-15), name
    # ... and differs from it during the ramp
    a, b = motion.sample(T_INSIDE), unramped.sample(T_INSIDE)
    assert np.max(np.abs(a.heave_m - b.heave_m)) > 1e-3 * np.max(np.abs(b.heave_m))
    assert np.all(np.abs(a.heave_m) <= np.abs(b.heave_m) + 1e-15)


def test_no_ramp_starts_on_the_wave():
    unramped = PlatformMotion(dataclasses.replace(SEA, ramp_s=0.0), E, seed=4)
    s = unramped.sample(np.array([0.0]))
    z = unramped.series.derivatives(np.array([0.0]), 1)
    assert s.heave_m[0] == pytest.approx(SEA.heave_scale * z[0, 0], abs=1e-15)
    assert s.heave_m[0] != 0.0


def x_a(motion: PlatformMotion, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Earth-frame position of joint 1, eq. (32)."""
    s = motion.sample(t)
    return -E * np.cos(s.pitch_rad), s.heave_m - E * np.sin(s.pitch_rad)


@pytest.mark.parametrize("ramped", [True, False])
def test_base_acceleration_is_the_second_derivative_of_x_a(motion, ramped):
    m = motion if ramped else PlatformMotion(dataclasses.replace(SEA, ramp_s=0.0), E, seed=4)
    s = m.sample(T_ALL)
    xp, yp = x_a(m, T_ALL + H)
    x0, y0 = x_a(m, T_ALL)
    xm, ym = x_a(m, T_ALL - H)
    ax = (xp - 2 * x0 + xm) / H**2
    ay = (yp - 2 * y0 + ym) / H**2
    assert close(s.base_acc_x_m_s2, ax, rel=2e-3)
    assert close(s.base_acc_y_m_s2, ay, rel=1e-3)
    # the x component is a genuine, nonzero signal (pitching about an offset axis)
    assert np.max(np.abs(s.base_acc_x_m_s2)) > 1e-4


def test_base_acceleration_with_a_large_offset_and_pitch():
    """Stronger pitch and offset make the centripetal e phi_dot^2 terms matter."""
    sea = dataclasses.replace(SEA, pitch_scale_rad_s_m=0.5)
    m = PlatformMotion(sea, 2.0, seed=9)
    t = T_AFTER
    s = m.sample(t)

    def xa(tt):
        ss = m.sample(tt)
        return -2.0 * np.cos(ss.pitch_rad), ss.heave_m - 2.0 * np.sin(ss.pitch_rad)

    (xp, yp), (x0, y0), (xm, ym) = xa(t + H), xa(t), xa(t - H)
    assert close(s.base_acc_x_m_s2, (xp - 2 * x0 + xm) / H**2, rel=1e-3)
    assert close(s.base_acc_y_m_s2, (yp - 2 * y0 + ym) / H**2, rel=1e-3)
    # the quadratic term is not negligible here: dropping it would fail the check above
    centripetal = 2.0 * np.cos(s.pitch_rad) * s.pitch_rate_rad_s**2
    assert np.max(np.abs(centripetal)) > 1e-2 * np.max(np.abs(s.base_acc_x_m_s2))


def test_scalar_and_vector_time_agree(motion):
    s = motion.sample(12.5)
    v = motion.sample(np.array([1.0, 12.5]))
    assert s.heave_m.shape == (1,)
    assert s.heave_m[0] == pytest.approx(v.heave_m[1], abs=1e-15)
    assert s.base_acc_y_m_s2[0] == pytest.approx(v.base_acc_y_m_s2[1], abs=1e-14)
