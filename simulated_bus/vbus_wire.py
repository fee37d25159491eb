"""Driving the channels' wires from the virtual bus's loop: offering each frame to its
channel's :class:`simulated_bus.wire.Wire`, the next time the loop must wake for a wire, the
frames a SYNC sends from the clients' transmit mailboxes, and delivering the frames whose
time on the wire has ended, stamped with that end time.

The wire model itself (arbitration order, bit time, its queue bound) is
:mod:`simulated_bus.wire`; this module only feeds it and fans out what it returns. The
worst-case bits of a frame (:data:`BITS`) are what the wire takes and what the load figure
counts, with or without wire time.

**Delivery in bursts.** A frame is never delivered before the end of its time on the wire, and
it carries that end as its stamp. Frames that follow each other back to back on the wire (a
device's TPDOs answering one SYNC, the master's RPDOs) are delivered together when the wire
falls idle after them, and at the latest once the oldest of them has waited ``hold_s`` (a
flood that never lets the wire fall idle is delivered every ``hold_s``): a receiver gets a
cycle's burst in one read instead of one wake-up per frame, and the last frame (the one it
waits for) leaves the moment it ends, as before. With ``split``, in two parts: those done
when the burst's last frame starts on the wire, then that frame at its end (one more
wake-up for every receiver, who handles the others while the last is on the wire: a shorter
path from the last frame to an answer, for more CPU). ``hold_s`` 0: each frame at its own end.
The wire model is exact however seldom it is advanced (:meth:`Wire.advance`), so the loop
wakes only when it delivers.

**Transmit mailboxes.** A client may leave frames with the bus to be sent when a trigger frame
(a SYNC) ends on the wire, as a CANopen device's controller sends a synchronous TPDO prepared
before the SYNC: ``< arm TRIG NOT_BEFORE NOT_AFTER ID HEXDATA >`` (ids ``%03X``, standard
only; the window in the stamps' time, s since the epoch, ``SECS.USECS``; HEXDATA two hex
digits a byte, ``-`` for none), one frame a line; ``< disarm TRIG >`` forgets them. At the end
of a trigger frame on the wire, the frames armed for it whose window holds the trigger's stamp
arrive on the wire at that instant (through the fault rules, from the client that armed them),
those whose window has passed are dropped, the others wait; the trigger frame reaches that
client as ``< fired TRIG SECS.USECS HEXDATA >`` instead of ``< frame ... >``, so that it knows
its answer went out. A frame armed after the end of a trigger its window holds, when that
trigger sent nothing of this client's, goes on the wire at once (a device answering late): a
client that sent its arm before it saw the trigger knows its answer goes out. Only this
project's client (:mod:`devices.socketcand`) arms; python-can's never sees a ``fired`` line.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from devices.busload import frame_bits
from simulated_bus.vbus_fanout import Channel, Client
from simulated_bus.vbus_protocol import fired_line, frame_line, stamp
from simulated_bus.wire import Wire

__all__ = ["BITS", "Deliver", "advance_wires", "next_wire_due", "offer"]

#: worst-case stuffed bits of a data frame: ``BITS[extended][length]``
BITS = (tuple(frame_bits(n, False) for n in range(9)), tuple(frame_bits(n, True) for n in range(9)))

#: what the server does with a batch of frame lines of one sender: (sender, channel, lines, bits, extended,
#: lines instead for some receivers)
Deliver = Callable[..., None]


def offer(wire: Wire, t_s: float, key: int, src: Client | None, id_hex: bytes, data_hex: bytes,
          n: int, ext: int) -> None:
    """Put one frame of ``src`` (None: the bus itself) on ``wire``, arrived at monotonic ``t_s``.

    ``key`` is its arbitration key, ``n`` its length in bytes, ``ext`` 1 if extended.
    """
    wire.offer(t_s, key, BITS[ext][n], (src, id_hex, data_hex, n, ext))


def next_wire_due(channels: Iterable[Channel], now: float, timeout: float, hold_s: float = 0.0,
                  split: bool = False) -> float:
    """``timeout`` (s from ``now``), shortened to the next time the loop must advance a wire:
    with ``hold_s`` 0 the next end or start of a frame; else the next delivery (the wire
    falling idle, the oldest undelivered frame's ``hold_s``, and with ``split`` the start of
    a burst's last frame)."""
    for ch in channels:
        w = ch.wire
        if hold_s <= 0.0:
            due = w.next_due_s()
        else:
            due = w.idle_at_s()
            first = ch.held[0][0] if ch.held else (w.inflight[0][0] if w.inflight else None)
            if first is not None and (due is None or first + hold_s < due):
                due = first + hold_s
            if split and first is not None and due is not None:      # the burst's last frame starts: the rest goes
                t = w.last_start_s()
                if t is not None and t > now and t < due and first <= t:
                    due = t
        if due is not None and due - now < timeout:
            timeout = due - now
    return timeout


def advance_wires(channels: Iterable[Channel], now: float, wall_off_s: float, deliver: Deliver,
                  hold_s: float = 0.0, split: bool = False) -> None:
    """Run every wire up to monotonic ``now`` and deliver what is due (module docstring), each
    frame stamped with the end of its time on the wire (``wall_off_s`` turns monotonic into
    wall-clock time); consecutive frames of one sender go out as one batch (the order is the
    wire's)."""
    for ch in channels:
        w = ch.wire
        done = w.advance(now)
        held = ch.held
        if done:
            held.extend(done)
        if not held:
            continue
        if hold_s > 0.0 and (w.pending or w.arrivals or (not split and w.inflight)) and now - held[0][0] < hold_s:
            continue                           # the burst goes on: delivered when the wire falls idle
        ch.held = []
        fired = ch.fired
        probe = ch.probe
        src = held[0][1][0]
        frames: list[bytes] = []
        variants: dict[Client, list[bytes]] | None = None
        bits = n_ext = 0
        for t_end, item in held:
            c, idb, hexb, n, ext = item
            if c is not src:
                deliver(src, ch, frames, bits, n_ext, variants)
                src, frames, bits, n_ext, variants = c, [], 0, 0, None
            ts = stamp(t_end + wall_off_s)
            line = frame_line(idb, ts, hexb)
            if probe is not None and not ext:
                probe.feed(int(idb, 16), t_end + wall_off_s)
            who = fired.pop(id(item), None) if fired else None
            if who:                            # their mailbox answered this frame: they hear it as fired
                alt = fired_line(idb, ts, hexb)
                if variants is None:
                    variants = {}
                for r in who:
                    if r not in variants:
                        variants[r] = list(frames)
                for r, v in variants.items():
                    v.append(alt if r in who else line)
            elif variants:
                for v in variants.values():
                    v.append(line)
            frames.append(line)
            bits += BITS[ext][n]
            n_ext += ext
        deliver(src, ch, frames, bits, n_ext, variants)
