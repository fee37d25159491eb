"""Cylinder geometry of section 2.2 (Fig. 3): the length between a cylinder's pivots and the
lever arm dl/dq, the diagonal of C(q) in (17)-(18). Pure functions of SI floats, used by the
law's feed-forward (hil.control) and by the rig's physics (simulated_bus) alike.
"""

from __future__ import annotations

from math import cos, sin, sqrt

__all__ = ["cylinder_geometry", "cylinder_length", "lever_arm"]


def cylinder_length(q_rad: float, radius_m: float, pivot_m: float, psi0_rad: float) -> float:
    """Length (m) between the cylinder's pivots for joint angle q (Fig. 3).

    l = sqrt(R^2 + d^2 - 2 R d cos(psi)), psi = q + psi0: law of cosines in the
    triangle joint - rod eye (at radius R) - barrel pivot (at distance d).
    """
    psi = q_rad + psi0_rad
    return sqrt(radius_m * radius_m + pivot_m * pivot_m - 2.0 * radius_m * pivot_m * cos(psi))


def lever_arm(q_rad: float, radius_m: float, pivot_m: float, psi0_rad: float) -> float:
    """dl/dq = R cos(gamma) (m/rad): the diagonal entry of C(q), eq. (18).

    gamma is the angle between the cylinder axis and the normal to the lever
    radius; cos(gamma) = d sin(psi) / l. With R1 = 0.28 m and R2 = 0.10 m the
    paper's lever radii.
    """
    psi = q_rad + psi0_rad
    l = sqrt(radius_m * radius_m + pivot_m * pivot_m - 2.0 * radius_m * pivot_m * cos(psi))
    return radius_m * pivot_m * sin(psi) / l


def cylinder_geometry(q_rad: float, radius_m: float, pivot_m: float, psi0_rad: float
                      ) -> tuple[float, float]:
    """(cylinder_length, lever_arm) in one evaluation (m, m/rad)."""
    psi = q_rad + psi0_rad
    l = sqrt(radius_m * radius_m + pivot_m * pivot_m - 2.0 * radius_m * pivot_m * cos(psi))
    return l, radius_m * pivot_m * sin(psi) / l
