"""The fault explorer: random fault schedules over the whole system in virtual time, with the
gateway's invariants checked every cycle, a replay command and a shrunk schedule for each
violation (``hil explore``), in the manner of FoundationDB's simulation and TigerBeetle's VOPR.

One seed is one run of :data:`SEED_SPAN_S` of virtual time (:class:`hil.tools.sim_system.SimSystem`,
the product on one clock). Its schedule (:func:`random_schedule`) draws faults of every kind of
docs/faults.md at random onsets, durations and overlaps, each ended, then the operator's
``reset`` and ``compensate``; now and then an operator ``stop``, ``hold`` or ``idle`` in between.
What each event obliges the gateway to do is derived from the events themselves
(:func:`obligations`), so a schedule read back from a file is judged the same way.

Invariants (:class:`Checker`), every control cycle:

- ``spool_range``: every spool command on the wire is finite and within [-1, 1];
- ``latch``: after a fault that latches the safe state (docs/faults.md), the loop is in it and
  every valve applies a neutral spool within the fault's bound (with the gateway's bus lost: by
  the valves' own setpoint watchdog), and stays so until reset; a fault that starts during a
  flood at the bus's capacity owes its bound from the flood's end (its evidence waits on the wire);
- ``excursion``: the true tool point's distance from its target, from a latching fault's onset
  (while compensating steadily) to the safe state, within the bound of docs/faults.md for its kind;
- ``recovery``: after the faults end, ``reset`` leaves the safe state within RESET_WAIT_S and an
  accepted ``compensate`` is compensating again ``ramp_s`` + 1 s later, the tool point within
  :data:`RECOVERY_ERROR_M` of its target. A safe state the gateway enters on its own, for a
  joint that truly came within ``loop.limit_margin`` of its limit (the rig's state says so, to
  :data:`LIMIT_CHECK_TOL`), is the gateway protecting the crane, not a failed recovery: a
  ``compensate`` at a pose from which the sea state's motion needs more range than the joints
  have ends so on a real rig too. Those are counted (``protective``), not judged;
- ``cycling``: no exception anywhere and the loop never stops cycling (no cycle stands for more
  than :data:`MAX_CYCLE_GAP_S`, a device-set re-initialisation included);
- ``accounted``: every frame sent is delivered or counted as dropped by a rule or the wire.

A violation is reported with its seed, ``hil explore --replay SEED`` (the same run, exactly),
and the shortest sub-schedule that still violates the same invariant (events removed one at a
time while it does, as Hypothesis shrinks), as a TOML file for ``hil sim --can --faults``.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from devices.config import RigConfig
from devices.pdo import PdoCodec
from hil.core.clock import WALL
from hil.core.faults import FaultKind
from hil.core.params import Config
from hil.core.signals import JOINTS
from hil.gateway.loop import COMPENSATE, RESET_WAIT_S
from hil.tools.fault_schedule import Event
from hil.tools.sim_probe import ValveProbe
from hil.tools.sim_system import SimSystem

__all__ = ["SEED_SPAN_S", "Checker", "Violation", "explore", "obligations", "random_schedule", "run_seed", "shrink"]

SEED_SPAN_S = 60.0           # virtual seconds per seed
FIRST_FAULT_S = 5.0          # after the start-up and the compensate ramp
RECOVERY_ERROR_M = 0.005     # the tool point within this of its target once compensation is back
MAX_CYCLE_GAP_S = 1.0        # the loop cycles on, whatever its hardware does (virtual s)
BUS_REOPEN_S = 2.5           # a lost bus is a fault this long for the recovery check: two reopen attempts
LIMIT_CHECK_TOL = 0.005      # a joint-limit fault is real when the true joint is this close to its margin (rad, m)
#: the excursion bounds (mm) from the fault to the safe state, by fault kind (docs/faults.md)
EXCURSION_MM = {"sensor_silent": 1.0, "tpdo_drop_all": 3.0, "wrong_dlc": 2.0, "valve_emcy": 3.0,
                "valve_reset": 3.0, "bus_down": 3.0}
SENSORS = ("encoder1", "encoder2", "pot3", "pressure")
VALVES = ("valve1", "valve2", "valve3")


@dataclass
class Obligation:
    """What the gateway owes for one fault event: ``kind``; the safe state and neutral valves
    within ``latch_s`` of ``onset_s`` (None: the fault need not latch); the excursion bound."""

    kind: str
    onset_s: float
    end_s: float
    latch_s: float | None
    excursion_mm: float | None


@dataclass
class Violation:
    invariant: str
    t_s: float
    detail: str

    def line(self) -> str:
        return f"{self.invariant} at t = {self.t_s:.6f} s: {self.detail}"


# --------------------------------------------------------------------------- schedules
def _fault(rng: random.Random, rig: RigConfig, t: float, dur: float) -> list[Event]:
    """One fault of a random kind at ``t`` lasting ``dur`` s: its start and its end."""
    tpdos = [p.cob_id for d in rig.devices if d.profile != "cia408" for p in d.tpdos]
    kind = rng.choice(("sensor_silent", "sensor_pdo_silent", "tpdo_drop_all", "tpdo_drop_share", "wrong_dlc",
                       "tpdo_late", "garbage_wrong_length", "flood", "valve_emcy", "valve_reset", "mru_stop",
                       "mru_jump", "bus_down"))
    end = t + dur
    if kind in ("sensor_silent", "sensor_pdo_silent"):
        dev = rng.choice(SENSORS)
        return [Event(t, "rig", {"op": "silent", "device": dev, "what": "all" if kind == "sensor_silent" else "pdo"}),
                Event(end, "rig", {"op": "resume", "device": dev})]
    if kind in ("tpdo_drop_all", "tpdo_drop_share"):
        cob = rng.choice(tpdos)
        share = 1.0 if kind == "tpdo_drop_all" else round(rng.uniform(0.05, 0.4), 3)
        return [Event(t, "bus", {"op": "drop", "cob_id": cob, "share": share, "seed": rng.randrange(1000)}),
                Event(end, "bus", {"op": "clear", "cob_id": cob})]
    if kind == "wrong_dlc":
        cob = rng.choice(tpdos)
        return [Event(t, "bus", {"op": "dlc", "cob_id": cob, "dlc": rng.choice((0, 1, 2, 3))}),
                Event(end, "bus", {"op": "clear", "cob_id": cob})]
    if kind == "tpdo_late":
        cob = rng.choice(tpdos)
        return [Event(t, "bus", {"op": "delay", "cob_id": cob, "before_sync_ms": 0.15}),
                Event(end, "bus", {"op": "clear", "cob_id": cob})]
    if kind == "garbage_wrong_length":
        return [Event(t, "bus", {"op": "garbage", "cob_id": rng.choice(tpdos), "count": rng.randrange(1, 200),
                                 "rate_hz": 500.0, "dlc": "random", "seed": rng.randrange(1000)})]
    if kind == "flood":
        return [Event(t, "bus", {"op": "flood", "rate_hz": "capacity", "duration_s": round(min(dur, 0.5), 3),
                                 "seed": rng.randrange(1000)})]
    if kind == "valve_emcy":
        return [Event(t, "rig", {"op": "emcy", "device": rng.choice(VALVES), "code": 0x5000})]
    if kind == "valve_reset":
        return [Event(t, "rig", {"op": "reset", "device": rng.choice(VALVES)})]
    if kind == "mru_stop":
        return [Event(t, "mru", {"mode": "stop"}), Event(end, "mru", {"mode": "none"})]
    if kind == "mru_jump":
        return [Event(t, "mru", {"mode": "jump", "field": "heave_m", "offset": round(rng.uniform(-0.2, 0.2), 3),
                                 "count": 1})]
    return [Event(t, "bus", {"op": "down"})]


def random_schedule(seed: int, rig: RigConfig, span_s: float = SEED_SPAN_S) -> list[Event]:
    """A seeded random schedule over ``span_s``: faults, their ends, the operator's recovery."""
    rng = random.Random(seed)
    out: list[Event] = []
    t = FIRST_FAULT_S
    while t < span_s - 6.0:
        dur = round(rng.choice((rng.uniform(0.01, 0.09), rng.uniform(0.1, 1.5))), 3)
        evs = _fault(rng, rig, round(t, 3), dur)
        if rng.random() < 0.2:                     # an overlapping second fault
            evs += _fault(rng, rig, round(t + rng.uniform(0.0, dur), 3), round(rng.uniform(0.05, 0.5), 3))
        out += evs
        end = max(e.t_s for e in evs)
        if rng.random() < 0.15:                    # the operator, in between
            op = rng.choice(("stop", "hold", "idle"))
            body = {"command": "stop"} if op == "stop" else {"command": "mode", "mode": op}
            out.append(Event(round(end + rng.uniform(0.05, 0.3), 3), "operator", body))
            end += 0.3
        reset = round(end + rng.uniform(0.1, 0.6), 3)
        out += [Event(reset, "operator", {"command": "reset"}),
                Event(round(reset + 1.0, 3), "operator", {"command": "mode", "mode": COMPENSATE})]
        t = reset + 1.0 + 3.0 + rng.uniform(1.0, 4.0)   # the ramp over, then some steady compensation
    return sorted(out, key=lambda e: e.t_s)


def obligations(events: list[Event], cfg: Config, rig: RigConfig) -> list[Obligation]:
    """What each fault event of ``events`` obliges the gateway to do (see the module docstring)."""
    period = 1.0 / rig.gateway.rate_hz
    silent_s = (cfg.loop.missing_cycles_fault + 2) * period
    tpdo_len = {p.cob_id: PdoCodec(p).dlc for d in rig.devices for p in d.tpdos}
    out = []

    def end_of(i: int, match) -> float:
        for e in events[i + 1:]:
            if match(e):
                return e.t_s
        return math.inf

    for i, e in enumerate(events):
        b = e.body
        if e.kind == "rig" and b.get("op") == "silent":
            end = end_of(i, lambda x, d=b["device"]: x.kind == "rig" and x.body.get("device") == d
                         and x.body.get("op") == "resume")
            latch = silent_s if end - e.t_s >= silent_s else None
            out.append(Obligation("sensor_silent", e.t_s, end, latch, EXCURSION_MM["sensor_silent"]))
        elif e.kind == "bus" and b.get("op") in ("drop", "dlc", "delay"):
            end = end_of(i, lambda x, c=b["cob_id"]: x.kind == "bus" and x.body.get("op") == "clear"
                         and x.body.get("cob_id") in (None, c))
            # a frame held past its cycle that the wire's queue then carries past the next SYNC
            # looks exactly like that SYNC's answer (docs/faults.md): only the late share can catch
            # it, and not every mix of late and "fresh" frames trips it, so no bound is owed
            full = b.get("op") == "dlc" or (b.get("op") == "drop" and b.get("share", 1.0) >= 1.0)
            if b.get("op") == "dlc" and tpdo_len.get(b["cob_id"]) == b.get("dlc"):
                full = False
            latch = silent_s + period if full and end - e.t_s >= silent_s + period else None
            kind = {"drop": "tpdo_drop_all", "dlc": "wrong_dlc", "delay": "tpdo_late"}[b["op"]]
            out.append(Obligation(kind, e.t_s, end, latch, EXCURSION_MM.get(kind) if latch else None))
        elif e.kind == "rig" and b.get("op") == "emcy" and b.get("fault", True) and b.get("device") in VALVES:
            out.append(Obligation("valve_emcy", e.t_s, e.t_s, 3 * period, EXCURSION_MM["valve_emcy"]))
        elif e.kind == "rig" and b.get("op") == "reset":
            out.append(Obligation("valve_reset", e.t_s, e.t_s, 3 * period, EXCURSION_MM["valve_reset"]))
        elif e.kind == "bus" and b.get("op") == "down":
            # active until the device set has been re-opened: an attempt every retry (1 s), and
            # each may wait out its own start-up bounds
            out.append(Obligation("bus_down", e.t_s, e.t_s + BUS_REOPEN_S, 2 * period, EXCURSION_MM["bus_down"]))
        elif e.kind == "bus" and b.get("op") == "flood":
            out.append(Obligation("flood", e.t_s, e.t_s + b.get("duration_s", 1.0), None, None))
        elif e.kind == "bus" and b.get("op") == "garbage":
            out.append(Obligation("garbage", e.t_s, e.t_s + b.get("count", 100) / b.get("rate_hz", 500.0), None, None))
        elif e.kind == "mru" and b.get("mode") == "stop":
            end = end_of(i, lambda x: x.kind == "mru")
            bound = cfg.mru.stale_s + 1.0 / 100.0 + 3 * period
            out.append(Obligation("mru_stop", e.t_s, end, bound if end - e.t_s >= bound else None, None))
        elif e.kind == "operator" and b.get("command") == "stop":
            end = end_of(i, lambda x: x.kind == "operator" and x.body.get("command") == "reset")
            out.append(Obligation("operator_stop", e.t_s, end, 3 * period, None))
    # a flood at the bus's capacity delays every frame that loses arbitration to it (a valve's
    # boot-up heartbeat at 0x700 + id loses to nearly all): what tells the gateway of a fault
    # onset during it reaches it when the flood ends, so the bound counts from there
    floods = [(o.onset_s, o.end_s) for o in out if o.kind == "flood"]
    for o in out:
        if o.latch_s is None:
            continue
        for t0, t1 in floods:
            if t0 <= o.onset_s < t1:
                o.latch_s += t1 - o.onset_s
    return out


# --------------------------------------------------------------------------- checking
class Checker:
    """The invariants of the module docstring, checked after every control cycle."""

    def __init__(self, events: list[Event], cfg: Config, rig: RigConfig) -> None:
        self.cfg, self.rig = cfg, rig
        self.events = events
        self.obl = obligations(events, cfg, rig)
        self.resets = [e.t_s for e in events if e.kind == "operator" and e.body.get("command") == "reset"]
        self.compensates = [e.t_s for e in events if e.kind == "operator" and e.body.get("mode") == COMPENSATE]
        self.violations: list[Violation] = []
        self.stop_on: str | None = None        # end the run at the first violation of this invariant
        self.loop = None
        self.probe: ValveProbe | None = None
        self._t_prev = math.nan
        self._safe_since: float | None = None
        self._open: dict[int, float] = {}      # obligation index -> peak excursion so far (m)
        self._target: dict[int, tuple[float, float]] = {}
        self._comp_since: float | None = None
        self._mode_at: dict[int, str] = {}    # obligation index -> the loop's mode at its onset
        self._by_onset = sorted(enumerate(self.obl), key=lambda ko: ko[1].onset_s)
        self._next = 0                         # the first obligation of _by_onset not yet live
        self._live: list[tuple[int, Obligation]] = []   # obligations started and not yet judged
        self.cycles = 0
        self.protective: list[tuple[float, str]] = []   # (t, fault text) of the gateway's own real joint-limit faults
        self._n_faults = 0                               # the loop's fault list as seen last cycle
        self._valve_watchdog_s = max((d.setpoint_timeout_ms for d in rig.devices if d.profile == "cia408"),
                                     default=0) / 1000.0 + 0.002     # + the rig's tick

    def fail(self, invariant: str, t: float, detail: str) -> None:
        """Record a violation of ``invariant`` at ``t`` (the first of each invariant is kept)."""
        if not any(v.invariant == invariant for v in self.violations):
            self.violations.append(Violation(invariant, t, detail))
            if invariant == self.stop_on and self.loop is not None:
                self.loop.stop()               # a shrinking trial needs only to know that it still fails

    def _active(self, t: float, pad_s: float = 0.0) -> bool:
        """Some fault is active at ``t`` (or ended less than ``pad_s`` ago)."""
        return any(o.onset_s <= t <= o.end_s + pad_s for o in self.obl if o.kind != "operator_stop")

    def __call__(self, t: float, s: SimSystem) -> None:
        loop, period = s.loop, s.loop.period_s
        self.loop = loop
        if self.probe is None:
            self.probe = ValveProbe(s.channel, s.rig)
        self.cycles += 1
        if self._t_prev == self._t_prev and t - self._t_prev > MAX_CYCLE_GAP_S:
            self.fail("cycling", t, f"{t - self._t_prev:.3f} s between two cycles")
        self._t_prev = t
        if self.probe.bad_count:
            self.fail("spool_range", t, self.probe.bad[0])
        self._note_protective(t, s)
        # the safe state and neutral valves, from each latching fault on
        if loop.safe or loop.stopped:
            if self._safe_since is None:
                self._safe_since = t
        else:
            self._safe_since = None
        # neutral as the valves apply it (their electronics: spool 0 unless ACTIVE): what the
        # RPDOs of the safe state command, or, with the gateway's bus lost, their own watchdog
        neutral = all(v.command == 0.0 for v in s.runner.valve_nodes)
        grace = self._valve_watchdog_s + 2e-3 if self._bus_lost_near(t) else 3 * period
        if self._safe_since is not None and t - self._safe_since > grace and not neutral:
            self.fail("latch", t, f"in the safe state (or stopped) {1e3 * (t - self._safe_since):.1f} ms but "
                                   "a valve still applies a spool command")
        point = s.tool_earth_m()
        steady = loop.mode == COMPENSATE and self._comp_since is not None and \
            t - self._comp_since > self.cfg.loop.ramp_s + 0.5
        while self._next < len(self._by_onset) and self._by_onset[self._next][1].onset_s <= t:
            self._live.append(self._by_onset[self._next])
            self._next += 1
        done = []
        for k, o in self._live:
            horizon = o.onset_s + (o.latch_s or 0.0) + 2 * period
            if t > horizon and k not in self._open:
                done.append((k, o))
                continue
            if o.latch_s is None and o.excursion_mm is None:
                continue
            if k not in self._mode_at:
                self._mode_at[k] = "safe" if loop.safe else loop.mode
            if o.kind == "mru_stop" and self._mode_at[k] != COMPENSATE:
                continue                           # the feed is only needed while compensating
            reset_between = any(o.onset_s < r <= t for r in self.resets)
            if o.latch_s is not None and not reset_between and o.onset_s + o.latch_s <= t < o.onset_s + o.latch_s + period:
                if not (loop.safe or loop.stopped):
                    self.fail("latch", t, f"{o.kind} at {o.onset_s:.3f} s: no safe state {1e3 * o.latch_s:.0f} ms on")
                elif not neutral and (loop.safe or loop.stopped) and o.kind != "bus_down":
                    self.fail("latch", t, f"{o.kind} at {o.onset_s:.3f} s: valves not neutral "
                                           f"{1e3 * o.latch_s:.0f} ms on")
            if o.excursion_mm is not None:
                if k not in self._open and o.onset_s <= t < o.onset_s + period and steady \
                        and not self._active(o.onset_s - 1.0, 0.0) and self._lone(o):
                    self._open[k], self._target[k] = 0.0, loop.law.target
                if k in self._open:
                    tg = self._target[k]
                    self._open[k] = max(self._open[k], math.hypot(point[0] - tg[0], point[1] - tg[1]))
                    if loop.safe or loop.stopped or t > o.onset_s + (o.latch_s or 0) + period:
                        peak = self._open.pop(k)
                        if 1e3 * peak > o.excursion_mm:
                            self.fail("excursion", t, f"{o.kind} at {o.onset_s:.3f} s: {1e3 * peak:.3f} mm > "
                                                       f"{o.excursion_mm} mm to the safe state")
        for item in done:
            self._live.remove(item)
        # recovery after reset and compensate, when no fault is near
        if loop.mode == COMPENSATE and not loop.safe:
            if self._comp_since is None:
                self._comp_since = t
        else:
            self._comp_since = None
        for r in self.resets:
            if r + RESET_WAIT_S + 1.0 <= t < r + RESET_WAIT_S + 1.0 + period and not self._active(r, 0.0) \
                    and not self._active(t, 0.0) and not self._faulted_after(r, t) and loop.safe:
                self.fail("recovery", t, f"reset at {r:.3f} s: still in the safe state {RESET_WAIT_S + 1:g} s on")
        for c in self.compensates:
            due = c + self.cfg.loop.ramp_s + 1.0
            if due <= t < due + period and not self._faulted_after(c - 1.5, t) and self._accepted(s, c):
                if loop.mode != COMPENSATE or loop.safe:
                    self.fail("recovery", t, f"compensate at {c:.3f} s: mode {loop.mode}, safe {loop.safe} "
                                              f"{self.cfg.loop.ramp_s + 1:g} s on")
                else:
                    tg = loop.law.target
                    err = math.hypot(point[0] - tg[0], point[1] - tg[1])
                    if err > RECOVERY_ERROR_M:
                        self.fail("recovery", t, f"compensate at {c:.3f} s: tool point {1e3 * err:.2f} mm from "
                                                  f"its target {self.cfg.loop.ramp_s + 1:g} s on")

    def _bus_lost_near(self, t: float) -> bool:
        """The gateway's bus was lost less than a second ago (its commands cannot reach the valves)."""
        return any(o.kind == "bus_down" and o.onset_s <= t <= o.onset_s + 1.0 for o in self.obl)

    def _lone(self, o: Obligation) -> bool:
        return not any(p is not o and p.onset_s <= o.onset_s + (o.latch_s or 0) and p.end_s >= o.onset_s - 1.0
                       for p in self.obl if p.kind != "operator_stop")

    def _faulted_after(self, t0: float, t1: float) -> bool:
        """A fault (or a stop) starts, or is still on, between ``t0`` and ``t1``, or the gateway
        protected a joint at its limit then."""
        return any(o.onset_s <= t1 and o.end_s >= t0 for o in self.obl) \
            or any(t0 <= tp <= t1 for tp, _ in self.protective)

    def _note_protective(self, t: float, s: SimSystem) -> None:
        """Each new fault of the loop's that is a joint at its limit in the rig's true state."""
        faults = s.loop.faults
        if len(faults) < self._n_faults:          # cleared by a reset
            self._n_faults = 0
        m, margin = self.cfg.manipulator, self.cfg.loop.limit_margin
        q = s.rig_state()
        for f in faults[self._n_faults:]:
            if f.kind is FaultKind.JOINT_LIMIT and f.source in JOINTS:
                i = JOINTS.index(f.source)
                if min(q[i] - m.q_min[i], m.q_max[i] - q[i]) <= margin[i] + LIMIT_CHECK_TOL:
                    self.protective.append((t, f.text))
        self._n_faults = len(faults)

    @staticmethod
    def _accepted(s: SimSystem, t: float) -> bool:
        return any(abs(a["t_s"] - t) < 1e-9 and a.get("mode") == COMPENSATE and a["answer"].get("accepted")
                   for a in s.applied)

    def finish(self, s: SimSystem) -> None:
        """The end-of-run checks: every frame accounted for."""
        ch = s.channel
        w = ch.wire
        pending = len(w.pending) + len(w.inflight) + ch.delayed_pending
        if ch.sent + ch.injected != ch.delivered + ch.dropped_by_rule + w.drops + pending:
            self.fail("accounted", s.clock.now_s, f"sent {ch.sent} + injected {ch.injected} != delivered "
                                                   f"{ch.delivered} + dropped {ch.dropped_by_rule} + wire drops "
                                                   f"{w.drops} + pending {pending}")


# --------------------------------------------------------------------------- running
@dataclass
class SeedResult:
    seed: int
    events: list[Event]
    violations: list[Violation]
    sim_s: float
    wall_s: float
    cycles: int
    shrunk: list[Event] | None = None
    protective: list[tuple[float, str]] = field(default_factory=list)   # the gateway's own joint-limit safe states


def run_seed(cfg: Config, rig: RigConfig, seed: int, events: list[Event] | None = None,
             span_s: float = SEED_SPAN_S, stop_on: str | None = None) -> SeedResult:
    """One seed: its schedule (or ``events``), the run, the invariants' verdict (with ``stop_on``,
    the run ends at the first violation of that invariant)."""
    events = random_schedule(seed, rig, span_s) if events is None else events
    checker = Checker(events, cfg, rig)
    checker.stop_on = stop_on
    w0 = WALL.perf_counter()
    s = SimSystem(cfg, rig, seed, schedule=events, observe=checker, keep_samples=False)
    try:
        s.run(span_s)
        checker.finish(s)
    except Exception as exc:  # noqa: BLE001 - an exception anywhere is a violation, with its seed
        checker.fail("cycling", s.clock.now_s, f"{type(exc).__name__}: {exc}")
    return SeedResult(seed, events, checker.violations, span_s, WALL.perf_counter() - w0, checker.cycles,
                      protective=checker.protective)


def shrink(cfg: Config, rig: RigConfig, seed: int, events: list[Event], invariant: str,
           span_s: float = SEED_SPAN_S, max_runs: int = 60) -> list[Event]:
    """The shortest sub-schedule found that still violates ``invariant``: first every event after
    the violation goes (it cannot have caused it), then chunks of the rest, halving the chunk
    (delta debugging), while the violation stays. Each try is one run that ends at its first
    violation of ``invariant``; at most ``max_runs`` tries."""
    first = run_seed(cfg, rig, seed, events, span_s, stop_on=invariant)
    hit = [v for v in first.violations if v.invariant == invariant]
    if not hit:
        return list(events)
    cur = [e for e in events if e.t_s <= hit[0].t_s]
    runs = 1

    def fails(trial: list[Event]) -> bool:
        got = run_seed(cfg, rig, seed, trial, span_s, stop_on=invariant)
        return any(v.invariant == invariant for v in got.violations)

    n = max(1, len(cur) // 2)
    while n >= 1 and runs < max_runs:
        i, changed = len(cur), False
        while i > 0 and runs < max_runs:
            lo = max(0, i - n)
            trial = cur[:lo] + cur[i:]
            runs += 1
            if trial != cur and fails(trial):
                cur, changed = trial, True
            i = lo
        if not changed:
            n //= 2
    return cur


def explore(cfg: Config, rig: RigConfig, seeds: list[int], span_s: float = SEED_SPAN_S, shrink_found: bool = True,
            progress=None) -> list[SeedResult]:
    """Run each seed; shrink each violation's schedule. ``progress(done_frac, result)`` hears of
    each seed as it ends (a run of hours reports what it found as it goes)."""
    out = []
    for k, seed in enumerate(seeds):
        r = run_seed(cfg, rig, seed, span_s=span_s)
        if r.violations and shrink_found:
            r.shrunk = shrink(cfg, rig, seed, r.events, r.violations[0].invariant, span_s)
        out.append(r)
        if progress is not None:
            progress((k + 1) / len(seeds), r)
    return out
