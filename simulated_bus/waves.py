"""Sea-surface elevation from a wave spectrum, eqs. (24)-(28).

Modified Pierson-Moskowitz (24)-(26):
    S(w) = A / w^5 exp(-B / w^4),  A = 172.53 H^2 / T^4,  B = 689.97 / T^4
(H significant height in m, T mean period in s, w in rad/s, S in m^2 s / rad).
Its zeroth moment is A / (4 B) = H^2 / 16.0, so H = 4 sqrt(m0).

Time series (27)-(28), following Perez (2005):
    zeta(t) = sum_n sqrt(2 S(w_n*) dw) cos(w_n* t + eps_n)
with w_n* drawn uniformly inside the n-th bin of width dw and eps_n uniformly in
[0, 2 pi) (docs/paper.md, departure 6: fixed frequencies would repeat with period 2 pi / dw).
(27) as printed writes "S . w_n* . dw" under the root; the factor is S evaluated
at w_n*, as the variance check sum a_n^2 / 2 = integral S dw requires.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["WaveSeries", "jonswap", "pierson_moskowitz", "spectrum_for"]


def pierson_moskowitz(omega_rad_s: np.ndarray, h13_m: float, tbar_s: float) -> np.ndarray:
    """Modified Pierson-Moskowitz spectrum S(w) (m^2 s/rad), eqs. (24)-(26)."""
    w = np.asarray(omega_rad_s, dtype=float)
    a = 172.53 * h13_m**2 / tbar_s**4
    b = 689.97 / tbar_s**4
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        s = a / w**5 * np.exp(-b / w**4)
    return np.where(w > 0.0, s, 0.0)


def jonswap(omega_rad_s: np.ndarray, h13_m: float, tbar_s: float, gamma: float = 3.3) -> np.ndarray:
    """JONSWAP: the modified PM shape times the peak enhancement gamma^Y, renormalised.

    Y = exp(-(w - w_p)^2 / (2 sigma^2 w_p^2)), sigma = 0.07 below the peak and
    0.09 above, w_p = (4 B / 5)^(1/4) the PM peak. The result is scaled so that
    its zeroth moment is still H^2 / 16 (same significant height as the PM of
    the same H), which keeps H_1/3 = 4 sqrt(m0).
    """
    w = np.asarray(omega_rad_s, dtype=float)
    b = 689.97 / tbar_s**4
    wp = (0.8 * b) ** 0.25

    def shape(x: np.ndarray) -> np.ndarray:
        sigma = np.where(x <= wp, 0.07, 0.09)
        return pierson_moskowitz(x, h13_m, tbar_s) * gamma ** np.exp(-((x - wp) ** 2) / (2 * sigma**2 * wp**2))

    grid = np.linspace(1e-3, 20.0 * wp, 200_000)
    m0_shape = np.trapezoid(shape(grid), grid)
    m0_target = np.trapezoid(pierson_moskowitz(grid, h13_m, tbar_s), grid)
    scale = m0_target / m0_shape if m0_shape > 0 else 0.0
    return shape(w) * scale


def spectrum_for(name: str, h13_m: float, tbar_s: float, gamma: float = 3.3):
    """The spectrum function S(w) named ``name`` ("pm" or "jonswap")."""
    if name == "pm":
        return lambda w: pierson_moskowitz(w, h13_m, tbar_s)
    if name == "jonswap":
        return lambda w: jonswap(w, h13_m, tbar_s, gamma)
    raise ValueError(f"sea.spectrum: {name!r} must be 'pm' or 'jonswap'")


@dataclass(frozen=True)
class WaveSeries:
    """A realisation of (27): amplitudes (m), frequencies (rad/s), phases (rad)."""

    amplitude_m: np.ndarray
    omega_rad_s: np.ndarray
    phase_rad: np.ndarray

    @classmethod
    def from_spectrum(cls, spectrum, omega_min_rad_s: float, omega_max_rad_s: float,
                      components: int, seed: int) -> WaveSeries:
        """Draw w_n* uniformly in each bin and eps_n in [0, 2 pi) from a seeded generator."""
        rng = np.random.default_rng(seed)
        dw = (omega_max_rad_s - omega_min_rad_s) / components
        centres = omega_min_rad_s + dw * (np.arange(components) + 0.5)
        omega = centres + rng.uniform(-0.5 * dw, 0.5 * dw, components)
        phase = rng.uniform(0.0, 2.0 * np.pi, components)
        amp = np.sqrt(2.0 * spectrum(omega) * dw)
        return cls(amp, omega, phase)

    def derivatives(self, t_s: np.ndarray, order: int = 3) -> np.ndarray:
        """zeta and its time derivatives up to ``order`` at times t: shape (order + 1, len(t)).

        d^k/dt^k cos(w t + e) = w^k cos(w t + e + k pi / 2).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        arg = np.outer(t, self.omega_rad_s) + self.phase_rad
        c = np.cos(arg)
        s = np.sin(arg)
        out = np.empty((order + 1, t.size))
        wk = self.amplitude_m.copy()
        for k in range(order + 1):
            basis = (c, -s, -c, s)[k % 4]
            out[k] = basis @ wk
            wk = wk * self.omega_rad_s
        return out

    def elevation(self, t_s: np.ndarray) -> np.ndarray:
        """zeta(t) (m), eq. (27)."""
        return self.derivatives(t_s, 0)[0]

    @property
    def variance_m2(self) -> float:
        """Variance of the series, sum a_n^2 / 2 (m^2)."""
        return float(np.sum(self.amplitude_m**2) / 2.0)
