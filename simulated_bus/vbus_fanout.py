"""Fan-out of frames to the raw clients of a channel: who is on which channel, each client's
bounded send queue, and sending those queues to the sockets.

Every client has a bounded send queue (``queue_frames``); frames that do not fit are dropped
and counted for that client, so a slow, stalled or dead client never stalls the others. A
batch of frames is joined once and the same bytes are queued for every receiver, so the cost
per frame and receiver is an append. The sender of a frame never gets it back.

The owner (:class:`simulated_bus.vbus_server.VirtualBusServer`) runs the select loop: it
marks clients to flush and calls :meth:`Fanout.flush` for them; a client whose socket fails
is handed back to the owner to close.
"""

from __future__ import annotations

import selectors
import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from simulated_bus.vbus_protocol import LineBuffer
from simulated_bus.wire import Wire

__all__ = ["SEND_COALESCE", "ST_CLOSING", "ST_HI", "ST_OPEN", "ST_RAW", "Channel", "Client", "Fanout", "channel_names"]

SEND_COALESCE = 262144   # join queued chunks up to this size before one send()

#: a connection's states: before ``open``, opened, in rawmode, closed (or closing)
ST_HI, ST_OPEN, ST_RAW, ST_CLOSING = 0, 1, 2, 3
_STATE_NAMES = {ST_HI: "handshake", ST_OPEN: "open", ST_RAW: "raw", ST_CLOSING: "closing"}


def channel_names(channels: Sequence[str] | str) -> tuple[str, ...]:
    """The channel names a bus serves (a sequence, or one comma-separated string); raises
    ValueError naming them if one is empty, has a space or ``<>``, or comes twice."""
    if isinstance(channels, str):
        channels = channels.split(",")
    names = [c.strip() for c in channels]
    if not names or any(not c or any(ch.isspace() or ch in "<>" for ch in c) for c in names):
        raise ValueError(f"channel names must be non-empty, without spaces or <>: {names!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate channel names: {names!r}")
    return tuple(names)


class Channel:
    """One channel: its raw clients in join order, its wire, the frames off the wire not yet
    delivered, the clients' transmit mailboxes, and its running totals."""

    __slots__ = ("armed", "bits", "clients", "expired", "fired", "frames", "frames_ext", "held", "last_trigger",
                 "late", "mailboxes", "name", "probe", "wire")

    def __init__(self, name: str, wire: Wire | None = None) -> None:
        self.name = name
        self.wire = wire                    # None: no wire time (frames go out as they come)
        self.clients: list[Client] = []    # raw clients, in join order
        self.frames = 0
        self.bits = 0                       # worst-case stuffed bits of those frames
        self.frames_ext = 0
        self.held: list = []                # (t_end, item) off the wire, waiting for the end of their burst
        # trigger id_hex -> [(client, not_before_s, not_after_s, id_hex, key, length, data_hex)], in arming order
        self.mailboxes: dict[bytes, list[tuple]] = {}
        self.fired: dict[int, list[Client]] = {}   # id() of a trigger frame's item -> clients it sent a mailbox of
        self.armed = 0                      # mailbox frames sent by a trigger
        self.expired = 0                    # mailbox frames dropped: their window passed
        self.late = 0                       # mailbox frames sent on arrival: armed after their trigger's end
        # trigger id_hex -> [stamp of its last end on the wire, clients it sent, clients that armed late for it]
        self.last_trigger: dict[bytes, list] = {}
        self.probe = None                   # a devices.busload.SyncToRpdo fed every delivered frame (< probe >)


class Client:
    """One connection: its socket, protocol state, send queue and counters."""

    __slots__ = (
        "channel",
        "cid",
        "close_after_flush",
        "drops",
        "fd",
        "frames_in",
        "frames_out",
        "hold_until",
        "lines",
        "malformed",
        "out",
        "out_off",
        "peer",
        "pending",
        "since",
        "sock",
        "state",
        "writing",
    )

    def __init__(self, sock: socket.socket, cid: int, peer: str) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.cid = cid
        self.peer = peer
        self.state = ST_HI
        self.channel: Channel | None = None
        self.lines = LineBuffer()                       # the received bytes, cut into lines
        self.out: deque[tuple[bytes, int]] = deque()   # (bytes, frames in it)
        self.out_off = 0                                # bytes of out[0] already sent
        self.pending = 0                                # frames queued, not yet fully sent
        self.hold_until = 0.0
        self.writing = False                            # registered for EVENT_WRITE
        self.frames_in = 0
        self.frames_out = 0                             # frames queued for this client
        self.drops = 0
        self.malformed = 0
        self.since = time.time()
        self.close_after_flush = False

    def info(self) -> dict[str, Any]:
        """This connection's counters and state, as :meth:`VirtualBusServer.stats` lists them."""
        return {"id": self.cid, "peer": self.peer, "state": _STATE_NAMES[self.state],
                "channel": self.channel.name if self.channel else None,
                "frames_in": self.frames_in, "frames_out": self.frames_out,
                "drops": self.drops, "malformed": self.malformed, "queued": self.pending,
                "connected_s": round(time.time() - self.since, 3)}

    def discard_queue(self) -> None:
        """Forget everything queued for this client (it is closed)."""
        self.out.clear()
        self.pending = 0


class Fanout:
    """Queues frames for the receivers of a channel and sends the queues.

    ``queue_frames`` bounds each client's queue. ``close`` is the owner's way to close a
    client whose socket fails. :meth:`attach` gives the select loop's selector (a client
    with bytes left waits for EVENT_WRITE) and starts a fresh set of clients to flush.
    """

    def __init__(self, queue_frames: int, close: Callable[[Client], None]) -> None:
        self.queue_frames = int(queue_frames)
        self.close = close
        self.dirty: set[Client] = set()      # clients with something new to send
        self._sel: selectors.BaseSelector | None = None

    def attach(self, sel: selectors.BaseSelector) -> set[Client]:
        """Use ``sel`` for the write interest; returns the (new, empty) set of clients to flush."""
        self._sel = sel
        self.dirty = set()
        return self.dirty

    def reply(self, c: Client, msg: bytes) -> None:
        """Queue a protocol answer (not a frame: it counts no frame) for ``c``."""
        c.out.append((msg, 0))
        self.dirty.add(c)

    def fanout(self, src: Client | None, ch: Channel, frames: list[bytes], bits: int, n_ext: int,
               variants: dict[Client, list[bytes]] | None = None) -> None:
        """Queue the frame lines ``frames`` (``bits`` in total, ``n_ext`` extended) from ``src``
        (None: the bus itself) for every other raw client of ``ch``, and count them; a client
        in ``variants`` gets its own lines for the same frames instead."""
        n = len(frames)
        if src is not None:
            src.frames_in += n
        ch.frames += n
        ch.bits += bits
        ch.frames_ext += n_ext
        blob = None
        qmax = self.queue_frames
        dirty = self.dirty
        for c in ch.clients:
            if c is src:
                continue
            space = qmax - c.pending
            if space >= n:
                if variants and c in variants:
                    c.out.append((b"".join(variants[c]), n))
                else:
                    if blob is None:
                        blob = b"".join(frames)
                    c.out.append((blob, n))
                c.pending += n
                c.frames_out += n
            else:
                if space > 0:
                    c.out.append((b"".join(frames[:space]), space))
                    c.pending += space
                    c.frames_out += space
                    c.drops += n - space
                else:
                    c.drops += n
            dirty.add(c)

    def flush(self, c: Client) -> None:
        """Send as much of ``c``'s queue as its socket takes now (nothing while it is held)."""
        if c.hold_until:
            return
        out = c.out
        while out:
            if len(out) > 1 and len(out[0][0]) - c.out_off < SEND_COALESCE:
                blob, nf = out.popleft()
                pieces = [blob[c.out_off:] if c.out_off else blob]
                size = len(pieces[0])
                while out and size < SEND_COALESCE:
                    b, k = out.popleft()
                    pieces.append(b)
                    size += len(b)
                    nf += k
                out.appendleft((b"".join(pieces), nf))
                c.out_off = 0
            blob, nf = out[0]
            try:
                sent = c.sock.send(memoryview(blob)[c.out_off:] if c.out_off else blob)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self.close(c)
                return
            if c.out_off + sent >= len(blob):
                out.popleft()
                c.out_off = 0
                c.pending -= nf
                continue
            c.out_off += sent
            break
        if out:
            if not c.writing:
                c.writing = True
                self._sel.modify(c.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, c)
        else:
            if c.writing:
                c.writing = False
                self._sel.modify(c.sock, selectors.EVENT_READ, c)
            if c.close_after_flush:
                self.close(c)
