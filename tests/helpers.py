"""Helpers shared by several test modules (imported as ``tests.helpers``); the shared
fixtures are in tests/conftest.py. Polling: simulated_bus.system.wait_for (one copy).

- the device set against the simulated nodes in one process, on a python-can `virtual`
  channel: :func:`virtual_rig`, :func:`new_channel`, :func:`cycle`;
- the simulated rig as a process (`hil rig`): :func:`rig_file`, :data:`RIG_READY`;
- the control loop on mock hardware in virtual time: :class:`Harness`.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from importlib import resources
from pathlib import Path

from devices.config import default_rig_config
from devices.deviceset import DeviceSet
from devices.valve import STATE_HOLD
from hil.core.params import load_config
from hil.gateway.loop import ControlLoop
from hil.gateway.mru import MruFilter
from simulated_bus.mock_hardware import SimHardware
from simulated_bus.system import wait_for

__all__ = ["RIG_READY", "Harness", "cycle", "new_channel", "rig_file", "virtual_rig"]

_channels = itertools.count()


def new_channel(prefix: str = "t") -> str:
    """A python-can virtual channel name no other test of this run uses."""
    return f"{prefix}{next(_channels)}"


#: SDO answer timeout of the test rigs (the product's 0.5 s): the simulated nodes answer from
#: a thread or a process that a loaded 2-core machine may hold up longer (a bound, not timing)
SDO_TIMEOUT_S = 2.0


def virtual_rig(channel: str):
    """The default rig on a python-can virtual channel, valve watchdogs and the SDO timeout
    well above the VM's stalls."""
    rig = default_rig_config()
    devs = tuple(dataclasses.replace(d, consumer_heartbeat_ms=400, setpoint_timeout_ms=400)
                 if d.profile == "cia408" else d for d in rig.devices)
    return dataclasses.replace(rig, devices=devs, gateway=dataclasses.replace(rig.gateway, sdo_timeout_s=SDO_TIMEOUT_S),
                               bus=dataclasses.replace(rig.bus, interface="virtual", channel=channel, options={}))


def cycle(ds: DeviceSet, u=(0.0, 0.0, 0.0), state=STATE_HOLD):
    """One SYNC cycle in the caller's thread: every TPDO must arrive (bounded wait, 2 s)."""
    ds.sync()
    assert ds.wait(2.0), "TPDOs of the cycle did not all arrive within 2 s"
    inp = ds.read()
    ds.write(u, state)
    return inp


#: what `hil rig` prints once its devices are up
RIG_READY = r"hil rig: \d+ simulated devices"


def rig_file(tmp_path: Path, port: int | None = None, interface: str | None = None) -> Path:
    """devices/data/rig.toml in ``tmp_path`` with the bus port, the valve watchdogs at 400 ms, the
    SDO timeout at :data:`SDO_TIMEOUT_S`."""
    text = resources.files("devices").joinpath("data", "rig.toml").read_text(encoding="utf-8")
    if port is not None:
        text = text.replace("port = 29536", f"port = {port}")
    # function, not timing: valve watchdogs well above the VM's stalls (the heartbeat test stops the beat)
    text = text.replace("setpoint_timeout_ms = 100", "setpoint_timeout_ms = 400")
    text = text.replace("consumer_heartbeat_ms = 200", "consumer_heartbeat_ms = 400")
    text = text.replace("sdo_timeout_s = 0.5", f"sdo_timeout_s = {SDO_TIMEOUT_S}")
    if interface == "socketcan":
        text = text.replace('interface = "socketcand"', 'interface = "socketcan"')
        text = text.replace('host = "127.0.0.1"\nport = 29536\n', "")
    p = tmp_path / "rig.toml"
    p.write_text(text, encoding="utf-8")
    return p


class Harness:
    """The control loop on SimHardware in virtual time: cycles stepped by hand, MRU at 100 Hz."""

    def __init__(self, overrides=None):
        self.cfg = load_config(overrides=overrides or {"sim": {"seed": 4}})
        self.hw = SimHardware(self.cfg)
        self.mru = MruFilter(self.cfg.mru)
        self.health = []
        self.loop = ControlLoop(self.cfg, self.hw, self.mru, publish_health=self.health.append, clock=self.hw.clock)
        self.seq = 0
        self.feed = True

    def offer_mru(self, at_s: float | None = None, **changes):
        """Offer the platform's sample of time ``at_s`` (default: now), with ``changes`` over it."""
        t = self.hw.t_s if at_s is None else at_s
        (h, hd, ph, phd), _ = self.hw.motion(t)
        self.seq += 1
        d = {"t_s": t, "seq": self.seq, "heave_m": h, "heave_rate_m_s": hd, "pitch_rad": ph,
             "pitch_rate_rad_s": phd}
        d.update(changes)
        return self.mru.offer(d, self.hw.clock.monotonic())

    def run(self, seconds: float):
        n = round(seconds * self.cfg.controller.rate_hz)
        for k in range(n):
            if self.feed and k % 5 == 0:      # MRU at 100 Hz, loop at 500 Hz
                self.offer_mru()
            self.loop.cycle()


def ready_idle(s) -> float:
    """Every process running (a rig restarted means a gateway restarted: its start-up brings
    the new devices up), stop and faults reset, mode idle; returns time.time() once a state
    published after that says "idle, not stopped, not safe"."""
    if not s.alive("rig"):
        if s.alive("gateway"):
            s.stop_process("gateway")
        s.start_process("rig")
    if not s.alive("gateway"):
        s.start_process("gateway")
    op = s.operator
    assert wait_for(lambda: op.alive and op.alive[-1] is True)
    # A precondition, not the subject of any test: on a loaded 2-core machine a process stall
    # can trip a fault (a device heartbeat silent for 300 ms) again right after the reset, so
    # the reset is tried up to three times before the precondition is called failed
    for _attempt in range(3):
        t = time.time()
        assert wait_for(lambda: op.accepts("reset") and op.accepts("mode", mode="idle"),
                        10.0)
        if s.wait_state(lambda st: st.get("mode") == "idle" and not st.get("stopped") and not st.get("safe"), t):
            return time.time()
    raise AssertionError(f"not ready and idle after three resets: {op.last_state().get('faults')}")
