"""Actuator maps of section 2.2: valve feed-forward
D(p) (19)-(23) in its two-chamber form, and the per-joint PI of Fig. 5.

Pure functions of SI floats. Spool positions are fractions of full stroke in
[-1, 1]; positive extends the cylinder (supply -> A, B -> tank).
"""

from __future__ import annotations

from math import isfinite, sqrt

__all__ = [
    "clip_spool",
    "pi_step",
    "valve_feedforward",
]



def valve_feedforward(v_m_s: float, pa_pa: float, pb_pa: float, ps_pa: float, pt_pa: float,
                      area_a_m2: float, area_b_m2: float, k_valve: float, dp_min_pa: float) -> float:
    """Spool fraction u that gives cylinder velocity v at the measured pressures, D(p) of (23).

    Two-chamber form of (19)-(22) (docs/paper.md, departure 5). For v >= 0 the valve meters
    supply -> A and B -> tank, so in steady flow
        A_A v = K u sqrt(p_s - p_A),   A_B v = K u sqrt(p_B - p_T),
    and eliminating the load:
        u = (v / K) sqrt((A_A^3 + A_B^3) / (A_A (p_s - p_A) + A_B (p_B - p_T))).
    For v < 0 the edges swap: A -> tank and supply -> B,
        u = (v / K) sqrt((A_A^3 + A_B^3) / (A_A (p_A - p_T) + A_B (p_s - p_B))).
    With A_B -> 0 this is the paper's (22). K = Q_N / sqrt(dp_N) (m^3/s/sqrt(Pa)).

    Guards (docs/paper.md, departure 4): the denominator is floored at dp_min (A_A + A_B), so
    (22)'s division by sqrt(|dp|) cannot explode; a non-finite pressure falls back
    to the null-load drop (p_s - p_T) / 2; the result is clipped to [-1, 1] and is
    never NaN or inf (a non-finite v gives 0, the neutral spool).
    """
    if v_m_s >= 0.0:
        den = area_a_m2 * (ps_pa - pa_pa) + area_b_m2 * (pb_pa - pt_pa)
    elif v_m_s < 0.0:
        den = area_a_m2 * (pa_pa - pt_pa) + area_b_m2 * (ps_pa - pb_pa)
    else:  # NaN velocity
        return 0.0
    floor = dp_min_pa * (area_a_m2 + area_b_m2)
    if not isfinite(den):
        den = 0.5 * (ps_pa - pt_pa) * (area_a_m2 + area_b_m2)
    if not den >= floor:
        den = floor
    u = v_m_s / k_valve * sqrt((area_a_m2 * area_a_m2 * area_a_m2 + area_b_m2 * area_b_m2 * area_b_m2) / den)
    if u > 1.0:
        return 1.0
    if u < -1.0:
        return -1.0
    return u if u == u else 0.0


def clip_spool(u: float) -> float:
    """Clip to [-1, 1]; NaN becomes 0 (neutral spool)."""
    if u > 1.0:
        return 1.0
    if u < -1.0:
        return -1.0
    return u if u == u else 0.0


def pi_step(integral_m: float, err_m_s: float, dt_s: float, kp: float, ki: float, u_ff: float
            ) -> tuple[float, float]:
    """One step of Fig. 5's PI on the cylinder velocity error, with clamping anti-windup.

    u = u_ff + kp e + ki I, I += e dt. The integral I (m) is frozen while u is
    saturated and e would drive it further into saturation (conditional
    integration), so it never winds up while the valve is at full stroke.
    A non-finite error (a bad input upstream) is not integrated: I is held and the
    output is u_ff + ki I (neutral if u_ff is not finite either), so one bad cycle
    cannot leave the integrator NaN or infinite.
    Returns (u clipped to [-1, 1], new I).
    """
    if err_m_s - err_m_s != 0.0:           # NaN or +-inf: I held
        return clip_spool(u_ff + ki * integral_m), integral_m
    u = u_ff + kp * err_m_s + ki * integral_m
    if (u >= 1.0 and err_m_s > 0.0) or (u <= -1.0 and err_m_s < 0.0):
        return clip_spool(u), integral_m
    integral_m += err_m_s * dt_s
    return clip_spool(u_ff + kp * err_m_s + ki * integral_m), integral_m
