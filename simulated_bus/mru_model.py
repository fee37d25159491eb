"""A datasheet-true MRU: the platform's motion as a preset's unit reports it, with its heave
filter, noise, slow pitch bias, latency and dropouts (``hil platform --mru``).

The unit measures on its own grid t_j = j / rate_hz (platform time, s; j = 0, 1, ...) and
sends measurement j at t_j + latency_s: the output stamped t_s describes the motion at
t_s - latency_s (a format without a time field is stamped on receipt, so the gateway sees
the latency as an error; docs/mru.md). Measurement j is, from the true motion at t_j
(simulated_bus.platform):

    heave        H(s) h + n_h            H the real-time heave filter (simulated_bus.heave_filter)
    heave rate   H(s) h_dot + n_hd       (H commutes with d/dt), none for presets without one
    pitch        phi + b + n_phi         b a Gauss-Markov bias: b_j+1 = b_j e^(-dt/tau) + ...
    pitch rate   phi_dot + n_phid

n_* white Gaussian noise of the preset's std; each output is lost with ``dropout_prob``.
The ``stewart`` preset instead reads the platform's leg encoders through its forward
kinematics (simulated_bus.stewart_legs): heave and pitch from the quantised legs, their rates
differentiated over one platform-controller step (which lags them by half that step).

All randomness comes from one numpy Generator seeded with ``seed``; its draws are made per
block of measurements whatever the preset's figures, so a seed gives the same stream. The
bias starts from its stationary distribution. Units: SI in every name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simulated_bus.heave_filter import BUTTERWORTH_ZETA, HighPass2
from simulated_bus.mru_presets import MruPreset
from simulated_bus.platform import PlatformMotion

__all__ = ["BLOCK", "MRU_SEED_OFFSET", "MruModel", "MruOutput"]

BLOCK = 512
"""Measurements computed (true motion, random draws) per block."""
MRU_SEED_OFFSET = 3_000_017
"""Callers seed the model with ``sim.seed + MRU_SEED_OFFSET`` (hil platform --mru, hil sim --mru):
a stream independent of the sea's and the sensors'."""


@dataclass(frozen=True, slots=True)
class MruOutput:
    """One output of the unit (platform time, s; SI values in the paper's frame, heave up)."""

    t_s: float            # when it is sent: t_meas_s + latency
    t_meas_s: float       # the instant it describes
    seq: int              # measurement index + 1 (a dropped output leaves a gap)
    heave_m: float
    heave_rate_m_s: float
    pitch_rad: float
    pitch_rate_rad_s: float

    def payload(self, epoch_s: float, source: str) -> dict:
        """The gateway's MRU sample (hil.gateway.mru), stamped with its send time as Unix time."""
        return {"t_s": epoch_s + self.t_s, "seq": self.seq, "heave_m": self.heave_m,
                "heave_rate_m_s": self.heave_rate_m_s, "pitch_rad": self.pitch_rad,
                "pitch_rate_rad_s": self.pitch_rate_rad_s, "source": source}


class MruModel:
    """The outputs of ``preset`` for ``motion``, in order, as time passes (:meth:`due`).

    Counters: ``measured`` (measurements made), ``dropped`` (outputs lost).
    """

    def __init__(self, preset: MruPreset, motion: PlatformMotion, seed: int, rate_hz: float | None = None) -> None:
        self.preset = preset
        self.motion = motion
        self.rate_hz = float(rate_hz) if rate_hz is not None else preset.rate_hz
        if not self.rate_hz > 0.0:
            raise ValueError(f"rate_hz: {self.rate_hz!r} must be > 0")
        self.dt_s = 1.0 / self.rate_hz
        self.rng = np.random.default_rng(seed)
        wc = preset.heave_corner_rad_s
        self._hp = None if wc is None else (HighPass2(wc, self.dt_s, BUTTERWORTH_ZETA),
                                            HighPass2(wc, self.dt_s, BUTTERWORTH_ZETA))
        self._bias_a = math.exp(-self.dt_s / preset.pitch_bias_tau_s)
        self._bias_b = preset.pitch_bias_rad * math.sqrt(1.0 - self._bias_a ** 2)
        self.bias_rad = preset.pitch_bias_rad * float(self.rng.standard_normal())
        self._legs_guess = (0.0, 0.0)
        self._block = -1
        self._rows: list[tuple] = []
        self.measured = 0
        self.dropped = 0

    # ------------------------------------------------------------------ measurements
    def _load_block(self, block: int) -> None:
        """True motion and random draws of measurements block*BLOCK .. (block+1)*BLOCK - 1."""
        t = (block * BLOCK + np.arange(BLOCK)) * self.dt_s
        p = self.motion.sample(t)
        noise = self.rng.standard_normal((BLOCK, 5))
        drop = self.rng.random(BLOCK)
        cols = [t, p.heave_m, p.heave_rate_m_s, p.pitch_rad, p.pitch_rate_rad_s]
        if self.preset.legs is not None:
            q = self.motion.sample(t - self.preset.controller_period_s)
            cols += [q.heave_m, q.pitch_rad]
        self._rows = list(zip(*(c.tolist() for c in cols), noise.tolist(), drop.tolist()))
        self._block = block

    def _measure(self) -> MruOutput | None:
        """Measurement ``self.measured`` (then counted); None if its output is lost."""
        j = self.measured
        block, i = divmod(j, BLOCK)
        if block != self._block:
            self._load_block(block)
        row = self._rows[i]
        t, h, hd, ph, phd = row[:5]
        n, u = row[-2], row[-1]
        pr = self.preset
        if pr.legs is not None:
            h, hd, ph, phd = self._legs(h, ph, row[5], row[6])
        elif self._hp is not None:
            h = self._hp[0].step(h)
            hd = self._hp[1].step(hd)
        self.bias_rad = self._bias_a * self.bias_rad + self._bias_b * n[4]
        self.measured += 1
        if u < pr.dropout_prob:
            self.dropped += 1
            return None
        return MruOutput(t + pr.latency_s, t, j + 1,
                         h + pr.heave_noise_m * n[0], hd + pr.heave_rate_noise_m_s * n[1],
                         ph + self.bias_rad + pr.pitch_noise_rad * n[2], phd + pr.pitch_rate_noise_rad_s * n[3])

    def _legs(self, h: float, ph: float, h_prev: float, ph_prev: float) -> tuple[float, float, float, float]:
        """Heave, rate, pitch, rate from the quantised legs now and one controller step before."""
        legs, dt_c = self.preset.legs, self.preset.controller_period_s
        prev = legs.measure(h_prev, ph_prev, self._legs_guess)
        now = legs.measure(h, ph, prev)
        self._legs_guess = now
        return now[0], (now[0] - prev[0]) / dt_c, now[1], (now[1] - prev[1]) / dt_c

    # ------------------------------------------------------------------ outputs
    def next_send_s(self) -> float:
        """When the next measurement's output is due (platform time, s)."""
        return self.measured * self.dt_s + self.preset.latency_s

    def due(self, t_s: float) -> list[MruOutput]:
        """Every output sent at or before platform time ``t_s`` (s) not yet returned, in order."""
        out = []
        while self.next_send_s() <= t_s + 1e-9:
            o = self._measure()
            if o is not None:
                out.append(o)
        return out

    def series(self, duration_s: float) -> list[MruOutput]:
        """Every output sent within [0, duration_s] (for offline use)."""
        return self.due(duration_s)
