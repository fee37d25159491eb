"""The MRU's vessel motion at its monitoring point turned into the paper's base motion (h_b,
phi_b and their rates at the platform's base frame origin, eq. 29-33), and back (what an MRU at
that point would report, for the simulated platform's output).

Axes: the vessel's forward, starboard, down; roll r positive port side up (about forward),
pitch p positive bow up (about starboard), Z-Y-X Euler angles, heading left out (it moves
nothing vertically). A point at lever arm d = (d_f, d_s, d_d) from the monitoring point (the
``[mru_bridge]`` lever, from the monitoring point to the base frame origin) sits, after the
rotation, at the depth offset

    z(r, p) = -sin p d_f + sin r cos p d_s + cos r cos p d_d      (the third row of R d)

so its heave (up) is the monitoring point's heave minus how much deeper it went than at rest:

    h_base = h_mru - (z(r, p) - d_d)
    h_base_dot = h_mru_dot - (dz/dp p_dot + dz/dr r_dot)

The paper's pitch phi_b raises the +x1 side of the crane (x_A = [-e cos phi, h - e sin phi],
eq. 32, joint 1 at -x1): with x1 toward the bow phi_b is the pitch; toward the stern minus the
pitch; toward port the roll (port up); toward starboard minus the roll. Angles are turned into
radians; the rates go along. The other angle only moves the lever arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.core.mru_bridge_config import MruBridgeSettings
from hil.link.mru_formats.motion import VesselMotion

__all__ = ["BaseMotion", "at_monitoring_point", "lever_depth_m", "to_base"]


@dataclass(frozen=True, slots=True)
class BaseMotion:
    """h_b (m, up), phi_b (rad, eq. 29-33) and their rates (None where the stream has none)."""

    heave_m: float
    pitch_rad: float
    heave_rate_m_s: float | None = None
    pitch_rate_rad_s: float | None = None


def lever_depth_m(roll_rad: float, pitch_rad: float, lever_m: tuple[float, float, float]) -> tuple[float, float, float]:
    """(z, dz/droll, dz/dpitch): how deep (m, down) the lever arm's end sits below the
    monitoring point at this attitude, and its derivatives (m/rad)."""
    f, s, d = lever_m
    cr, sr, cp, sp = math.cos(roll_rad), math.sin(roll_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    z = -sp * f + sr * cp * s + cr * cp * d
    dz_dr = cr * cp * s - sr * cp * d
    dz_dp = -cp * f - sr * sp * s - cr * sp * d
    return z, dz_dr, dz_dp


def _phi_of(roll_rad: float, pitch_rad: float, x1_toward: str) -> float:
    return {"bow": pitch_rad, "stern": -pitch_rad, "port": roll_rad, "starboard": -roll_rad}[x1_toward]


def to_base(m: VesselMotion, s: MruBridgeSettings) -> BaseMotion:
    """The paper's base motion of one MRU epoch (module docstring); rates only if ``m`` has them."""
    r, p = math.radians(m.roll_deg), math.radians(m.pitch_deg)
    z, dz_dr, dz_dp = lever_depth_m(r, p, s.lever_m)
    heave = m.heave_m - (z - s.lever_down_m)
    phi = _phi_of(r, p, s.x1_toward)
    if not m.has_rates:
        return BaseMotion(heave, phi)
    r_dot, p_dot = math.radians(m.roll_rate_deg_s), math.radians(m.pitch_rate_deg_s)
    heave_rate = m.heave_rate_m_s - (dz_dp * p_dot + dz_dr * r_dot)
    return BaseMotion(heave, phi, heave_rate, _phi_of(r_dot, p_dot, s.x1_toward))


def at_monitoring_point(b: BaseMotion, s: MruBridgeSettings, sender_time_s: float | None = None) -> VesselMotion:
    """What an MRU at the monitoring point reports when the base moves as ``b`` (the inverse of
    :func:`to_base`; the angle that is not phi_b is 0, heading 0); rates 0 where ``b`` has none."""
    phi = b.pitch_rad
    phi_dot = b.pitch_rate_rad_s if b.pitch_rate_rad_s is not None else 0.0
    h_dot = b.heave_rate_m_s if b.heave_rate_m_s is not None else 0.0
    sign = -1.0 if s.x1_toward in ("stern", "starboard") else 1.0
    if s.x1_toward in ("bow", "stern"):
        r, p, r_dot, p_dot = 0.0, sign * phi, 0.0, sign * phi_dot
    else:
        r, p, r_dot, p_dot = sign * phi, 0.0, sign * phi_dot, 0.0
    z, dz_dr, dz_dp = lever_depth_m(r, p, s.lever_m)
    return VesselMotion(roll_deg=math.degrees(r), pitch_deg=math.degrees(p), heave_m=b.heave_m + (z - s.lever_down_m),
                        heading_deg=0.0, roll_rate_deg_s=math.degrees(r_dot), pitch_rate_deg_s=math.degrees(p_dot),
                        heave_rate_m_s=h_dot + dz_dp * p_dot + dz_dr * r_dot, sender_time_s=sender_time_s)
