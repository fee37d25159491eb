"""The offline closed loop fed by a preset's MRU: the gateway's control loop on the simulated rig
in virtual time, its MRU samples from simulated_bus.mru_model, and the tool-point error held
against the MRU's own error carried to the tool point (``hil sim --mru``, bench/mru_presets.py).

One run (:func:`run_mru`): :class:`~hil.gateway.loop.ControlLoop` on SimHardware, one
SimClock; before each control cycle every MRU output sent by then is offered to the loop's
:class:`~hil.gateway.mru.MruFilter` in the gateway's JSON schema, stamped with its send time
(as a bridge stamps a format without a time field). The operator's way: idle, then
``compensate`` at ``compensate_at_s`` (the target captured from the MRU's view, the ramp),
then the error measured from ``measure_from_s`` on:

- ``error_rms_mm``: the tool point's true earth-frame distance from T*, its true earth
  position when compensation was entered (what the laser tracker marks), RMS per cycle;
- ``floor_rms_mm``: the MRU's own error at the tool point, RMS per delivered output:
  |x_ref(T*, the output) - x_ref(T*, the true motion at its send time)|, x_ref the reference
  of (29)-(33) (hil.control.reference): the tool's error were the reference tracked perfectly;
- ``points``: the true earth tool point per cycle, so two runs of one seed (the same rig, sea
  and sensor noise) give the part of the error that the MRU feed made (bench/mru_presets.py).

:func:`conditioning_for` gives the gateway's ``[mru.conditioning]`` for a preset: what a
commissioning engineer would enter from its datasheet (latency, white noise per field).
:class:`ModelFeed` puts a preset's outputs into the whole system in virtual time instead
(hil.tools.sim_system, ``hil sim --can --mru``), each at its send time.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from hil.control.reference import compensation_reference
from hil.core.conditioning import MruConditioning
from hil.core.kinematics import forward_kinematics, tool_point_earth
from hil.core.params import Config
from hil.gateway.loop import COMPENSATE, ControlLoop
from hil.gateway.mru import MruFilter
from simulated_bus.heave_filter import BUTTERWORTH_ZETA
from simulated_bus.mru_model import MRU_SEED_OFFSET, MruModel, MruOutput
from simulated_bus.mru_presets import MruPreset, preset

try:                                               # the rig model behind the loop's hardware calls
    from simulated_bus.mock_hardware import SimHardware
except ImportError:                                # pragma: no cover - before it moved out of hil.tools.sim
    from hil.tools.sim import SimHardware  # type: ignore[attr-defined,no-redef]

__all__ = ["SOURCE", "ModelFeed", "conditioning_for", "print_summary", "run_mru", "system_with_mru",
           "with_conditioning"]

SOURCE = "mru-model"


def conditioning_for(p: MruPreset, cfg: Config, enabled: bool = True,
                     heave_filter_known: bool = False) -> MruConditioning:
    """The conditioning settings for a feed of preset ``p``: its latency and white noise figures
    (for ``stewart`` the leg encoders' quantisation differentiated over the controller's step:
    about 0.3 resolution / step in heave rate, that over the top plate's half-width in pitch
    rate, as simulated_bus.mru_model measures), the sea state's band; ``heave_filter_known``: its
    real-time heave filter too (a vendor's is not published: the best case)."""
    base = cfg.mru.conditioning
    hr, pr = p.heave_rate_noise_m_s, p.pitch_rate_noise_rad_s
    if p.legs is not None and p.controller_period_s > 0.0:
        hr = 0.3 * p.legs.resolution_m / p.controller_period_s
        pr = hr / p.legs.top_half_width_m
    wc = p.heave_corner_rad_s if heave_filter_known and p.heave_corner_rad_s is not None else 0.0
    return dataclasses.replace(base, enabled=enabled, latency_s=p.latency_s, heave_noise_m=p.heave_noise_m,
                               heave_filter_corner_rad_s=wc, heave_filter_zeta=BUTTERWORTH_ZETA,
                               heave_rate_noise_m_s=hr, pitch_noise_rad=p.pitch_noise_rad,
                               pitch_rate_noise_rad_s=pr,
                               band_rad_s=(cfg.sea.omega_min_rad_s, cfg.sea.omega_max_rad_s))


def with_conditioning(cfg: Config, cond: MruConditioning) -> Config:
    """``cfg`` with ``[mru.conditioning]`` replaced."""
    return dataclasses.replace(cfg, mru=dataclasses.replace(cfg.mru, conditioning=cond))


def _tool_earth(hw, cfg: Config) -> tuple[float, float]:
    m = cfg.manipulator
    (h, _, ph, _), _ = hw.motion(hw.t_s)
    x = hw.x
    return tool_point_earth(*forward_kinematics(x[0], x[1], x[2], m.link1_m, m.link2_m), h, ph, m.base_offset_m)


class _TodaysFeed:
    """The feed as ``hil platform`` sends it without ``--mru``: the exact motion every 1/100 s,
    stamped with its own time (simulated_bus.stewart.mru_sample)."""

    def __init__(self, motion, rate_hz: float = 100.0) -> None:
        self.motion, self.dt_s, self.measured, self.dropped = motion, 1.0 / rate_hz, 0, 0

    def due(self, t_s: float):
        from simulated_bus.stewart import mru_sample

        out = []
        while self.measured * self.dt_s <= t_s + 1e-9:
            t = self.measured * self.dt_s
            self.measured += 1
            d = mru_sample(self.motion, t, 0.0, self.measured)
            out.append(MruOutput(t, t, self.measured, d["heave_m"], d["heave_rate_m_s"], d["pitch_rad"],
                                 d["pitch_rate_rad_s"]))
        return out


def run_mru(cfg: Config, mru: str | MruPreset = "ideal", conditioning: bool = False, *,
            duration_s: float | None = None, compensate_at_s: float = 2.0, measure_from_s: float = 10.0,
            rate_hz: float | None = None, todays_feed: bool = False,
            heave_filter_known: bool = False) -> dict[str, Any]:
    """One closed-loop run fed by preset ``mru``; ``conditioning`` on: the gateway conditioned
    with :func:`conditioning_for` the preset (off: ``cfg``'s own ``[mru.conditioning]``). The
    summary (see the module docstring); ``duration_s`` defaults to ``cfg.sim.duration_s``; a run
    that ends before ``measure_from_s`` is measured from the end of the loop's ramp into
    compensation (``loop.ramp_s``).
    ``todays_feed``: the samples as ``hil platform`` sends them without ``--mru`` instead;
    ``heave_filter_known``: the conditioning undoes the preset's heave filter as well."""
    p = preset(mru) if isinstance(mru, str) else mru
    if conditioning:
        cfg = with_conditioning(cfg, conditioning_for(p, cfg, heave_filter_known=heave_filter_known))
    duration = cfg.sim.duration_s if duration_s is None else duration_s
    if not compensate_at_s < measure_from_s < duration:    # a short run: from the end of the loop's ramp
        after_ramp = compensate_at_s + cfg.loop.ramp_s
        measure_from_s = after_ramp if after_ramp < duration else compensate_at_s
    hw = SimHardware(cfg)
    clock = hw.clock
    filt = MruFilter(cfg.mru, clock=clock)
    loop = ControlLoop(cfg, hw, filt, clock=clock)
    model = _TodaysFeed(hw.platform) if todays_feed else MruModel(p, hw.platform, cfg.sim.seed + MRU_SEED_OFFSET,
                                                                    rate_hz)
    n = max(1, round(duration * cfg.controller.rate_hz))
    k_comp = round(compensate_at_s * cfg.controller.rate_hz)
    e = cfg.manipulator.base_offset_m
    points = np.full((n, 2), math.nan)
    t_cycle = np.empty(n)
    heave = np.empty(n)
    floor: list[float] = []
    target = (math.nan, math.nan)
    refused = None
    for k in range(n):
        t = hw.t_s
        for o in model.due(t):
            filt.offer(o.payload(0.0, SOURCE), clock.monotonic())
            if t >= measure_from_s and math.isfinite(target[0]):
                (h, hd, ph, phd), _ = hw.motion(o.t_s)
                a = compensation_reference(*target, o.heave_m, o.heave_rate_m_s, o.pitch_rad, o.pitch_rate_rad_s, e)
                b = compensation_reference(*target, h, hd, ph, phd, e)
                floor.append(math.hypot(a[0] - b[0], a[1] - b[1]))
        if k == k_comp:
            target = _tool_earth(hw, cfg)
            ans = loop.command("mode", {"mode": COMPENSATE})
            refused = None if ans["accepted"] else ans["reason"]
        loop.cycle()
        t_cycle[k] = hw.t_s
        heave[k] = hw.motion(hw.t_s)[0][0]
        points[k] = _tool_earth(hw, cfg)
    win = t_cycle >= measure_from_s
    err = np.hypot(points[win, 0] - target[0], points[win, 1] - target[1])
    err_rms = float(np.sqrt(np.mean(err ** 2))) if err.size else math.nan
    heave_rms = float(np.sqrt(np.mean(heave[win] ** 2))) if err.size else math.nan
    return {
        "mru": "today" if todays_feed else p.name, "conditioning": conditioning,
        "heave_filter_known": conditioning and heave_filter_known, "seed": cfg.sim.seed,
        "duration_s": duration, "measured_from_s": measure_from_s,
        "error_rms_mm": 1e3 * err_rms, "heave_rms_mm": 1e3 * heave_rms,
        "error_ratio": err_rms / heave_rms if heave_rms > 0 else math.inf,
        "floor_rms_mm": 1e3 * float(np.sqrt(np.mean(np.square(floor)))) if floor else math.nan,
        "mru_measured": model.measured, "mru_dropped": model.dropped, "mru_accepted": filt.accepted,
        "mru_rejected": dict(filt.rejected), "compensate_refused": refused,
        "safe_state": loop.faults[0].text if loop.faults else None, "mode": loop.mode,
        "conditioner": filt.counters()["conditioning"],
        "target_earth_m": list(target), "captured_target_earth_m": list(loop.law.target),
        "window": win, "points": points,
    }


def print_summary(summary: dict[str, Any], as_json: bool = False) -> int:
    """``hil sim --mru``'s output: the summary without its arrays, as JSON or one key a line."""
    import json

    out = {k: v for k, v in summary.items() if k not in ("points", "window")}
    if as_json:
        print(json.dumps(out, default=str))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


class ModelFeed:
    """A preset's outputs as the MRU feed of a :class:`hil.tools.sim_system.SimSystem` (its
    ``mru_feed``): each output offered (``SimSystem.offer_mru``: fault injector, JSON, the
    gateway's filter) at its send time, stamped with it."""

    def __init__(self, p: MruPreset, motion, seed: int) -> None:
        self.model = MruModel(p, motion, seed + MRU_SEED_OFFSET)
        self.system = None

    def start(self, system) -> None:
        self.system = system
        system.clock.call_at(self.model.next_send_s(), self._tick)

    def _tick(self) -> None:
        system = self.system
        clock = system.clock
        for o in self.model.due(clock.now_s):
            system.offer_mru(o.payload(clock.epoch_s, SOURCE))
        clock.call_at(self.model.next_send_s(), self._tick)


def system_with_mru(cfg: Config, rig, schedule, mru: str, conditioning: bool = False):
    """A :class:`hil.tools.sim_system.SimSystem` fed by preset ``mru`` (``hil sim --can --mru``),
    the gateway conditioned for it if ``conditioning``."""
    from hil.tools.sim_system import SimSystem

    p = preset(mru)
    if conditioning:
        cfg = with_conditioning(cfg, conditioning_for(p, cfg))
    system = SimSystem(cfg, rig, schedule=schedule)
    system.mru_feed = ModelFeed(p, system.platform, system.seed)
    return system
