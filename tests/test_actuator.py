"""Actuator maps: cylinder geometry C(q) (17)-(18), valve feed-forward D(p) (19)-(23), PI."""

import math

import numpy as np
import pytest

from hil.control import oracle
from hil.control.actuator import clip_spool, pi_step, valve_feedforward
from hil.core.geometry import cylinder_length, lever_arm
from hil.core.params import default_config
from simulated_bus.hydraulics import valve_flows

CFG = default_config()
M = CFG.manipulator
PS, PT, DP_TR = M.supply_pa, M.tank_pa, M.laminar_dp_pa
DP_MIN = CFG.controller.dp_min_frac * PS
# (area A, area B, K) per joint
VALVES = [(c.area_a_m2, c.area_b_m2, M.valve_gain(i)) for i, c in enumerate(M.cylinders)]


def lever_args(i: int) -> tuple[float, float, float]:
    lv = M.levers[i]
    return lv.radius_m, lv.pivot_distance_m, lv.psi0_rad


# --------------------------------------------------------------------------- C(q)


@pytest.mark.parametrize("i", [0, 1])
def test_lever_arm_is_the_derivative_of_cylinder_length(i):
    step = 1e-6
    for q in np.linspace(M.q_min[i], M.q_max[i], 41):
        fd = (cylinder_length(q + step, *lever_args(i)) - cylinder_length(q - step, *lever_args(i))) / (2 * step)
        assert lever_arm(q, *lever_args(i)) == pytest.approx(fd, rel=1e-7, abs=1e-10)


@pytest.mark.parametrize("i", [0, 1])
def test_lever_radius_is_the_largest_lever_arm(i):
    """R cos(gamma) == R exactly where the lever is perpendicular to the cylinder.

    That is where cos(psi) = R/d (right angle at the rod eye), not at psi = pi/2:
    at psi = pi/2 the lever is perpendicular to the joint-pivot line and
    cos(gamma) = d / sqrt(R^2 + d^2) (0.944 for joint 1, 0.984 for joint 2).
    """
    r, d, psi0 = lever_args(i)
    assert r == (0.28, 0.10)[i]  # the paper's R1, R2
    q_perp = math.acos(r / d) - psi0
    assert M.q_min[i] < q_perp < M.q_max[i]
    assert lever_arm(q_perp, r, d, psi0) == pytest.approx(r, rel=1e-12)
    assert lever_arm(math.pi / 2 - psi0, r, d, psi0) == pytest.approx(r * d / math.hypot(r, d), rel=1e-12)
    qs = np.linspace(M.q_min[i], M.q_max[i], 401)
    assert max(lever_arm(q, r, d, psi0) for q in qs) <= r * (1 + 1e-12)


@pytest.mark.parametrize("i", [0, 1])
def test_lever_arm_positive_over_joint_range_and_matches_oracle(i):
    for q in np.linspace(M.q_min[i], M.q_max[i], 201):
        c = lever_arm(q, *lever_args(i))
        assert c > 0.0
        assert c == pytest.approx(oracle.lever_arm(q, *lever_args(i)), rel=1e-12)


# --------------------------------------------------------------------------- D(p)


def steady_pressures(v: float, u: float, aa: float, ab: float, k: float) -> tuple[float, float]:
    """Chamber pressures at which spool u passes exactly Q_A = A_A v, Q_B = -A_B v (turbulent)."""
    da, db = (aa * v / (k * u)) ** 2, (ab * v / (k * u)) ** 2
    return (PS - da, PT + db) if u >= 0 else (PT + da, PS - db)


@pytest.mark.parametrize("joint", [0, 1, 2])
@pytest.mark.parametrize("u", [-1.0, -0.6, -0.25, -0.05, 0.05, 0.3, 0.7, 1.0])
@pytest.mark.parametrize("dp_a", [2e6, 5e6, 9e6])
def test_feedforward_inverts_the_orifice_model(joint, u, dp_a):
    aa, ab, k = VALVES[joint]
    v = k * u * math.sqrt(dp_a) / aa  # metering-edge drop dp_a on the A side
    pa, pb = steady_pressures(v, u, aa, ab, k)
    assert min(abs(PS - pa), abs(pa - PT), abs(PS - pb), abs(pb - PT)) > DP_TR  # turbulent edges
    assert valve_feedforward(v, pa, pb, PS, PT, aa, ab, k, DP_MIN) == pytest.approx(u, rel=1e-12)
    qa, qb, _, _ = valve_flows(u, pa, pb, PS, PT, k, 0.0, DP_TR)
    assert qa == pytest.approx(aa * v, rel=1e-12)
    assert qb == pytest.approx(-ab * v, rel=1e-12)


@pytest.mark.parametrize("v", [-0.05, -0.01, 0.01, 0.05])
def test_feedforward_reduces_to_single_edge_eq_22(v):
    aa, _, k = VALVES[0]
    q_n, dp_n = M.valve_nominal_flow_m3_s[0], M.valve_nominal_dp_pa[0]
    pa, pb = 6e6, 3e6
    dp = PS - pa if v >= 0 else pa - PT  # (21) with p_T = 0
    u22 = aa * v / q_n * math.sqrt(dp_n / abs(dp))
    assert valve_feedforward(v, pa, pb, PS, PT, aa, 0.0, k, DP_MIN) == pytest.approx(u22, rel=1e-12)
    errs = [abs(valve_feedforward(v, pa, pb, PS, PT, aa, aa * f, k, DP_MIN) - u22) for f in (1e-1, 1e-2, 1e-3)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3 * abs(u22)


BAD = [0.0, -1e7, math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("joint", [0, 2])
@pytest.mark.parametrize("pa", BAD + [5e6])
@pytest.mark.parametrize("pb", BAD + [5e6])
@pytest.mark.parametrize("v", [-1e9, -0.02, 0.0, 0.02, 1e9, math.inf, -math.inf])
def test_feedforward_guards_keep_the_spool_finite_and_bounded(joint, pa, pb, v):
    aa, ab, k = VALVES[joint]
    u = valve_feedforward(v, pa, pb, PS, PT, aa, ab, k, DP_MIN)
    assert math.isfinite(u) and -1.0 <= u <= 1.0
    assert u == pytest.approx(oracle.valve_feedforward(v, pa, pb, PS, PT, aa, ab, k, DP_MIN), abs=1e-15)
    if abs(v) >= 1e9:
        assert u == math.copysign(1.0, v)


@pytest.mark.parametrize("pa", [5e6, math.nan, math.inf])
def test_nan_velocity_gives_neutral_spool(pa):
    aa, ab, k = VALVES[1]
    assert valve_feedforward(math.nan, pa, 5e6, PS, PT, aa, ab, k, DP_MIN) == 0.0
    assert oracle.valve_feedforward(math.nan, pa, 5e6, PS, PT, aa, ab, k, DP_MIN) == 0.0


@pytest.mark.parametrize("pa", [5e6, math.nan])
def test_nan_supply_pressure_falls_back_to_the_clamp(pa):
    aa, ab, k = VALVES[0]
    u = valve_feedforward(0.005, pa, 5e6, math.nan, PT, aa, ab, k, DP_MIN)
    assert u == pytest.approx(0.005 / k * math.sqrt((aa**3 + ab**3) / (DP_MIN * (aa + ab))), rel=1e-12)


def test_feedforward_near_zero_drop_is_bounded_by_the_clamp():
    aa, ab, k = VALVES[0]
    v = 0.005
    bound = v / k * math.sqrt((aa**3 + ab**3) / (DP_MIN * (aa + ab)))
    assert bound < 1.0  # the clamp, not the clip, is what limits u here
    for eps in (0.0, 1.0, 1e3, -1e3, 1e5):
        u_pos = valve_feedforward(v, PS - eps, PT + eps, PS, PT, aa, ab, k, DP_MIN)
        u_neg = valve_feedforward(-v, PT + eps, PS - eps, PS, PT, aa, ab, k, DP_MIN)
        assert 0.0 < u_pos <= bound * (1 + 1e-12)
        assert -bound * (1 + 1e-12) <= u_neg < 0.0
    assert valve_feedforward(v, PS, PT, PS, PT, aa, ab, k, DP_MIN) == pytest.approx(bound, rel=1e-12)


def test_feedforward_matches_oracle_at_random_operating_points():
    rng = np.random.default_rng(0)
    for _ in range(500):
        joint = int(rng.integers(3))
        aa, ab, k = VALVES[joint]
        v = rng.uniform(-0.08, 0.08)
        pa, pb = rng.uniform(-0.1 * PS, 1.1 * PS, size=2)
        got = valve_feedforward(v, pa, pb, PS, PT, aa, ab, k, DP_MIN)
        want = float(oracle.valve_feedforward(v, pa, pb, PS, PT, aa, ab, k, DP_MIN))
        assert got == pytest.approx(want, rel=1e-12, abs=1e-300)


# --------------------------------------------------------------------------- spool clip and PI


def test_clip_spool():
    assert [clip_spool(u) for u in (-2.0, -1.0, 0.3, 1.0, 7.0, math.nan, math.inf, -math.inf)] == \
        [-1.0, -1.0, 0.3, 1.0, 1.0, 0.0, 1.0, -1.0]


def test_pi_integrates_when_unsaturated_and_freezes_outward_at_saturation():
    u, i = pi_step(0.0, 0.01, 0.002, 5.0, 60.0, 0.1)
    assert i == pytest.approx(2e-5) and u == pytest.approx(0.1 + 0.05 + 60.0 * 2e-5)
    u, i = pi_step(0.01, 0.01, 0.002, 5.0, 60.0, 0.9)  # 0.9 + 0.05 + 0.6 > 1 and e > 0: freeze
    assert (u, i) == (1.0, 0.01)
    u, i = pi_step(0.01, -0.01, 0.002, 5.0, 60.0, 0.9)  # error pulls back: unwind, still saturated
    assert i == pytest.approx(0.01 - 2e-5) and u == 1.0
    u, i = pi_step(0.0, -0.05, 0.002, 5.0, 60.0, 0.9)  # 0.9 - 0.25: back inside the stroke
    assert i == pytest.approx(-1e-4) and u == pytest.approx(0.65 - 60.0 * 1e-4)
    u, i = pi_step(-0.01, -0.01, 0.002, 5.0, 60.0, -0.9)
    assert (u, i) == (-1.0, -0.01)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_pi_holds_its_integral_on_a_nonfinite_error(bad):
    u, i = pi_step(0.001, bad, 0.002, 5.0, 60.0, 0.1)      # not integrated: u = u_ff + ki I
    assert i == 0.001 and u == pytest.approx(0.1 + 60.0 * 0.001)
    u, i = pi_step(0.001, bad, 0.002, 5.0, 60.0, math.nan)  # no feed-forward either: neutral
    assert i == 0.001 and u == 0.0
    u, i = pi_step(i, 0.01, 0.002, 5.0, 60.0, 0.1)          # the next good error integrates on
    assert i == pytest.approx(0.001 + 2e-5) and math.isfinite(u)
