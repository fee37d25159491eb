"""The simulated rig's SYNC answer prepared ahead of its SYNC, on the machine's clock.

Once every valve that takes RPDOs has this cycle's command, the rig's model is stepped to the
next SYNC (the last SYNC's stamp plus the period), the sensors are sampled there and every
node's TPDOs are armed in the bus's transmit mailbox
(:meth:`devices.socketcand.SocketcandBus.arm`, ``hil bus`` only), valid for half a period
either side. The bus sends them at that SYNC's end with no round trip to the rig, and the
SYNC arrives as a :class:`devices.socketcand.FiredFrame`. A SYNC without its answer armed is
answered live (sampled at its stamp) and the next answer is armed right after it. What a
node would answer changing, or any NMT command, empties the mailbox. A bus without a
mailbox (kernel vcan, a real socketcand daemon) is noticed after :data:`UNFIRED_GIVE_UP`
SYNCs and every SYNC is answered live from then on.

The rig judges each SYNC it answered by when its answer went out: a mailbox answer armed
after its SYNC ended (the bus sent it late), or a live answer sent more than half a period
after its SYNC (a real device answers in a fraction of a millisecond), missed its SYNC. Over
:data:`MISSED_WINDOW` answered SYNCs, a share missed above :data:`MISSED_SHARE_TOO_SLOW` says
the machine is too slow for the rate (:meth:`Rig.answers_missed`), which the gateway would
otherwise see only as late TPDOs from a device.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from typing import Any, Protocol

import can

from devices.socketcand import FiredFrame
from hil.core.clock import Clock

__all__ = ["MISSED_SHARE_TOO_SLOW", "MISSED_WINDOW", "UNFIRED_GIVE_UP", "AnswerAhead"]

_log = logging.getLogger("simulated_bus.rig_runner")

UNFIRED_GIVE_UP = 50
"""Armed SYNCs in a row that came without their answer sent, with none ever sent, after which
the rig stops arming (the bus has no transmit mailbox)."""

MISSED_WINDOW = 1000
"""Answered SYNCs over which the share missed is judged: 2 s at 500 Hz, so that one
stall of the machine (35-300 ms on these VMs: docs/benchmarks.md) is at most 15 % of it."""

MISSED_SHARE_TOO_SLOW = 0.3
"""Above this share of missed answers the machine is too slow for the rate: demos that never
compensated missed 62 % and 89 %, one at half the rate that compensated 11 % (docs/benchmarks.md,
"The demo's rate on a slow machine")."""


class Rig(Protocol):
    """What the answer ahead needs of the rig (:class:`simulated_bus.rig_runner.RigRunner`)."""

    clock: Clock
    lock: threading.Lock               # the model: held while it is stepped and sampled
    period_s: float
    sync_id: int
    responder: Any                     # simulated_bus.sync_responder.SyncResponder
    valve_nodes: tuple
    bus: can.BusABC | None

    def advance_model(self, now: float) -> None: ...

    def mono(self, stamp_s: float) -> float: ...

    def mono_of(self, stamp_s: float) -> float: ...

    def sample_sensors(self) -> None: ...

    def note_delay(self, delay_s: float) -> None: ...

    def answers_missed(self, share: float, syncs: int) -> None: ...


class AnswerAhead:
    """Arms the rig's next SYNC answer in the bus's mailbox and counts how SYNCs were answered."""

    def __init__(self, runner: Rig) -> None:
        self.runner = runner
        self.lock = threading.Lock()       # arming and emptying the mailbox, one at a time
        self.arming = False                # the bus has a transmit mailbox and it works (RigRunner.start)
        self.arms = 0                      # answers armed
        self.fired = 0                     # SYNCs that came with their armed answer sent
        self.missed = 0                    # SYNCs armed for that came without it (answered live)
        self.late = 0                      # of the fired: armed after the SYNC's end, sent late by the bus
        self.live = 0                      # SYNCs answered live
        self.unfired = 0                   # armed SYNCs in a row that came without their answer
        self.too_late = 0                  # SYNCs whose answer could not be armed before they came
        self._answered = 0                 # this window: SYNCs answered (MISSED_WINDOW)
        self._missed = 0                   # of them: answered late
        self._answers_seen = 0             # the responder's answer count at the last SYNC judged
        self._judged: float | None = None  # stamp of the SYNC judged as the mailbox's (on_sync)
        self.armed_for: float | None = None      # the SYNC stamp the mailbox's answer is for
        self.last_sync: float | None = None      # stamp of the last SYNC
        self.commanded: set = set()              # valves with their command since that SYNC
        self.last_cmd = -1e9                     # clock.monotonic() of the last valve command

    def status(self) -> dict:
        """The counters, as the rig's fault status reports them under ``mailbox``."""
        return {"arming": self.arming, "armed": self.arms, "fired": self.fired, "late": self.late,
                "missed": self.missed, "too_late": self.too_late, "live": self.live}

    def _tally(self, missed: bool) -> None:
        """One SYNC answered; a window's share missed above the bound is said."""
        self._answered += 1
        self._missed += missed
        if self._answered >= MISSED_WINDOW:
            share = self._missed / self._answered
            self._answered = self._missed = 0
            if share > MISSED_SHARE_TOO_SLOW:
                self.runner.answers_missed(share, MISSED_WINDOW)

    def after_sync(self, msg: can.Message) -> None:
        """A SYNC after the responder saw it: a live answer judged by when it went out."""
        led = self.runner.responder.ledger
        answered, self._answers_seen = led.answers != self._answers_seen, led.answers
        if answered and self._judged != msg.timestamp and led.last_sync_stamp_s == msg.timestamp:
            self._tally(led.last_answer_s - msg.timestamp > 0.5 * self.runner.period_s)

    def on_sync(self, msg: can.Message) -> None:
        """A SYNC, before the responder sees it: sent by the mailbox, or to be answered live
        (the sensors sampled at its stamp)."""
        r = self.runner
        stamp = msg.timestamp
        armed_for, self.armed_for = self.armed_for, None
        self.commanded.clear()
        fired = isinstance(msg, FiredFrame)
        late = not fired and armed_for is not None and abs(stamp - armed_for) <= 0.5 * r.period_s
        if late:
            self.late += 1                     # armed before this SYNC was seen, after it ended: the bus sends it late
            fired = True
        if fired:
            self._tally(late)
            self._judged = stamp
            self.fired += 1
            self.unfired = 0
            r.responder.answered_by_mailbox = True
            with r.lock:                       # the steps up to now while the wire carries the answer, so that
                r.advance_model(r.clock.monotonic())   # few are left between the RPDOs and the next SYNC
        else:
            r.note_delay(r.clock.time() - stamp)
            self.live += 1
            if armed_for is not None:
                self.missed += 1
                self.unfired += 1
                if self.unfired >= UNFIRED_GIVE_UP and not self.fired:
                    self.arming = False
                    _log.info("rig: %d armed SYNC answers never sent by the bus: answering every SYNC live",
                              self.unfired)
            with r.lock:
                r.advance_model(r.mono(stamp))
                r.sample_sensors()
        self.last_sync = stamp

    def before_command(self, stamp_s: float) -> None:
        """A valve's RPDO: the model up to the RPDO's end on the wire, the old commands held."""
        r = self.runner
        r.note_delay(r.clock.time() - stamp_s)
        with r.lock:
            r.advance_model(r.mono(stamp_s))

    def on_command(self, valve) -> None:
        """A valve took its command: once every valve has this cycle's, arm the next answer."""
        r = self.runner
        self.commanded.add(valve)
        self.last_cmd = r.clock.monotonic()
        if not self.arming or self.last_sync is None or self.armed_for is not None:
            return
        if all(v in self.commanded for v in r.valve_nodes if v.takes_rpdo):
            self.arm_next()

    def arm_next(self) -> None:
        """The model to the next SYNC, the sensors sampled there, every node's TPDOs armed."""
        r = self.runner
        nxt = self.last_sync + r.period_s
        t = r.mono_of(nxt)
        if t <= r.clock.monotonic():           # too late: that SYNC is answered live
            self.too_late += 1
            return
        with self.lock:
            with r.lock:
                r.advance_model(t)
                r.sample_sensors()
                _senders, out = r.responder.pack()
            if not out:
                return
            half = 0.5 * r.period_s
            try:
                r.bus.arm(r.sync_id, nxt - half, nxt + half, out)
            except Exception:  # noqa: BLE001 - the bus is down: that SYNC (if any) is answered live
                return
            self.armed_for = nxt
            self.arms += 1

    def disarm(self) -> None:
        """Empty the mailbox: what a node would answer changed (the next SYNC is answered live)."""
        bus = self.runner.bus
        with self.lock:
            if self.armed_for is None or bus is None:
                return
            self.armed_for = None
            with contextlib.suppress(Exception):
                bus.disarm(self.runner.sync_id)


class Front(can.Listener):
    """The rig's look at each frame before canopen routes it: a SYNC goes to
    :meth:`AnswerAhead.on_sync` first."""

    def __init__(self, ahead: AnswerAhead, sync_id: int) -> None:
        self.ahead = ahead
        self.sync_id = sync_id

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == self.sync_id and not msg.is_extended_id:
            self.ahead.on_sync(msg)


class Back(can.Listener):
    """After canopen has routed a SYNC: judge a live answer's time; arm the next answer at once."""

    def __init__(self, ahead: AnswerAhead, sync_id: int) -> None:
        self.ahead = ahead
        self.sync_id = sync_id

    def on_message_received(self, msg: can.Message) -> None:
        a = self.ahead
        if msg.arbitration_id != self.sync_id or msg.is_extended_id:
            return
        a.after_sync(msg)
        if not isinstance(msg, FiredFrame) and a.arming and a.armed_for is None and a.last_sync == msg.timestamp:
            a.arm_next()
