"""Reading a recording for the fit: the measured signals, the spool commands, the base motion.

A recording is the CSV that ``hil sim --out DIR`` writes (``timeseries.csv``, columns of
:data:`hil.tools.sim.COLUMNS`), or any CSV with those column names, one row per control
cycle. :func:`load_recording` reads and checks it (columns present, finite, evenly spaced
rows); :func:`base_motion` gives the rig's base input per row, the accelerations from a
Savitzky-Golay derivative (:func:`derivative`) of the recorded rates; :func:`sensor_sigma`
the measurement 1-sigma of each fitted signal, which scales the residuals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.core.params import Manipulator
from hil.tools.calibrate.specs import SIGNALS, CalibrationError
from simulated_bus.platform import base_acceleration
from simulated_bus.sensors import sensor_steps

__all__ = ["Recording", "base_motion", "derivative", "load_recording", "sensor_sigma"]

_BASE_COLUMNS = ("t_s", "heave_m", "pitch_rad", "u1_cmd", "u2_cmd", "u3_cmd")


@dataclass
class Recording:
    """What the fit uses of a recording (SI, one row per control cycle)."""

    path: Path
    t_s: np.ndarray          # (N,)
    dt_s: float
    y: np.ndarray            # (N, 9) measured SIGNALS: q1, q2, q3, pa1, pb1, ..., pb3
    u: np.ndarray            # (N, 3) spool commands
    heave_m: np.ndarray
    heave_rate_m_s: np.ndarray
    pitch_rad: np.ndarray
    pitch_rate_rad_s: np.ndarray
    spool: np.ndarray | None  # (N, 3) reported spool positions, if recorded


def load_recording(path: str | Path) -> Recording:
    """Read a recording: ``timeseries.csv`` of ``hil sim --out DIR`` (or that directory)."""
    from hil.tools.report import read_csv

    p = Path(path)
    if p.is_dir():
        p = p / "timeseries.csv"
    try:
        data, cols = read_csv(p)
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        raise CalibrationError(f"{p}: not a recording CSV ({exc})") from None
    need = list(_BASE_COLUMNS) + list(SIGNALS)
    missing = [c for c in need if c not in cols]
    if missing:
        raise CalibrationError(f"{p}: recording lacks the column(s) {', '.join(missing)} "
                               "(the CSV of `hil sim --out DIR` has them)")
    if len(data) < 50:
        raise CalibrationError(f"{p}: recording too short ({len(data)} rows)")

    def col(name: str) -> np.ndarray:
        return data[:, cols.index(name)].astype(float)

    used = need + [c for c in ("heave_rate_m_s", "pitch_rate_rad_s") if c in cols]
    for name in used:
        bad = np.flatnonzero(~np.isfinite(col(name)))
        if len(bad):
            raise CalibrationError(f"{p}: column {name} is not finite at row {bad[0] + 1} (and {len(bad) - 1} more)")
    t = col("t_s")
    dts = np.diff(t)
    dt = float(np.median(dts))
    if not dt > 0 or np.max(np.abs(dts - dt)) > 1e-3 * dt + 1e-9:
        raise CalibrationError(f"{p}: rows must be evenly spaced in t_s (one per control cycle); "
                               f"steps range {dts.min():.6g}..{dts.max():.6g} s")
    y = np.stack([col(c) for c in SIGNALS], axis=1)
    u = np.stack([col(f"u{i + 1}_cmd") for i in range(3)], axis=1)
    heave, pitch = col("heave_m"), col("pitch_rad")
    hd = col("heave_rate_m_s") if "heave_rate_m_s" in cols else derivative(heave, dt, 1)
    phid = col("pitch_rate_rad_s") if "pitch_rate_rad_s" in cols else derivative(pitch, dt, 1)
    spool = (np.stack([col(f"spool{i + 1}") for i in range(3)], axis=1)
             if all(f"spool{i + 1}" in cols for i in range(3)) else None)
    return Recording(p, t, dt, y, u, heave, hd, pitch, phid, spool)


def derivative(x: np.ndarray, dt: float, order: int = 1) -> np.ndarray:
    """Savitzky-Golay derivative (21 samples, cubic), exact for cubics, smoothing noise."""
    from scipy.signal import savgol_filter

    n = len(x)
    win = min(21, n if n % 2 else n - 1)
    if win < 5:
        return np.gradient(x, dt) if order == 1 else np.gradient(np.gradient(x, dt), dt)
    return savgol_filter(x, win, min(3, win - 1), deriv=order, delta=dt, mode="interp")


def base_motion(rec: Recording, base_offset_m: float) -> np.ndarray:
    """(N, 5): the rig's base input (phi, phi_dot, phi_ddot, a_Ax, a_Ay) per row, the
    accelerations from the derivative of the recorded rates (see :mod:`simulated_bus.platform`)."""
    phi, phid = rec.pitch_rad, rec.pitch_rate_rad_s
    phidd = derivative(phid, rec.dt_s)
    hdd = derivative(rec.heave_rate_m_s, rec.dt_s)
    ax, ay = base_acceleration(phi, phid, phidd, hdd, base_offset_m)
    return np.stack([phi, phid, phidd, ax, ay], axis=1)


def sensor_sigma(m: Manipulator) -> np.ndarray:
    """(9,) each fitted signal's measurement 1-sigma (SI): quantisation step / sqrt(12)
    combined with the Gaussian noise of ``[sensors]`` (steps: :func:`simulated_bus.sensors.sensor_steps`)."""
    rad_per_count, m_per_lsb, pa_per_lsb = sensor_steps(m)
    enc = rad_per_count / math.sqrt(12.0)
    pot = math.hypot(m.pot_noise_m, m_per_lsb / math.sqrt(12.0))
    pres = math.hypot(m.pressure_noise_pa, pa_per_lsb / math.sqrt(12.0))
    return np.array([enc, enc, pot] + [pres] * 6)
