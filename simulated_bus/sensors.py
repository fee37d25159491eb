"""The rig's sensors as the real devices report them: integer raw values, then SI.

- joints 1-2: absolute single-turn encoders (CiA 406), ``counts_per_rev`` counts
  per revolution, rounded to the nearest count (quantisation only);
- joint 3: linear potentiometer on a 16-bit measuring amplifier (CiA 404), 0 ..
  ``pot_range_m`` over raw 0 .. 32767, Gaussian noise before quantisation;
- pressures A and B of each cylinder and the supply: transducers 0 .. ``pressure_range_pa``
  over raw 0 .. 32767 (INT16), Gaussian noise before quantisation, clipped to INT16.
Noise comes from a seeded numpy generator, so a run is reproducible.
"""

from __future__ import annotations

import math

import numpy as np

from hil.core.params import Manipulator

__all__ = ["INT16_FULL_SCALE", "NOISE_DRAWS_PER_READING", "SENSOR_SEED_OFFSET", "SensorModel", "sensor_steps"]

INT16_FULL_SCALE = 32767

SENSOR_SEED_OFFSET = 1_000_003
"""The sensors' noise generator is seeded with ``sim.seed + SENSOR_SEED_OFFSET``: a stream of its own,
apart from the wave's (seeded with ``sim.seed``), the same in every simulation of one seed."""

NOISE_DRAWS_PER_READING = 8
"""Standard normals one reading draws, in order: the potentiometer, then pA1 pB1 pA2 pB2 pA3 pB3 p_supply."""


def sensor_steps(manip: Manipulator) -> tuple[float, float, float]:
    """The quantisation steps: (rad per encoder count, m per potentiometer LSB, Pa per pressure LSB).
    Raw values are rounded half to even and (pot, pressures) clipped to INT16."""
    return (2.0 * math.pi / manip.encoder_counts_per_rev, manip.pot_range_m / INT16_FULL_SCALE,
            manip.pressure_range_pa / INT16_FULL_SCALE)


class SensorModel:
    """Raw readings and their SI values for the 3 positions and 7 pressures."""

    def __init__(self, manip: Manipulator, seed: int, block: int = 4096) -> None:
        self.manip = manip
        self.rad_per_count, self.m_per_lsb, self.pa_per_lsb = sensor_steps(manip)
        self._rng = np.random.default_rng(seed)
        self._block = block
        self._noise: list[float] = []
        self._k = 0

    def _normal(self) -> float:
        if self._k >= len(self._noise):
            self._noise = self._rng.standard_normal(self._block).tolist()
            self._k = 0
        v = self._noise[self._k]
        self._k += 1
        return v

    def raw(self, x: list[float]) -> tuple[int, int, int, tuple[int, ...]]:
        """(encoder1 counts, encoder2 counts, pot raw, (pA1, pB1, pA2, pB2, pA3, pB3, p_supply) raw)."""
        m = self.manip
        e1 = round(x[0] / self.rad_per_count)
        e2 = round(x[1] / self.rad_per_count)
        pot = round((x[2] + m.pot_noise_m * self._normal()) / self.m_per_lsb)
        pot = min(max(pot, -INT16_FULL_SCALE - 1), INT16_FULL_SCALE)
        pres = []
        for p in (x[6], x[7], x[8], x[9], x[10], x[11], m.supply_pa):
            r = round((p + m.pressure_noise_pa * self._normal()) / self.pa_per_lsb)
            pres.append(min(max(r, -INT16_FULL_SCALE - 1), INT16_FULL_SCALE))
        return e1, e2, pot, tuple(pres)

    def measure(self, x: list[float]) -> tuple[tuple[float, float, float], tuple[float, ...]]:
        """SI values of one reading: (q1 rad, q2 rad, q3 m), (pA1, pB1, ..., p_supply) in Pa."""
        e1, e2, pot, pres = self.raw(x)
        q = (e1 * self.rad_per_count, e2 * self.rad_per_count, pot * self.m_per_lsb)
        return q, tuple(r * self.pa_per_lsb for r in pres)
