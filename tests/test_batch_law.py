"""hil.control.batch_law: the batched tool-point law against ToolPointLaw, cycle by cycle, with
different gains per run (null space on and off, a saturating PI, a bad measurement)."""

import dataclasses
import math

import numpy as np
import pytest

from hil.control.batch_law import BatchToolPointLaw, compensation_references, tool_points_earth
from hil.control.law import COMPENSATE, ToolPointLaw
from hil.control.reference import compensation_reference
from hil.core.kinematics import tool_point_earth
from hil.core.params import default_config

CFG = default_config()
M = CFG.manipulator
C = CFG.controller
E = M.base_offset_m

CONTROLLERS = [
    C,
    dataclasses.replace(C, kp_task_1_s=9.0, kd_task=0.3, pi_ki_1_m=(12.0, 3.0, 8.0), null_space_gain=0.1),
    dataclasses.replace(C, null_space=False, ff_weight=0.8, dp_min_frac=0.2),
    dataclasses.replace(C, kp_task_1_s=40.0, pi_kp_1_m_s=(1.0, 1.0, 1.0), pi_ki_1_m=(100.0, 100.0, 100.0)),
]
Q0 = [(1.45, 1.30, 0.04), (1.11, 2.19, 0.199), (2.2, 0.99, 0.001), (1.9, 1.6, 0.1)]


def _measurements(k: int, s: int):
    """A deterministic trajectory of measurements per run: q moving off its start, pressures moving."""
    t = 0.002 * k
    q = tuple(Q0[s][i] + 0.02 * math.sin(3.0 * t + i + s) for i in range(3))
    qd = tuple(0.06 * math.cos(3.0 * t + i + s) for i in range(3))
    pa = tuple(8e6 + 3e6 * math.sin(5.0 * t + i) for i in range(3))
    pb = tuple(4e6 + 2e6 * math.cos(4.0 * t + s) for i in range(3))
    mru = (0.4 * math.sin(0.8 * t + s), 0.32 * math.cos(0.8 * t + s), 0.03 * math.sin(0.6 * t), 0.018 * math.cos(0.6 * t))
    return q, qd, pa, pb, mru


def test_batch_law_equals_tool_point_law():
    n, cycles = len(CONTROLLERS), 300
    scalar = [ToolPointLaw(M, c) for c in CONTROLLERS]
    batch = BatchToolPointLaw(M, CONTROLLERS)
    targets = np.empty((2, n))
    for s, law in enumerate(scalar):
        q, _, _, _, mru = _measurements(0, s)
        law.capture_target(q, mru, COMPENSATE)
        targets[:, s] = tool_points_earth(*law.tool_point(q), mru[0], mru[2], E)
        assert law.target == pytest.approx(tuple(targets[:, s]), abs=1e-15)
    saturated = np.zeros(n)
    for k in range(1, cycles):
        rows = [_measurements(k, s) for s in range(n)]
        if k == 150:  # one bad pressure reading on run 0: the feed-forward falls back, the PI holds
            rows[0] = (rows[0][0], rows[0][1], (math.nan,) + rows[0][2][1:], rows[0][3], rows[0][4])
        if k == 200:  # and a bad velocity on run 2: the error is not integrated
            rows[2] = (rows[2][0], (math.inf,) + rows[2][1][1:], rows[2][2], rows[2][3], rows[2][4])
        u_ref = np.array([law.step(*r) for law, r in zip(scalar, rows)]).T
        q, qd, pa, pb, mru = (np.array([r[i] for r in rows]).T for i in range(5))
        ref = compensation_references(targets[0], targets[1], mru[0], mru[1], mru[2], mru[3], E)
        with np.errstate(invalid="ignore"):  # the bad readings
            u = batch.step(q, qd, pa, pb, *ref)
        np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(batch.integral, np.array([law.integral for law in scalar]).T, rtol=1e-9,
                                   atol=1e-15)
        assert np.isfinite(u).all()
        saturated += (np.abs(u) >= 1.0).any(axis=0)
    assert saturated[3] > 0          # the high-gain run saturates (anti-windup exercised)
    assert saturated[0] < cycles     # the shipped gains do not


def test_batched_references_equal_the_scalar_ones():
    rng = np.random.default_rng(2)
    xt, yt, h, hd, phi, phid = rng.normal(size=(6, 5))
    got = compensation_references(xt, yt, h, hd, phi, phid, E)
    for j in range(5):
        want = compensation_reference(xt[j], yt[j], h[j], hd[j], phi[j], phid[j], E)
        assert [float(g[j]) for g in got] == pytest.approx(want, rel=1e-13, abs=1e-15)
        assert [float(g[j]) for g in tool_points_earth(xt, yt, h, phi, E)] == pytest.approx(
            tool_point_earth(xt[j], yt[j], h[j], phi[j], E), rel=1e-13, abs=1e-15)


def test_batch_law_refuses_mixed_rates():
    with pytest.raises(ValueError, match="rate_hz"):
        BatchToolPointLaw(M, [C, dataclasses.replace(C, rate_hz=2 * C.rate_hz)])
