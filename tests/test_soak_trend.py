"""The soak's trend test (simulated_bus.soak_trend, used by bench/soak.py): pure functions on
synthetic series, fixed seeds."""

from __future__ import annotations

import numpy as np
import pytest

from simulated_bus import soak_trend as soak

T_MIN = np.arange(60) / 6.0                    # 10 min sampled every 10 s, in minutes


def test_ols_slope_of_a_line():
    assert soak.ols_slope(T_MIN, 3.0 + 0.25 * T_MIN) == pytest.approx(0.25, abs=1e-12)
    assert np.isnan(soak.ols_slope(np.ones(5), np.arange(5.0)))


def test_a_leak_is_an_upward_trend():
    rng = np.random.default_rng(1)
    y = 50.0 + 0.5 * T_MIN + rng.normal(0.0, 0.05, T_MIN.size)   # 0.5 MiB/min
    tr = soak.trend(T_MIN, y, threshold=0.1)
    assert tr.verdict == "upward trend" and tr.lo > 0.1 and tr.lo < 0.5 < tr.hi


def test_flat_noise_is_no_upward_trend():
    rng = np.random.default_rng(2)
    y = 50.0 + rng.normal(0.0, 0.2, T_MIN.size)
    tr = soak.trend(T_MIN, y, threshold=0.1)
    assert tr.verdict == "no upward trend" and tr.lo < 0.0 < tr.hi


def test_a_significant_but_tiny_slope_is_below_the_threshold():
    y = 50.0 + 0.01 * T_MIN                                     # exact line: interval is a point
    tr = soak.trend(T_MIN, y, threshold=0.1)
    assert tr.lo > 0.0 and tr.verdict == "no upward trend"


def test_too_few_samples():
    assert soak.trend(T_MIN[:3], T_MIN[:3], threshold=0.1).verdict == "too few samples"


def test_the_bootstrap_is_deterministic():
    rng = np.random.default_rng(3)
    y = rng.normal(0.0, 1.0, T_MIN.size)
    assert soak.trend(T_MIN, y, 0.1) == soak.trend(T_MIN, y, 0.1)


def test_rates_per_min_of_a_counter():
    t_s = np.array([0.0, 10.0, 20.0, 30.0])
    tm, rate = soak.rates_per_min(t_s, np.array([0, 1, 1, 4]))
    assert list(tm) == pytest.approx([5 / 60, 15 / 60, 25 / 60]) and list(rate) == pytest.approx([6.0, 0.0, 18.0])


def test_role_of_the_demo_processes():
    assert soak.role_of(["/usr/bin/python3", "-u", "-m", "hil", "run", "--rig", "x"]) == "gateway"
    assert soak.role_of(["/usr/bin/python3", "-u", "-m", "hil", "router", "--zenoh-port", "7"]) == "router"
    assert soak.role_of(["/usr/bin/python3", "-c", "pass"]) is None
    assert soak.option(["-m", "hil", "router", "--zenoh-port", "7"], "--zenoh-port") == "7"
