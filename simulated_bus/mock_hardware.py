"""Mock hardware for the control loop: the rig model read and written in virtual time.

:class:`SimHardware` has the methods of :class:`hil.core.hardware.Hardware`, as the CANopen
device set has: ``read`` gives the sensors' quantised, noisy readings of the rig's true
state, ``write`` holds the spool commands for one control period while the rig model
integrates over it (zero-order hold, ``n_sub`` fixed rig steps). It is what ``hil sim``
puts behind :class:`~hil.gateway.loop.ControlLoop`, and what the loop's tests step by hand;
``hil sim --can`` puts the real device set and the simulated CANopen nodes there instead.
"""

from __future__ import annotations

import math

import numpy as np

from devices.valve import spool_neutral
from hil.core.clock import SimClock
from hil.core.faults import Fault
from hil.core.hardware import Measurement
from hil.core.kinematics import forward_kinematics, tool_point_earth
from hil.core.params import Config
from hil.core.signals import JOINTS, PRESSURES_A, PRESSURES_B, SENSOR_READINGS, SUPPLY
from simulated_bus.platform import PlatformMotion
from simulated_bus.rig import RigModel
from simulated_bus.sensors import SENSOR_SEED_OFFSET, SensorModel

__all__ = ["SimHardware"]


class SimHardware:
    """The rig model behind the loop's hardware calls, on the loop's virtual clock.

    ``clock`` is the loop's :class:`hil.core.clock.SimClock`; the hardware's time ``t_s`` is its
    ``time()``. Each cycle's first ``write`` integrates the rig over one control period with
    the command held and advances the clock by that period (a second write in the same cycle,
    the safe state's, only changes what the valves are told). ``silent`` names input frames
    (labels as the device set's, "encoder1 TPDO1", ...: the shipped rig configuration's TPDOs)
    that do not arrive (fault injection): as on the bus, they are reported missing, and their
    signals keep the last value that arrived and are named in ``Measurement.stale``. The
    valves report neutral unless commanded active. ``faults`` (:class:`hil.core.faults.Fault`
    records) are reported by every ``read`` until cleared.

    The platform motion is evaluated a second of control cycles at a time (times on the
    control grid k / rate_hz; any other time is evaluated alone): the wave's cost is per
    call, not per sample.
    """

    def __init__(self, cfg: Config, platform: PlatformMotion | None = None, clock: SimClock | None = None) -> None:
        m, s = cfg.manipulator, cfg.sim
        self.cfg = cfg
        self.clock = clock if clock is not None else SimClock(epoch_s=0.0)
        self.rig = RigModel(m, s.rig_step_s)
        self.x = self.rig.equilibrium_state(s.q0)
        self.sensors = SensorModel(m, seed=s.seed + SENSOR_SEED_OFFSET)
        self.platform = platform if platform is not None else PlatformMotion(cfg.sea, m.base_offset_m, s.seed)
        self.period_s = 1.0 / cfg.controller.rate_hz
        self.n_sub = round(self.period_s / s.rig_step_s)
        self.active = False
        self.silent: set[str] = set()
        self._silent_cycles: dict[str, int] = {}
        self.faults: tuple[Fault, ...] = ()
        from devices.config import default_rig_config

        self.frames: dict[str, tuple[str, ...]] = {
            f"{d.name} TPDO{p.number}": tuple(sig.name for sig in p.signals)
            for d in default_rig_config().devices for p in d.tpdos}
        self._arrived: tuple[float, ...] = (math.nan,) * len(SENSOR_READINGS)   # last values that arrived
        self._chunk = max(1, int(cfg.controller.rate_hz))   # cycles of motion per evaluation
        self._table_k0 = -1                        # first cycle of the motion table
        self._table: list[tuple] = []
        self._wrote = False                        # this cycle's rig step is done
        self._mot_t = math.nan                     # the last time motion() was asked for, and its answer
        self._mot: tuple = ()

    @property
    def t_s(self) -> float:
        """The hardware's time (s): the clock's."""
        return self.clock.time()

    def motion(self, t_s: float):
        """((h, h_dot, phi, phi_dot), (phi, phi_dot, phi_ddot, a_x, a_y)) at time ``t_s``: the MRU's
        view and the base motion the rig feels (SI)."""
        if t_s == self._mot_t:
            return self._mot
        self._mot_t = t_s
        self._mot = self._motion(t_s)
        return self._mot

    def _motion(self, t_s: float):
        k = round(t_s / self.period_s)
        if k >= 0 and abs(t_s - k * self.period_s) < 1e-9:
            if not self._table_k0 <= k < self._table_k0 + len(self._table):
                self._table_k0 = k0 = k - k % self._chunk
                p = self.platform.sample(np.arange(k0, k0 + self._chunk) * self.period_s)
                self._table = list(zip(
                    zip(p.heave_m.tolist(), p.heave_rate_m_s.tolist(), p.pitch_rad.tolist(),
                        p.pitch_rate_rad_s.tolist()),
                    zip(p.pitch_rad.tolist(), p.pitch_rate_rad_s.tolist(), p.pitch_acc_rad_s2.tolist(),
                        p.base_acc_x_m_s2.tolist(), p.base_acc_y_m_s2.tolist())))
            return self._table[k - self._table_k0]
        p = self.platform.sample(np.array([t_s]))
        mru = (float(p.heave_m[0]), float(p.heave_rate_m_s[0]), float(p.pitch_rad[0]), float(p.pitch_rate_rad_s[0]))
        base = (float(p.pitch_rad[0]), float(p.pitch_rate_rad_s[0]), float(p.pitch_acc_rad_s2[0]),
                float(p.base_acc_x_m_s2[0]), float(p.base_acc_y_m_s2[0]))
        return mru, base

    def tool_point_earth_m(self) -> tuple[float, float]:
        """The tool point's true earth-frame position now (m)."""
        m = self.cfg.manipulator
        (h, _, ph, _), _ = self.motion(self.t_s)
        return tool_point_earth(*forward_kinematics(self.x[0], self.x[1], self.x[2], m.link1_m, m.link2_m),
                                h, ph, m.base_offset_m)

    def tool_error_m(self, target: tuple[float, float]) -> float:
        """True earth-frame distance of the tool point from ``target`` (m)."""
        xe, ye = self.tool_point_earth_m()
        return math.hypot(xe - target[0], ye - target[1])

    # --- the Hardware protocol
    def start_cycle(self) -> None:
        self._wrote = False

    def wait_inputs(self, timeout_s: float) -> bool:
        return not self.silent

    def reset_faults(self) -> str:
        """No device to reset: the faults set in ``faults`` stay until cleared."""
        return "no device reset"

    def read(self) -> Measurement:
        q, p = self.sensors.measure(self.x)
        x = self.x
        spool = (x[12], x[13], x[14])
        neutral = not self.active and all(map(spool_neutral, spool))
        if not self.silent and not self._silent_cycles:
            self._arrived = (*q, *p)
            return Measurement((q[0], q[1], q[2]), (p[0], p[2], p[4]), (p[1], p[3], p[5]), p[6], spool, {},
                               self.faults, neutral)
        for k in list(self._silent_cycles):
            if k not in self.silent:
                del self._silent_cycles[k]
        for k in self.silent:
            self._silent_cycles[k] = self._silent_cycles.get(k, 0) + 1
        missing = {k: n * self.period_s for k, n in self._silent_cycles.items()}
        last = dict(zip(SENSOR_READINGS, self._arrived))      # what arrived by the cycle before
        now = dict(zip(SENSOR_READINGS, (*q, *p)))
        stale: tuple[str, ...] = ()
        if self.silent:
            stale = tuple(n for k in self.silent for n in self.frames.get(k, ()) if n in now)
            for n in stale:
                now[n] = last[n]
        self._arrived = tuple(now[n] for n in SENSOR_READINGS)
        return Measurement(tuple(now[n] for n in JOINTS), tuple(now[n] for n in PRESSURES_A),
                           tuple(now[n] for n in PRESSURES_B), now[SUPPLY], spool, missing, self.faults, neutral, stale)

    def write(self, u: tuple[float, float, float], active: bool) -> None:
        self.active = active
        if self._wrote:
            return                                  # the safe state's second write: the step is done
        self._wrote = True
        cmd = u if active else (0.0, 0.0, 0.0)
        _, base = self.motion(self.t_s)
        step, x = self.rig.step, self.x
        for _ in range(self.n_sub):
            step(x, cmd, base)
        self.clock.run_until(self.clock.monotonic() + self.period_s)   # the cycle's time has passed
