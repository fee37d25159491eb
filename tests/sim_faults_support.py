"""Running one fault scenario of the whole system in virtual time (hil.tools.sim_system) and
reading off, exactly, how the gateway reacted: the cycle and time of the safe state, the wire
time from which every valve RPDO is neutral, the tool-point excursion, the health events."""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.core.params import load_config
from hil.tools.fault_schedule import Event
from hil.tools.sim_probe import Excursion, ValveProbe
from hil.tools.sim_system import SimSystem

#: the shipped configuration with the platform's ramp-in and the loop's hold -> compensate blend at
#: 1 s each instead of 5 s and 3 s: every fault starts once both are over, and so the part of each
#: run before the fault (the same in every test) is short
CFG = load_config(overrides={"sea": {"ramp_s": 1.0}, "loop": {"ramp_s": 1.0}})
EPOCH = 1_700_000_000.0


@dataclass
class Reaction:
    """What one run showed (times in virtual s from the start)."""

    onset_s: float
    safe_s: float | None = None
    safe_cycle: int | None = None
    onset_cycle: int | None = None
    neutral_wire_s: float | None = None
    excursion_mm: float = 0.0
    base_mm: float = 0.0
    fault_kind: str | None = None
    fault_source: str | None = None
    events: list = field(default_factory=list)
    system: SimSystem | None = None
    bad_commands: int = 0


def run_fault(schedule: list[Event], onset_s: float, duration_s: float, seed: int = 11, cfg=CFG, rig=None,
              base_window_s: float = 0.5) -> Reaction:
    """Run the system with ``schedule``; the fault starts at ``onset_s`` (virtual s)."""
    r = Reaction(onset_s)
    exc, base = Excursion(), Excursion()
    state = {"probe": None}

    def observe(t: float, s: SimSystem) -> None:
        loop = s.loop
        if state["probe"] is None:
            state["probe"] = ValveProbe(s.channel, s.rig)
        if r.onset_cycle is None and t >= onset_s:
            r.onset_cycle = loop._k
            exc.start(t, loop.law.target)
        if base.target is None and onset_s - base_window_s <= t < onset_s and loop.mode == "compensate":
            base.start(t, loop.law.target)
        if t >= onset_s:
            base.stop()
        point = s.tool_earth_m()
        base.feed(point)
        exc.feed(point)
        if loop.safe and r.safe_cycle is None and t >= onset_s:
            r.safe_cycle = loop._k
            exc.stop()
        probe = state["probe"]
        if r.safe_cycle is not None and r.neutral_wire_s is None:
            since = probe.all_neutral_since()
            if since is not None:
                r.neutral_wire_s = since

    s = SimSystem(cfg, rig, seed, schedule=schedule, observe=observe, keep_samples=False)
    s.run(duration_s)
    r.system = s
    r.events = s.health
    r.excursion_mm = 1e3 * exc.peak_m
    r.base_mm = 1e3 * base.peak_m
    r.bad_commands = state["probe"].bad_count if state["probe"] else 0
    for e in s.health:
        if e["event"] == "safe_state" and e["t_s"] - EPOCH >= onset_s:
            r.safe_s = round(e["t_s"] - EPOCH, 9)
            r.fault_kind, r.fault_source = e.get("fault_kind"), e.get("fault_source")
            break
    return r
