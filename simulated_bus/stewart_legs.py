"""The Stewart platform's own motion sensors: leg-length encoders in the pitch plane, read back
through the platform's forward kinematics (the ``stewart`` MRU preset, the paper's source).

The paper's platform has six legs; it is driven here in heave and pitch only, so its pitch
plane is modelled as a planar section: two legs, base joints at x = +-b on the floor, top
joints at +-a along the top plate, whose centre sits at height z0 + h and which is pitched by
phi (the paper's frame: x horizontal, y up, pitch positive raising the +x end):

    top+ = ( a cos phi, z0 + h + a sin phi),   base+ = ( b, 0)
    top- = (-a cos phi, z0 + h - a sin phi),   base- = (-b, 0)
    L+- = |top+- - base+-|

Surge is held by the other legs (the platform is not driven in surge). The legs' encoders are
quantised to ``resolution_m``; the forward kinematics (two equations, two unknowns h and
phi) is solved by Newton's method from the last solution. The geometry is ours (a lab-sized
platform: the paper does not give its platform's dimensions or sensors), and so is the
encoder resolution (1 um: an absolute linear encoder or a magnetostrictive transducer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["PlanarStewart"]


@dataclass(frozen=True, slots=True)
class PlanarStewart:
    """Two legs in the pitch plane (SI): base half-width b, top half-width a, neutral height z0,
    encoder resolution (m per count)."""

    base_half_width_m: float = 0.6
    top_half_width_m: float = 0.4
    neutral_height_m: float = 0.8
    resolution_m: float = 1e-6

    def leg_lengths(self, heave_m: float, pitch_rad: float) -> tuple[float, float]:
        """Inverse kinematics: (L+, L-) in m for the top plate at heave h (m) and pitch phi (rad)."""
        a, b, z = self.top_half_width_m, self.base_half_width_m, self.neutral_height_m + heave_m
        c, s = math.cos(pitch_rad), math.sin(pitch_rad)
        return math.hypot(a * c - b, z + a * s), math.hypot(b - a * c, z - a * s)

    def jacobian(self, heave_m: float, pitch_rad: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """d(L+, L-)/d(h, phi): ((dL+/dh, dL+/dphi), (dL-/dh, dL-/dphi))."""
        a, b, z = self.top_half_width_m, self.base_half_width_m, self.neutral_height_m + heave_m
        c, s = math.cos(pitch_rad), math.sin(pitch_rad)
        lp, lm = self.leg_lengths(heave_m, pitch_rad)
        return (((z + a * s) / lp, (-(a * c - b) * a * s + (z + a * s) * a * c) / lp),
                ((z - a * s) / lm, ((b - a * c) * a * s - (z - a * s) * a * c) / lm))

    def quantise(self, length_m: float) -> float:
        """The encoder's reading of a leg length (m): whole counts of ``resolution_m``."""
        return round(length_m / self.resolution_m) * self.resolution_m

    def forward(self, leg_plus_m: float, leg_minus_m: float, guess: tuple[float, float] = (0.0, 0.0),
                tol_m: float = 1e-12, max_iter: int = 20) -> tuple[float, float]:
        """Forward kinematics: (heave m, pitch rad) whose legs have these lengths, by Newton's
        method from ``guess``; raises ValueError if it does not converge (a length no pose has)."""
        h, ph = guess
        for _ in range(max_iter):
            lp, lm = self.leg_lengths(h, ph)
            rp, rm = lp - leg_plus_m, lm - leg_minus_m
            if abs(rp) < tol_m and abs(rm) < tol_m:
                return h, ph
            (j11, j12), (j21, j22) = self.jacobian(h, ph)
            det = j11 * j22 - j12 * j21
            if det == 0.0:
                break
            h -= (j22 * rp - j12 * rm) / det
            ph -= (-j21 * rp + j11 * rm) / det
        raise ValueError(f"legs {leg_plus_m:.6f} m, {leg_minus_m:.6f} m: forward kinematics did not converge")

    def measure(self, heave_m: float, pitch_rad: float, guess: tuple[float, float] = (0.0, 0.0)) -> tuple[float, float]:
        """What the platform's sensors report for the true pose: the legs' lengths, quantised as
        the encoders count them, through the forward kinematics (heave m, pitch rad)."""
        lp, lm = self.leg_lengths(heave_m, pitch_rad)
        return self.forward(self.quantise(lp), self.quantise(lm), guess)
