"""simulated_bus.batch_rig: the batched rig model, its spools and its sensors against the scalar
references (RigModel.step, SensorModel). Fixed inputs and seeds; no timing assertions."""

import dataclasses
import math

import numpy as np
import pytest

from hil.core.params import default_config
from simulated_bus.batch_rig import BatchRig, BatchSensors, spool_openings
from simulated_bus.platform import PlatformMotion, base_acceleration
from simulated_bus.rig import RigModel, spool_discretisation
from simulated_bus.sensors import NOISE_DRAWS_PER_READING, SensorModel

CFG = default_config()
M = CFG.manipulator
Q0S = [(1.45, 1.30, 0.04), (1.11, 2.19, 0.199), (2.69, 0.99, 0.001), (1.9, 1.6, 0.1)]


def _commands(t: float, s: int) -> tuple[float, float, float]:
    """Sign-changing spool commands; valve 3 overdriven past 1 (clipped) to press the telescope into a stop."""
    return (0.4 * math.sin(9 * t + s), 0.3 * math.sin(13 * t + 2 * s), -1.4 * math.sin(7 * t + s))


def _bases(n: int, dt: float, seed: int = 0) -> list[tuple[float, ...]]:
    ps = PlatformMotion(CFG.sea, M.base_offset_m, seed).sample(np.arange(n) * dt + 10.0)
    return list(zip(ps.pitch_rad.tolist(), ps.pitch_rate_rad_s.tolist(), ps.pitch_acc_rad_s2.tolist(),
                    ps.base_acc_x_m_s2.tolist(), ps.base_acc_y_m_s2.tolist()))


MANIPULATORS = {
    "shipped": (M, 5e-4),
    "slow valves, heavy payload, 0.25 ms": (dataclasses.replace(
        M, valve_bandwidth_hz=(20.0, 35.0, 50.0), valve_damping_ratio=(0.9, 0.5, 1.2), payload_kg=M.payload_kg * 3.0,
        bulk_modulus_pa=0.6 * M.bulk_modulus_pa), 2.5e-4),
}


@pytest.mark.parametrize("name", list(MANIPULATORS))
def test_batch_rig_with_its_spools_equals_rig_model_step(name):
    """Spools integrated (tune's option): four trajectories from different poses under base motion,
    one pressed into an end stop, every state of all 18 equal to RigModel.step's."""
    manip, dt = MANIPULATORS[name]
    n_steps, S = 600, len(Q0S)
    rig = RigModel(manip, dt)
    xs = [rig.equilibrium_state(q0) for q0 in Q0S]
    br = BatchRig(manip, dt)
    X = np.array(xs).T.copy()
    q, w, pa, pb, sp, sv = (X[0:3].copy(), X[3:6].copy(), X[6:12:2].copy(), X[7:12:2].copy(), X[12:15].copy(),
                            X[15:18].copy())
    hit_stop = False
    for k, base in enumerate(_bases(n_steps, dt)):
        us = [_commands(k * dt, s) for s in range(S)]
        for s in range(S):
            rig.step(xs[s], us[s], base)
        u = np.clip(np.array(us).T, -1.0, 1.0)
        opening = br.spool_step(sp, sv, u)
        br.step(q, w, pa, pb, opening, [np.full(S, v) for v in base])
        hit_stop |= any(x[2] > manip.q_max[2] or x[2] < manip.q_min[2] for x in xs)
    ref = np.array(xs).T
    assert hit_stop
    np.testing.assert_allclose(sp, ref[12:15], rtol=0, atol=1e-13)
    np.testing.assert_allclose(sv, ref[15:18], rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(q, ref[0:3], rtol=0, atol=1e-10)
    np.testing.assert_allclose(w, ref[3:6], rtol=0, atol=1e-8)
    np.testing.assert_allclose(pa, ref[6:12:2], rtol=1e-10, atol=1e-3)
    np.testing.assert_allclose(pb, ref[7:12:2], rtol=1e-10, atol=1e-3)


def test_a_held_base_field_is_the_same_step():
    """step(field=acceleration_field(base)) is step(base): the closed loop computes the field once per cycle."""
    br = BatchRig(M, 5e-4)
    x = np.array([RigModel(M).equilibrium_state(q0) for q0 in Q0S]).T
    base = [np.full(4, v) for v in _bases(1, 5e-4)[0]]
    opening = np.array([[0.3, -0.2, 0.1, 0.0]] * 3)
    a = [x[0:3].copy(), x[3:6].copy(), x[6:12:2].copy(), x[7:12:2].copy()]
    b = [v.copy() for v in a]
    br.step(*a, opening, base)
    br.step(*b, opening, None, field=br.acceleration_field(base))
    for va, vb in zip(a, b):
        np.testing.assert_array_equal(va, vb)
    assert not np.array_equal(a[1], x[3:6])  # it moved


def test_batch_rig_with_fitted_parameters_equals_rig_model_step():
    """Openings given (calibrate's option), the fitted parameters different per trajectory."""
    rng = np.random.default_rng(5)
    S, dt, n = 4, 5e-4, 800
    scale = 1.0 + 0.3 * rng.standard_normal((5, S))
    mans = [dataclasses.replace(
        M, valve_nominal_flow_m3_s=tuple(np.array(M.valve_nominal_flow_m3_s) * scale[0, s]),
        bulk_modulus_pa=M.bulk_modulus_pa * scale[1, s],
        viscous_n_s_m=tuple(np.array(M.viscous_n_s_m) * scale[2, s]),
        coulomb_n=tuple(np.array(M.coulomb_n) * scale[3, s]), payload_kg=M.payload_kg * scale[4, s])
        for s in range(S)]
    rigs = [RigModel(m, dt) for m in mans]
    xs = [r.equilibrium_state(q0) for r, q0 in zip(rigs, Q0S)]
    br = BatchRig(M, dt, batch_ndim=1)
    X = np.array(xs).T.copy()
    q, w, pa, pb = X[0:3].copy(), X[3:6].copy(), X[6:12:2].copy(), X[7:12:2].copy()
    kv = np.array([[m.valve_gain(i) for m in mans] for i in range(3)])
    beta = np.array([m.bulk_modulus_pa for m in mans])
    visc = np.array([m.viscous_n_s_m for m in mans]).T
    coul = np.array([m.coulomb_n for m in mans]).T
    pay = np.array([m.payload_kg for m in mans])
    for k, base in enumerate(_bases(n, dt)):
        for s in range(S):
            rigs[s].step(xs[s], _commands(k * dt, s), base)
        opening = np.clip(np.array([[xs[s][12 + i] for s in range(S)] for i in range(3)]), -1.0, 1.0)
        br.step(q, w, pa, pb, opening, [np.full(S, v) for v in base], kv, beta, visc, coul, pay)
    ref = np.array(xs).T
    np.testing.assert_allclose(q, ref[0:3], rtol=0, atol=1e-10)
    np.testing.assert_allclose(w, ref[3:6], rtol=0, atol=1e-8)
    np.testing.assert_allclose(pa, ref[6:12:2], rtol=1e-10, atol=1e-3)
    np.testing.assert_allclose(pb, ref[7:12:2], rtol=1e-10, atol=1e-3)


def test_spool_openings_follow_the_rig_spools():
    rig = RigModel(M, 5e-4)
    x = rig.equilibrium_state(CFG.sim.q0)
    u = np.array([(1.5 * math.sin(0.05 * k), 0.2 * math.cos(0.11 * k), -0.01 * k) for k in range(60)])
    op = spool_openings(u, M, 5e-4, 4)
    ref = []
    for row in u:
        for _ in range(4):
            rig.step(x, tuple(row), (0.0,) * 5)
            ref.append([min(1.0, max(-1.0, v)) for v in x[12:15]])
    np.testing.assert_allclose(op, np.array(ref), rtol=0, atol=1e-13)


def test_one_spool_discretisation():
    """Both models step the spool with spool_discretisation; it is the exact response of the 2nd-order spool."""
    dt = 5e-4
    assert RigModel(M, dt).spool_coefficients == spool_discretisation(M, dt) == BatchRig(M, dt).spool_coefficients
    w = 2.0 * math.pi * M.valve_bandwidth_hz[0]
    z = M.valve_damping_ratio[0]
    e00, _, e02, _, _, _ = spool_discretisation(M, dt)[0]
    # step response from rest, under-damped 2nd order: x(dt) = 1 - e^(-z w dt) (cos wd dt + z/sqrt(1-z^2) sin wd dt)
    assert z < 1.0
    wd = w * math.sqrt(1.0 - z * z)
    x1 = 1.0 - math.exp(-z * w * dt) * (math.cos(wd * dt) + z / math.sqrt(1.0 - z * z) * math.sin(wd * dt))
    assert e02 == pytest.approx(x1, rel=1e-9)
    assert e00 + e02 == pytest.approx(1.0, rel=1e-12)  # a spool at the command stays there


def test_batch_sensors_read_as_the_sensor_model():
    """Same true state and the same noise draws: the same quantised readings, bit for bit."""
    seed = 7
    rig = RigModel(M)
    xs = [rig.equilibrium_state(q0) for q0 in Q0S]
    xs[1][6] = 1e9  # a pressure beyond the transducer's range: clipped to INT16
    sens = BatchSensors(M)
    for x in xs:
        ref = SensorModel(M, seed)
        q_ref, p_ref = ref.measure(list(x))
        noise = np.random.default_rng(seed).standard_normal(NOISE_DRAWS_PER_READING).reshape(-1, 1)
        X = np.array(x).reshape(-1, 1)
        qm, pam, pbm = sens.measure(X[0:3], X[6:12:2], X[7:12:2], noise)
        assert qm[:, 0].tolist() == list(q_ref)
        assert pam[:, 0].tolist() == list(p_ref[0:6:2])
        assert pbm[:, 0].tolist() == list(p_ref[1:6:2])
    assert pam[0, 0] != xs[3][6]  # quantised and noisy, not the true value


def test_the_platform_and_the_base_acceleration_agree():
    """PlatformMotion's base accelerations are base_acceleration of its own pitch and heave (one formula)."""
    ps = PlatformMotion(CFG.sea, M.base_offset_m, 3).sample(np.linspace(6.0, 9.0, 7))
    ax, ay = base_acceleration(ps.pitch_rad, ps.pitch_rate_rad_s, ps.pitch_acc_rad_s2, ps.heave_acc_m_s2,
                               M.base_offset_m)
    np.testing.assert_array_equal(ax, ps.base_acc_x_m_s2)
    np.testing.assert_array_equal(ay, ps.base_acc_y_m_s2)
    # a float input gives floats: x_A = [-e cos phi, h - e sin phi], phi = w t, h = 0 -> a = e w^2 [cos, sin]
    ax1, ay1 = base_acceleration(0.3, 2.0, 0.0, 0.0, 1.5)
    assert (ax1, ay1) == pytest.approx((1.5 * 4.0 * math.cos(0.3), 1.5 * 4.0 * math.sin(0.3)), rel=1e-14)
