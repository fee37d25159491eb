"""Valve and chamber flow models of the simulated rig (pure functions, SI units).

The servo valve is a critically lapped 4/3 valve with two metering edges in use
at a time (docs/paper.md, departure 5): for spool u >= 0, supply -> A and B -> tank; for
u < 0, A -> tank and supply -> B. Each edge is a sharp-edged orifice
    Q = K |u| sign(dp) sqrt(|dp|),  K = Q_N / sqrt(dp_N)       (20)
turning laminar below dp_tr (Q = K |u| dp / sqrt(dp_tr)) so that dQ/dp stays
bounded at dp = 0. At null a laminar leakage G per edge flows supply -> chamber
and chamber -> tank.
"""

from __future__ import annotations

from math import sqrt

__all__ = ["orifice", "valve_flows"]


def orifice(k_open: float, dp_pa: float, dp_tr_pa: float) -> tuple[float, float]:
    """Flow (m^3/s) through an orifice of coefficient k_open = K |u| and its slope dQ/d(dp).

    Turbulent above |dp| = dp_tr, laminar below, continuous at the joint.
    """
    if dp_pa >= dp_tr_pa:
        r = sqrt(dp_pa)
        return k_open * r, 0.5 * k_open / r
    if dp_pa <= -dp_tr_pa:
        r = sqrt(-dp_pa)
        return -k_open * r, 0.5 * k_open / r
    g = k_open / sqrt(dp_tr_pa)
    return g * dp_pa, g


def valve_flows(u: float, pa_pa: float, pb_pa: float, ps_pa: float, pt_pa: float, k_valve: float,
                g_leak: float, dp_tr_pa: float) -> tuple[float, float, float, float]:
    """Flows into chambers A and B (m^3/s) for spool fraction u, and dQ_A/dp_A, dQ_B/dp_B.

    u is the spool position already limited to its stroke [-1, 1]. Slopes are
    <= 0 (a rising chamber pressure lowers the inflow); the rig's integrator
    uses them for its linearly implicit pressure update.
    """
    if u >= 0.0:
        k = k_valve * u
        qa, sa = orifice(k, ps_pa - pa_pa, dp_tr_pa)
        qb, sb = orifice(k, pb_pa - pt_pa, dp_tr_pa)
        qb = -qb
    else:
        k = -k_valve * u
        qa, sa = orifice(k, pa_pa - pt_pa, dp_tr_pa)
        qa = -qa
        qb, sb = orifice(k, ps_pa - pb_pa, dp_tr_pa)
    qa += g_leak * (ps_pa + pt_pa - 2.0 * pa_pa)
    qb += g_leak * (ps_pa + pt_pa - 2.0 * pb_pa)
    return qa, qb, -sa - 2.0 * g_leak, -sb - 2.0 * g_leak
