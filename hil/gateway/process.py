"""``hil run``: the control process. Joins the loop (hil.gateway.loop) with the CANopen device
set (devices) and the Zenoh side (hil.link.zenoh_link): the one module that knows both
the signal names of the rig configuration and the loop's measurements.

    bus -> DeviceSet (start-up, identity checked) -> DeviceSetHardware -> ControlLoop
    Zenoh: MRU subscriber -> MruFilter; telemetry and health publishers (never block);
           command queryable -> ControlLoop.command; liveliness token.
SIGINT, SIGTERM and any exception put the valves in the safe state (neutral,
HOLD) before exit and flush every recording.

One master per rig: before its first frame the gateway listens on the bus
(``DeviceSet.open``) and asks Zenoh for a live gateway token of its rig name
(:func:`refuse_if_gateway_alive`); either raises ``AnotherMasterError`` with
nothing sent. While running, the device set's faults for frames on our own
COB-ids come with ``foreign_frames`` health events (COB-id, count, time).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from devices.config import RigConfig
from devices.deviceset import AnotherMasterError, DeviceSet, FrameRecorder
from devices.valve import STATE_ACTIVE, STATE_FAULT_HOLD, STATE_HOLD, ValveStatus, spool_neutral
from hil.core.clock import WALL, Clock
from hil.core.faults import FaultKind
from hil.core.params import Config
from hil.core.rt import IO_BELOW_LOOP, sched_fifo
from hil.core.signals import JOINTS, PRESSURES_A, PRESSURES_B, SUPPLY
from hil.gateway.loop import ControlLoop, Measurement
from hil.gateway.mru import MruFilter

__all__ = ["DeviceSetHardware", "GatewayProcess", "enter_mode", "live_config", "refuse_if_gateway_alive"]


_log = logging.getLogger(__name__)


class DeviceSetHardware:
    """The loop's Hardware protocol over a started :class:`DeviceSet`.

    When the bus connection is lost (``ds.lost``) the device set reports it as a fault
    every cycle, so the loop is in its safe state; with ``reopen`` given, this class
    then builds a new, started device set in a background thread every ``retry_s``
    (``reopen()`` opens the bus, checks every identity, brings the devices up and
    returns it, or raises) and swaps it in at the start of a cycle. The loop stays in
    the safe state it latched until an operator ``reset``; ``on_event(dict)`` hears
    of each loss, failed attempt and return.
    """

    def __init__(self, ds: DeviceSet, reopen: Callable[[], DeviceSet] | None = None, retry_s: float = 1.0,
                 on_event: Callable[[dict], None] | None = None, clock: Clock = WALL) -> None:
        self.ds = ds
        self.clock = clock       # the events' times; the reopen attempt's thread (run at once in virtual time)
        self._status = tuple(v.status_signal for v in ds.valves)      # by object (0x6041), see devices.valve
        self._spool = tuple(v.spool_signal for v in ds.valves)        # 0x6301:1
        self._valve_names = tuple(v.dev.name for v in ds.valves)
        # input frame (the device set's label) -> its signals: a missing frame's values are stale
        self._frame_signals = {f"{d.name} TPDO{p.number}": tuple(sig.name for sig in p.signals)
                               for d in ds.rig.devices for p in d.tpdos}
        self._reopen = reopen
        self.retry_s = retry_s
        self._on_event = on_event
        self._attempt = None                 # the reopen attempt's thread
        self._result: list = []              # [DeviceSet] or [Exception], from the attempt thread
        self._next_try = 0.0
        self._announced: str | None = None
        self.reopened = 0

    def _event(self, event: str, **kw) -> None:
        if self._on_event is not None:
            self._on_event({"t_s": self.clock.time(), "event": event, **kw})

    def _recover(self) -> None:
        """Called each cycle while the bus is lost: start, or collect, one reopen attempt."""
        self._announce()
        if self._reopen is None:
            return
        if self._attempt is not None:
            if self._attempt.is_alive():
                return
            self._attempt = None
            got = self._result.pop() if self._result else RuntimeError("reopen returned nothing")
            if isinstance(got, DeviceSet):
                got.receive_inline()
                old, self.ds = self.ds, got
                self._announced = None
                old.close(stop_recorder=False)
                self._event("bus_back", detail="devices up again; the safe state stays latched until reset")
                self.reopened += 1           # last: whoever sees the count sees the event
                return
            self._event("bus_reopen_failed", fault=str(got))
        now = self.clock.monotonic()
        if now >= self._next_try:
            self._next_try = now + self.retry_s

            def attempt() -> None:
                sched_fifo(0)        # not at the loop's real-time priority, which a new thread inherits
                try:
                    self._result.append(self._reopen())
                except Exception as exc:  # any failure is reported and retried
                    self._result.append(exc)

            self._attempt = self.clock.start_thread(attempt, "bus-reopen")

    def _announce(self) -> None:
        if self._announced != self.ds.lost:
            self._announced = self.ds.lost
            self._event("bus_lost", fault=self.ds.lost, fault_kind=FaultKind.BUS_LOST.value,
                        fault_source=self.ds.rig.bus.channel)

    def start_cycle(self) -> None:
        if self.ds.lost is not None:
            self._recover()
        self.ds.sync()

    def reset_faults(self) -> str:
        """The operator's reset, from the loop's thread: fault reset to faulted valves; a
        device that is not OPERATIONAL (it reset mid-run) gets the whole device set
        re-initialised (the bus-reopen path: new connection, identities, SDO
        configuration, NMT start). Returns what was done, for the health event."""
        down = self.ds.not_operational() if self.ds.lost is None else []
        if down and self._reopen is not None:
            self.ds.lost = f"re-initialising the devices ({', '.join(down)} not OPERATIONAL)"
            self._announced = self.ds.lost            # not a loss: no bus_lost event
            self._next_try = 0.0
            self._event("devices_reinit", devices=down)
            return f"re-initialising {', '.join(down)}"
        reset = self.ds.reset_faults()
        return f"fault reset sent to {', '.join(reset)}" if reset else "device faults cleared"

    def wait_inputs(self, timeout_s: float) -> bool:
        return self.ds.wait(timeout_s)

    def read(self) -> Measurement:
        inp = self.ds.read()
        if self.ds.lost is not None:
            self._announce()                 # in the cycle that reads the loss, before the safe state
        for ev in self.ds.pending_events():  # another master's frames (COB-id, count, time), unknown nodes
            if self._on_event is not None:
                self._on_event(ev)
        v = inp.values
        spool = tuple(v[n] for n in self._spool)
        neutral = True
        for name, n, s in zip(self._valve_names, self._status, spool):
            word = v[n]
            state = ValveStatus(int(word)).state if math.isfinite(word) else "unknown"
            if state not in (STATE_HOLD, STATE_FAULT_HOLD, "DISABLED") or not spool_neutral(s):
                # a valve that is not OPERATIONAL (reset, pre-operational) has its outputs
                # off (CiA 301/408): neutral, whatever its last status word said
                if self.ds.node_operational(name):
                    neutral = False
                    break
        missing = inp.missing
        stale = tuple(n for label in missing for n in self._frame_signals.get(label, ())) if missing else ()
        return Measurement(tuple(v[n] for n in JOINTS), tuple(v[n] for n in PRESSURES_A),
                           tuple(v[n] for n in PRESSURES_B), v.get(SUPPLY, math.nan), spool, missing, inp.faults,
                           neutral, stale)

    def write(self, u: tuple[float, float, float], active: bool) -> None:
        self.ds.write(u, STATE_ACTIVE if active else STATE_HOLD)


def refuse_if_gateway_alive(session, keys, timeout_s: float = 5.0) -> None:
    """Raise AnotherMasterError if a gateway's liveliness token ``hil/<rig>/alive/gateway``
    is already declared on Zenoh (another ``hil run`` for this rig name is running).

    ``timeout_s`` bounds the liveliness query; the router answers at once with what it
    knows (no token: an empty answer, no wait), so the bound only matters on a loaded
    machine, where a short one lets the answer come too late and the token go unseen."""
    for reply in session.liveliness().get(keys.alive, timeout=timeout_s):
        if reply.ok is not None:
            raise AnotherMasterError(f"another gateway is alive on Zenoh for rig {keys.rig!r} "
                                     f"({reply.ok.key_expr} is declared); not starting (stop it first, or use "
                                     "another --rig-name for another rig)")


def live_config(cfg: Config, rig: RigConfig) -> Config:
    """The loop runs at the rig's SYNC rate: gateway.rate_hz replaces controller.rate_hz
    (ConfigError if the [loop] settings do not fit that rate, naming the field)."""
    from hil.core.params import check_live

    check_live(cfg, rig.gateway.rate_hz, "gateway.rate_hz")
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, rate_hz=rig.gateway.rate_hz))


class GatewayProcess:
    """Everything ``hil run`` starts, in order, and stops in reverse (bounded in time)."""

    def __init__(self, cfg: Config, rig: RigConfig, rig_name: str = "rig1", zenoh_config=None,
                 record_path: str | Path | None = None) -> None:
        self.cfg = live_config(cfg, rig)
        self.rig = rig
        self.rig_name = rig_name
        self.zenoh_config = zenoh_config
        self.record_path = record_path
        self._ds0: DeviceSet | None = None
        self.hw: DeviceSetHardware | None = None
        self.recorder: FrameRecorder | None = None
        self.loop: ControlLoop | None = None
        self.mru_sub = None
        self.cmd = None
        self.state_pub = None               # hil.link.zenoh_link.Publisher, from start()
        self.health_pub = None
        self.rt_note: str | None = None     # what realtime_tuning() could not do, for the command to print
        self._closers: list = []

    def start(self) -> None:
        from hil.link import zenoh_link as zl
        from hil.link import zenoh_session
        from hil.link.commands import CommandServer
        self.recorder = FrameRecorder(self.record_path) if self.record_path else None
        if self.recorder is not None:
            self._closers.append(self.recorder.stop)
        self._closers.append(self._close_devices)
        rt = self.cfg.loop.rt_priority
        import zenoh

        keys = zl.Keys(self.rig_name)
        # one master per rig: listen on the bus, then ask Zenoh for a live gateway of this
        # rig, both before the first frame of our own (AnotherMasterError: nothing was sent).
        # The listen runs at normal priority: a gateway that refuses never competes with the
        # running one's devices at real-time priority (the notifier thread stays normal too;
        # the cycle's thread owns the bus once the loop runs).
        ds = DeviceSet(self.rig, recorder=self.recorder)
        try:
            ds.open()                   # listens first: AnotherMasterError, nothing sent
            if rt > IO_BELOW_LOOP:      # every thread made from here (Zenoh, publishers) inherits it
                sched_fifo(rt - IO_BELOW_LOOP)
            session = zenoh.open(self.zenoh_config if self.zenoh_config is not None else zenoh_session.make_config("client"))
            self._closers.append(session.close)
            refuse_if_gateway_alive(session, keys)
            ds.start_up()
        except BaseException:
            ds.close(stop_recorder=False)
            raise
        self._ds0 = ds
        self.state_pub = state_pub = zl.Publisher(session, keys.state)
        self.health_pub = health_pub = zl.Publisher(session, keys.health)
        self._closers += [state_pub.close, health_pub.close]
        mru = MruFilter(self.cfg.mru, on_event=health_pub.put)
        self.hw = DeviceSetHardware(self._ds0, reopen=self._open_devices, on_event=health_pub.put)
        def publish_state(sample: dict) -> None:
            try:
                state_pub.put(zl.encode_json(sample))       # encoded here, in the next cycle's wire time
            except ValueError as exc:                        # counted like the publisher's own errors
                state_pub.errors += 1
                state_pub.last_error = str(exc)

        self.loop = ControlLoop(self.cfg, self.hw, mru, publish=publish_state, publish_health=health_pub.put,
                                extra_telemetry=self.link_counters)
        self.mru_sub = zl.Subscriber(session, keys.mru, lambda d, info: mru.offer(d, time.monotonic()))
        self._closers.append(self.mru_sub.close)
        self.cmd = CommandServer(session, keys, lambda name, args: self.loop.command(name, args))
        self._closers.append(self.cmd.close)
        token = zl.declare_alive(session, keys)
        self._closers.append(token.undeclare)
        health_pub.put({"t_s": time.time(), "event": "started", "devices": [d.name for d in self.rig.devices]})
        self.rt_note = realtime_tuning(rt_priority=self.cfg.loop.rt_priority)   # the command prints it

    def link_counters(self) -> dict:
        """Counters of the Zenoh side and the bus, for telemetry and the exit summary:
        MRU samples refused before validation (wrong encoding, not JSON), commands
        received / handled / malformed / refused busy, bus re-openings, and the telemetry
        samples the state and health publishers lost: dropped (a full queue) or not sent
        (an error), as :class:`hil.link.zenoh_link.Publisher` counts every loss."""
        sub, cmd = self.mru_sub, self.cmd
        pubs = {"state": self.state_pub, "health": self.health_pub}
        return {
            "telemetry_lost": {k: {"dropped": p.dropped, "errors": p.errors} for k, p in pubs.items() if p is not None},
            "mru_undecodable": sub.rejected if sub else 0,
            "mru_undecodable_reason": sub.last_reject_reason if sub else None,
            "cmd": {"received": cmd.received, "handled": cmd.handled, "malformed": cmd.malformed,
                    "busy": cmd.busy, "reply_errors": cmd.reply_errors} if cmd else {},
            "bus_reopened": self.hw.reopened if self.hw else 0,
            "bus": self.ds.stats.as_dict() if self.ds is not None else {},
        }

    @property
    def ds(self) -> DeviceSet | None:
        """The device set in use (a new one after the bus came back)."""
        return self.hw.ds if self.hw is not None else self._ds0

    def _open_devices(self) -> DeviceSet:
        """A new device set on a new bus connection, every identity checked and every
        device OPERATIONAL (raises ConfigError, DeviceError or can.CanError)."""
        ds = DeviceSet(self.rig, recorder=self.recorder)
        try:
            ds.open()
            ds.start_up()
        except BaseException:
            ds.close(stop_recorder=False)
            raise
        return ds

    def _close_devices(self) -> None:
        ds = self.ds
        if ds is None:
            return
        try:
            for _ in range(3):              # neutral, and confirmed on the bus by the valves' status
                ds.sync()
                ds.wait(0.01)
                ds.neutral()
        finally:
            ds.close(stop_recorder=False)

    def run(self, duration_s: float | None = None) -> dict:
        """Run the loop; the summary adds this process's CPU use (fraction of one core)."""
        assert self.loop is not None and self.hw is not None
        self.hw.ds.receive_inline()         # from here the cycle's thread owns the bus
        cpu0, wall0 = time.process_time(), time.monotonic()
        summary = self.loop.run(duration_s)
        summary["cpu_frac"] = (time.process_time() - cpu0) / max(time.monotonic() - wall0, 1e-9)
        summary["mru"] = self.loop.mru.counters()
        summary.update(self.link_counters())
        return summary

    def stop(self) -> None:
        if self.loop is not None:
            self.loop.stop()

    def close(self) -> None:
        errors = []
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception as exc:  # keep closing the rest
                errors.append(exc)
        self._closers.clear()
        for exc in errors:
            _log.warning("while closing: %s", exc)


def enter_mode(loop: ControlLoop, mode: str, timeout_s: float = 10.0, settle_s: float = 0.2,
               poll_s: float = 0.01) -> str | None:
    """Ask the loop for ``mode`` until it is in it (``hil run --start-mode``); None once it
    is, else why not, in one line.

    An accepted ``mode`` command can still be refused by the cycle that applies it: no
    finite reading of every joint yet (the first cycles' TPDOs not all in), published as
    ``mode_refused``. So an acceptance is followed by up to ``settle_s`` of looking at
    ``loop.mode``, and the request is made again while ``timeout_s`` lasts; likewise while
    the MRU feed is not yet fresh. A latched stop or the safe state ends it at once: the
    operator's reset, not this start-up request, decides what comes after them."""
    end = time.monotonic() + timeout_s
    why = "no answer"
    while time.monotonic() < end:
        r = loop.command("mode", {"mode": mode})
        if r["accepted"]:
            settled = min(end, time.monotonic() + settle_s)
            while time.monotonic() < settled:
                if loop.mode == mode:
                    return None
                time.sleep(poll_s)
            why = "refused by the cycle (no finite reading of every joint yet)"
        else:
            why = r.get("reason", "refused")
            if loop.stopped or loop.safe:
                return why
        time.sleep(poll_s)
    return f"{why}, for {timeout_s:g} s"


def realtime_tuning(switch_interval_s: float = 0.0005, rt_priority: int = 0) -> str | None:
    """Make a Python process behave better next to a fixed-rate loop; returns a note
    if the real-time priority could not be had (None otherwise).

    - with ``rt_priority`` > 0 the calling thread (the cycle's; call this after every
      other thread is started: those run at ``rt_priority - 5``, see hil.core.rt) runs
      SCHED_FIFO at that priority, as ros2_control's controller manager does: it
      preempts every normal process the moment its deadline comes, instead of
      queueing behind the simulated rig or a compiler on a busy core. The kernel's
      RT throttling (``sched_rt_runtime_us``) still leaves the rest of the machine 5 %;
    - the GIL switch interval drops from 5 ms to ``switch_interval_s``, so a thread
      woken at its deadline waits at most that long for another thread (a Zenoh
      callback, the telemetry encoder) to hand over the interpreter;
    - everything allocated during start-up is frozen out of the garbage
      collector's reach (gc.freeze), so a full collection in the cycle scans only
      what the cycle itself allocates.
    """
    import gc

    note = None
    if rt_priority > 0 and sched_fifo(rt_priority) is not None:
        note = (f"loop.rt_priority = {rt_priority}: SCHED_FIFO not permitted here; running at normal priority "
                "(grant CAP_SYS_NICE or an rtprio limit, or set loop.rt_priority = 0)")
    sys.setswitchinterval(switch_interval_s)
    gc.collect()
    gc.freeze()
    return note


def install_signal_handlers(gw: GatewayProcess) -> None:
    """SIGINT and SIGTERM end the loop; ``close()`` then puts the valves in the safe state."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: gw.stop())
