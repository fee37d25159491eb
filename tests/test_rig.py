"""The simulated rig: valve flows (two metering edges, docs/paper.md, departure 5), the rigid-body
and hydraulic model (RigModel.rhs) and its fixed-step integrator (RigModel.step).
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil.core.geometry import lever_arm
from hil.core.params import default_config
from simulated_bus.hydraulics import orifice, valve_flows
from simulated_bus.rig import GRAVITY_M_S2, STATE_SIZE, RigModel

CFG = default_config()
M = CFG.manipulator
Q0 = CFG.sim.q0
PS, PT, DP_TR = M.supply_pa, M.tank_pa, M.laminar_dp_pa
K0 = M.valve_gain(0)
G0 = M.valve_null_leakage_m3_s_pa[0]
ZERO3 = (0.0, 0.0, 0.0)
NO_LEAK = dataclasses.replace(M, valve_null_leakage_m3_s_pa=ZERO3)
FRICTIONLESS = dataclasses.replace(NO_LEAK, viscous_n_s_m=ZERO3, coulomb_n=ZERO3)
NO_STOPS = dataclasses.replace(M, stop_stiffness_n_m=ZERO3, stop_damping_n_s_m=ZERO3)


def lever_args(i):
    lv = M.levers[i]
    return lv.radius_m, lv.pivot_distance_m, lv.psi0_rad


def lever(q, i):
    """dl_i/dq_i (m/rad; 1 for the telescope)."""
    return lever_arm(q, *lever_args(i)) if i < 2 else 1.0


def finite(x):
    return all(math.isfinite(v) for v in x)


# =========================================================================== hydraulics


@pytest.mark.parametrize("k", [K0, 0.3 * K0, 1e-3 * K0])
def test_orifice_is_continuous_at_the_laminar_boundary(k):
    for side in (1.0, -1.0):
        at = side * DP_TR
        q_turb, _ = orifice(k, side * DP_TR * (1 + 1e-9), DP_TR)
        q_lam, _ = orifice(k, side * DP_TR * (1 - 1e-9), DP_TR)
        q_at, _ = orifice(k, at, DP_TR)
        assert q_at == pytest.approx(side * k * math.sqrt(DP_TR), rel=1e-12)
        assert q_turb == pytest.approx(q_at, rel=1e-8)
        assert q_lam == pytest.approx(q_at, rel=1e-8)
    # odd in dp, zero at dp = 0, bounded slope there
    q, s = orifice(k, 0.0, DP_TR)
    assert q == 0.0 and s == pytest.approx(k / math.sqrt(DP_TR))
    for dp in (3e3, 5e4, 2e5, 7e6):
        assert orifice(k, -dp, DP_TR)[0] == pytest.approx(-orifice(k, dp, DP_TR)[0], rel=1e-15)


def test_nominal_rating_eq_20():
    """Fully open, rated drop across one edge: the rated flow Q_N."""
    for i in range(3):
        qa, qb, _, _ = valve_flows(1.0, PS - M.valve_nominal_dp_pa[i], PT + M.valve_nominal_dp_pa[i], PS, PT,
                                   M.valve_gain(i), 0.0, DP_TR)
        assert qa == pytest.approx(M.valve_nominal_flow_m3_s[i], rel=1e-12)
        assert qb == pytest.approx(-M.valve_nominal_flow_m3_s[i], rel=1e-12)


@pytest.mark.parametrize("u", [0.7, 0.05, -0.05, -0.7])
@pytest.mark.parametrize("g", [0.0, G0])
def test_valve_flows_continuous_at_each_edge_boundary(u, g):
    """Sweep each chamber pressure across the point where its metering edge turns laminar."""
    if u >= 0:
        pa_edges, pb_edges = (PS - DP_TR, PS + DP_TR), (PT + DP_TR, PT - DP_TR)
    else:
        pa_edges, pb_edges = (PT + DP_TR, PT - DP_TR), (PS - DP_TR, PS + DP_TR)
    eps = 1e-6
    for pa0 in pa_edges:
        lo = valve_flows(u, pa0 - eps, 5e6, PS, PT, K0, g, DP_TR)
        hi = valve_flows(u, pa0 + eps, 5e6, PS, PT, K0, g, DP_TR)
        assert hi[0] == pytest.approx(lo[0], rel=1e-9, abs=1e-15)
    for pb0 in pb_edges:
        lo = valve_flows(u, 5e6, pb0 - eps, PS, PT, K0, g, DP_TR)
        hi = valve_flows(u, 5e6, pb0 + eps, PS, PT, K0, g, DP_TR)
        assert hi[1] == pytest.approx(lo[1], rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("g", [0.0, G0])
def test_valve_flows_continuous_through_u_zero(g):
    rng = np.random.default_rng(3)
    for pa, pb in rng.uniform(PT, PS, (50, 2)):
        at0 = valve_flows(0.0, pa, pb, PS, PT, K0, g, DP_TR)
        for du in (1e-9, 1e-12):
            plus = valve_flows(du, pa, pb, PS, PT, K0, g, DP_TR)
            minus = valve_flows(-du, pa, pb, PS, PT, K0, g, DP_TR)
            bound = 2 * K0 * du * math.sqrt(PS) + 1e-18
            for j in (0, 1):
                assert abs(plus[j] - at0[j]) <= bound
                assert abs(minus[j] - at0[j]) <= bound


@pytest.mark.parametrize("pt", [PT, 3e5])
def test_flows_vanish_at_null_without_leakage_and_leak_with_it(pt):
    rng = np.random.default_rng(4)
    for pa, pb in rng.uniform(pt - 1e6, PS + 1e6, (50, 2)):
        qa, qb, _, _ = valve_flows(0.0, pa, pb, PS, pt, K0, 0.0, DP_TR)
        assert qa == 0.0 and qb == 0.0
        qa, qb, sa, sb = valve_flows(0.0, pa, pb, PS, pt, K0, G0, DP_TR)
        # laminar leak supply -> chamber and chamber -> tank, per edge
        assert qa == pytest.approx(G0 * (PS - pa) - G0 * (pa - pt), rel=1e-12, abs=1e-22)
        assert qb == pytest.approx(G0 * (PS - pb) - G0 * (pb - pt), rel=1e-12, abs=1e-22)
        assert sa == pytest.approx(-2 * G0) and sb == pytest.approx(-2 * G0)


@pytest.mark.parametrize("pt", [PT, 3e5])
def test_flow_directions_of_the_two_metering_edges(pt):
    """u > 0: supply -> A and B -> tank (extends); u < 0: A -> tank and supply -> B."""
    pa, pb = 5e6, 4e6
    qa, qb, _, _ = valve_flows(0.5, pa, pb, PS, pt, K0, 0.0, DP_TR)
    assert qa == pytest.approx(0.5 * K0 * math.sqrt(PS - pa))
    assert qb == pytest.approx(-0.5 * K0 * math.sqrt(pb - pt))
    qa, qb, _, _ = valve_flows(-0.5, pa, pb, PS, pt, K0, 0.0, DP_TR)
    assert qa == pytest.approx(-0.5 * K0 * math.sqrt(pa - pt))
    assert qb == pytest.approx(0.5 * K0 * math.sqrt(PS - pb))
    # a chamber above supply pushes back into the supply line through the open edge
    qa, _, _, _ = valve_flows(0.5, PS + 2e6, pb, PS, pt, K0, 0.0, DP_TR)
    assert qa == pytest.approx(-0.5 * K0 * math.sqrt(2e6))


def test_valve_flow_slopes_equal_finite_differences():
    rng = np.random.default_rng(5)
    h = 1.0  # Pa
    checked = {"laminar": 0, "turbulent": 0}
    cases = [(u, pa, pb, g) for u, pa, pb in zip(rng.uniform(-1, 1, 300), rng.uniform(PT - 1e6, PS + 1e6, 300),
                                                  rng.uniform(PT - 1e6, PS + 1e6, 300))
             for g in (0.0, G0)]
    # plus points inside the laminar band of each edge
    for u in (0.4, -0.4):
        for d in (-0.6, -0.1, 0.3, 0.8):
            cases.append((u, PS + d * DP_TR, PT + d * DP_TR, G0))
            cases.append((u, PT + d * DP_TR, PS + d * DP_TR, G0))
    for u, pa, pb, g in cases:
        dpa = (PS - pa) if u >= 0 else (pa - PT)
        dpb = (pb - PT) if u >= 0 else (PS - pb)
        if abs(abs(dpa) - DP_TR) < 10 * h or abs(abs(dpb) - DP_TR) < 10 * h:
            continue  # the slope has a kink at the laminar joint
        _, _, sa, sb = valve_flows(u, pa, pb, PS, PT, K0, g, DP_TR)
        fa = (valve_flows(u, pa + h, pb, PS, PT, K0, g, DP_TR)[0]
              - valve_flows(u, pa - h, pb, PS, PT, K0, g, DP_TR)[0]) / (2 * h)
        fb = (valve_flows(u, pa, pb + h, PS, PT, K0, g, DP_TR)[1]
              - valve_flows(u, pa, pb - h, PS, PT, K0, g, DP_TR)[1]) / (2 * h)
        assert sa <= 0.0 and sb <= 0.0
        assert sa == pytest.approx(fa, rel=1e-5, abs=1e-20)
        assert sb == pytest.approx(fb, rel=1e-5, abs=1e-20)
        # cross terms: Q_A does not depend on p_B and vice versa
        assert valve_flows(u, pa, pb + 1e5, PS, PT, K0, g, DP_TR)[0] == valve_flows(u, pa, pb, PS, PT, K0, g, DP_TR)[0]
        checked["laminar" if abs(dpa) < DP_TR else "turbulent"] += 1
    assert checked["laminar"] >= 8 and checked["turbulent"] >= 100


# =========================================================================== rig: geometry and statics


def test_cylinder_positions_span_the_stroke():
    rig = RigModel(M)
    lo = rig.cylinder_positions(M.q_min)
    hi = rig.cylinder_positions(M.q_max)
    assert lo == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)
    assert hi == pytest.approx(rig.derived.stroke, rel=1e-12)
    assert all(s > 0 for s in rig.derived.stroke)


def potential_and_kinetic_state(q, qd=ZERO3):
    """A state with zero chamber pressures (no oil energy) and spools at null."""
    return list(q) + list(qd) + [0.0] * 12


def random_configurations(n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = np.array(M.q_min), np.array(M.q_max)
    span = hi - lo
    return lo + 0.05 * span + 0.9 * span * rng.random((n, 3))


def test_generalized_gravity_is_the_gradient_of_the_potential_energy():
    """tau_g = dV/dq, V from RigModel.energy at zero velocity and zero pressure."""
    rig = RigModel(M)
    h = 1e-6
    for q in random_configurations(20, 1):
        tau = rig.generalized_gravity(tuple(q))
        for i in range(3):
            e = np.zeros(3)
            e[i] = h
            dv = (rig.energy(potential_and_kinetic_state(q + e)) - rig.energy(potential_and_kinetic_state(q - e))) / (2 * h)
            assert tau[i] == pytest.approx(dv, rel=1e-6, abs=1e-6)
    # sign: with link 2 horizontal and every body right of joint 1, joint 1 must push up
    q = (1.2, 1.2, 0.1)
    tau = rig.generalized_gravity(q)
    assert tau[0] > 0.0
    # joint 3 on a horizontal link 2 carries no gravity load; on a rising one, m g sin(q1 - q2)
    assert tau[2] == pytest.approx(0.0, abs=1e-12)
    q = (2.0, 1.2, 0.1)
    assert rig.generalized_gravity(q)[2] == pytest.approx(
        (M.telescope_kg + M.payload_kg) * GRAVITY_M_S2 * math.sin(0.8), rel=1e-12)


def bodies(q):
    """Independent forward kinematics of the four bodies: (mass, COM, absolute angle, inertia)."""
    q1, q2, q3 = q
    a = q1 - q2
    e1 = np.array([math.cos(q1), math.sin(q1)])
    u = np.array([math.cos(a), math.sin(a)])
    l1, l2 = M.link1_m, M.link2_m
    return [
        (M.link1_kg, M.link1_com_m * e1, q1, M.link1_inertia_kg_m2),
        (M.link2_kg, l1 * e1 + M.link2_com_m * u, a, M.link2_inertia_kg_m2),
        (M.telescope_kg, l1 * e1 + (l2 - M.telescope_com_from_tip_m + q3) * u, a, M.telescope_inertia_kg_m2),
        (M.payload_kg, l1 * e1 + (l2 + q3) * u, a, 0.0),
    ]


def test_kinetic_and_potential_energy_match_independent_kinematics():
    """The mass matrix in RigModel.energy against 1/2 sum m |v|^2 + 1/2 I w^2 from forward kinematics."""
    rig = RigModel(M)
    rng = np.random.default_rng(2)
    h = 1e-6
    for q in random_configurations(10, 2):
        qd = rng.normal(0.0, [0.5, 0.5, 0.1])
        plus, minus = bodies(q + h * qd), bodies(q - h * qd)
        kin = sum(0.5 * bp[0] * np.sum(((bp[1] - bm[1]) / (2 * h)) ** 2) + 0.5 * bp[3] * ((bp[2] - bm[2]) / (2 * h)) ** 2
                  for bp, bm in zip(plus, minus))
        pot = GRAVITY_M_S2 * sum(b[0] * b[1][1] for b in bodies(q))
        e_rest = rig.energy(potential_and_kinetic_state(q))
        e_move = rig.energy(potential_and_kinetic_state(q, qd))
        assert e_rest == pytest.approx(pot, rel=1e-12, abs=1e-9)
        assert e_move - e_rest == pytest.approx(kin, rel=1e-6)


def mass_matrix(rig, q):
    """M(q) by polarisation of the kinetic energy in RigModel.energy."""
    def kin(qd):
        return rig.energy(potential_and_kinetic_state(q, qd)) - rig.energy(potential_and_kinetic_state(q))
    eye = np.eye(3)
    mm = np.diag([2 * kin(eye[i]) for i in range(3)])
    for i in range(3):
        for j in range(i + 1, 3):
            mm[i, j] = mm[j, i] = kin(eye[i] + eye[j]) - kin(eye[i]) - kin(eye[j])
    return mm


def test_rhs_acceleration_is_lagranges_equation():
    """Without friction and pressure: M qdd + (Mdot qd - 1/2 d/dq (qd^T M qd)) + tau_g = 0."""
    rig = RigModel(FRICTIONLESS)
    rng = np.random.default_rng(6)
    h = 1e-6
    for q in random_configurations(6, 6):
        qd = rng.normal(0.0, [0.6, 0.6, 0.15])
        dm = [(mass_matrix(rig, q + h * e) - mass_matrix(rig, q - h * e)) / (2 * h) for e in np.eye(3)]
        mdot = sum(dm[k] * qd[k] for k in range(3))
        coriolis = mdot @ qd - 0.5 * np.array([qd @ dm[i] @ qd for i in range(3)])
        tau_g = np.array(rig.generalized_gravity(tuple(q)))
        expect = np.linalg.solve(mass_matrix(rig, q), -tau_g - coriolis)
        got = np.array(rig.rhs(0.0, potential_and_kinetic_state(q, qd), ZERO3)[3:6])
        assert np.allclose(got, expect, rtol=1e-5, atol=1e-5 * np.max(np.abs(expect)))
        assert np.max(np.abs(coriolis)) > 1e-3  # the velocity terms are exercised


def test_pitching_base_is_a_shift_of_joint_1():
    """On a base pitched by phi(t) the arm moves like one whose q1 is q1 + phi in the earth frame.

    So qdd(q, qd; phi, phid, phidd, a_A) = qdd(q + phi e1, qd + phid e1; level base, a_A) - phidd e1,
    which checks the Euler, centrifugal and Coriolis terms of the rotating base frame.
    """
    rig = RigModel(FRICTIONLESS)
    rng = np.random.default_rng(8)
    for q in random_configurations(8, 8):
        q = q.copy()
        q[0] = min(q[0], M.q_max[0] - 0.1)
        qd = rng.normal(0.0, [0.4, 0.4, 0.1])
        phi, phid, phidd = rng.normal(0.0, [0.05, 0.3, 1.5])
        ax, ay = rng.normal(0.0, 1.0, 2)
        moving = rig.rhs(0.0, potential_and_kinetic_state(q, qd), ZERO3, (phi, phid, phidd, ax, ay))[3:6]
        shifted = rig.rhs(0.0, potential_and_kinetic_state(q + [phi, 0, 0], qd + [phid, 0, 0]), ZERO3,
                          (0.0, 0.0, 0.0, ax, ay))[3:6]
        expect = np.array(shifted) - [phidd, 0.0, 0.0]
        assert np.allclose(moving, expect, rtol=1e-9, atol=1e-9)
    # a vertical base acceleration is an extra gravity
    q = tuple(random_configurations(1, 9)[0])
    g_up = rig.generalized_gravity(q, (0.0, 0.0, 0.0, 0.0, 0.5 * GRAVITY_M_S2))
    assert g_up == pytest.approx(tuple(1.5 * t for t in rig.generalized_gravity(q)), rel=1e-12)


@pytest.mark.parametrize("base", [(0.0, 0.0, 0.0, 0.0, 0.0), (0.04, 0.0, 0.0, 0.3, -0.8)])
def test_equilibrium_state_is_at_rest(base):
    rig = RigModel(NO_LEAK)
    x = rig.equilibrium_state(Q0, base=base)
    assert len(x) == STATE_SIZE
    dx = rig.rhs(0.0, x, ZERO3, base)
    assert np.max(np.abs(dx[3:6])) < 1e-9
    assert np.max(np.abs(dx[6:12])) == 0.0
    assert x[7] == pytest.approx(0.35 * PS) and PT < x[6] < PS


# =========================================================================== rig: time response


def run(rig, x, seconds, u=ZERO3, base=(0.0, 0.0, 0.0, 0.0, 0.0), every=None):
    """Step the rig; return the states every ``every`` steps (or none)."""
    n = round(seconds / rig.dt_s)
    out = []
    for k in range(n):
        rig.step(x, u(k * rig.dt_s) if callable(u) else u, base)
        if every and (k + 1) % every == 0:
            out.append(list(x))
    return out


HOLD_S = 2.0


def leak_drift(manip):
    rig = RigModel(manip)
    x = rig.equilibrium_state(Q0)
    c0 = np.array(rig.cylinder_positions(x))
    run(rig, x, HOLD_S)
    assert finite(x)
    return np.array(rig.cylinder_positions(x)) - c0, np.array(x[:3]) - Q0


def test_closed_valves_hold_with_drift_explained_by_the_null_leakage():
    drift, _ = leak_drift(M)
    for i, c in enumerate(M.cylinders):
        # a chamber's leak is G (p_s + p_T - 2 p), at most G (p_s - p_T) in or out
        q_leak_max = M.valve_null_leakage_m3_s_pa[i] * (PS - PT)
        bound = 2.0 * q_leak_max * HOLD_S / c.area_a_m2
        assert abs(drift[i]) < bound, (i, drift[i], bound)
        assert abs(drift[i]) > 1e-3 * bound  # the leak does act
    # twice the leakage, twice the drift
    double = dataclasses.replace(M, valve_null_leakage_m3_s_pa=tuple(2 * g for g in M.valve_null_leakage_m3_s_pa))
    drift2, _ = leak_drift(double)
    assert np.allclose(drift2 / drift, 2.0, rtol=0.15)


def test_closed_valves_without_leakage_hold_exactly():
    rig = RigModel(NO_LEAK)
    x = rig.equilibrium_state(Q0)
    x0 = list(x)
    run(rig, x, HOLD_S)
    assert np.max(np.abs(np.array(x[:3]) - x0[:3])) < 1e-12
    assert np.max(np.abs(x[3:6])) < 1e-12
    assert np.allclose(x[6:12], x0[6:12], rtol=1e-12, atol=0.0)


def perturbed_state(rig):
    """Off equilibrium: joint velocities and chamber pressures, valves closed."""
    x = rig.equilibrium_state(Q0)
    x[3:6] = [0.05, -0.1, 0.02]
    x[6] *= 1.1
    x[9] *= 0.9
    x[10] *= 1.05
    return x


def kinetic(rig, x):
    rest = list(x)
    rest[3:6] = ZERO3
    return rig.energy(x) - rig.energy(rest)


def energy_trace(manip, dt, seconds):
    rig = RigModel(manip, dt)
    x = perturbed_state(rig)
    k0 = kinetic(rig, x)
    e = [rig.energy(x)]
    for _ in range(round(seconds / dt)):
        rig.step(x, ZERO3)
        e.append(rig.energy(x))
    assert finite(x)
    return np.array(e), k0, x


def test_energy_decays_with_friction_and_closed_valves():
    e, k0, x = energy_trace(NO_LEAK, 5e-4, 3.0)
    assert k0 > 0.05
    assert e[-1] <= e[0] + 1e-9
    assert e[-1] < e[0] - 0.5 * k0             # friction took at least the initial kinetic energy's half
    assert np.max(np.diff(e)) < 1e-4 * k0      # and no step put energy in
    assert np.max(e) <= e[0] + 1e-9
    assert np.max(np.abs(x[3:6])) < 1e-6       # at rest again


@pytest.fixture(scope="module")
def frictionless_traces():
    return {dt: energy_trace(FRICTIONLESS, dt, 3.0) for dt in (5e-4, 2.5e-4)}


def test_energy_stays_in_a_band_without_friction(frictionless_traces):
    e, k0, x = frictionless_traces[5e-4]
    assert np.max(e) - e[0] < 0.1 * k0
    assert np.min(e) - e[0] > -0.25 * k0
    # still oscillating (nothing dissipated it)
    assert np.max(np.abs(x[3:6])) > 1e-3


def test_energy_band_shrinks_with_the_step(frictionless_traces):
    """The band is the symplectic integrator's O(dt) modified-energy wobble."""
    band = {dt: np.ptp(t[0]) for dt, t in frictionless_traces.items()}
    assert band[2.5e-4] < 0.7 * band[5e-4]
    assert band[2.5e-4] > 0.0


def oil_mass(rig, x):
    """V exp(p / beta) per chamber: constant for a closed chamber, dp = -beta dV / V."""
    xc = rig.cylinder_positions(x)
    out = []
    for i, c in enumerate(rig.params.cylinders):
        s = rig.derived.stroke[i]
        va = c.dead_volume_a_m3 + c.area_a_m2 * xc[i]
        vb = c.dead_volume_b_m3 + c.area_b_m2 * (s - xc[i])
        beta = rig.params.bulk_modulus_pa
        out += [va * math.exp(x[6 + 2 * i] / beta), vb * math.exp(x[7 + 2 * i] / beta)]
    return np.array(out)


def test_closed_chambers_conserve_oil_mass():
    rig = RigModel(FRICTIONLESS)
    x = perturbed_state(rig)
    m0 = oil_mass(rig, x)
    run(rig, x, 3.0)
    assert np.max(np.abs(oil_mass(rig, x) / m0 - 1.0)) < 1e-8


# ------------------------------------------------------------------ end stops


@pytest.mark.parametrize("joint, sign", [(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)])
def test_end_stops_hold_a_fully_open_valve(joint, sign):
    rig = RigModel(M)
    x = rig.equilibrium_state(Q0)
    u = [0.0, 0.0, 0.0]
    u[joint] = float(sign)
    limit = M.q_max[joint] if sign > 0 else M.q_min[joint]
    max_pen = 0.0
    n = round(3.0 / rig.dt_s)
    for _ in range(n):
        rig.step(x, u)
        max_pen = max(max_pen, sign * (x[joint] - limit))
    assert finite(x)
    pen = sign * (x[joint] - limit)
    assert pen > 0.0, "the valve drove the joint onto its stop"
    assert abs(x[3 + joint]) < 1e-4, "and it came to rest there"
    # static balance at the stop: c (F_p - F_stop) = tau_g with F_stop = k_stop c pen
    c = lever(x[joint], joint)
    aa, ab = M.cylinders[joint].area_a_m2, M.cylinders[joint].area_b_m2
    f_p = x[6 + 2 * joint] * aa - x[7 + 2 * joint] * ab
    # gravity alone (generalized_gravity beyond a limit includes the stop's own force)
    tau_g = RigModel(NO_STOPS).generalized_gravity(tuple(x[:3]))[joint]
    assert rig.generalized_gravity(tuple(x[:3]))[joint] == pytest.approx(c * f_p, rel=1e-3)
    expect = sign * (f_p - tau_g / c) / (M.stop_stiffness_n_m[joint] * c)
    assert pen == pytest.approx(expect, rel=0.05)
    # the valve is stalled: the open edges have equalised the chambers with supply and tank
    pa, pb = x[6 + 2 * joint], x[7 + 2 * joint]
    if sign > 0:
        assert pa == pytest.approx(PS, rel=0.01) and pb == pytest.approx(PT, abs=0.01 * PS)
    else:
        assert pa == pytest.approx(PT, abs=0.01 * PS) and pb == pytest.approx(PS, rel=0.01)
    # small: mm at the cylinder, mrad at a revolute joint, even on impact
    assert max_pen < 4.0 * expect
    assert max_pen * c < 2e-3
    assert max_pen < (0.025 if joint < 2 else 0.002)
    # the other joints stay inside their travel (plus a stop's give)
    for i in range(3):
        assert M.q_min[i] - 0.03 < x[i] < M.q_max[i] + 0.03


# ------------------------------------------------------------------ step() against rhs()


def smooth_u(t):
    return tuple(0.05 * math.sin(2 * math.pi * 2.0 * t + i) for i in range(3))


def smooth_base(t):
    w, a = 2.0, 0.02
    return (a * math.sin(w * t), a * w * math.cos(w * t), -a * w * w * math.sin(w * t),
            0.3 * math.sin(3.0 * t), 0.5 * math.cos(2.0 * t))


SCALE = np.array([1e-3] * 3 + [1e-2] * 3 + [1e5] * 6 + [1e-2] * 3 + [1.0] * 3)
T_IVP = 0.3


@pytest.fixture(scope="module")
def ivp_reference():
    rig = RigModel(M)
    x0 = rig.equilibrium_state(Q0)
    sol = solve_ivp(lambda t, x: rig.rhs(t, x, smooth_u(t), smooth_base(t)), (0.0, T_IVP), x0,
                    method="Radau", rtol=1e-9, atol=1e-9 * SCALE)
    assert sol.status == 0
    return x0, sol.y[:, -1]


def fixed_step(dt, x0):
    rig = RigModel(M, dt)
    x = list(x0)
    for k in range(round(T_IVP / dt)):
        t = k * dt
        rig.step(x, smooth_u(t), smooth_base(t))
    return np.array(x)


def test_step_agrees_with_solve_ivp_on_rhs(ivp_reference):
    x0, ref = ivp_reference
    x = fixed_step(2.5e-4, x0)
    assert np.max(np.abs(ref[:3] - np.array(x0[:3]))) > 1e-3   # the arm did move
    assert np.max(np.abs(x[:3] - ref[:3])) < 5e-5              # rad, rad, m
    assert np.max(np.abs(x[3:6] - ref[3:6])) < 2e-3            # rad/s, m/s
    assert np.max(np.abs(x[6:12] - ref[6:12])) < 1e4           # Pa (0.1 bar)
    assert np.max(np.abs(x[12:15] - ref[12:15])) < 1e-3


def test_step_converges_at_first_order(ivp_reference):
    x0, ref = ivp_reference
    err = {dt: np.max(np.abs((fixed_step(dt, x0) - ref) / SCALE)) for dt in (5e-4, 2.5e-4, 1.25e-4)}
    r1 = err[5e-4] / err[2.5e-4]
    r2 = err[2.5e-4] / err[1.25e-4]
    assert 1.6 < r1 < 2.5 and 1.6 < r2 < 2.5, err


# ------------------------------------------------------------------ violent inputs


def test_bang_bang_spools_keep_pressures_above_cavitation_and_finite():
    rig = RigModel(M)
    x = rig.equilibrium_state(Q0)
    freqs = (3.0, 4.3, 5.7)
    p_min, p_max = math.inf, -math.inf
    hit_floor = False
    for k in range(round(3.0 / rig.dt_s)):
        t = k * rig.dt_s
        u = tuple(1.0 if math.sin(2 * math.pi * f * t + i) >= 0 else -1.0 for i, f in enumerate(freqs))
        base = (0.05 * math.sin(1.3 * t), 0.065 * math.cos(1.3 * t), -0.085 * math.sin(1.3 * t),
                2.0 * math.sin(5 * t), 3.0 * math.cos(4 * t))
        rig.step(x, u, base)
        lo, hi = min(x[6:12]), max(x[6:12])
        p_min, p_max = min(p_min, lo), max(p_max, hi)
        hit_floor = hit_floor or lo == M.cavitation_pa
        assert finite(x)
    assert p_min >= M.cavitation_pa
    assert hit_floor, "the test is violent enough to reach the cavitation floor"
    assert p_max < 3.0 * PS
    for i in range(3):
        assert M.q_min[i] - 0.03 < x[i] < M.q_max[i] + 0.03


def test_step_treats_nan_as_neutral_and_clips_inf():
    rig = RigModel(M)
    ref0, ref1, a, b = (rig.equilibrium_state(Q0) for _ in range(4))
    run(rig, ref0, 0.05, (0.0, 0.0, 0.0))
    run(rig, ref1, 0.05, (1.0, -1.0, 1.0))
    run(rig, a, 0.05, (math.nan, math.nan, math.nan))
    run(rig, b, 0.05, (math.inf, -math.inf, 7.0))
    assert a == ref0
    assert b == ref1


def test_rhs_treats_nan_as_neutral_like_step():
    rig = RigModel(M)
    x = rig.equilibrium_state(Q0)
    assert rig.rhs(0.0, x, (math.nan, 0.0, 0.0)) == rig.rhs(0.0, x, ZERO3)


# ------------------------------------------------------------------ directions and spool dynamics


@pytest.mark.parametrize("joint", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_positive_spool_extends_the_cylinder_and_raises_the_joint(joint, sign):
    rig = RigModel(M)
    x = rig.equilibrium_state(Q0)
    c0 = rig.cylinder_positions(x)
    u = [0.0, 0.0, 0.0]
    u[joint] = 0.3 * sign
    run(rig, x, 0.15, tuple(u))
    dq = x[joint] - Q0[joint]
    dc = rig.cylinder_positions(x)[joint] - c0[joint]
    assert sign * dq > 1e-3 * (1.0 if joint < 2 else 0.5)
    assert sign * dc > 0.0
    assert sign * x[3 + joint] > 0.0


def test_spool_step_response_is_the_exact_second_order_solution():
    rig = RigModel(M)
    x = rig.equilibrium_state(Q0)
    w = 2 * math.pi * M.valve_bandwidth_hz[0]
    z = M.valve_damping_ratio[0]
    wd = w * math.sqrt(1 - z * z)
    u = 0.02
    for n in (1, 3, 10, 40):
        y = rig.equilibrium_state(Q0)
        run(rig, y, n * rig.dt_s, (u, u, u))
        t = n * rig.dt_s
        expect = u * (1 - math.exp(-z * w * t) * (math.cos(wd * t) + z / math.sqrt(1 - z * z) * math.sin(wd * t)))
        assert y[12] == pytest.approx(expect, rel=1e-9, abs=1e-15)
    run(rig, x, 0.2, (u, u, u))
    assert x[12:15] == pytest.approx([u, u, u], rel=1e-6)
