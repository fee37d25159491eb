"""Compensation reference for global fixation, eqs. (29)-(33).

Earth frame x^(0): X horizontal, Y up; the platform pitches by phi about a point
that heaves by h; the manipulator base A sits at distance e along the platform's
-x axis, so x_A = [-e cos phi, h - e sin phi] (32). The base frame is the earth
frame turned by phi: base = A(phi) earth with A of (31).
"""

from __future__ import annotations

from math import cos, sin

__all__ = ["compensation_reference", "reference_from_rotation"]


def compensation_reference(xt_m: float, yt_m: float, h_m: float, hd_m_s: float, phi_rad: float,
                           phid_rad_s: float, e_m: float) -> tuple[float, float, float, float]:
    """Base-frame reference (x_ref, x_ref_dot) that holds the tool at the earth point (xt, yt).

    x_PA = x_P - x_A                                              (32)
    x_PA_dot = -x_A_dot = [-e sin(phi) phi_dot, -(h_dot - e cos(phi) phi_dot)]
                    (33), first component with the sign corrected (docs/paper.md, departure 3)
    x_ref = A x_PA,  x_ref_dot = phi_dot B x_PA + A x_PA_dot      (29)-(31)
    Returns (x_ref1, x_ref2, x_ref1_dot, x_ref2_dot) in m and m/s.
    """
    return reference_from_rotation(cos(phi_rad), sin(phi_rad), xt_m, yt_m, h_m, hd_m_s, phid_rad_s, e_m)


def reference_from_rotation(c, s, xt_m, yt_m, h_m, hd_m_s, phid_rad_s, e_m: float):
    """:func:`compensation_reference` given ``c, s = cos(phi), sin(phi)``: the one definition of
    (29)-(33), for Python floats (:mod:`hil.control.law`) and numpy arrays alike
    (:mod:`hil.control.batch_law`, broadcast)."""
    px = xt_m + e_m * c
    py = yt_m - h_m + e_m * s
    pxd = -e_m * s * phid_rad_s
    pyd = -(hd_m_s - e_m * c * phid_rad_s)
    return (c * px + s * py,
            -s * px + c * py,
            phid_rad_s * (-s * px + c * py) + c * pxd + s * pyd,
            phid_rad_s * (-c * px - s * py) - s * pxd + c * pyd)

