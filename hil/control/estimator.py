"""Joint velocity estimate from sampled, quantised positions.

qd_k = qd_{k-1} + alpha ((q_k - q_{k-1}) / dt - qd_{k-1}),  alpha = dt / (tau + dt),
tau = 1 / (2 pi f_c): a first-order low-pass (cut-off f_c, Hz) on the backward
difference. Encoder counts and potentiometer steps make the raw difference noisy;
the filter trades that for a phase lag of about atan(f / f_c).

A position that is not finite (NaN, +-inf: a bad reading, or an input the loop
marks as missing this cycle) is skipped: that joint's estimate and its last good
position are held, and it is counted in ``skipped``. When a good position comes
back after a gap, the difference is taken over the gap's time,
(q_k - q_last_good) / (t_k - t_last_good), so the estimate neither jumps nor stays
poisoned. Each update may say how long it stands for (``dt_s``: a loop that skipped
deadlines); by default the nominal period.
A joint has no estimate (0) until it has had two good positions.
"""

from __future__ import annotations

from math import nan, pi

__all__ = ["VelocityEstimator"]


class VelocityEstimator:
    """Filtered backward difference for three joints (rad/s, rad/s, m/s)."""

    __slots__ = ("_dt", "_gap", "_q", "_tau", "qd", "skipped")

    def __init__(self, dt_s: float, cutoff_hz: float) -> None:
        self._tau = 1.0 / (2.0 * pi * cutoff_hz)
        self._dt = dt_s                    # the nominal period (s)
        self._q = [nan, nan, nan]          # last good position per joint (nan: none yet)
        self._gap = [0.0, 0.0, 0.0]        # time (s) of the skipped updates since it
        self.qd = [0.0, 0.0, 0.0]
        self.skipped = [0, 0, 0]           # non-finite positions skipped, per joint

    def update(self, q: tuple[float, float, float] | list[float], dt_s: float | None = None) -> list[float]:
        """Feed the positions of this cycle (rad, rad, m; non-finite = no position this
        cycle); returns the velocity estimate (rad/s, rad/s, m/s; the same list each call).
        ``dt_s``: the time since the previous update (s) where it is not the nominal period
        (a loop that skipped deadlines): the difference and the filter use it."""
        prev, gap, qd = self._q, self._gap, self.qd
        dt = self._dt if dt_s is None else dt_s
        a, k = dt / (self._tau + dt), 1.0 / dt
        for i in range(3):
            qi = q[i]
            if qi - qi != 0.0:             # NaN or +-inf: skipped, estimate and position held
                self.skipped[i] += 1
                gap[i] += dt
                continue
            p = prev[i]
            if p == p:
                g = gap[i]
                qd[i] += a * (((qi - p) * k if g == 0.0 else (qi - p) / (g + dt)) - qd[i])
            prev[i] = qi
            gap[i] = 0.0
        return qd
