"""Joint velocity estimate from sampled, quantised positions.

qd_k = qd_{k-1} + alpha ((q_k - q_{k-1}) / dt - qd_{k-1}),  alpha = dt / (tau + dt),
tau = 1 / (2 pi f_c): a first-order low-pass (cut-off f_c, Hz) on the backward
difference. Encoder counts and potentiometer steps make the raw difference noisy;
the filter trades that for a phase lag of about atan(f / f_c).
"""

from __future__ import annotations

from math import pi

__all__ = ["VelocityEstimator"]


class VelocityEstimator:
    """Filtered backward difference for three joints (rad/s, rad/s, m/s)."""

    __slots__ = ("_alpha", "_inv_dt", "_q", "qd")

    def __init__(self, dt_s: float, cutoff_hz: float) -> None:
        tau = 1.0 / (2.0 * pi * cutoff_hz)
        self._alpha = dt_s / (tau + dt_s)
        self._inv_dt = 1.0 / dt_s
        self._q: list[float] | None = None
        self.qd = [0.0, 0.0, 0.0]

    def update(self, q: tuple[float, float, float] | list[float]) -> list[float]:
        """Feed the positions of this cycle; returns the velocity estimate (same list each call)."""
        prev = self._q
        qd = self.qd
        if prev is None:
            self._q = [q[0], q[1], q[2]]
            return qd
        a, k = self._alpha, self._inv_dt
        for i in range(3):
            qi = q[i]
            qd[i] += a * ((qi - prev[i]) * k - qd[i])
            prev[i] = qi
        return qd
