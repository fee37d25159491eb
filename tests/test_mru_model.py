"""The datasheet MRU model (simulated_bus.mru_model, heave_filter, mru_presets, stewart_legs):
offline and deterministic, each property exact or analytically bounded."""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
import pytest

from hil.core.errors import ConfigError
from hil.core.params import load_config
from simulated_bus.heave_filter import HighPass2, corner_for_error, discrete_response, response
from simulated_bus.mru_model import MruModel
from simulated_bus.mru_presets import PRESETS, MruPreset, preset
from simulated_bus.platform import PlatformMotion
from simulated_bus.stewart_legs import PlanarStewart

CFG = load_config()
MOTION = PlatformMotion(CFG.sea, CFG.manipulator.base_offset_m, 3)
STILL = PlatformMotion(dataclasses.replace(CFG.sea, heave_scale=0.0, pitch_scale_rad_s_m=0.0),
                       CFG.manipulator.base_offset_m, 3)
NOISELESS = dict(heave_noise_m=0.0, heave_rate_noise_m_s=0.0, pitch_noise_rad=0.0, pitch_rate_noise_rad_s=0.0,
                 pitch_bias_rad=0.0, dropout_prob=0.0)


@pytest.mark.parametrize("name", ["mru5", "mru5plus", "mru3", "ellipse"])
def test_heave_filter_corner_gives_the_datasheet_error_at_its_longest_period(name):
    p = preset(name)
    w = 2.0 * math.pi / p.heave_period_max_s
    assert abs(abs(1.0 - response(w, p.heave_corner_rad_s)) - p.heave_filter_error) < 1e-12
    # shorter periods are better, longer worse: the error rises with the period
    assert abs(1.0 - response(2.0 * w, p.heave_corner_rad_s)) < p.heave_filter_error
    assert abs(1.0 - response(0.5 * w, p.heave_corner_rad_s)) > p.heave_filter_error


def test_discrete_heave_filter_gain_and_phase_equal_the_transfer_function():
    """A sinusoid of the datasheet's period through HighPass2: its steady-state complex gain is the
    bilinear transform's exactly, which is H(jw) within the warping of w (w dt)^2 / 12."""
    p = preset("mru5")
    wc, dt = p.heave_corner_rad_s, 0.05
    w = 2.0 * math.pi / p.heave_period_max_s
    f = HighPass2(wc, dt)
    n = round(4000.0 / dt)                 # 25 corner time constants 1 / (zeta wc): the transient is gone
    ys = [f.step(math.sin(w * k * dt)) for k in range(n)]
    k = np.arange(n - round(p.heave_period_max_s / dt) * 4, n)
    a = np.column_stack([np.sin(w * k * dt), np.cos(w * k * dt)])
    (s, c), *_ = np.linalg.lstsq(a, np.asarray(ys)[k], rcond=None)
    gain = complex(s, c)                   # sin -> |G| sin(wt + arg G) = Re(G) sin + Im(G) cos
    assert abs(gain - discrete_response(w, wc, dt)) < 1e-9
    h = response(w, wc)
    assert abs(gain - h) < abs(h) * (w * dt) ** 2 / 12.0 * 2.0
    assert abs(abs(1.0 - gain) - 0.05) < 1e-4      # the datasheet's 5 % at 25 s


def test_corner_for_error_refuses_what_no_corner_gives():
    with pytest.raises(ValueError):
        corner_for_error(25.0, 1.5)


@pytest.mark.parametrize("field,sigma_of", [
    ("heave_m", lambda p: p.heave_noise_m), ("heave_rate_m_s", lambda p: p.heave_rate_noise_m_s),
    ("pitch_rate_rad_s", lambda p: p.pitch_rate_noise_rad_s)])
def test_white_noise_std_of_a_preset_within_its_statistical_bound(field, sigma_of):
    """On a still platform every output of these fields is the preset's white noise alone: the
    sample std of n draws lies within 5 sigma of chi-square's spread, sigma (1 +- 5 / sqrt(2 n))."""
    p = dataclasses.replace(preset("mru3"), dropout_prob=0.0)
    out = MruModel(p, STILL, seed=11).series(60.0)
    x = np.array([getattr(o, field) for o in out])
    n = len(x)
    assert n == round(60.0 * p.rate_hz) + 1 - round(p.latency_s * p.rate_hz)
    sd = float(np.sqrt(np.mean(x ** 2)))
    assert abs(sd / sigma_of(p) - 1.0) < 5.0 / math.sqrt(2 * n)


def test_pitch_error_is_white_noise_on_a_slow_bias():
    """Pitch on a still platform: bias b plus white noise; successive differences cancel the bias
    (its step std is sigma_b sqrt(1 - a^2), a = exp(-dt / tau)) and leave sqrt(2) sigma_n."""
    p = dataclasses.replace(preset("mru3"), dropout_prob=0.0)
    m = MruModel(p, STILL, seed=12)
    out = m.series(60.0)
    x = np.array([o.pitch_rad for o in out])
    d = np.diff(x)
    n = len(d)
    sd = float(np.std(d))
    step = p.pitch_bias_rad * math.sqrt(1.0 - math.exp(-2.0 / p.rate_hz / p.pitch_bias_tau_s))
    expect = math.sqrt(2.0 * p.pitch_noise_rad ** 2 + step ** 2)
    assert abs(sd / expect - 1.0) < 5.0 / math.sqrt(n)            # differences: about half as many dof
    assert abs(float(np.mean(x)) - m.bias_rad) < 5.0 * p.pitch_bias_rad   # the mean is the (slow) bias


@pytest.mark.parametrize("n_samples", [1, 4])
def test_latency_shifts_the_outputs_by_exactly_n_samples(n_samples):
    base = dataclasses.replace(preset("mru5"), dropout_prob=0.0, latency_s=0.0)
    late = dataclasses.replace(base, latency_s=n_samples / base.rate_hz)
    a = MruModel(base, MOTION, seed=5).series(10.0)
    b = MruModel(late, MOTION, seed=5).series(10.0)
    assert len(b) == len(a) - n_samples
    for x, y in zip(a, b):
        assert (y.heave_m, y.heave_rate_m_s, y.pitch_rad, y.pitch_rate_rad_s, y.seq, y.t_meas_s) == \
               (x.heave_m, x.heave_rate_m_s, x.pitch_rad, x.pitch_rate_rad_s, x.seq, x.t_meas_s)
        assert y.t_s == x.t_s + late.latency_s


def test_an_output_describes_the_motion_a_latency_before_it_is_sent():
    p = dataclasses.replace(preset("mru5"), heave_period_max_s=None, latency_s=0.012, **NOISELESS)
    out = MruModel(p, MOTION, seed=1).series(5.0)
    t = np.array([o.t_s for o in out])
    truth = MOTION.sample(t - 0.012)                 # (numpy's sums in another order: 1e-15)
    assert np.allclose([o.heave_m for o in out], truth.heave_m, rtol=0.0, atol=1e-15)
    assert np.allclose([o.pitch_rate_rad_s for o in out], truth.pitch_rate_rad_s, rtol=0.0, atol=1e-15)


def test_dropouts_leave_gaps_in_seq_and_nothing_else():
    p = dataclasses.replace(preset("ellipse"), dropout_prob=0.3)
    m = MruModel(p, MOTION, seed=9)
    out = m.series(60.0)
    seqs = [o.seq for o in out]
    assert seqs == sorted(set(seqs))
    assert len(out) + m.dropped == m.measured
    n = m.measured
    assert abs(m.dropped - 0.3 * n) < 5.0 * math.sqrt(n * 0.3 * 0.7)     # binomial, 5 sigma


def test_a_seed_gives_one_stream():
    p = preset("mru5")
    a = MruModel(p, MOTION, seed=4).series(3.0)
    b = MruModel(p, MOTION, seed=4).series(3.0)
    c = MruModel(p, MOTION, seed=5).series(3.0)
    assert a == b and a != c


def test_ideal_is_the_exact_motion():
    out = MruModel(preset("ideal"), MOTION, seed=0).series(5.0)
    t = np.array([o.t_s for o in out])
    truth = MOTION.sample(t)
    assert np.allclose([o.heave_m for o in out], truth.heave_m, rtol=0.0, atol=1e-15)
    assert np.allclose([o.pitch_rad for o in out], truth.pitch_rad, rtol=0.0, atol=1e-15)
    assert t[1] - t[0] == pytest.approx(0.01)


def test_stewart_forward_kinematics_inverts_the_legs():
    legs = PlanarStewart()
    for h, ph in [(0.0, 0.0), (0.1, 0.05), (-0.12, -0.08), (0.05, -0.03)]:
        got = legs.forward(*legs.leg_lengths(h, ph))
        assert abs(got[0] - h) < 1e-11 and abs(got[1] - ph) < 1e-11


def test_stewart_jacobian_is_the_derivative_of_the_legs():
    legs = PlanarStewart()
    h, ph, eps = 0.04, 0.03, 1e-6
    jac = legs.jacobian(h, ph)
    for col, (dh, dph) in enumerate([(eps, 0.0), (0.0, eps)]):
        lp = legs.leg_lengths(h + dh, ph + dph)
        lm = legs.leg_lengths(h - dh, ph - dph)
        for row in range(2):
            assert abs((lp[row] - lm[row]) / (2 * eps) - jac[row][col]) < 1e-8


def test_stewart_sensors_err_by_at_most_their_quantisation_through_the_kinematics():
    """|pose error| <= |J^-1| (res / 2, res / 2): each leg within half a count."""
    legs = PlanarStewart()
    for h, ph in [(0.03, 0.02), (-0.07, 0.01), (0.1, -0.05)]:
        mh, mph = legs.measure(h, ph)
        (a, b), (c, d) = legs.jacobian(h, ph)
        det = a * d - b * c
        half = legs.resolution_m / 2.0
        bound_h = (abs(d) + abs(b)) / abs(det) * half * 1.001
        bound_ph = (abs(c) + abs(a)) / abs(det) * half * 1.001
        assert abs(mh - h) <= bound_h and abs(mph - ph) <= bound_ph
        assert (mh, mph) != (h, ph)                    # quantised: not the exact pose


def test_stewart_preset_rates_are_the_legs_differentiated_over_one_controller_step():
    p = preset("stewart")
    out = MruModel(p, MOTION, seed=0).series(2.0)
    o = out[150]
    legs, dt = p.legs, p.controller_period_s
    truth_now = MOTION.sample(np.array([o.t_meas_s]))
    truth_prev = MOTION.sample(np.array([o.t_meas_s - dt]))
    prev = legs.measure(float(truth_prev.heave_m[0]), float(truth_prev.pitch_rad[0]))
    now = legs.measure(float(truth_now.heave_m[0]), float(truth_now.pitch_rad[0]), prev)
    assert o.heave_m == pytest.approx(now[0], abs=1e-12)
    assert o.heave_rate_m_s == pytest.approx((now[0] - prev[0]) / dt, abs=1e-9)
    assert o.pitch_rate_rad_s == pytest.approx((now[1] - prev[1]) / dt, abs=1e-9)
    assert o.t_s - o.t_meas_s == pytest.approx(p.latency_s)


def test_every_preset_says_where_each_of_its_numbers_comes_from():
    figures = ("rate_hz", "latency_s", "heave_period_max_s", "heave_noise_m", "heave_rate_noise_m_s",
               "pitch_noise_rad", "pitch_rate_noise_rad_s", "pitch_bias_rad", "pitch_bias_tau_s", "dropout_prob")
    for name, p in PRESETS.items():
        if name == "ideal":
            continue
        cited = {f.strip() for fields, _ in p.sources for f in fields.split(",")}
        for f in figures:
            v = getattr(p, f)
            if v and f != "pitch_bias_tau_s" or (f == "pitch_bias_tau_s" and p.pitch_bias_rad):
                assert f in cited, f"{name}.{f} = {v} cites no source"
        assert all(text for _, text in p.sources)


def test_kongsberg_presets_follow_the_datasheet_ordering():
    """Roll/pitch 0.01 (5+) < 0.02 (5) < 0.08 deg (3) RMS, the total of white noise and bias."""
    acc = {n: math.degrees(preset(n).pitch_accuracy_rad()) for n in ("mru5plus", "mru5", "mru3")}
    assert acc["mru5plus"] == pytest.approx(0.01) and acc["mru5"] == pytest.approx(0.02)
    assert acc["mru3"] == pytest.approx(0.08)
    assert preset("mru3").heave_period_max_s < preset("mru5").heave_period_max_s


def test_unknown_preset_names_the_choices():
    with pytest.raises(ValueError, match="mru5plus"):
        preset("mru9")


def test_platform_command_takes_the_preset_and_its_rate():
    from hil.tools.commands.platform import _mru_preset, add_arguments

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    p, rate = _mru_preset(ap.parse_args(["--mru", "ellipse"]))
    assert isinstance(p, MruPreset) and p.name == "ellipse" and rate == 50.0
    assert _mru_preset(ap.parse_args([])) == (None, 100.0)
    assert _mru_preset(ap.parse_args(["--mru", "mru5", "--rate", "100"]))[1] == 100.0
    with pytest.raises(ConfigError, match="--mru mru5"):
        _mru_preset(ap.parse_args(["--mru", "mru5", "--latency-ms", "5"]))


def test_the_simulator_sends_the_model_outputs():
    from hil.link import zenoh_link as zl
    from simulated_bus.stewart import StewartSimulator

    got = []
    sim = StewartSimulator(None, zl.Keys("t"), CFG.sea, CFG.manipulator.base_offset_m, 3, 0.0, 200.0,
                           fault_control=False, sink=got.append, mru=preset("mru5"))
    assert sim.model is not None and sim.model.rate_hz == 200.0
    want = MruModel(preset("mru5"), MOTION, 3 + 3_000_017).series(0.5)
    assert [o.payload(0.0, "") for o in sim.model.due(0.5)] == [o.payload(0.0, "") for o in want]
