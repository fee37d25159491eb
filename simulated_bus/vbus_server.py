"""The virtual bus server: its connections and the select loop that serves them, handing
each client's lines to the protocol, the fault rules, the wires and the fan-out.

One ``select`` loop in a background thread (no asyncio, no ``selectors``: less overhead per
wake-up); per received chunk it parses every complete line, stamps the batch once and appends
the joined batch to each receiver's queue, so the cost per frame is a few microseconds. With
wire time on it wakes only to deliver: a burst of frames back to back on the wire goes to each
receiver in one write when the wire falls idle (at most ``burst_hold_s`` after the first of
them ended; :mod:`simulated_bus.vbus_wire`), and a client's transmit mailbox (``< arm ... >``)
is sent by its trigger's end on the wire without a round trip to the client. It binds
127.0.0.1 unless told otherwise.
The mailboxes themselves are :mod:`simulated_bus.vbus_mailbox`; the loop waits with
:mod:`simulated_bus.vbus_poll`.

Frames for a new raw client are held ``hold_s`` (default 50 ms) after its rawmode
``< ok >`` and then delivered (held, not dropped): python-can's client reads the ``< ok >``
with a single ``recv`` and compares it exactly, so nothing may follow it in the same read.
Frames are stamped with the server's receive time (``time.time()``), or with wire time
on, with the end of their time on the wire.

Robustness: a malformed line is counted (per client and in total) and rejected: during the
handshake with an ``< error ... >`` answer, in raw mode silently (an ``< error >`` line
would make python-can's client raise). A line longer than ``MAX_LINE`` bytes is discarded
up to its ``>`` and counted once. Abrupt disconnects (RST, SIGKILL) close that client, and
an unexpected error in one client's handling closes that client only.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import threading
import time
from collections.abc import Sequence
from typing import Any

from hil.core.rt import FRAME_PATH_ABOVE, raise_if_fifo
from simulated_bus.faults import BusFaults
from simulated_bus.vbus_client import DEFAULT_BITRATE, DEFAULT_HOST
from simulated_bus.vbus_fanout import ST_CLOSING, ST_HI, ST_OPEN, ST_RAW, Channel, Client, Fanout, channel_names
from simulated_bus.vbus_faults import FaultRelease
from simulated_bus.vbus_handshake import on_handshake_line, probe_request
from simulated_bus.vbus_mailbox import MAILBOX_MAX, arm, disarm, fire
from simulated_bus.vbus_poll import Poller, set_timer_slack_ns
from simulated_bus.vbus_protocol import (
    ECHO,
    GREETING,
    OK,
    SendReader,
    error_line,
    fault_request,
    frame_line,
    split_segment,
    stamp,
)
from simulated_bus.vbus_stats import SNAPSHOT_S, BusStats, channel_figures
from simulated_bus.vbus_wire import BITS, advance_wires, next_wire_due, offer
from simulated_bus.wire import Wire

__all__ = ["DEFAULT_BURST_HOLD_S", "DEFAULT_HOLD_S", "DEFAULT_QUEUE_FRAMES", "MAILBOX_MAX", "RECV_BYTES",
           "VirtualBusServer"]

DEFAULT_QUEUE_FRAMES = 32768
DEFAULT_HOLD_S = 0.05
DEFAULT_BURST_HOLD_S = 0.001   # a burst's first frame waits at most this long for the rest (wire time on)
RECV_BYTES = 262144      # one recv per readable client per loop turn


_QUICKACK = getattr(socket, "TCP_QUICKACK", None)   # Linux

# the server's log keeps the name of the module users know it by
_log = logging.getLogger("simulated_bus.vbus")


class VirtualBusServer:
    """A socketcand-compatible virtual CAN bus, served from a background thread.

    ``channels`` are the names a client may ``open``; each frame goes to every
    other raw client on its channel. ``port=0`` picks a free port (``.port`` after
    :meth:`start`). ``queue_frames`` bounds each client's send queue (frames beyond
    it are dropped and counted). ``hold_s`` is the pause after a rawmode ``< ok >``
    before frames flow. ``sndbuf`` sets SO_SNDBUF on client sockets (None: the
    kernel's autotuning). ``max_clients`` bounds the connections.

    ``wire_time`` (default on): each channel serialises its frames at ``bitrate`` in
    arbitration order and delivers each at the end of its time on the wire
    (:mod:`simulated_bus.wire`); ``queue_frames`` also bounds the frames waiting for the
    wire (beyond it they are dropped and counted). Frames back to back on the wire are
    delivered together when the wire falls idle, the first at most ``burst_hold_s`` after its
    end (0: each at its own end; ``burst_split``: those done when the burst's last frame starts,
    then that frame); a client's transmit mailbox goes on the wire at its trigger's
    end (:mod:`simulated_bus.vbus_wire`). Off, frames are delivered as fast as
    the sockets allow (throughput tests).
    Use as a context manager, or :meth:`start` / :meth:`stop`.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0,
                 channels: Sequence[str] | str = ("vcan0",), bitrate: int = DEFAULT_BITRATE,
                 queue_frames: int = DEFAULT_QUEUE_FRAMES, hold_s: float = DEFAULT_HOLD_S,
                 sndbuf: int | None = None, max_clients: int = 64, wire_time: bool = True,
                 burst_hold_s: float = DEFAULT_BURST_HOLD_S, burst_split: bool = False) -> None:
        if bitrate <= 0:
            raise ValueError(f"bitrate {bitrate} must be > 0")
        if queue_frames < 1:
            raise ValueError(f"queue_frames {queue_frames} must be >= 1")
        if not 0.0 <= burst_hold_s <= 1.0:
            raise ValueError(f"burst_hold_s {burst_hold_s} must be in 0..1 s")
        self.host = host
        self.port = port
        self.channel_names = channel_names(channels)
        self.bitrate = int(bitrate)
        self.queue_frames = int(queue_frames)
        self.hold_s = float(hold_s)
        self.sndbuf = sndbuf
        self.max_clients = int(max_clients)
        self.wire_time = bool(wire_time)
        self.burst_hold_s = float(burst_hold_s)
        self.burst_split = bool(burst_split)
        self._wall_off = time.time() - time.monotonic()   # monotonic -> wall clock, for frame stamps
        self._lsock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._lock = threading.Lock()      # guards snapshots and the client table for stats()
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._clients: dict[int, Client] = {}
        self._channels: dict[bytes, Channel] = {}
        self._sends = SendReader()
        self._next_id = 1
        self._stats = BusStats(time.monotonic())
        self._error: BaseException | None = None
        self._release = FaultRelease()
        self._out = Fanout(self.queue_frames, self._close)
        self._requests = {b"stats": lambda _p: self.stats(), b"fault": self._fault_request,
                          b"probe": lambda p: probe_request(p, self._channels)}
        self._held: list[Client] = []       # raw clients whose frames are still held

    @property
    def faults(self) -> BusFaults:
        """The bus's fault rules (``< fault JSON >``; :mod:`simulated_bus.faults`)."""
        return self._release.faults

    @property
    def error(self) -> BaseException | None:
        """What crashed the loop thread, or None while it runs or after it stopped cleanly."""
        return self._error

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> VirtualBusServer:
        """Bind, listen and start the loop thread; returns when connections are accepted."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        ls = socket.socket(family, socket.SOCK_STREAM)
        try:
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((self.host, self.port))
            ls.listen(128)
            ls.setblocking(False)
        except BaseException:
            ls.close()
            raise
        self._lsock = ls
        self.port = ls.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        t0 = time.monotonic()
        self._channels = {n.encode(): Channel(n, Wire(self.bitrate, self.queue_frames) if self.wire_time else None)
                          for n in self.channel_names}
        for ch in self._channels.values():
            if ch.wire is not None:
                ch.wire.on_end = lambda t_end, item, ch=ch: fire(ch, t_end, item, self._wall_off, self._release)
        self._stats.restart(t0, self.channel_names)
        self._wall_off = time.time() - time.monotonic()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"vbus:{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the loop, close every client and the listening socket (bounded by ``timeout``)."""
        th = self._thread
        if th is None:
            return
        self._stopping = True
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        th.join(timeout)
        if th.is_alive():    # should not happen; close from here so clients see EOF
            _log.error("vbus loop did not stop within %.1f s; closing sockets", timeout)
            for c in list(self._clients.values()):
                with contextlib.suppress(OSError):
                    c.sock.close()
            with contextlib.suppress(OSError):
                self._lsock.close()
        for s in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                s.close()
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> VirtualBusServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----------------------------------------------------------------- statistics
    def stats(self, window_s: float = 1.0) -> dict[str, Any]:
        """Bus statistics: per channel totals, rates over the last ``window_s`` and load.

        ``channels[name]``: ``frames``, ``bits`` (worst-case stuffed), ``frames_ext``,
        ``frames_s``, ``bits_s``, ``load_pct`` (of ``bitrate``) over the window (at most
        10 s), ``mean_frames_s`` and ``mean_load_pct`` since start, ``clients`` (raw).
        ``clients``: one dict per connection (``peer``, ``channel``, ``state``,
        ``frames_in`` sent by it, ``frames_out`` queued for it, ``drops``, ``malformed``,
        ``queued``). Totals: ``malformed``, ``drops`` (including closed clients),
        ``accepted``, ``disconnects``, ``rejected``.
        """
        now = time.monotonic()
        with self._lock:
            clients = [c.info() for c in self._clients.values()]
            closed = list(self._stats.closed_info)
            chans = self._stats.channels(now, window_s, self._channels.values(), self.bitrate)
        out = self._stats.report(
            now, window_s, host=self.host, port=self.port, bitrate=self.bitrate, wire_time=self.wire_time,
            queue_frames=self.queue_frames, chans=chans, clients=clients, closed=closed,
            wire_drops=sum(ch.wire.drops for ch in self._channels.values() if ch.wire is not None),
            faults=self._release.counters())
        out.update(channel_figures(self._channels.values()))
        out["burst_hold_us"] = round(self.burst_hold_s * 1e6, 1)
        out["burst_split"] = self.burst_split
        return out

    # ----------------------------------------------------------------- the loop
    def _run(self) -> None:
        # select(2) takes its timeout in microseconds (epoll and poll round up to whole
        # milliseconds): delayed frames (fault injection) leave when they are due, and the
        # wire's frames at the end of their time on the wire. The kernel's default timer
        # slack (50 us for a normal thread) would add up to that to every wake-up: 1 us here.
        set_timer_slack_ns(1000)
        raise_if_fifo(FRAME_PATH_ABOVE)    # the wire: above the other simulated devices' bulk work
        sel = Poller()
        self._sel = sel
        sel.register(self._lsock, selectors.EVENT_READ, None)
        sel.register(self._wake_r, selectors.EVENT_READ, False)
        held: list[Client] = []
        self._held = held
        dirty = self._out.attach(sel)
        release = self._release
        deliver = self._out.fanout
        next_snap = time.monotonic() + SNAPSHOT_S
        hold, split = self.burst_hold_s, self.burst_split
        channels = list(self._channels.values())
        try:
            while not self._stopping:
                now = time.monotonic()
                timeout = next_snap - now
                if held:
                    timeout = min(timeout, min(c.hold_until for c in held) - now)
                timeout = release.next_due_s(now, timeout)
                if self.wire_time:
                    timeout = next_wire_due(channels, now, timeout, hold, split)
                events = sel.select(max(timeout, 0.0))
                for c, mask in events:
                    if c is None:
                        try:
                            self._accept()
                        except Exception:
                            _log.exception("vbus: accept failed")
                    elif c is False:
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(4096)
                    else:
                        try:
                            if mask & selectors.EVENT_READ and c.state != ST_CLOSING:
                                self._on_readable(c)
                            if mask & selectors.EVENT_WRITE and c.state != ST_CLOSING:
                                dirty.add(c)
                        except Exception:     # one client's trouble never stops the bus
                            _log.exception("vbus: client %s: unexpected error, closing it", c.peer)
                            self._close(c)
                now = time.monotonic()
                if release.busy:
                    release.release(now, self._channels.values(), deliver)
                if self.wire_time:
                    advance_wires(channels, time.monotonic(), self._wall_off, deliver, hold, split)
                if held:
                    for c in [c for c in held if c.hold_until <= now]:
                        held.remove(c)
                        c.hold_until = 0.0
                        dirty.add(c)
                if dirty:
                    for c in list(dirty):
                        if c.state != ST_CLOSING:
                            try:
                                self._out.flush(c)
                            except Exception:
                                _log.exception("vbus: client %s: unexpected error, closing it", c.peer)
                                self._close(c)
                    dirty.clear()
                if now >= next_snap:
                    self._wall_off = time.time() - time.monotonic()
                    with self._lock:
                        self._stats.snapshot(now, self._channels.values())
                    next_snap = now + SNAPSHOT_S
        except BaseException as exc:   # pragma: no cover - a bug; keep it visible
            self._error = exc
            _log.exception("vbus loop crashed")
        finally:
            for c in list(self._clients.values()):
                self._close(c, count=False)
            with contextlib.suppress(Exception):
                sel.close()
            with contextlib.suppress(OSError):
                self._lsock.close()

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:   # EMFILE and the like: keep serving the others
                _log.warning("vbus accept failed: %s", exc)
                return
            if len(self._clients) >= self.max_clients:
                self._stats.rejected += 1
                with contextlib.suppress(OSError):
                    sock.send(error_line(b"too many clients"))
                sock.close()
                continue
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if _QUICKACK is not None:
                    sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
            if self.sndbuf:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(self.sndbuf))
            c = Client(sock, self._next_id, f"{addr[0]}:{addr[1]}")
            self._next_id += 1
            self._stats.accepted += 1
            with self._lock:
                self._clients[c.fd] = c
            self._sel.register(sock, selectors.EVENT_READ, c)
            try:
                sock.send(GREETING)   # a fresh socket's buffer is empty: this never blocks
            except OSError:
                self._close(c)

    def _close(self, c: Client, count: bool = True) -> None:
        if c.state == ST_CLOSING:
            return
        c.state = ST_CLOSING
        with contextlib.suppress(Exception):
            self._sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()
        with self._lock:
            self._clients.pop(c.fd, None)
            if c.channel is not None and c in c.channel.clients:
                c.channel.clients.remove(c)
            self._stats.client_closed(c)
        if c in self._held:
            self._held.remove(c)
        ch = c.channel
        if ch is not None and ch.mailboxes:    # its mailboxes go with it
            for trig in list(ch.mailboxes):
                ch.mailboxes[trig] = [e for e in ch.mailboxes[trig] if e[0] is not c]
                if not ch.mailboxes[trig]:
                    del ch.mailboxes[trig]
        c.discard_queue()
        if count:
            self._stats.disconnects += 1

    def _on_readable(self, c: Client) -> None:
        try:
            chunk = c.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(c)
            return
        if not chunk:
            self._close(c)
            return
        if _QUICKACK is not None:
            # python-can's client leaves Nagle on: without an immediate ACK its next
            # small send would wait for our delayed ACK (40 ms on Linux).
            try:
                c.sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
            except OSError:
                pass
        parts, bad = c.lines.feed(chunk)
        c.malformed += bad
        if c.state == ST_RAW or c.state == ST_OPEN:
            self._on_lines(c, parts)
        else:
            for i, p in enumerate(parts):
                on_handshake_line(c, p, self._channels, self._out, self._requests)
                if c.close_after_flush:
                    return
                if c.state != ST_HI:        # opened: the rest goes the raw path
                    if c.state in (ST_OPEN, ST_RAW):
                        self._on_lines(c, parts[i + 1:])
                    return

    def _on_lines(self, c: Client, parts: list[bytes]) -> None:
        ch = c.channel
        frames: list[bytes] = []
        bits = 0
        n_ext = 0
        ts = b""
        read_send = self._sends.read
        release = self._release
        faults = release.faults
        wire = ch.wire if ch is not None else None
        t_arr = time.monotonic() if wire is not None else 0.0
        for p in parts:
            toks, bad = split_segment(p)
            if bad:
                c.malformed += bad
            if toks is None:
                continue
            cmd = toks[0]
            if cmd == b"send":
                r = read_send(toks)
                if r is None:
                    c.malformed += 1
                    continue
                idb, ext, key, n, hexb = r
                if faults.active and not ext:
                    hexb = release.filter(ch, c, idb, hexb, time.monotonic())
                    if hexb is None:
                        continue
                    n = len(hexb) // 2
                if wire is not None:
                    offer(wire, t_arr, key, c, idb, hexb, n, ext)
                    continue
                if not ts:
                    t_now = time.time()
                    ts = stamp(t_now)
                if ch.probe is not None and not ext:
                    ch.probe.feed(int(idb, 16), t_now)
                frames.append(frame_line(idb, ts, hexb))
                bits += BITS[ext][n]
                n_ext += ext
            elif cmd == b"rawmode" and len(toks) == 1 and c.state == ST_OPEN:
                if frames:                     # frames before the mode switch
                    self._out.fanout(c, ch, frames, bits, n_ext)
                    frames, bits, n_ext = [], 0, 0
                self._out.reply(c, OK)
                self._out.flush(c)
                if c.state == ST_CLOSING:
                    return
                c.state = ST_RAW
                c.hold_until = time.monotonic() + self.hold_s
                self._held.append(c)
                with self._lock:
                    ch.clients.append(c)
            elif cmd == b"arm" and c.state == ST_RAW:
                r = self._sends.arm(toks)
                if r is None:
                    c.malformed += 1
                elif wire is not None:         # without wire time there is no trigger's end: nothing fires
                    arm(ch, c, r, t_arr, release)
            elif cmd == b"disarm" and c.state == ST_RAW and len(toks) == 2:
                disarm(ch, c, toks[1])
            elif cmd == b"bcmmode" and len(toks) == 1 and c.state == ST_OPEN:
                self._out.reply(c, OK)
            elif cmd == b"echo" and len(toks) == 1:
                self._out.reply(c, ECHO)
            else:
                c.malformed += 1
                if c.state == ST_OPEN:        # still in the handshake: say so
                    self._out.reply(c, error_line(b"unknown command"))
        if frames:
            self._out.fanout(c, ch, frames, bits, n_ext)

    def _fault_request(self, p: bytes) -> dict[str, Any]:
        """``< fault {...} >``: a fault rule command (:class:`simulated_bus.vbus_faults.FaultRelease`)."""
        try:
            obj = fault_request(p)
        except (ValueError, UnicodeDecodeError) as exc:
            return self._release.refuse(f"command: not JSON: {exc}")
        with self._lock:
            load = self._stats.load_last_second(time.monotonic(), self._channels.values(), self.bitrate)
        return self._release.command(obj, self.channel_names, time.monotonic(), load, self.bitrate)
