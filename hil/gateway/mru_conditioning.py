"""Conditioning of the MRU feed: a Kalman filter on a bank of harmonic oscillators spanning the
wave band, which filters the feed's white noise and predicts the motion across its latency.

Each channel (heave h, pitch phi) is modelled as a slow level l plus N oscillators at fixed
frequencies w_i, geometrically spaced across the wave band (``band_rad_s``):

    y = l + sum_i c_i,    y_dot = -sum_i w_i s_i
    (c_i, s_i) rotate at w_i:  c' = cos(w dt) c - sin(w dt) s,  s' = sin(w dt) c + cos(w dt) s

White noise drives each oscillator's rate (the s_i direction, so the value stays the integral
of the rate), with intensity PHASOR_WALK dw_i sigma_i^2 (dw_i the sub-band it stands for,
sigma_i^2 = std^2 / N: a flat prior over the band): enough for the oscillators to follow the
beating of the wave components inside their sub-bands (PHASOR_WALK = 0.03 was chosen on the
bench, bench/mru_presets.py: larger lets more rate noise through, far smaller no longer follows
the beats). The level random-walks by ``*_level_drift_*`` in an hour, so a slow pitch bias or a
tilted mounting passes through unchanged (the gateway cannot tell it from the motion, and does
not try). Both the value and the rate of each sample are measurements, with the feed's
noise (the settings' ``*_noise_*``, floored at 1 um / 1 urad so a perfect feed is taken as it is).

Where the MRU's real-time heave filter H(s) is known (``heave_filter_corner_rad_s`` > 0), each
heave oscillator's phasor c + j s is divided by H(j w_i) before prediction: the filter's gain and
phase error undone at the oscillator's frequency (the level, which H removes, is left alone).

Prediction: a sample stamped t_s describes the motion at t_s - latency_s; the motion at the
loop's time is the filter's state rotated forward by the age of the sample plus the latency
(the age capped at max_predict_s as the plain prediction is). Each accepted sample builds a
new immutable :class:`Snapshot`, swapped in as one object, so the loop's thread reads it
without a lock. Telemetry: :meth:`MruConditioner.state` (settings, updates, resets, each
channel's level, innovation RMS and the period of its strongest oscillator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.core.conditioning import MruConditioning

__all__ = ["RESET_GAP_S", "MruConditioner", "Snapshot", "WaveKalman", "oscillator_bank"]

PHASOR_WALK = 0.03          # the phasors' random walk, as a share of dw_i sigma_i^2 (module docstring)
RESET_GAP_S = 1.0           # a gap longer than this between samples (or time running back): start afresh
_NOISE_FLOOR = (1e-6, 1e-5)  # value, rate: the smallest noise std assumed (m or rad, per s)
_INNOV_ALPHA = 0.01          # the innovation RMS is an exponential mean over about 100 samples


def oscillator_bank(band_rad_s: tuple[float, float], n: int) -> tuple[np.ndarray, np.ndarray]:
    """(w_i, dw_i) rad/s: n frequencies geometrically spaced across the band, each the centre of
    a sub-band of relative width r (the ratio between neighbours), and those sub-bands' widths."""
    lo, hi = band_rad_s
    r = (hi / lo) ** (1.0 / n)
    edges = lo * r ** np.arange(n + 1)
    return np.sqrt(edges[:-1] * edges[1:]), np.diff(edges)


class WaveKalman:
    """One channel: the state [l, c_1, s_1, ..., c_N, s_N] and its covariance."""

    def __init__(self, omegas: np.ndarray, widths: np.ndarray, std: float, level_drift: float,
                 noise: float, rate_noise: float) -> None:
        self.w = np.asarray(omegas, dtype=float)
        n_osc = len(self.w)
        self.n = 1 + 2 * n_osc
        var_i = std * std / n_osc
        self.q = np.empty(self.n)                  # random-walk intensities (per s)
        self.q[0] = level_drift * level_drift / 3600.0
        self.q[1::2] = self.q[2::2] = PHASOR_WALK * np.asarray(widths) * var_i
        self.p0 = np.empty(self.n)
        self.p0[0] = std * std
        self.p0[1:] = var_i
        self.h = np.zeros((2, self.n))
        self.h[0, 0] = 1.0
        self.h[0, 1::2] = 1.0
        self.h[1, 2::2] = -self.w
        self.r = np.diag([max(noise, _NOISE_FLOOR[0]) ** 2, max(rate_noise, _NOISE_FLOOR[1]) ** 2])
        self._ic = np.arange(1, self.n, 2)
        self._is = self._ic + 1
        self.innovation_ms = 0.0                   # exponential mean of the value's squared innovation
        self.reset()

    def reset(self) -> None:
        self.x = np.zeros(self.n)
        self.P = np.diag(self.p0)

    def advance(self, dt_s: float) -> None:
        """The model's prediction over dt (s): phasors rotated, covariance grown (the rotation is
        block-diagonal: applied to the (c, s) rows and columns directly)."""
        if dt_s <= 0.0:
            return
        cw, sw = np.cos(self.w * dt_s), np.sin(self.w * dt_s)
        x = self.x.copy()
        c, s = self.x[1::2], self.x[2::2]
        x[1::2], x[2::2] = cw * c - sw * s, sw * c + cw * s
        self.x = x
        P = self.P.copy()
        pc, ps = self.P[1::2, :], self.P[2::2, :]
        P[1::2, :], P[2::2, :] = cw[:, None] * pc - sw[:, None] * ps, sw[:, None] * pc + cw[:, None] * ps
        pc, ps = P[:, 1::2].copy(), P[:, 2::2].copy()
        P[:, 1::2], P[:, 2::2] = pc * cw - ps * sw, pc * sw + ps * cw
        # the noise drives each oscillator's rate (s); over dt it is rotated into c as well:
        # Q = q int_0^dt (-sin w t, cos w t)^T (-sin w t, cos w t) dt  (exact)
        ic, is_ = self._ic, self._is
        w2 = 2.0 * self.w
        sin2, cos2 = np.sin(w2 * dt_s), np.cos(w2 * dt_s)
        q = self.q[1::2]
        P[0, 0] += self.q[0] * dt_s
        P[ic, ic] += q * (0.5 * dt_s - sin2 / (2.0 * w2))
        P[is_, is_] += q * (0.5 * dt_s + sin2 / (2.0 * w2))
        cross = -q * (1.0 - cos2) / (2.0 * w2)
        P[ic, is_] += cross
        P[is_, ic] += cross
        self.P = P

    def update(self, y: float, y_dot: float) -> float:
        """Take one sample (value, rate); returns the value's innovation (before the update)."""
        h, P, x = self.h, self.P, self.x
        v0 = y - (x[0] + x[1::2].sum())
        v1 = y_dot + float(self.w @ x[2::2])
        ph = P @ h.T                                 # n x 2
        s00, s01 = ph[0, 0] + ph[1::2, 0].sum() + self.r[0, 0], ph[0, 1] + ph[1::2, 1].sum()
        s11 = -float(self.w @ ph[2::2, 1]) + self.r[1, 1]
        det = s00 * s11 - s01 * s01
        if not det > 0.0:
            raise np.linalg.LinAlgError("innovation covariance not positive definite")
        k = ph @ np.array([[s11, -s01], [-s01, s00]]) / det
        self.x = x + k[:, 0] * v0 + k[:, 1] * v1
        P = P - k @ ph.T                             # P - K S K^T, K S = P H^T
        self.P = 0.5 * (P + P.T)
        self.innovation_ms += _INNOV_ALPHA * (v0 * v0 - self.innovation_ms)
        return float(v0)


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The filter's state after one sample, for prediction from any thread."""

    t_s: float                # the sample's time (sender's clock, s)
    rx_s: float               # its local receive time (s)
    latency_s: float
    w: np.ndarray             # oscillator frequencies (rad/s)
    heave: tuple[float, np.ndarray, np.ndarray]   # (level, c, s)
    pitch: tuple[float, np.ndarray, np.ndarray]

    def at(self, horizon_s: float) -> tuple[float, float, float, float]:
        """(h m, h_dot m/s, phi rad, phi_dot rad/s) ``horizon_s`` after the instant the sample
        describes (its t_s - latency_s)."""
        cw, sw = np.cos(self.w * horizon_s), np.sin(self.w * horizon_s)
        out = []
        for level, c, s in (self.heave, self.pitch):
            c2, s2 = cw * c - sw * s, sw * c + cw * s
            out += [level + float(c2.sum()), -float(self.w @ s2)]
        return out[0], out[1], out[2], out[3]


class MruConditioner:
    """Both channels' filters, fed the accepted samples (:meth:`update`, the subscriber's thread);
    the loop predicts from :attr:`snapshot` (:meth:`Snapshot.at`, the loop's thread)."""

    def __init__(self, settings: MruConditioning) -> None:
        self.settings = st = settings
        self.w, widths = oscillator_bank(st.band_rad_s, st.oscillators)
        wc, z = st.heave_filter_corner_rad_s, st.heave_filter_zeta
        jw = 1j * self.w
        # the heave the MRU sends is H(jw) times the true one, per oscillator: undone by 1 / H (exact at w_i)
        self._unfilter = None if wc <= 0.0 else (jw * jw + 2.0 * z * wc * jw + wc * wc) / (jw * jw)
        self.heave = WaveKalman(self.w, widths, st.heave_std_m, st.heave_level_drift_m, st.heave_noise_m,
                                st.heave_rate_noise_m_s)
        self.pitch = WaveKalman(self.w, widths, st.pitch_std_rad, st.pitch_level_drift_rad, st.pitch_noise_rad,
                                st.pitch_rate_noise_rad_s)
        self.snapshot: Snapshot | None = None
        self.updates = 0
        self.resets = 0
        self.errors = 0
        self._t_last = -math.inf

    def reset(self) -> None:
        """Start afresh with the next sample (a re-synchronised feed)."""
        self.heave.reset()
        self.pitch.reset()
        self._t_last = -math.inf
        self.snapshot = None
        self.resets += 1

    def update(self, t_s: float, rx_s: float, heave_m: float, heave_rate_m_s: float, pitch_rad: float,
               pitch_rate_rad_s: float) -> None:
        """Take one accepted sample; never raises (a numerical failure starts the filter afresh)."""
        try:
            dt = t_s - self._t_last
            if not 0.0 < dt <= RESET_GAP_S:
                if self._t_last != -math.inf:
                    self.resets += 1
                self.heave.reset()
                self.pitch.reset()
                dt = 0.0
            self._t_last = t_s
            for kf, y, yd in ((self.heave, heave_m, heave_rate_m_s), (self.pitch, pitch_rad, pitch_rate_rad_s)):
                kf.advance(dt)
                kf.update(y, yd)
            if not (np.all(np.isfinite(self.heave.x)) and np.all(np.isfinite(self.pitch.x))):
                raise FloatingPointError("non-finite state")
            self.updates += 1
            hx, px = self.heave.x, self.pitch.x
            hc, hs = hx[1::2].copy(), hx[2::2].copy()
            if self._unfilter is not None:
                z = self._unfilter * (hc + 1j * hs)
                hc, hs = z.real, z.imag
            self.snapshot = Snapshot(t_s, rx_s, self.settings.latency_s, self.w, (float(hx[0]), hc, hs),
                                     (float(px[0]), px[1::2].copy(), px[2::2].copy()))
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self.errors += 1
            self.reset()

    def state(self) -> dict:
        """Settings and state for telemetry (JSON-ready)."""
        st = self.settings
        out = {"enabled": True, "latency_s": st.latency_s, "oscillators": st.oscillators,
               "band_rad_s": list(st.band_rad_s), "heave_filter_corner_rad_s": st.heave_filter_corner_rad_s,
               "updates": self.updates, "resets": self.resets,
               "errors": self.errors}
        for name, kf in (("heave", self.heave), ("pitch", self.pitch)):
            x = kf.x
            energy = x[1::2] ** 2 + x[2::2] ** 2
            out[name] = {"level": float(x[0]), "innovation_rms": math.sqrt(kf.innovation_ms),
                         "peak_period_s": float(2.0 * math.pi / self.w[int(np.argmax(energy))])}
        return out
