"""Stewart-platform motion from the wave series (section 3.1), as an MRU reports it.

    h(t)   = w(t) s_h zeta(t)            heave, down-scaled elevation (m)
    phi(t) = w(t) s_phi zeta_dot(t)      pitch from the scaled time derivative,
                                         "emulating the tangent of the wave" (rad)
w(t) is a raised-cosine ramp-in over ramp_s (the platform starts at rest). All
time derivatives follow analytically, so the rig feels exactly the motion the
MRU reports. Joint 1 (point A) sits at x_A = [-e cos phi, h - e sin phi] (32).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.core.params import SeaState
from simulated_bus.waves import WaveSeries, spectrum_for

__all__ = ["PlatformMotion", "PlatformSamples", "base_acceleration"]


def base_acceleration(pitch_rad, pitch_rate_rad_s, pitch_acc_rad_s2, heave_acc_m_s2, base_offset_m: float):
    """(a_Ax, a_Ay) m/s^2: the earth-frame acceleration of joint 1 at x_A = [-e cos phi, h - e sin phi]
    (32), the second time derivative of x_A; floats or numpy arrays."""
    e = base_offset_m
    c, s = np.cos(pitch_rad), np.sin(pitch_rad)
    w2 = pitch_rate_rad_s * pitch_rate_rad_s
    ax = e * (c * w2 + s * pitch_acc_rad_s2)
    ay = heave_acc_m_s2 + e * (s * w2 - c * pitch_acc_rad_s2)
    return ax, ay


@dataclass(frozen=True)
class PlatformSamples:
    """Platform motion at a set of times (arrays, SI)."""

    t_s: np.ndarray
    heave_m: np.ndarray
    heave_rate_m_s: np.ndarray
    heave_acc_m_s2: np.ndarray
    pitch_rad: np.ndarray
    pitch_rate_rad_s: np.ndarray
    pitch_acc_rad_s2: np.ndarray
    base_acc_x_m_s2: np.ndarray   # earth-frame acceleration of joint 1
    base_acc_y_m_s2: np.ndarray


class PlatformMotion:
    """Heave and pitch of the platform for a sea state and seed."""

    def __init__(self, sea: SeaState, base_offset_m: float, seed: int) -> None:
        self.sea = sea
        self.base_offset_m = base_offset_m
        spec = spectrum_for(sea.spectrum, sea.significant_height_m, sea.mean_period_s, sea.jonswap_gamma)
        self.series = WaveSeries.from_spectrum(spec, sea.omega_min_rad_s, sea.omega_max_rad_s,
                                               sea.components, seed)

    def _ramp(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T = self.sea.ramp_s
        if T <= 0.0:
            one = np.ones_like(t)
            zero = np.zeros_like(t)
            return one, zero, zero
        a = np.pi / T
        inside = t < T
        x = np.clip(t, 0.0, T) * a
        w = np.where(inside, 0.5 * (1.0 - np.cos(x)), 1.0)
        w1 = np.where(inside, 0.5 * a * np.sin(x), 0.0)
        w2 = np.where(inside, 0.5 * a * a * np.cos(x), 0.0)
        return w, w1, w2

    def sample(self, t_s: np.ndarray) -> PlatformSamples:
        """Motion at times t (s), vectorised."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        z0, z1, z2, z3 = self.series.derivatives(t, 3)
        w, w1, w2 = self._ramp(t)
        sh, sp = self.sea.heave_scale, self.sea.pitch_scale_rad_s_m
        h = sh * w * z0
        hd = sh * (w1 * z0 + w * z1)
        hdd = sh * (w2 * z0 + 2 * w1 * z1 + w * z2)
        phi = sp * w * z1
        phid = sp * (w1 * z1 + w * z2)
        phidd = sp * (w2 * z1 + 2 * w1 * z2 + w * z3)
        ax, ay = base_acceleration(phi, phid, phidd, hdd, self.base_offset_m)
        return PlatformSamples(t, h, hd, hdd, phi, phid, phidd, ax, ay)
