"""ToolPointLaw (closed-form floats) against OracleLaw (numpy matrices), and its modes."""

import dataclasses

import numpy as np
import pytest

from hil.control import oracle
from hil.control.law import COMPENSATE, HOLD, ToolPointLaw
from hil.core.params import default_config

CFG = default_config()
M, C = CFG.manipulator, CFG.controller
Q0 = np.array(CFG.sim.q0)
Q_MID = 0.5 * (np.array(M.q_min) + M.q_max)
MRU_MAX = np.array([0.1, 0.3, 0.05, 0.1])  # h m, h_dot m/s, phi rad, phi_dot rad/s


def measurements(rng: np.random.Generator, spread: float, centre: np.ndarray = Q_MID):
    """One cycle's (q, qd, pa, pb, mru), SI units; spread 0..1 scales the disturbances.

    q scatters about ``centre`` by spread x joint range, the MRU sample by spread x MRU_MAX / 0.05.
    """
    span = np.array(M.q_max) - M.q_min
    q = np.clip(centre + rng.normal(scale=spread, size=3) * span, M.q_min, M.q_max)
    qd = rng.normal(scale=0.05, size=3) * np.array(C.qd_max)
    pa, pb = rng.uniform(0.0, M.supply_pa, size=(2, 3))
    mru = rng.uniform(-1.0, 1.0, size=4) * MRU_MAX * min(1.0, spread / 0.05)
    return tuple(q), tuple(qd), tuple(pa), tuple(pb), tuple(mru)


@pytest.mark.parametrize("mode", [COMPENSATE, HOLD])
@pytest.mark.parametrize("null_space", [True, False])
def test_law_matches_oracle_over_a_sequence(mode, null_space):
    # stiffer gains than the defaults (and kd, which defaults to 0) so both branches
    # of the anti-windup and every term are exercised
    ctrl = dataclasses.replace(C, null_space=null_space, kd_task=0.4, kp_task_1_s=20.0,
                               null_space_gain=0.3, pi_kp_1_m_s=(5.0, 5.0, 5.0), pi_ki_1_m=(60.0, 60.0, 60.0))
    law, ref = ToolPointLaw(M, ctrl), oracle.OracleLaw(M, ctrl)
    rng = np.random.default_rng(0)
    q, _, _, _, mru = measurements(rng, 0.0)
    law.capture_target(q, mru, mode)
    ref.capture_target(q, mru, mode)
    saturated = frozen = linear = 0
    for k in range(200):
        spread = 0.05 if k % 40 < 8 else 0.0005  # bursts of large errors saturate the valves
        meas = measurements(rng, spread)
        if k == 100:  # a new target mid-sequence resets the integrators
            law.capture_target(meas[0], meas[4], mode)
            ref.capture_target(meas[0], meas[4], mode)
            assert law.integral == [0.0, 0.0, 0.0]
        before = list(law.integral)
        u = law.step(*meas)
        np.testing.assert_allclose(u, ref.step(*meas), rtol=0, atol=1e-9)
        np.testing.assert_allclose(law.integral, ref.integral, rtol=1e-9, atol=1e-15)
        for name in ("x", "xd", "x_ref", "xd_ref", "qd_ref", "v_ref", "u_ff"):
            np.testing.assert_allclose(getattr(law, name), getattr(ref, name), rtol=1e-9, atol=1e-12)
        sat = np.abs(u) == 1.0
        saturated += int(sat.sum())
        frozen += int(np.sum(sat & (np.array(before) == law.integral)))
        linear += int(np.sum(~sat))
    assert min(saturated, frozen, linear) > 20  # both branches of the anti-windup were exercised


def test_null_space_off_gives_the_pure_weighted_pseudo_inverse():
    rng = np.random.default_rng(0)
    w = oracle.weight_matrix(C.qd_min, C.qd_max)
    on = ToolPointLaw(M, dataclasses.replace(C, null_space_gain=0.3))
    off = ToolPointLaw(M, dataclasses.replace(C, null_space_gain=0.3, null_space=False))
    q, _, _, _, mru = measurements(rng, 0.0)
    on.capture_target(q, mru)
    off.capture_target(q, mru)
    for _ in range(20):
        meas = measurements(rng, 0.01)
        on.step(*meas)
        off.step(*meas)
        j = oracle.jacobian(meas[0], M.link1_m, M.link2_m)
        x_cmd = np.array(off.xd_ref) + C.kp_task_1_s * (np.array(off.x_ref) - off.x) \
            + C.kd_task * (np.array(off.xd_ref) - off.xd)
        pure = oracle.weighted_pinv(j, w) @ x_cmd
        np.testing.assert_allclose(off.qd_ref, pure, rtol=1e-12, atol=1e-15)
        # with the null space on, the extra joint motion is pure self-motion
        extra = np.array(on.qd_ref) - pure
        assert np.linalg.norm(extra) > 1e-4
        np.testing.assert_allclose(j @ extra, 0.0, atol=1e-12)


def test_hold_at_the_current_point_commands_zero_task_velocity():
    q, zero = tuple(Q0), (0.0, 0.0, 0.0)
    p = (0.5 * M.supply_pa,) * 3
    j = oracle.jacobian(q, M.link1_m, M.link2_m)
    outputs = []
    for mrus in ([(0.0, 0.0, 0.0, 0.0)] * 3, [(0.1, 0.3, 0.05, -0.1), (-0.1, -0.2, -0.04, 0.2), (0.0, 0.1, 0.0, 0.0)]):
        law = ToolPointLaw(M, C)
        law.capture_target(q, (0.0, 0.0, 0.0, 0.0), HOLD)
        seq = []
        for mru in mrus:
            seq.append(law.step(q, zero, p, p, mru))
            np.testing.assert_allclose(law.x_ref, law.x, atol=1e-15)
            assert law.xd_ref == (0.0, 0.0)
            np.testing.assert_allclose(j @ law.qd_ref, 0.0, atol=1e-12)
        outputs.append(seq)
    # the MRU sample must not matter in HOLD
    np.testing.assert_allclose(outputs[0], outputs[1], atol=1e-15)
    # only null-space self-motion is left: it drives q0 (off centre) towards mid-range
    assert np.linalg.norm(law.qd_ref) > 1e-4


def test_capture_target_rejects_an_unknown_mode():
    with pytest.raises(ValueError):
        ToolPointLaw(M, C).capture_target(tuple(Q0), (0.0, 0.0, 0.0, 0.0), "drift")


def test_the_integrators_and_the_blend_advance_by_the_time_the_cycle_stands_for():
    """step(..., dt_s): a cycle that stands for two periods (deadlines skipped) integrates the
    PI error and advances the compensate blend by two periods, not one; without dt_s, by
    the nominal period. The output of the cycle itself is the same (the integral enters
    it from the next cycle on)."""
    rng = np.random.default_rng(3)
    q, qd, pa, pb, mru = measurements(rng, 0.0005)
    t_s = 1.0 / C.rate_hz
    laws = {}
    for dt in (None, t_s, 2.0 * t_s):
        law = ToolPointLaw(M, C)
        law.capture_target(Q_MID, mru, COMPENSATE, ramp_s=1.0)
        u = law.step(q, qd, pa, pb, mru, dt)
        laws[dt] = (u, list(law.integral), law.blend)
    (u1, i1, b1), (u2, i2, b2) = laws[t_s], laws[2.0 * t_s]
    assert laws[None] == laws[t_s]                                       # None: the nominal period
    assert max(abs(x) for x in i1) > 0.0 and u2 != u1
    assert i2 == pytest.approx([2.0 * x for x in i1], rel=1e-12)           # I += e dt, from I = 0
    assert b1 == pytest.approx(t_s / 1.0) and b2 == pytest.approx(2.0 * t_s / 1.0)
