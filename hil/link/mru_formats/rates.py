"""Rates from a stream that carries none: the backward difference of successive samples, through
a first-order low-pass.

    raw_k  = (x_k - x_{k-1}) / (t_k - t_{k-1})
    rate_k = rate_{k-1} + a (raw_k - rate_{k-1}),   a = 1 - exp(-2 pi f_c (t_k - t_{k-1}))

(the low-pass discretised for the actual spacing, so an uneven stream is filtered by its real
intervals). The difference is the slope at the middle of the interval, half a sample period T
late; this filter, fed the newest difference, runs half a sample ahead of the continuous one, so
the two cancel and the rate lags the true one by 1 / (2 pi f_c) at frequencies well below f_c,
with an amplitude of 1 / sqrt(1 + (f / f_c)^2). At f_c = 5 Hz: 32 ms; at a wave period of 8 s
(0.125 Hz) a phase lag of 1.4 deg and an amplitude 0.03 % low. A lower f_c smooths a coarse
format's steps (1 cm of heave at 100 Hz is a 1 m/s raw step) at the price of lag: at 1 Hz,
159 ms, 5.7 deg and 0.8 % at 8 s.

The first sample (and the first after a gap longer than ``max_gap_s``, or a time going back) has
no rate yet: 0, and the filter starts from the next raw difference. Samples closer than
``min_dt_s`` to the last one used (two frames stamped at one read) leave the rate as it is and
the difference is taken over the longer interval next time.
"""

from __future__ import annotations

import math

__all__ = ["RateEstimator"]


class RateEstimator:
    """Filtered derivative of one signal (module docstring)."""

    def __init__(self, cutoff_hz: float, max_gap_s: float, min_dt_s: float = 0.001) -> None:
        self.cutoff_hz = cutoff_hz
        self.max_gap_s = max_gap_s
        self.min_dt_s = min_dt_s
        self._t: float | None = None
        self._x = 0.0
        self.rate: float = 0.0
        self._primed = False
        self.restarts = 0

    @property
    def lag_s(self) -> float:
        """The delay of the rate at frequencies well below the cut-off (s; module docstring)."""
        return 1.0 / (2.0 * math.pi * self.cutoff_hz)

    def update(self, t_s: float, x: float) -> float:
        """The rate after the sample ``x`` at ``t_s``."""
        if self._t is None or t_s - self._t > self.max_gap_s or t_s < self._t:
            if self._t is not None:
                self.restarts += 1
            self._t, self._x, self.rate, self._primed = t_s, x, 0.0, False
            return self.rate
        dt = t_s - self._t
        if dt < self.min_dt_s:
            return self.rate
        raw = (x - self._x) / dt
        if self._primed:
            self.rate += (1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt)) * (raw - self.rate)
        else:
            self.rate, self._primed = raw, True
        self._t, self._x = t_s, x
        return self.rate
