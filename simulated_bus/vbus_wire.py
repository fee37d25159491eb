"""Driving the channels' wires from the virtual bus's loop: offering each frame to its
channel's :class:`simulated_bus.wire.Wire`, the next time a wire has work, and delivering
the frames whose time on the wire has ended, stamped with that end time.

The wire model itself (arbitration order, bit time, its queue bound) is
:mod:`simulated_bus.wire`; this module only feeds it and fans out what it returns. The
worst-case bits of a frame (:data:`BITS`) are what the wire takes and what the load figure
counts, with or without wire time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from devices.busload import frame_bits
from simulated_bus.vbus_fanout import Channel, Client
from simulated_bus.vbus_protocol import frame_line, stamp
from simulated_bus.wire import Wire

__all__ = ["BITS", "Deliver", "advance_wires", "next_wire_due", "offer"]

#: worst-case stuffed bits of a data frame: ``BITS[extended][length]``
BITS = (tuple(frame_bits(n, False) for n in range(9)), tuple(frame_bits(n, True) for n in range(9)))

#: what the server does with a batch of frame lines of one sender: (sender, channel, lines, bits, extended)
Deliver = Callable[[Client | None, Channel, list[bytes], int, int], None]


def offer(wire: Wire, t_s: float, key: int, src: Client | None, id_hex: bytes, data_hex: bytes,
          n: int, ext: int) -> None:
    """Put one frame of ``src`` (None: the bus itself) on ``wire``, arrived at monotonic ``t_s``.

    ``key`` is its arbitration key, ``n`` its length in bytes, ``ext`` 1 if extended.
    """
    wire.offer(t_s, key, BITS[ext][n], (src, id_hex, data_hex, n, ext))


def next_wire_due(channels: Iterable[Channel], now: float, timeout: float) -> float:
    """``timeout`` (s from ``now``), shortened to the next time one of the wires has work."""
    for ch in channels:
        due = ch.wire.next_due_s()
        if due is not None and due - now < timeout:
            timeout = due - now
    return timeout


def advance_wires(channels: Iterable[Channel], now: float, wall_off_s: float, deliver: Deliver) -> None:
    """Deliver every frame whose time on the wire has ended by monotonic ``now``, stamped with
    its end time (``wall_off_s`` turns monotonic into wall-clock time); consecutive frames of
    one sender go out as one batch (the order is the wire's)."""
    for ch in channels:
        done = ch.wire.advance(now)
        if not done:
            continue
        src = done[0][1][0]
        frames: list[bytes] = []
        bits = n_ext = 0
        for t_end, (c, idb, hexb, n, ext) in done:
            if c is not src:
                deliver(src, ch, frames, bits, n_ext)
                src, frames, bits, n_ext = c, [], 0, 0
            frames.append(frame_line(idb, stamp(t_end + wall_off_s), hexb))
            bits += BITS[ext][n]
            n_ext += ext
        deliver(src, ch, frames, bits, n_ext)
