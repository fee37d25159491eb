"""Forward kinematics (1)-(2) and Jacobian (5) against finite differences and the oracle."""

import numpy as np
import pytest

from hil.control import oracle
from hil.core.kinematics import forward_kinematics, jacobian
from hil.core.params import default_config

M = default_config().manipulator
L1, L2 = M.link1_m, M.link2_m


def random_configs(n: int = 50) -> np.ndarray:
    """n joint configurations drawn uniformly inside the joint limits (rad, rad, m)."""
    return np.random.default_rng(0).uniform(M.q_min, M.q_max, size=(n, 3))


def test_forward_kinematics_at_a_hand_computed_pose():
    # q1 = pi/2 (link 1 straight up), q2 = pi/2 (link 2 horizontal), telescope out 0.1 m
    x1, x2 = forward_kinematics(np.pi / 2, np.pi / 2, 0.1, L1, L2)
    assert x1 == pytest.approx(L2 + 0.1, abs=1e-15)
    assert x2 == pytest.approx(L1, abs=1e-15)


def test_jacobian_matches_central_differences():
    step = 1e-6
    for q in random_configs():
        j = np.reshape(jacobian(*q, L1, L2), (2, 3))
        fd = np.empty((2, 3))
        for k in range(3):
            dq = np.zeros(3)
            dq[k] = step
            fd[:, k] = (np.subtract(forward_kinematics(*(q + dq), L1, L2),
                                    forward_kinematics(*(q - dq), L1, L2))) / (2 * step)
        np.testing.assert_allclose(j, fd, rtol=0, atol=1e-8)


def test_closed_form_matches_oracle():
    for q in random_configs():
        np.testing.assert_allclose(forward_kinematics(*q, L1, L2),
                                   oracle.forward_kinematics(q, L1, L2), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(np.reshape(jacobian(*q, L1, L2), (2, 3)),
                                   oracle.jacobian(q, L1, L2), rtol=1e-12, atol=1e-15)


def test_jacobian_has_full_rank_over_the_workspace():
    for q in random_configs():
        assert np.linalg.svd(oracle.jacobian(q, L1, L2), compute_uv=False)[-1] > 0.5
