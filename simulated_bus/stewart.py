"""The Stewart platform simulator: MRU samples on Zenoh, in real time, from the wave
generator (``hil platform``).

The platform's motion is a pure function of time since an epoch (UNIX time, s)
and the sea state's seed (simulated_bus.platform). The rig process (``hil rig
--platform --epoch E``) drives its base with the same function of the same clock,
so the gateway sees the platform exactly as the rig feels it. Each sample is the
motion at its own time ``t_s`` (UNIX time), published ``latency_s`` later, with
optional Gaussian noise (seeded) on each field.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hil import zenoh_link as zl
from hil.params import SeaState
from simulated_bus.platform import PlatformMotion

__all__ = ["StewartSimulator", "mru_sample"]


def mru_sample(motion: PlatformMotion, t_motion_s: float, epoch_s: float, seq: int,
               noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
               rng: np.random.Generator | None = None) -> dict:
    """The MRU payload for the platform motion at ``t_motion_s`` after the epoch."""
    p = motion.sample(np.array([t_motion_s]))
    vals = [float(p.heave_m[0]), float(p.heave_rate_m_s[0]), float(p.pitch_rad[0]), float(p.pitch_rate_rad_s[0])]
    if rng is not None:
        vals = [v + s * float(rng.standard_normal()) if s > 0 else v for v, s in zip(vals, noise)]
    return {"t_s": epoch_s + t_motion_s, "seq": seq, "heave_m": vals[0], "heave_rate_m_s": vals[1],
            "pitch_rad": vals[2], "pitch_rate_rad_s": vals[3]}


class StewartSimulator:
    """Publishes ``hil/<rig>/mru`` at ``rate_hz`` until stopped."""

    def __init__(self, session, keys: zl.Keys, sea: SeaState, base_offset_m: float, seed: int, epoch_s: float,
                 rate_hz: float = 100.0, latency_s: float = 0.0,
                 noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> None:
        self.motion = PlatformMotion(sea, base_offset_m, seed)
        self.epoch_s = epoch_s
        self.period_s = 1.0 / rate_hz
        self.latency_s = latency_s
        self.noise = noise
        self.rng = np.random.default_rng(seed + 7) if any(n > 0 for n in noise) else None
        self.pub = zl.Publisher(session, keys.mru, express=True)
        self.seq = 0
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()

    def run(self, duration_s: float | None = None) -> int:
        """Publish until stop() or ``duration_s``; returns the number of samples sent."""
        start = time.time()
        next_t = start
        while not self._stop.is_set():
            now = time.time()
            if duration_s is not None and now - start >= duration_s:
                break
            t_motion = now - self.latency_s - self.epoch_s
            self.seq += 1
            self.pub.put(mru_sample(self.motion, t_motion, self.epoch_s, self.seq, self.noise, self.rng))
            next_t += self.period_s
            delay = next_t - time.time()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.time()
        self.pub.close()
        return self.seq
