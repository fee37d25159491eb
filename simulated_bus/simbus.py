"""A CAN channel in virtual time: python-can buses on a simulated clock whose medium is the
wire model and the virtual bus's fault rules.

    clock = SimClock(); ch = SimChannel(clock, bitrate=1_000_000)
    gateway_bus, rig_bus = ch.bus("gateway"), ch.bus("rig")      # python-can BusABC, both

A frame sent at virtual time t goes through the channel's :class:`simulated_bus.faults.BusFaults`
(dropped, delayed, rewritten, as the live virtual bus does), then onto the
:class:`simulated_bus.wire.Wire` (arbitration order, worst-case stuffed bit time at the
bitrate), and is delivered to every other bus on the channel at the end of its last bit,
as an event of the clock, stamped with that wire time (``Message.timestamp``, the clock's
UNIX time). Injected frames (garbage, floods) are events too. Each bus either queues what
it receives (``recv`` runs the clock until a frame is there or the timeout has passed in
virtual time) or, once :meth:`SimBus.attach` ed, hands each frame to its listeners as it
is delivered: what python-can's ``Notifier`` thread does, without the thread. Periodic sends
(canopen's heartbeats) are timers of the clock.

Every frame is accounted for: delivered, dropped by a rule (``dropped_by_rule``) or refused
by a full wire queue (``wire.drops``). :attr:`SimChannel.trace` is a SHA-256 over every
delivered frame with its wire time: two runs with the same seed give the same digest.
"""

from __future__ import annotations

import hashlib
import struct
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import can

from devices.busload import frame_bits
from hil.core.clock import SimClock
from simulated_bus.faults import BusFaults
from simulated_bus.wire import Wire, arbitration_key

__all__ = ["SimBus", "SimChannel"]

_FRAME = struct.Struct("<qIB")       # wire end (ns), id, dlc: the trace record before the payload


class SimChannel:
    """One CAN channel on a :class:`SimClock`: fault rules, wire, and the buses on it."""

    def __init__(self, clock: SimClock, bitrate: int = 1_000_000, name: str = "vcan0",
                 max_queue: int = 4096) -> None:
        self.clock = clock
        self.name = name
        self.bitrate = int(bitrate)
        self.wire = Wire(self.bitrate, max_queue)
        self.faults = BusFaults(clock)
        self.buses: list[SimBus] = []
        self.trace = hashlib.sha256()
        self.sent = 0                 # frames offered by the buses (injections not included)
        self.injected = 0
        self.delivered = 0
        self.dropped_by_rule = 0
        self.delayed_pending = 0      # frames a delay rule holds, not yet on the wire
        self._wake_s: float | None = None        # when the wire next has something to do
        self._wake_timer = None
        self._inject_timer = None
        self._load_mark = (0.0, 0.0)  # (clock s, wire busy s) a second ago: the load for "capacity"
        self.taps: list[Callable[[float, can.Message], None]] = []   # observers of every delivered frame

    def bus(self, name: str) -> SimBus:
        """A new python-can bus on this channel."""
        return SimBus(self, name)

    # ------------------------------------------------------------------ faults
    def load_frac(self) -> float:
        """The wire's load over about the last second (fraction of its bit time)."""
        t0, busy0 = self._load_mark
        now = self.clock.now_s
        span = now - t0
        return (self.wire.busy_s - busy0) / span if span > 0.0 else 0.0

    def fault(self, command: dict) -> dict:
        """Apply one fault command (the virtual bus's ``< fault JSON >`` schema,
        simulated_bus.faults); returns its answer, with ``t_s`` the clock's UNIX time."""
        now = self.clock.now_s
        ans = self.faults.command(command, (self.name,), now, {self.name: self.load_frac()}, self.bitrate)
        self._schedule_injection()
        return ans

    def _schedule_injection(self) -> None:
        nd = self.faults.next_due(self.clock.now_s)
        if nd is None:
            return
        if self._inject_timer is not None:
            self._inject_timer.cancel()
        # never the same instant again: a frame due "now" by rounding is due a nanosecond on
        self._inject_timer = self.clock.call_at(self.clock.now_s + max(nd, 1e-9), self._inject)

    def _inject(self) -> None:
        self._inject_timer = None
        now = self.clock.now_s
        for cob, hexdata in self.faults.due(now).get(self.name, ()):
            self.injected += 1
            self._to_wire(now, None, cob, False, bytes.fromhex(hexdata.decode()))
        self._schedule_injection()

    # ------------------------------------------------------------------ the medium
    def offer(self, sender: SimBus | None, msg: can.Message) -> None:
        """A frame a bus sends now: through the fault rules, onto the wire."""
        self.offer_raw(sender, msg.arbitration_id, msg.is_extended_id, bytes(msg.data))

    def offer_raw(self, sender: SimBus | None, cob: int, ext: bool, data: bytes) -> None:
        """:meth:`offer` for a frame given as its id, id kind and payload."""
        now = self.clock.now_s
        if now - self._load_mark[0] >= 1.0:
            self._load_mark = (now, self.wire.busy_s)
        self.sent += 1
        if self.faults.active and not ext:
            got = self.faults.filter(self.name, cob, data.hex().upper().encode(), now)
            if got is None:
                self.dropped_by_rule += 1
                return
            due, hexdata = got
            data = bytes.fromhex(hexdata.decode())
            if due > now:
                self.delayed_pending += 1
                self.clock.call_at(due, lambda: self._release(sender, cob, ext, data))
                return
        self._to_wire(now, sender, cob, ext, data)

    def _release(self, sender: SimBus | None, cob: int, ext: bool, data: bytes) -> None:
        self.delayed_pending -= 1
        self._to_wire(self.clock.now_s, sender, cob, ext, data)

    def _to_wire(self, t_s: float, sender: SimBus | None, cob: int, ext: bool, data: bytes) -> None:
        if self.wire.offer(t_s, arbitration_key(cob, ext), frame_bits(len(data), ext), (sender, cob, ext, data)):
            self._wake()

    def _wake(self) -> None:
        nd = self.wire.next_due_s()
        if nd is not None and (self._wake_s is None or nd < self._wake_s):
            if self._wake_timer is not None:
                self._wake_timer.cancel()              # superseded by the earlier one
            self._wake_s = nd
            self._wake_timer = self.clock.call_at(nd, self._advance)

    def _advance(self) -> None:
        now = self.clock.now_s
        self._wake_s = self._wake_timer = None
        for t_end, (sender, cob, ext, data) in self.wire.advance(now):
            self._deliver(t_end, sender, cob, ext, data)
        self._wake()

    def _deliver(self, t_end: float, sender: SimBus | None, cob: int, ext: bool, data: bytes) -> None:
        self.delivered += 1
        self.trace.update(_FRAME.pack(round(t_end * 1e9), cob | (0x80000000 if ext else 0), len(data)) + data)
        msg = _message(self.clock.epoch_s + t_end, cob, ext, data, self.name)   # one, shared: nobody edits it
        for tap in self.taps:
            tap(t_end, msg)
        for bus in self.buses:
            if bus is not sender:
                bus._receive(msg)

    def counters(self) -> dict[str, Any]:
        """Every frame accounted for: sent + injected = delivered + dropped by a rule + refused
        by the wire's queue + still on the way (delayed by a rule, or on the wire)."""
        return {"sent": self.sent, "injected": self.injected, "delivered": self.delivered,
                "dropped_by_rule": self.dropped_by_rule, "delayed_pending": self.delayed_pending,
                "wire": self.wire.stats()}


def _message(stamp_s: float, cob: int, ext: bool, data: bytes, channel: str) -> can.Message:
    """A received data frame, built without python-can's constructor (its checks and copies are
    most of a simulated frame's cost; the fields are the ones it would set)."""
    m = _new_message(can.Message)
    m.timestamp, m.arbitration_id, m.is_extended_id, m.data, m.dlc = stamp_s, cob, ext, bytearray(data), len(data)
    m.channel, m.is_rx = channel, True
    m.is_remote_frame = m.is_error_frame = m.is_fd = m.bitrate_switch = m.error_state_indicator = False
    return m


_new_message = can.Message.__new__


class _Attached:
    """What :meth:`SimBus.attach` returns: the shape of python-can's ``Notifier`` that
    :class:`devices.deviceset.DeviceSet` and canopen use (``listeners``, ``stop``)."""

    def __init__(self, bus: SimBus, listeners: list) -> None:
        self.bus = bus
        self.listeners = listeners
        self.exception = None

    def stop(self, timeout: float = 5.0) -> None:
        if self.bus._attached is self:
            self.bus._attached = None
        for listener in self.listeners:
            listener.stop()


class _PeriodicTask:
    """A periodic send on the clock (python-can's CyclicSendTask shape: stop, modify_data)."""

    def __init__(self, bus: SimBus, msg: can.Message, period_s: float) -> None:
        self.msg = msg
        self.period = period_s
        self._bus = bus
        self._timer = bus.channel.clock.call_every(period_s, self._send, "periodic-send")

    def _send(self) -> bool:
        if self._bus.closed:
            return False
        self._bus.send(self.msg)
        return True

    def modify_data(self, msg: can.Message) -> None:
        self.msg = msg

    def stop(self) -> None:
        self._timer.cancel()


class SimBus(can.BusABC):
    """One node's python-can bus on a :class:`SimChannel` (receives every frame but its own)."""

    def __init__(self, channel: SimChannel, name: str = "sim", **kwargs: Any) -> None:
        self.channel = channel
        self.channel_info = f"simulated {channel.name} ({name})"
        self.name = name
        self.closed = False
        self.down = False                 # fault injection: the bus connection is gone
        self._queue: deque[can.Message] = deque()
        self._attached: _Attached | None = None
        super().__init__(channel=channel.name, **kwargs)
        channel.buses.append(self)

    sends_many = True            # devices.deviceset.send_frames hands over raw (id, payload) pairs

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.closed or self.down:
            raise can.CanOperationError(f"{self.channel_info}: the bus is down")
        self.channel.offer(self, msg)

    def send_many(self, frames) -> None:
        """Standard-id frames ``(cob_id, data)`` back to back, as one write."""
        if self.closed or self.down:
            raise can.CanOperationError(f"{self.channel_info}: the bus is down")
        offer = self.channel.offer_raw
        for cob, data in frames:
            offer(self, cob, False, bytes(data))

    def _receive(self, msg: can.Message) -> None:
        if self.closed or self.down:         # a lost connection receives nothing
            return
        att = self._attached
        if att is not None:
            for listener in att.listeners:
                listener.on_message_received(msg)
        else:
            self._queue.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame; waits (runs the clock) up to ``timeout`` s of virtual time, or until
        the clock has nothing left to run (None: no limit)."""
        if self.down:
            raise can.CanOperationError(f"{self.channel_info}: the bus is down")
        q = self._queue
        if not q and (timeout is None or timeout > 0.0):
            clock = self.channel.clock
            end = clock.now_s + timeout if timeout is not None else float("inf")
            if end == float("inf"):
                while not q and clock.next_event_s() is not None:
                    clock.run_until(clock.next_event_s(), lambda: bool(q))
            else:
                clock.run_until(end, lambda: bool(q))
        return q.popleft() if q else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self._queue.popleft() if self._queue else None), False

    def attach(self, listeners: Sequence[Any]) -> _Attached:
        """Hand each frame, as it is delivered, to ``listeners`` (python-can ``Listener`` s);
        what was queued goes to them first."""
        att = self._attached = _Attached(self, list(listeners))
        while self._queue:
            msg = self._queue.popleft()
            for listener in att.listeners:
                listener.on_message_received(msg)
        return att

    def _send_periodic_internal(self, msgs, period: float, duration: float | None = None, autostart: bool = True,
                                modifier_callback=None) -> _PeriodicTask:
        msg = msgs[0] if isinstance(msgs, (list, tuple)) else msgs
        return _PeriodicTask(self, msg, period)

    def shutdown(self) -> None:
        self.closed = True
        if self in self.channel.buses:
            self.channel.buses.remove(self)
        super().shutdown()
