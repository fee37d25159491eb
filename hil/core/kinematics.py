"""Forward kinematics (1)-(2) and Jacobian (5) of the two-revolute, one-telescopic arm.

Base frame: x1 horizontal, x2 vertical, origin at joint 1. q1 is the angle of
link 1 from x1 (rad), q2 the angle of link 2 below link 1 (rad, so link 2 points at
q1 - q2), q3 the telescope extension (m). Closed-form Python floats: these run in
the control cycle.
"""

from __future__ import annotations

from math import cos, sin

__all__ = ["forward_kinematics", "jacobian", "kinematics"]


def forward_kinematics(q1: float, q2: float, q3: float, l1_m: float, l2_m: float) -> tuple[float, float]:
    """Tool point (x1, x2) in the base frame (m), eqs. (1)-(2).

    x1 = L1 cos q1 + (L2 + q3) cos(q1 - q2)
    x2 = L1 sin q1 + (L2 + q3) sin(q1 - q2)
    """
    r = l2_m + q3
    a = q1 - q2
    return l1_m * cos(q1) + r * cos(a), l1_m * sin(q1) + r * sin(a)


def jacobian(q1: float, q2: float, q3: float, l1_m: float, l2_m: float
             ) -> tuple[float, float, float, float, float, float]:
    """J = df/dq, eq. (5), row-major (J11, J12, J13, J21, J22, J23).

    Columns 1-2 in m/rad, column 3 dimensionless.
    """
    r = l2_m + q3
    a = q1 - q2
    ca, sa = cos(a), sin(a)
    rs, rc = r * sa, r * ca
    return (-l1_m * sin(q1) - rs, rs, ca,
            l1_m * cos(q1) + rc, -rc, sa)


def kinematics(q1: float, q2: float, q3: float, l1_m: float, l2_m: float
               ) -> tuple[float, float, float, float, float, float, float, float]:
    """(x1, x2, J11, J12, J13, J21, J22, J23): (1)-(2) and (5) sharing their sines and cosines."""
    r = l2_m + q3
    a = q1 - q2
    ca, sa = cos(a), sin(a)
    c1, s1 = l1_m * cos(q1), l1_m * sin(q1)
    rs, rc = r * sa, r * ca
    return c1 + rc, s1 + rs, -s1 - rs, rs, ca, c1 + rc, -rc, sa


def tool_point_earth(x1_m: float, x2_m: float, h_m: float, phi_rad: float, e_m: float
                     ) -> tuple[float, float]:
    """Earth-frame position (m) of a base-frame point (x1_m, x2_m), the base heaved by h_m and
    pitched by phi_rad, its origin at e_m from the pitch axis: x^(0) = x_A + A(phi)^T x (29)."""
    c, s = cos(phi_rad), sin(phi_rad)
    return -e_m * c + c * x1_m - s * x2_m, h_m - e_m * s + s * x1_m + c * x2_m
