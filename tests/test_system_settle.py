"""The fault campaign's pacing (simulated_bus.operator_client.Operator.tool_error_m / wait_settled):
the tool error is measured against the gateway's target of the last state before the
window, and a campaign waits for a settled arm before it injects a fault."""

from __future__ import annotations

import math
import threading
import time

import pytest

from simulated_bus.operator_client import Operator


def _operator(target, tool_points, t0_s: float, dt_s: float = 0.01) -> Operator:
    op = Operator.__new__(Operator)            # no Zenoh session: the samples are given
    op.lock = threading.Lock()
    op.states = [{"_rx_s": t0_s - 1.0, "target_earth_m": [9.0, 9.0]},      # an older target
                 {"_rx_s": t0_s - 0.1, "target_earth_m": target}]
    op.tracker = [{"t_s": t0_s + k * dt_s, "tool_earth_m": p} for k, p in enumerate(tool_points)]
    op.health = []
    return op


def test_the_error_is_the_largest_distance_from_the_last_target_before_the_window():
    op = _operator([1.0, 2.0], [[1.0, 2.0], [1.003, 2.004], [1.0, 1.999]], t0_s=100.0)
    assert op.tool_error_m(100.0, 101.0) == pytest.approx(0.005)
    assert op.tool_error_m(100.015, 101.0) == pytest.approx(0.001)        # the window excludes the second
    assert op.tool_error_m(100.0, 101.0, target=[1.0, 1.999]) == pytest.approx(math.hypot(0.003, 0.005))


def test_the_rms_error_over_the_window():
    op = _operator([0.0, 0.0], [[0.003, 0.0], [0.0, 0.004], [0.0, 0.0]], t0_s=100.0)
    assert op.tool_error_rms_m(100.0, 101.0) == pytest.approx(math.sqrt((9e-6 + 16e-6) / 3))
    assert op.tool_error_rms_m(200.0, 201.0) is None


def test_no_target_or_no_samples_is_none():
    op = _operator(None, [[1.0, 2.0]], t0_s=100.0)
    assert op.tool_error_m(100.0, 101.0) is None
    op = _operator([1.0, 2.0], [[1.0, 2.0]], t0_s=100.0)
    assert op.tool_error_m(200.0, 201.0) is None
    assert op.tool_error_m(50.0, 51.0) is None          # no state before the window either


def test_settled_when_the_error_holds_within_the_bound():
    now = time.time()
    op = _operator([0.0, 0.0], [[0.0002, 0.0]] * 1000, t0_s=now - 0.05)   # 0.2 mm for the next 10 s
    e = op.wait_settled(max_m=0.5e-3, window_s=0.05, hold_s=0.1, timeout_s=5.0)
    assert e == pytest.approx(0.0002)


def test_not_settled_within_the_timeout_is_none():
    now = time.time()
    op = _operator([0.0, 0.0], [[0.002, 0.0]] * 1000, t0_s=now - 0.05)    # 2 mm throughout
    assert op.wait_settled(max_m=0.5e-3, window_s=0.05, hold_s=0.1, timeout_s=0.3) is None
