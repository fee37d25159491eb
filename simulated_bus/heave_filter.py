"""The real-time heave filter of an MRU: a second-order high-pass on the heave, its transfer
function, its corner chosen from a datasheet's figure, and its discrete form.

Real-time heave is acceleration integrated twice and high-pass filtered, or it would drift
(SBG's and Kongsberg's descriptions of their real-time heave). The filtered heave is
H(s) h(s) with

    H(s) = s^2 / (s^2 + 2 zeta w_c s + w_c^2)

so its error against the true heave is (1 - H(j w)) h: a gain and phase error that grows
with the wave period. A datasheet's "5 % up to 25 s" is read as |1 - H(j 2 pi / 25 s)| = 0.05
(gain and phase error together), which fixes the corner w_c (:func:`corner_for_error`). The
filter is applied to heave and to heave rate alike (H commutes with d/dt). The vendors' own
filters are adaptive and not published: the order and damping (2, 1/sqrt(2)) are ours.

:class:`HighPass2` is its bilinear (Tustin) discretisation: its response at w is exactly
H(j w_a) with w_a = (2 / dt) tan(w dt / 2) (:func:`discrete_response`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["HighPass2", "corner_for_error", "discrete_response", "response"]

BUTTERWORTH_ZETA = 1.0 / math.sqrt(2.0)


def response(omega_rad_s: float, corner_rad_s: float, zeta: float = BUTTERWORTH_ZETA) -> complex:
    """H(j w) of the continuous filter at w (rad/s)."""
    s = 1j * omega_rad_s
    return s * s / (s * s + 2.0 * zeta * corner_rad_s * s + corner_rad_s * corner_rad_s)


def discrete_response(omega_rad_s: float, corner_rad_s: float, dt_s: float, zeta: float = BUTTERWORTH_ZETA) -> complex:
    """The response of :class:`HighPass2` (step ``dt_s``) at w: H(j w_a), w_a = (2/dt) tan(w dt/2)."""
    return response(2.0 / dt_s * math.tan(omega_rad_s * dt_s / 2.0), corner_rad_s, zeta)


def corner_for_error(period_s: float, error: float, zeta: float = BUTTERWORTH_ZETA) -> float:
    """The corner w_c (rad/s) at which |1 - H(j 2 pi / period)| equals ``error`` (0 < error < 1):
    |1 - H| rises monotonically with w_c, so it is found by bisection (to 1e-15 relative)."""
    if not 0.0 < error < 1.0 or not period_s > 0.0:
        raise ValueError(f"error {error!r} must be in (0, 1) and period {period_s!r} s > 0")
    w = 2.0 * math.pi / period_s
    lo, hi = 0.0, w
    while abs(1.0 - response(w, hi, zeta)) < error:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if abs(1.0 - response(w, mid, zeta)) < error:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


@dataclass
class HighPass2:
    """H(s) discretised by the bilinear transform at step ``dt_s``; starts at rest (zero state)."""

    corner_rad_s: float
    dt_s: float
    zeta: float = BUTTERWORTH_ZETA
    _b: tuple[float, float, float] = field(init=False, repr=False)
    _a: tuple[float, float] = field(init=False, repr=False)
    _z1: float = field(default=0.0, init=False, repr=False)
    _z2: float = field(default=0.0, init=False, repr=False)

    def __post_init__(self) -> None:
        k = 2.0 / self.dt_s
        wc, z = self.corner_rad_s, self.zeta
        a0 = k * k + 2.0 * z * wc * k + wc * wc
        self._b = (k * k / a0, -2.0 * k * k / a0, k * k / a0)
        self._a = ((2.0 * wc * wc - 2.0 * k * k) / a0, (k * k - 2.0 * z * wc * k + wc * wc) / a0)

    def step(self, x: float) -> float:
        """One sample in, one out (transposed direct form II)."""
        b0, b1, b2 = self._b
        a1, a2 = self._a
        y = b0 * x + self._z1
        self._z1 = b1 * x - a1 * y + self._z2
        self._z2 = b2 * x - a2 * y
        return y
