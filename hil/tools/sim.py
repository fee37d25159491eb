"""Offline closed-loop simulation: the tool-point law against the rig model under the
platform motion, as fast as the machine allows (``hil sim``).

This is the one module that joins the law (:mod:`hil.control.law`) with the simulated rig
(:mod:`simulated_bus`). Per control cycle (1 / controller.rate_hz):
    sensors (quantised, noisy) -> velocity estimate -> law -> spool commands,
then the rig integrates n_sub fixed steps with the commands held (zero-order hold).
The platform motion is evaluated once per cycle and held over its rig steps: the
wave's fastest components have periods above 2 s, so holding the base
acceleration for 2 ms changes it by well under 1 %. The MRU sample the law sees is
the platform's exact motion at the cycle's time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hil.control.estimator import VelocityEstimator
from hil.control.law import ToolPointLaw
from hil.core.clock import SimClock
from hil.link.faults import Fault
from hil.model.kinematics import forward_kinematics, tool_point_earth
from hil.model.params import Config
from hil.model.signals import JOINTS, PRESSURES_A, PRESSURES_B, SENSOR_READINGS, SUPPLY
from simulated_bus.platform import PlatformMotion
from simulated_bus.rig import RigModel
from simulated_bus.sensors import SensorModel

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
    """Run the closed loop for ``cfg.sim.duration_s`` and return the time series and summary."""
    m, c, s = cfg.manipulator, cfg.controller, cfg.sim
    rig = RigModel(m, s.rig_step_s)
    law = ToolPointLaw(m, c)
    dt_c = 1.0 / c.rate_hz
    n_sub = round(dt_c / s.rig_step_s)
    est = VelocityEstimator(dt_c, c.velocity_filter_hz)
    sensors = SensorModel(m, seed=s.seed + 1_000_003)
    platform = PlatformMotion(cfg.sea, m.base_offset_m, s.seed)
    e = m.base_offset_m
    l1, l2 = m.link1_m, m.link2_m

    n_cycles = max(1, round(s.duration_s * c.rate_hz))
    x = rig.equilibrium_state(s.q0)
    p0 = platform.sample(np.array([0.0]))
    q_meas, p_meas = sensors.measure(x)
    est.update(q_meas)
    law.capture_target(q_meas, (float(p0.heave_m[0]), 0.0, float(p0.pitch_rad[0]), 0.0))
    # earth target from the true position (what the laser tracker would mark)
    tx, ty = tool_point_earth(*forward_kinematics(x[0], x[1], x[2], l1, l2),
                              float(p0.heave_m[0]), float(p0.pitch_rad[0]), e)
    law.target = (tx, ty)

    rows = np.empty((n_cycles, len(COLUMNS)))
    chunk = max(1, int(c.rate_hz))  # one second of cycles per platform evaluation
    wall0 = time.perf_counter()
    k = 0
    while k < n_cycles:
        kn = min(n_cycles, k + chunk)
        ps = platform.sample(np.arange(k, kn) * dt_c)
        motion = zip(ps.heave_m.tolist(), ps.heave_rate_m_s.tolist(), ps.pitch_rad.tolist(),
                     ps.pitch_rate_rad_s.tolist(), ps.pitch_acc_rad_s2.tolist(),
                     ps.base_acc_x_m_s2.tolist(), ps.base_acc_y_m_s2.tolist())
        block = []
        t_k = k * dt_c
        for h, hd, ph, phd, phdd, ax, ay in motion:
            q_meas, p_meas = sensors.measure(x)
            qd_est = est.update(q_meas)
            u = law.step(q_meas, qd_est, (p_meas[0], p_meas[2], p_meas[4]),
                         (p_meas[1], p_meas[3], p_meas[5]), (h, hd, ph, phd))
            xe, ye = tool_point_earth(*forward_kinematics(x[0], x[1], x[2], l1, l2), h, ph, e)
            xr = law.x_ref
            block.append((t_k, h, hd, ph, phd, *x[0:12], u[0], u[1], u[2], x[12], x[13], x[14],
                          xe, ye, xe - tx, ye - ty, xr[0], xr[1]))
            base = (ph, phd, phdd, ax, ay)
            for _ in range(n_sub):
                rig.step(x, u, base)
            t_k += dt_c
        rows[k:kn] = block
        k = kn
        if progress is not None:
            progress(k / n_cycles)
    wall = time.perf_counter() - wall0
    summary = summarize(rows, m.q_min, m.q_max)
    summary["realtime_factor"] = summary["duration_s"] / wall if wall > 0 else float("inf")
    summary["wall_s"] = wall
    summary["seed"] = s.seed
    summary["null_space"] = c.null_space
    return SimResult(rows, summary, m.q_min, m.q_max)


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


class SimHardware:
    """Mock hardware for :class:`hil.gateway.loop.ControlLoop`: the rig model in virtual time.

    Each ``write`` holds the spool commands for one control period and integrates
    the rig over it; ``read`` returns the sensors' quantised, noisy readings.
    ``clock`` is the loop's virtual clock (a :class:`hil.core.clock.SimClock` whose ``time()``
    is ``t_s``): each ``write`` advances it by one period. ``silent`` names input frames (labels as
    the device set's, "encoder1 TPDO1", ...: the shipped rig configuration's TPDOs)
    that do not arrive (fault injection): as on the bus, they are reported missing,
    and their signals keep the last value that arrived and are named in
    ``Measurement.stale``. The valves report neutral unless commanded active.
    ``faults`` (hil.link.faults.Fault records) are reported by every ``read`` until cleared.
    """

    def __init__(self, cfg: Config, platform: PlatformMotion | None = None, clock: SimClock | None = None) -> None:
        m, s = cfg.manipulator, cfg.sim
        self.cfg = cfg
        self.clock = clock if clock is not None else SimClock(epoch_s=0.0)   # the loop's clock: t_s is its time
        self.rig = RigModel(m, s.rig_step_s)
        self.x = self.rig.equilibrium_state(s.q0)
        self.sensors = SensorModel(m, seed=s.seed + 1_000_003)
        self.platform = platform if platform is not None else PlatformMotion(cfg.sea, m.base_offset_m, s.seed)
        self.period_s = 1.0 / cfg.controller.rate_hz
        self.n_sub = round(self.period_s / s.rig_step_s)
        self.t_s = 0.0
        self.active = False
        self.silent: set[str] = set()
        self._silent_cycles: dict[str, int] = {}
        self.faults: tuple[Fault, ...] = ()
        from devices.config import default_rig_config

        self.frames: dict[str, tuple[str, ...]] = {
            f"{d.name} TPDO{p.number}": tuple(sig.name for sig in p.signals)
            for d in default_rig_config().devices for p in d.tpdos}
        self._last: dict[str, float] = {}          # signal -> last value that "arrived"

    def motion(self, t_s: float):
        """(h, h_dot, phi, phi_dot) and the base tuple for the rig at time t."""
        p = self.platform.sample(np.array([t_s]))
        mru = (float(p.heave_m[0]), float(p.heave_rate_m_s[0]), float(p.pitch_rad[0]), float(p.pitch_rate_rad_s[0]))
        base = (float(p.pitch_rad[0]), float(p.pitch_rate_rad_s[0]), float(p.pitch_acc_rad_s2[0]),
                float(p.base_acc_x_m_s2[0]), float(p.base_acc_y_m_s2[0]))
        return mru, base

    def tool_error_m(self, target: tuple[float, float]) -> float:
        """True earth-frame distance of the tool point from ``target`` (m)."""
        m = self.cfg.manipulator
        (h, _, ph, _), _ = self.motion(self.t_s)
        xe, ye = tool_point_earth(*forward_kinematics(self.x[0], self.x[1], self.x[2], m.link1_m, m.link2_m),
                                  h, ph, m.base_offset_m)
        return float(np.hypot(xe - target[0], ye - target[1]))

    # --- the Hardware protocol
    def start_cycle(self) -> None:
        pass

    def wait_inputs(self, timeout_s: float) -> bool:
        return not self.silent

    def reset_faults(self) -> str:
        """No device to reset: the faults set in ``faults`` stay until cleared."""
        return "no device reset"

    def read(self):
        from hil.gateway.loop import Measurement

        q, p = self.sensors.measure(self.x)
        spool = (self.x[12], self.x[13], self.x[14])
        neutral = not self.active and all(abs(v) < 0.01 for v in spool)
        for k in list(self._silent_cycles):
            if k not in self.silent:
                del self._silent_cycles[k]
        for k in self.silent:
            self._silent_cycles[k] = self._silent_cycles.get(k, 0) + 1
        missing = {k: n * self.period_s for k, n in self._silent_cycles.items()}
        now = dict(zip(SENSOR_READINGS, (*q, *p)))
        stale: tuple[str, ...] = ()
        if self.silent:
            stale = tuple(n for k in self.silent for n in self.frames.get(k, ()) if n in now)
            for n in stale:
                now[n] = self._last.get(n, float("nan"))
        self._last.update(now)
        return Measurement(tuple(now[n] for n in JOINTS), tuple(now[n] for n in PRESSURES_A),
                           tuple(now[n] for n in PRESSURES_B), now[SUPPLY], spool, missing, self.faults, neutral, stale)

    def write(self, u: tuple[float, float, float], active: bool) -> None:
        self.active = active
        cmd = u if active else (0.0, 0.0, 0.0)
        _, base = self.motion(self.t_s)
        for _ in range(self.n_sub):
            self.rig.step(self.x, cmd, base)
        self.t_s += self.period_s
        self.clock.run_until(self.clock.monotonic() + self.period_s)   # the cycle's time has passed
