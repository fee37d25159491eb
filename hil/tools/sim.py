"""Offline closed-loop simulation (``hil sim``): the gateway's control loop against the rig
model under the platform motion, in virtual time, as fast as the machine allows.

The product's :class:`~hil.gateway.loop.ControlLoop` runs (its conditioning, checks,
degraded mode and safe state included) on :class:`simulated_bus.mock_hardware.SimHardware`,
one :class:`hil.core.clock.SimClock` for both. Per control cycle (1 / controller.rate_hz):
    sensors (quantised, noisy) -> the loop (velocity estimate, checks, law) -> spool commands,
then the rig integrates n_sub fixed steps with the commands held (zero-order hold), the
platform motion of the cycle's start held over them: the wave's fastest components have
periods above 2 s, so holding the base acceleration for 2 ms changes it by well under 1 %.
The MRU sample the loop sees is the platform's exact motion at the cycle's time (a perfect
feed, age 0). The run compensates from t = 0, without the operator's ramp, about the tool
point's true earth position at t = 0 (what the laser tracker marks), so the error
measures tracking alone; ``hil sim --can`` (hil.tools.sim_system) runs the operator's way.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hil.control.law import COMPENSATE
from hil.core.clock import SimClock
from hil.core.kinematics import forward_kinematics, tool_point_earth
from hil.core.params import Config
from hil.gateway.loop import ControlLoop
from hil.gateway.mru import MruFilter, MruSample
from simulated_bus.mock_hardware import SimHardware

__all__ = ["COLUMNS", "SimResult", "run_sim", "summarize"]

COLUMNS: tuple[str, ...] = (
    "t_s", "heave_m", "heave_rate_m_s", "pitch_rad", "pitch_rate_rad_s",
    "q1_rad", "q2_rad", "q3_m", "qd1_rad_s", "qd2_rad_s", "qd3_m_s",
    "pa1_pa", "pb1_pa", "pa2_pa", "pb2_pa", "pa3_pa", "pb3_pa",
    "u1_cmd", "u2_cmd", "u3_cmd", "spool1", "spool2", "spool3",
    "tool_x_earth_m", "tool_y_earth_m", "err_x_m", "err_y_m",
    "x_ref_base_m", "y_ref_base_m",
)
"""Columns of the time series, one row per control cycle (true rig values, SI)."""


@dataclass
class SimResult:
    """Time series (one row per control cycle, :data:`COLUMNS`) and the run's summary."""

    data: np.ndarray
    summary: dict
    q_min: tuple[float, float, float]
    q_max: tuple[float, float, float]
    columns: tuple[str, ...] = field(default=COLUMNS)

    def col(self, name: str) -> np.ndarray:
        """One column by name."""
        return self.data[:, self.columns.index(name)]


def run_sim(cfg: Config, progress: Callable[[float], None] | None = None) -> SimResult:
    """Run the closed loop for ``cfg.sim.duration_s`` and return the time series and summary.

    The summary has :func:`summarize`'s figures, the speed (``realtime_factor``, ``wall_s``),
    and what the loop says of the run: ``safe_state`` (the fault text of its first safe-state
    entry, or None) and ``overruns``."""
    m, c, s = cfg.manipulator, cfg.controller, cfg.sim
    period_s = 1.0 / c.rate_hz
    n_cycles = max(1, round(s.duration_s * c.rate_hz))
    clock = SimClock(start_s=-period_s, epoch_s=0.0)     # the first cycle's deadline is t = 0
    rec = _Recorder(cfg, clock, n_cycles, progress)
    mru = MruFilter(cfg.mru, clock=clock)
    loop = ControlLoop(cfg, rec, mru, clock=clock)
    rec.loop = loop
    rec.offer_mru(0.0)                                   # the feed is there before the first cycle
    tx, ty = rec.tool_point_earth_m()
    rec.target = (tx, ty)
    x0 = rec.x
    loop.law.capture_target((x0[0], x0[1], x0[2]), rec.motion(0.0)[0], COMPENSATE)
    loop.law.target = (tx, ty)                           # the true point, not the sensors' view of it
    loop.mode = COMPENSATE
    wall0 = time.perf_counter()
    stats = loop.run((n_cycles + 1) * period_s)          # from t = -period: the wait for the first deadline, n cycles
    wall = time.perf_counter() - wall0
    rows = np.array(rec.rows, dtype=float).reshape(-1, len(COLUMNS))
    summary = summarize(rows, m.q_min, m.q_max)
    summary["realtime_factor"] = summary["duration_s"] / wall if wall > 0 else float("inf")
    summary["wall_s"] = wall
    summary["seed"] = s.seed
    summary["null_space"] = c.null_space
    summary["safe_state"] = loop.faults[0].text if loop.faults else None
    summary["overruns"] = stats["overruns"]
    return SimResult(rows, summary, m.q_min, m.q_max)


class _Recorder(SimHardware):
    """SimHardware that feeds the loop's MRU filter a perfect sample at each cycle's start and
    records one row of :data:`COLUMNS` per cycle (the true state at the cycle's start)."""

    def __init__(self, cfg: Config, clock: SimClock, n_cycles: int,
                 progress: Callable[[float], None] | None) -> None:
        super().__init__(cfg, clock=clock)
        self.loop: ControlLoop | None = None
        self.rows: list[tuple[float, ...]] = []       # one row of COLUMNS per cycle (an array at the end)
        self.n_cycles = n_cycles
        self.target = (0.0, 0.0)
        self._progress = progress
        self._per_progress = max(1, int(cfg.controller.rate_hz))
        self._seq = 0
        m = cfg.manipulator
        self._geom = (m.link1_m, m.link2_m, m.base_offset_m)

    def offer_mru(self, t_s: float) -> None:
        (h, hd, ph, phd), _ = self.motion(t_s)
        self._seq += 1
        self.loop.mru.accept(MruSample(t_s, self._seq, h, hd, ph, phd, self.clock.monotonic()))

    def start_cycle(self) -> None:
        super().start_cycle()
        if self.rows:
            self.offer_mru(self.t_s)

    def write(self, u: tuple[float, float, float], active: bool) -> None:
        if not self._wrote and len(self.rows) < self.n_cycles:
            t = self.t_s
            (h, hd, ph, phd), _ = self.motion(t)
            x = self.x
            l1, l2, e = self._geom
            xe, ye = tool_point_earth(*forward_kinematics(x[0], x[1], x[2], l1, l2), h, ph, e)
            cmd = u if active else (0.0, 0.0, 0.0)
            law = self.loop.law
            xr = law.x_ref if active else (math.nan, math.nan)
            tx, ty = self.target
            self.rows.append((t, h, hd, ph, phd, *x[0:12], cmd[0], cmd[1], cmd[2], x[12], x[13], x[14],
                              xe, ye, xe - tx, ye - ty, xr[0], xr[1]))
            k = len(self.rows)
            if self._progress is not None and k % self._per_progress == 0:
                self._progress(k / self.n_cycles)
        super().write(u, active)


def summarize(rows: np.ndarray, q_min, q_max) -> dict:
    """Summary figures of a time series with :data:`COLUMNS` (see ``hil sim --help``)."""
    ci = COLUMNS.index
    t = rows[:, ci("t_s")]
    ex, ey = rows[:, ci("err_x_m")], rows[:, ci("err_y_m")]
    err = np.hypot(ex, ey)
    heave = rows[:, ci("heave_m")]
    q = rows[:, ci("q1_rad"):ci("q3_m") + 1]
    u = rows[:, ci("u1_cmd"):ci("u3_cmd") + 1]
    sat = np.abs(u) >= 1.0 - 1e-9
    margins = np.minimum(q - np.asarray(q_min), np.asarray(q_max) - q)
    n = len(t)
    tail = margins[n - max(1, n // 10):]
    dt = (t[1] - t[0]) if n > 1 else 0.0
    heave_rms = float(np.sqrt(np.mean(heave**2)))
    err_rms = float(np.sqrt(np.mean(err**2)))
    return {
        "duration_s": float(n * dt),
        "error_rms_mm": 1e3 * err_rms,
        "error_peak_mm": 1e3 * float(err.max()),
        "error_x_rms_mm": 1e3 * float(np.sqrt(np.mean(ex**2))),
        "error_y_rms_mm": 1e3 * float(np.sqrt(np.mean(ey**2))),
        "error_x_peak_mm": 1e3 * float(np.abs(ex).max()),
        "error_y_peak_mm": 1e3 * float(np.abs(ey).max()),
        "heave_rms_mm": 1e3 * heave_rms,
        "pitch_rms_deg": float(np.degrees(np.sqrt(np.mean(rows[:, ci("pitch_rad")] ** 2)))),
        "error_ratio": err_rms / heave_rms if heave_rms > 0 else float("inf"),
        "min_limit_margin": [float(v) for v in margins.min(axis=0)],
        "final_limit_margin": [float(v) for v in tail.min(axis=0)],
        "spool_saturated_frac": float(sat.any(axis=1).mean()),
        "spool_saturated_frac_per_valve": [float(v) for v in sat.mean(axis=0)],
    }
