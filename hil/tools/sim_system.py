"""The whole system on one simulated clock: the gateway's control loop and CANopen master,
the simulated devices and rig, the CAN wire and the MRU feed, in virtual time, one thread.

    sys = SimSystem(cfg, rig, seed=7, schedule=load_schedule("faults.toml"))
    summary = sys.run(60.0)            # the keys of ``hil demo --json``, and trace_sha256

What runs is the product, not a model of it: :class:`hil.gateway.loop.ControlLoop` on
:class:`hil.gateway.process.DeviceSetHardware` over a :class:`devices.deviceset.DeviceSet`
(NMT, SDO start-up against the EDS files, SYNC, heartbeats, EMCY, PDOs) on a python-can bus
of :mod:`simulated_bus.simbus`, whose other end is :class:`simulated_bus.rig_runner.RigRunner`
with its :mod:`simulated_bus.nodes`. The MRU samples go through the same
:class:`simulated_bus.mru_faults.MruFaultInjector` and JSON decoding as on Zenoh, into the
gateway's :class:`hil.gateway.mru.MruFilter`. Every random draw comes from the seed (sea
state, sensor noise, the devices' SYNC answer times, the fault rules), so a seed, a rig, a
configuration and a schedule give the same run, frame for frame: ``trace_sha256`` hashes
every frame on the wire with its wire time and every telemetry sample.
``hil sim`` without ``--can`` runs the same loop on the mock hardware instead
(:mod:`hil.tools.sim`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from devices.busload import cycle_budget
from devices.config import RigConfig, default_rig_config
from devices.deviceset import DeviceSet
from hil.core.clock import WALL, SimClock
from hil.core.kinematics import forward_kinematics, tool_point_earth
from hil.core.params import Config
from hil.gateway.loop import COMPENSATE, ControlLoop
from hil.gateway.mru import MruFilter
from hil.gateway.process import DeviceSetHardware, live_config
from hil.link import zenoh_link as zl
from hil.tools.fault_schedule import Event
from hil.tools.recording import summarize
from simulated_bus.mru_faults import MruFaultInjector, parse_fault
from simulated_bus.platform import PlatformMotion
from simulated_bus.rig_faults import apply_rig_fault
from simulated_bus.rig_runner import RigRunner
from simulated_bus.simbus import SimChannel
from simulated_bus.sync_responder import ANSWER_TIME_S, answer_time

__all__ = ["ANSWER_SEED_OFFSET", "SimSystem"]

ANSWER_SEED_OFFSET = 2_000_029
"""The devices' SYNC answer times are drawn from ``seed + ANSWER_SEED_OFFSET``."""
TRACKER_HZ = 50.0          # the laser tracker's rate (simulated_bus.tracker)
MOTION_GRID_HZ, MOTION_BLOCK = 1000, 1000   # the true motion's table: 1 ms samples, a second at a time
MRU_SOURCE = "platform"


class SimSystem:
    """Gateway, devices, rig, wire and MRU on one :class:`SimClock` (see the module docstring).

    ``observe(t_s, system)`` (optional) is called after every control cycle: the invariant
    checks of ``hil explore`` hang there.
    """

    def __init__(self, cfg: Config, rig: RigConfig | None = None, seed: int | None = None,
                 schedule: Iterable[Event] = (), answer_span_s: tuple[float, float] = ANSWER_TIME_S,
                 mru_rate_hz: float = 100.0, start_mode: str | None = COMPENSATE,
                 observe: Callable[[float, SimSystem], None] | None = None, keep_samples: bool = True) -> None:
        if seed is not None:
            cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, seed=int(seed)))
        self.seed = cfg.sim.seed
        self.rig = rig if rig is not None else default_rig_config()
        self.clock = clock = SimClock()
        self.cfg = live_config(cfg, self.rig)
        self.platform = PlatformMotion(cfg.sea, cfg.manipulator.base_offset_m, self.seed)
        self.health: list[dict] = []
        self.rec: dict[str, list[tuple[float, dict]]] = {"state": [], "tracker": [], "mru": []}
        self.keep_samples = keep_samples
        self.observe = observe
        self.start_mode = start_mode
        self._hash = hashlib.sha256()
        self._motion_block = -1
        self._motion: list[tuple[float, float, float, float]] = []
        self.samples_state = 0
        self.mru = MruFilter(self.cfg.mru, on_event=self._health, clock=clock)
        self.mru_inject = MruFaultInjector(mru_rate_hz)
        self.mru_rate_hz = mru_rate_hz
        self.mru_feed = None                   # set before start(): its samples instead of the exact motion's
        self.mru_undecodable = 0
        self._mru_seq = 0
        self.channel = SimChannel(clock, self.rig.bus.bitrate, self.rig.bus.channel)
        self.runner = RigRunner(self.rig, self.cfg, bus=self.channel.bus("rig"), platform=self.platform,
                                epoch_s=clock.epoch_s, clock=clock,
                                answer_delay_s=answer_time(self.seed + ANSWER_SEED_OFFSET, answer_span_s))
        self.hw = DeviceSetHardware(self._new_devices(start=False), reopen=self._new_devices,
                                    on_event=self._health, clock=clock)
        self.loop = ControlLoop(self.cfg, self.hw, self.mru, publish=self._state, publish_health=self._health,
                                clock=clock, extra_telemetry=self._counters)
        self.schedule = sorted(schedule, key=lambda e: e.t_s)
        self.applied: list[dict] = []          # each scheduled event with its answer

    # ------------------------------------------------------------------ parts
    def _new_devices(self, start: bool = True) -> DeviceSet:
        """A device set on a new bus of the channel (the first one is started by :meth:`start`)."""
        bus = self.channel.bus(f"gateway{len(self.channel.buses)}")
        ds = DeviceSet(self.rig, bus=bus, clock=self.clock)
        if start:                            # as hil.gateway.process.GatewayProcess._open_devices
            try:
                ds.open(listen_s=0.0)
                ds.start_up()
            except BaseException:
                ds.close()                   # its master heartbeat stops: a failed attempt leaves nothing
                bus.shutdown()
                raise
            ds.receive_inline()
        return ds

    @property
    def ds(self) -> DeviceSet:
        return self.hw.ds

    def _health(self, ev: dict) -> None:
        self.health.append(ev)
        self._hash.update(json.dumps(ev, sort_keys=True, default=str).encode())

    def _state(self, sample: dict) -> None:
        self.samples_state += 1
        self._hash.update(json.dumps(sample, sort_keys=True, separators=(",", ":")).encode())
        if self.keep_samples:
            self.rec["state"].append((sample["t_s"], sample))

    def _counters(self) -> dict:
        return {"bus": self.ds.stats.as_dict(), "bus_reopened": self.hw.reopened,
                "mru_undecodable": self.mru_undecodable}

    def motion(self, t_s: float) -> tuple[float, float, float, float]:
        """The platform's true (heave m, heave rate m/s, pitch rad, pitch rate rad/s) at virtual time t,
        on a 1 ms grid (the control cycles, MRU and tracker instants all lie on it), computed a
        second of samples at a time in one numpy call."""
        k = round(t_s * MOTION_GRID_HZ)
        block, i = divmod(k, MOTION_BLOCK)
        if block != self._motion_block:
            ts = (block * MOTION_BLOCK + np.arange(MOTION_BLOCK)) / MOTION_GRID_HZ
            p = self.platform.sample(ts)
            self._motion = list(zip(p.heave_m.tolist(), p.heave_rate_m_s.tolist(), p.pitch_rad.tolist(),
                                    p.pitch_rate_rad_s.tolist()))
            self._motion_block = block
        return self._motion[i]

    def rig_state(self) -> list[float]:
        """The rig model's true state vector (joints, rates, pressures, spools)."""
        return self.runner.x

    def tool_earth_m(self) -> tuple[float, float]:
        """The true earth-frame tool point now (m): the laser tracker's reading."""
        m, x = self.cfg.manipulator, self.rig_state()
        h, _, ph, _ = self.motion(self.clock.now_s)
        return tool_point_earth(*forward_kinematics(x[0], x[1], x[2], m.link1_m, m.link2_m), h, ph,
                                m.base_offset_m)

    def _mru_tick(self) -> None:
        self._mru_seq += 1
        h, hd, ph, phd = self.motion(self.clock.now_s)
        self.offer_mru({"t_s": self.clock.time(), "seq": self._mru_seq, "heave_m": h, "heave_rate_m_s": hd,
                        "pitch_rad": ph, "pitch_rate_rad_s": phd, "source": MRU_SOURCE})

    def offer_mru(self, sample: dict) -> None:
        """One MRU sample now, through the feed's fault injector and JSON decoding, to the gateway."""
        rx = self.clock.monotonic()
        for emit in self.mru_inject.apply(sample):
            try:
                d = zl.decode_json(emit.payload, emit.encoding)
            except ValueError:
                self.mru_undecodable += 1
                continue
            self.mru.offer(d, rx)
        if self.keep_samples:
            self.rec["mru"].append((sample["t_s"], sample))

    def _tracker_tick(self) -> None:
        x = self.rig_state()
        h, _, ph, _ = self.motion(self.clock.now_s)
        t = self.clock.time()
        self.rec["tracker"].append((t, {"t_s": t, "tool_earth_m": list(self.tool_earth_m()), "heave_m": h,
                                        "pitch_rad": ph, "q": [x[0], x[1], x[2]], "spool": [x[12], x[13], x[14]]}))

    # ------------------------------------------------------------------ faults
    def apply(self, ev: Event) -> dict:
        """Apply one scheduled event now; returns its answer (refusals are answers, not errors)."""
        kind, body = ev.kind, dict(ev.body)
        if kind == "bus":
            if body.get("op") in ("down", "up"):
                self._bus_link(body["op"] == "down")
                ans = {"ok": True}
            else:
                ans = self.channel.fault(body)
        elif kind == "rig":
            ans = apply_rig_fault(self.runner, body)
        elif kind == "mru":
            spec = parse_fault(body)
            self.mru_inject.set(spec, self.clock.time())
            ans = {"ok": True, "mode": spec.mode}
        else:
            cmd = body.get("command")
            ans = self.loop.command(cmd, {k: v for k, v in body.items() if k != "command"})
        rec = {"t_s": self.clock.now_s, "kind": kind, **body, "answer": ans}
        self.applied.append(rec)
        self._hash.update(json.dumps(rec, sort_keys=True, default=str).encode())
        return ans

    def _bus_link(self, down: bool) -> None:
        """The gateway's bus connection lost (``down``) or back: its next send or receive fails."""
        bus = self.ds.network.bus
        bus.down = down

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        """Power the rig up, bring the devices up over CAN (SDO, NMT), and start the feeds."""
        clock = self.clock
        if self.mru_feed is not None:            # a feed of its own (hil.tools.mru_sim.ModelFeed)
            self.mru_feed.start(self)
        else:
            clock.call_every(1.0 / self.mru_rate_hz, self._mru_tick, "mru")
        self.runner.start()
        ds = self.hw.ds
        ds.open(listen_s=self.rig.gateway.listen_before_start_s)
        ds.start_up()
        ds.receive_inline()
        clock.call_every(1.0 / TRACKER_HZ, self._tracker_tick, "tracker")
        for ev in self.schedule:
            clock.call_at(ev.t_s, lambda ev=ev: self.apply(ev))
        if self.start_mode is not None:
            clock.call_at(clock.now_s + 0.1, lambda: self.loop.command("mode", {"mode": self.start_mode}))

    def run(self, duration_s: float) -> dict:
        """Start, run the loop for ``duration_s`` of virtual time, stop; returns the summary."""
        self.start()
        if self.observe is not None:
            obs, loop, clock = self.observe, self.loop, self.clock
            inner = loop.cycle

            def cycle():
                out = inner()
                obs(clock.now_s, self)
                return out

            loop.cycle = cycle
        w0 = WALL.perf_counter()           # the run's own speed, for the report: never in the trace
        stats = self.loop.run(duration_s)
        wall_s = WALL.perf_counter() - w0
        self.stop()
        return self.summary(stats, duration_s, wall_s)

    def stop(self) -> None:
        ds = self.hw.ds
        for _ in range(3):                # neutral, as GatewayProcess closes
            ds.sync()
            ds.wait(0.01)
            ds.neutral()
        self.clock.sleep(0.01)
        ds.close()
        self.runner.stop()
        for bus in list(self.channel.buses):
            bus.shutdown()

    @property
    def trace_sha256(self) -> str:
        h = self._hash.copy()
        h.update(self.channel.trace.digest())
        return h.hexdigest()

    def summary(self, stats: dict, duration_s: float, wall_s: float) -> dict:
        m = self.cfg.manipulator
        out = summarize(self.rec, m.q_min, m.q_max, self.cfg.loop.ramp_s)
        for k in ("loop_lateness_p99_us", "overrun_frac", "compute_p99_us", "mru_age_p99_ms", "cycles", "overruns",
                  "skipped", "skipped_frac", "incomplete", "compute_p50_us", "loop_lateness_p50_us", "stages_us"):
            out[k] = stats.get(k)
        out["faults"] = [f.text for f in self.loop.faults]
        out["mru_rejected"] = dict(self.mru.rejected)
        out["bus"] = {"interface": "simulated", "channel": self.rig.bus.channel, **self.ds.stats.as_dict(),
                      **self.channel.counters()}
        out["wire_floor_us"] = round(cycle_budget(self.rig).wire_floor_s * 1e6, 1)
        out["health_events"] = [e["event"] for e in self.health]
        out["schedule"] = self.applied
        out["seed"] = self.seed
        out["can"] = True
        out["sim_s"] = duration_s
        out["wall_s"] = wall_s
        out["realtime_factor"] = duration_s / wall_s if wall_s > 0 else math.inf
        out["trace_sha256"] = self.trace_sha256
        return out


def run_once(cfg: Config, rig: RigConfig | None, seed: int, duration_s: float,
             schedule: Iterable[Event] = ()) -> dict[str, Any]:
    """One run; the summary."""
    return SimSystem(cfg, rig, seed, schedule=schedule).run(duration_s)
