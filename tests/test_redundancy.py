"""Weighted pseudo-inverse (11)-(13) and joint-limit avoidance (15)-(16)."""

import numpy as np
import pytest

from hil.control import oracle
from hil.control.redundancy import (
    joint_limit_cost,
    joint_limit_gradient,
    resolve_rates,
    velocity_weights_inverse,
    weighted_pinv,
)
from hil.core.kinematics import jacobian
from hil.core.params import default_config

CFG = default_config()
M, C = CFG.manipulator, CFG.controller
W = oracle.weight_matrix(C.qd_min, C.qd_max)
WINV = velocity_weights_inverse(C.qd_min, C.qd_max)


def cases(n: int = 50):
    """(q, J as a 2x3 array, J row-major tuple, J_W^+ as a 3x2 array) at random poses."""
    rng = np.random.default_rng(0)
    for q in rng.uniform(M.q_min, M.q_max, size=(n, 3)):
        jt = jacobian(*q, M.link1_m, M.link2_m)
        pt = weighted_pinv(jt, WINV)
        yield q, np.reshape(jt, (2, 3)), jt, np.reshape(pt, (3, 2))


def projector(jt, pt) -> np.ndarray:
    """(I - J_W^+ J) from the closed form: its columns are resolve_rates(0, e_k)."""
    return np.column_stack([resolve_rates(jt, pt, 0.0, 0.0, tuple(e)) for e in np.eye(3)])


def test_weights_match_eq_11():
    np.testing.assert_allclose(WINV, np.diag(np.linalg.inv(W)), rtol=1e-12)
    np.testing.assert_allclose(np.diag(W), 1.0 / (np.array(C.qd_max) - C.qd_min) ** 2, rtol=1e-12)


def test_pinv_is_a_right_inverse():
    for _, j, _, p in cases():
        np.testing.assert_allclose(j @ p, np.eye(2), atol=1e-12)


def test_projector_annihilates_task_motion_and_is_idempotent():
    for _, j, jt, p in cases():
        n = projector(jt, tuple(p.ravel()))
        np.testing.assert_allclose(j @ n, 0.0, atol=1e-12)
        np.testing.assert_allclose(n @ n, n, atol=1e-12)
        assert np.linalg.matrix_rank(n, tol=1e-9) == 1  # one redundant DOF


def test_resolve_rates_meets_the_task_velocity():
    rng = np.random.default_rng(0)
    for _, j, jt, p in cases():
        xd, qd0 = rng.normal(size=2), rng.normal(size=3)
        qd = resolve_rates(jt, tuple(p.ravel()), xd[0], xd[1], tuple(qd0))
        np.testing.assert_allclose(j @ qd, xd, atol=1e-12)


def test_weighted_pinv_is_the_weighted_minimum_norm_solution():
    rng = np.random.default_rng(0)
    for _, j, _, p in cases():
        xd = rng.normal(size=2)
        qd = p @ xd
        basis = np.linalg.svd(j)[2][2:].T  # 3x1 null-space basis
        best = qd @ W @ qd
        for z in rng.normal(scale=0.5, size=(20, 1)):
            alt = qd + basis @ z
            np.testing.assert_allclose(j @ alt, xd, atol=1e-12)
            assert alt @ W @ alt > best
        # the unweighted pseudo-inverse (7) meets the task too, but at a higher W-cost
        plain = np.linalg.pinv(j) @ xd
        assert plain @ W @ plain >= best * (1 - 1e-12)


def test_closed_form_matches_oracle():
    for q, j, jt, p in cases():
        np.testing.assert_allclose(p, oracle.weighted_pinv(j, W), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(projector(jt, tuple(p.ravel())), oracle.null_space_projector(j, W),
                                   rtol=1e-12, atol=1e-13)
        assert joint_limit_cost(tuple(q), M.q_min, M.q_max) == pytest.approx(
            oracle.joint_limit_cost(q, M.q_min, M.q_max), rel=1e-12)
        np.testing.assert_allclose(joint_limit_gradient(*q, M.q_min, M.q_max),
                                   oracle.joint_limit_gradient(q, M.q_min, M.q_max), rtol=1e-12)


def test_cost_is_zero_at_mid_range_and_one_third_per_joint_at_a_limit():
    mid = 0.5 * (np.array(M.q_min) + M.q_max)
    assert joint_limit_cost(tuple(mid), M.q_min, M.q_max) == pytest.approx(0.0, abs=1e-15)
    assert joint_limit_cost(M.q_max, M.q_min, M.q_max) == pytest.approx(1.0, rel=1e-12)
    assert joint_limit_cost(M.q_min, M.q_min, M.q_max) == pytest.approx(1.0, rel=1e-12)


def test_gradient_matches_finite_differences_of_cost():
    step = 1e-6
    for q, *_ in cases():
        g = joint_limit_gradient(*q, M.q_min, M.q_max)
        for k in range(3):
            dq = np.zeros(3)
            dq[k] = step
            fd = (joint_limit_cost(tuple(q + dq), M.q_min, M.q_max)
                  - joint_limit_cost(tuple(q - dq), M.q_min, M.q_max)) / (2 * step)
            assert g[k] == pytest.approx(fd, rel=1e-6, abs=1e-8)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_descending_the_gradient_moves_a_joint_away_from_its_upper_limit(k):
    q = 0.5 * (np.array(M.q_min) + M.q_max)
    q[k] = M.q_max[k] - 0.02 * (M.q_max[k] - M.q_min[k])
    qd0 = -C.null_space_gain * np.array(joint_limit_gradient(*q, M.q_min, M.q_max))
    assert qd0[k] < 0.0
    q_next = q + 0.01 * qd0
    assert joint_limit_cost(tuple(q_next), M.q_min, M.q_max) < joint_limit_cost(tuple(q), M.q_min, M.q_max)
    assert M.q_max[k] - q_next[k] > M.q_max[k] - q[k]


def test_projected_self_motion_never_raises_the_cost():
    """(I - J_W^+ J) W^-1 is symmetric PSD, so qd0 = -k W^-1 dh/dq projected descends h."""
    rng = np.random.default_rng(1)
    worst = -np.inf
    for q in rng.uniform(M.q_min, M.q_max, size=(2000, 3)):
        jt = jacobian(*q, M.link1_m, M.link2_m)
        pt = weighted_pinv(jt, WINV)
        g = np.array(joint_limit_gradient(*q, M.q_min, M.q_max))
        qd0 = tuple(-np.array(WINV) * g)
        qd = np.array(resolve_rates(jt, pt, 0.0, 0.0, qd0))
        worst = max(worst, float(g @ qd))
    assert worst <= 1e-12
