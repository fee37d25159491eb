"""Redundancy resolution: weighted pseudo-inverse (11)-(13) and joint-limit avoidance (15)-(16).

Everything on 2x3 / 3x2 matrices is written out in closed form on Python floats
(row-major tuples); :mod:`hil.control.oracle` holds the same equations in numpy for tests.
"""

from __future__ import annotations

__all__ = [
    "joint_limit_cost",
    "joint_limit_gradient",
    "joint_limit_gradient_coefficients",
    "resolve_rates",
    "velocity_weights_inverse",
    "weighted_pinv",
    "weighted_rates",
]

Mat23 = tuple[float, float, float, float, float, float]
Mat32 = tuple[float, float, float, float, float, float]
Vec3 = tuple[float, float, float]


def velocity_weights_inverse(qd_min: Vec3, qd_max: Vec3) -> Vec3:
    """Diagonal of W^-1 from the joint velocity ranges, eq. (11): W_i = 1 / (v_i^U - v_i^L)^2."""
    return tuple((hi - lo) ** 2 for lo, hi in zip(qd_min, qd_max))  # type: ignore[return-value]


def weighted_pinv(j: Mat23, winv: Vec3) -> Mat32:
    """J_W^+ = W^-1 J^T (J W^-1 J^T)^-1, eq. (12), row-major 3x2 (P11, P12, P21, P22, P31, P32).

    ``winv`` is the diagonal of W^-1. Raises ZeroDivisionError at a singular J.
    """
    j11, j12, j13, j21, j22, j23 = j
    w1, w2, w3 = winv
    # Rows of W^-1 J^T
    a1, b1 = w1 * j11, w1 * j21
    a2, b2 = w2 * j12, w2 * j22
    a3, b3 = w3 * j13, w3 * j23
    # S = J W^-1 J^T (2x2 symmetric)
    s11 = j11 * a1 + j12 * a2 + j13 * a3
    s12 = j11 * b1 + j12 * b2 + j13 * b3
    s22 = j21 * b1 + j22 * b2 + j23 * b3
    det = s11 * s22 - s12 * s12
    i11, i12, i22 = s22 / det, -s12 / det, s11 / det
    return (a1 * i11 + b1 * i12, a1 * i12 + b1 * i22,
            a2 * i11 + b2 * i12, a2 * i12 + b2 * i22,
            a3 * i11 + b3 * i12, a3 * i12 + b3 * i22)


def resolve_rates(j: Mat23, p: Mat32, xd1: float, xd2: float, qd0: Vec3) -> Vec3:
    """qd = J_W^+ xd + (I - J_W^+ J) qd0, eq. (13), as J_W^+ (xd - J qd0) + qd0.

    The projector is the n x n (3x3) one of (13); the text under Fig. 6 writes
    (I - J J_W^+), which is 2x2 and cannot act on qd0 (docs/paper.md, departure 1).
    """
    j11, j12, j13, j21, j22, j23 = j
    o1, o2, o3 = qd0
    e1 = xd1 - (j11 * o1 + j12 * o2 + j13 * o3)
    e2 = xd2 - (j21 * o1 + j22 * o2 + j23 * o3)
    p11, p12, p21, p22, p31, p32 = p
    return (p11 * e1 + p12 * e2 + o1, p21 * e1 + p22 * e2 + o2, p31 * e1 + p32 * e2 + o3)


def weighted_rates(j: Mat23, winv: Vec3, xd1: float, xd2: float, qd0: Vec3) -> Vec3:
    """resolve_rates(j, weighted_pinv(j, winv), xd1, xd2, qd0) fused: eq. (12)-(13) in one pass.

    qd = W^-1 J^T (J W^-1 J^T)^-1 (xd - J qd0) + qd0, without forming J_W^+.
    """
    j11, j12, j13, j21, j22, j23 = j
    w1, w2, w3 = winv
    o1, o2, o3 = qd0
    e1 = xd1 - (j11 * o1 + j12 * o2 + j13 * o3)
    e2 = xd2 - (j21 * o1 + j22 * o2 + j23 * o3)
    a1, b1 = w1 * j11, w1 * j21
    a2, b2 = w2 * j12, w2 * j22
    a3, b3 = w3 * j13, w3 * j23
    s11 = j11 * a1 + j12 * a2 + j13 * a3
    s12 = j11 * b1 + j12 * b2 + j13 * b3
    s22 = j21 * b1 + j22 * b2 + j23 * b3
    det = s11 * s22 - s12 * s12
    y1 = (s22 * e1 - s12 * e2) / det
    y2 = (s11 * e2 - s12 * e1) / det
    return a1 * y1 + b1 * y2 + o1, a2 * y1 + b2 * y2 + o2, a3 * y1 + b3 * y2 + o3


def joint_limit_cost(q: Vec3, q_min: Vec3, q_max: Vec3) -> float:
    """h(q) = 1/3 sum ((q_i - a_i) / (a_i - y_i^U))^2, a_i = (y^U + y^L) / 2, eqs. (15)-(16).

    Dimensionless: 0 at mid-range, 1/3 per joint at a limit.
    """
    h = 0.0
    for qi, lo, hi in zip(q, q_min, q_max):
        a = 0.5 * (hi + lo)
        h += ((qi - a) / (a - hi)) ** 2
    return h / 3.0


def joint_limit_gradient_coefficients(q_min: Vec3, q_max: Vec3) -> tuple[Vec3, Vec3]:
    """(a, c) with dh/dq_i = c_i (q_i - a_i): a_i = (y^U + y^L) / 2, c_i = 2 / (3 (a_i - y_i^U)^2)."""
    a = tuple(0.5 * (hi + lo) for lo, hi in zip(q_min, q_max))
    c = tuple(2.0 / 3.0 / (ai - hi) ** 2 for ai, hi in zip(a, q_max))
    return a, c  # type: ignore[return-value]


def joint_limit_gradient(q1: float, q2: float, q3: float, q_min: Vec3, q_max: Vec3) -> Vec3:
    """dh/dq_i = 2/3 (q_i - a_i) / (a_i - y_i^U)^2 (1/rad or 1/m).

    The null-space velocity *descends* this: qd0 = -k W^-1 dh/dq (docs/paper.md, departure 2;
    (14) as printed would ascend it and drive the joints into their limits; W^-1
    makes the projected self-motion a descent direction, see hil.control.law).
    """
    (a1, a2, a3), (c1, c2, c3) = joint_limit_gradient_coefficients(q_min, q_max)
    return c1 * (q1 - a1), c2 * (q2 - a2), c3 * (q3 - a3)
