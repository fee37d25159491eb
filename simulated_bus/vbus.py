"""The cross-process virtual CAN bus: a socketcand-compatible TCP server.

Where the kernel has no SocketCAN (no ``vcan0``), processes share a CAN bus
through this server. It speaks the socketcand ASCII protocol, so python-can's
stock ``socketcand`` interface and every python-can tool attach unchanged::

    can.Bus(interface="socketcand", host="127.0.0.1", port=29536, channel="vcan0")
    python -m can.logger -i socketcand --bus-kwargs host=127.0.0.1 port=29536 -c vcan0
    python -m can.viewer -i socketcand --bus-kwargs host=127.0.0.1 port=29536 -c vcan0
    python -m can.player -i socketcand --bus-kwargs host=127.0.0.1 port=29536 -c vcan0 run.asc

(``--bus-kwargs`` swallows every word after it: put it before ``-c`` and the file.)
Pass ``tcp_tune=True`` to ``can.Bus`` for lower latency (TCP_NODELAY on the
client; the server already sets TCP_NODELAY and answers with quick ACKs).

Knows nothing of what frames mean: it moves them between processes.

Protocol (what python-can 4.6's client does, matched exactly):

* on connect the server sends ``< hi >``; the client sends ``< open CH >``,
  the server answers ``< ok >``; the client sends ``< rawmode >``, the server
  answers ``< ok >``. The client reads each answer with a single ``recv`` and
  compares it exactly, so nothing may follow an ``< ok >`` in the same read:
  frames for a new raw client are held ``hold_s`` (default 50 ms) after its
  rawmode ``< ok >`` and then delivered (held, not dropped).
* the client sends ``< send ID DLC b0 b1 ... >`` (``ID`` ``%03X`` standard or
  ``%08X`` extended; 1-3 hex digits are taken as standard, 4-8 as extended);
  the server sends every *other* raw client on the same channel
  ``< frame ID SECS.USECS HEXDATA >`` with the server's receive time
  (``time.time()``); the ID's length (3 or 8) tells standard from extended; an
  empty payload gives two spaces before ``>``.
* ``< echo >`` is answered with ``< echo >`` (as socketcand does).
* extension: ``< stats >`` sent instead of ``< open CH >`` is answered with one
  line of JSON (what :meth:`VirtualBusServer.stats` returns) and the server
  closes the connection; :func:`query_stats` and ``--query`` use it.

Robustness: every client has a bounded send queue (``queue_frames``); frames
that do not fit are dropped and counted for that client, so a slow, stalled or
dead client never stalls the others. A malformed line is counted (per client
and in total) and rejected: during the handshake with an ``< error ... >``
answer, in raw mode silently (an ``< error >`` line would make python-can's
client raise). A line longer than ``MAX_LINE`` bytes is discarded up to its
``>`` and counted once. Abrupt disconnects (RST, SIGKILL) close that client.

When the server stops, python-can's client does not notice in ``recv`` (which
keeps returning None on the closed socket until its timeout); its next ``send``
after the close fails.

Statistics per channel (:meth:`VirtualBusServer.stats`, ``--stats-interval``,
``--query``): frames and bits in total and per second over the last second,
and the load in % of the nominal bitrate (default 1 Mbit/s) with worst-case
bit stuffing (:func:`frame_bits`).

python-can's socketcand client logs a warning ("Got incomplete message") every
time a ``recv`` ends inside a frame, which under load is most reads. Processes
that use it should call :func:`quiet_socketcand_logger` (this module's
helpers, the tests and the benches do); the logger is named after the module,
``can.interfaces.socketcand.socketcand``.

The server is one ``selectors`` loop in a background thread (no asyncio: less
overhead per frame); per received chunk it parses every complete line, stamps
the batch once and appends the joined batch to each receiver's queue, so the
cost per frame is a few microseconds. It binds 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import logging
import selectors
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

from devices.busload import (
    frame_bits,  # worst-case bits of a frame: one definition for gateway and bus
)
from simulated_bus.faults import BusFaults
from simulated_bus.vbus_client import DEFAULT_BITRATE, DEFAULT_HOST, DEFAULT_PORT, GREETING, query_stats
from simulated_bus.wire import Wire, arbitration_key

__all__ = [
    "DEFAULT_BITRATE",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "DEFAULT_QUEUE_FRAMES",
    "SOCKETCAND_LOGGER",
    "VirtualBusServer",
    "add_arguments",
    "frame_bits",
    "main",
    "quiet_socketcand_logger",
    "run",
]

DEFAULT_QUEUE_FRAMES = 32768
DEFAULT_HOLD_S = 0.05
MAX_LINE = 512           # longest accepted line, bytes (a full 8-byte send is ~40)
RECV_BYTES = 262144      # one recv per readable client per loop turn
SEND_COALESCE = 262144   # join queued chunks up to this size before one send()
SNAPSHOT_S = 0.25        # statistics snapshot period
SNAPSHOT_KEEP = 41       # 10 s of snapshots
CLOSED_KEEP = 64         # closed clients whose final counters stats() still reports

#: python-can's socketcand client logger (named after its module).
SOCKETCAND_LOGGER = "can.interfaces.socketcand.socketcand"

_log = logging.getLogger(__name__)


def _set_timer_slack_ns(ns: int) -> None:
    """prctl(PR_SET_TIMERSLACK) for the calling thread (Linux; elsewhere nothing)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, ctypes.c_ulong(ns), 0, 0, 0)   # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


def quiet_socketcand_logger(level: int = logging.ERROR) -> None:
    """Lower python-can's socketcand client logger to ``level`` (default ERROR).

    Its "Got incomplete message => waiting for more data" warning fires whenever a
    ``recv`` ends inside a frame, i.e. on most reads under load, and with no logging
    configured Python's last-resort handler prints every one to stderr.
    ``can.socketcand`` is set too, in case a python-can version names it so.
    """
    for name in (SOCKETCAND_LOGGER, "can.socketcand"):
        logging.getLogger(name).setLevel(level)


_BITS = (tuple(frame_bits(n, False) for n in range(9)), tuple(frame_bits(n, True) for n in range(9)))
_HEX = b"0123456789abcdefABCDEF"
# data-byte token (1-2 hex digits, either case) -> two upper-case hex digits
_BYTE: dict[bytes, bytes] = {}
for _i in range(256):
    _out = b"%02X" % _i
    for _t in {b"%x" % _i, b"%X" % _i, b"%02x" % _i, _out}:
        _BYTE[_t] = _out
_DLC = {b"%d" % n: n for n in range(9)}
_DLC.update({b"0%d" % n: n for n in range(9)})

_QUICKACK = getattr(socket, "TCP_QUICKACK", None)   # Linux

_HI = GREETING
_OK = b"< ok >"
_ECHO = b"< echo >"

_ST_HI, _ST_OPEN, _ST_RAW, _ST_CLOSING = 0, 1, 2, 3
_STATE_NAMES = {_ST_HI: "handshake", _ST_OPEN: "open", _ST_RAW: "raw", _ST_CLOSING: "closing"}


class _Channel:
    __slots__ = ("bits", "clients", "frames", "frames_ext", "name", "snaps", "wire")

    def __init__(self, name: str, t0: float, wire: Wire | None = None) -> None:
        self.name = name
        self.wire = wire                    # None: no wire time (frames go out as they come)
        self.clients: list[_Client] = []   # raw clients, in join order
        self.frames = 0
        self.bits = 0
        self.frames_ext = 0
        self.snaps: deque[tuple[float, int, int]] = deque([(t0, 0, 0)], maxlen=SNAPSHOT_KEEP)


class _Client:
    __slots__ = (
        "channel",
        "cid",
        "close_after_flush",
        "discarding",
        "drops",
        "fd",
        "frames_in",
        "frames_out",
        "hold_until",
        "inbuf",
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
        self.state = _ST_HI
        self.channel: _Channel | None = None
        self.inbuf = b""
        self.discarding = False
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
        return {"id": self.cid, "peer": self.peer, "state": _STATE_NAMES[self.state],
                "channel": self.channel.name if self.channel else None,
                "frames_in": self.frames_in, "frames_out": self.frames_out,
                "drops": self.drops, "malformed": self.malformed, "queued": self.pending,
                "connected_s": round(time.time() - self.since, 3)}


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
    wire (beyond it they are dropped and counted). Off, frames are delivered as fast as
    the sockets allow (throughput tests).
    Use as a context manager, or :meth:`start` / :meth:`stop`.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0,
                 channels: Sequence[str] | str = ("vcan0",), bitrate: int = DEFAULT_BITRATE,
                 queue_frames: int = DEFAULT_QUEUE_FRAMES, hold_s: float = DEFAULT_HOLD_S,
                 sndbuf: int | None = None, max_clients: int = 64, wire_time: bool = True) -> None:
        if isinstance(channels, str):
            channels = [c for c in channels.split(",")]
        channels = [c.strip() for c in channels]
        if not channels or any(not c or any(ch.isspace() or ch in "<>" for ch in c) for c in channels):
            raise ValueError(f"channel names must be non-empty, without spaces or <>: {channels!r}")
        if len(set(channels)) != len(channels):
            raise ValueError(f"duplicate channel names: {channels!r}")
        if bitrate <= 0:
            raise ValueError(f"bitrate {bitrate} must be > 0")
        if queue_frames < 1:
            raise ValueError(f"queue_frames {queue_frames} must be >= 1")
        self.host = host
        self.port = port
        self.channel_names = tuple(channels)
        self.bitrate = int(bitrate)
        self.queue_frames = int(queue_frames)
        self.hold_s = float(hold_s)
        self.sndbuf = sndbuf
        self.max_clients = int(max_clients)
        self.wire_time = bool(wire_time)
        self._wall_off = time.time() - time.monotonic()   # monotonic -> wall clock, for frame stamps
        self._lsock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._lock = threading.Lock()      # guards snapshots and the client table for stats()
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._clients: dict[int, _Client] = {}
        self._channels: dict[bytes, _Channel] = {}
        self._idcache: dict[bytes, tuple[bytes, int, int]] = {}   # token -> (id, extended, arbitration key)
        self._next_id = 1
        self._t0 = time.monotonic()
        self._accepted = 0
        self._disconnects = 0
        self._rejected = 0
        self._malformed_closed = 0         # malformed / drops of clients already gone
        self._drops_closed = 0
        self._error: BaseException | None = None
        self.faults = BusFaults()          # fault rules (``< fault JSON >``; simulated_bus.faults)
        self._delayed: list[tuple[float, int, _Channel, bytes, int, bytes, _Client | None]] = []
        self._delay_seq = 0
        self._closed_info: deque[dict[str, Any]] = deque(maxlen=CLOSED_KEEP)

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
        self._t0 = time.monotonic()
        self._channels = {n.encode(): _Channel(n, self._t0, Wire(self.bitrate, self.queue_frames)
                                               if self.wire_time else None)
                          for n in self.channel_names}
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
        chans: dict[str, Any] = {}
        with self._lock:
            clients = [c.info() for c in self._clients.values()]
            closed = list(self._closed_info)
            for ch in self._channels.values():
                frames, bits = ch.frames, ch.bits
                t_ref, f_ref, b_ref = ch.snaps[0]
                for t, f, b in ch.snaps:
                    if t <= now - window_s:
                        t_ref, f_ref, b_ref = t, f, b
                    else:
                        break
                dt = max(now - t_ref, 1e-9)
                bits_s = (bits - b_ref) / dt
                up = max(now - self._t0, 1e-9)
                chans[ch.name] = {
                    "frames": frames, "bits": bits, "frames_ext": ch.frames_ext,
                    "frames_s": round((frames - f_ref) / dt, 1), "bits_s": round(bits_s, 1),
                    "load_pct": round(100.0 * bits_s / self.bitrate, 3),
                    "mean_frames_s": round(frames / up, 1),
                    "mean_load_pct": round(100.0 * bits / up / self.bitrate, 3),
                    "clients": len(ch.clients),
                }
                if ch.wire is not None:
                    chans[ch.name]["wire"] = ch.wire.stats()
        return {
            "host": self.host, "port": self.port, "bitrate": self.bitrate, "wire_time": self.wire_time,
            "uptime_s": round(now - self._t0, 3), "window_s": window_s,
            "queue_frames": self.queue_frames, "channels": chans, "clients": clients,
            "accepted": self._accepted, "disconnects": self._disconnects, "rejected": self._rejected,
            "malformed": self._malformed_closed + sum(c["malformed"] for c in clients),
            "drops": self._drops_closed + sum(c["drops"] for c in clients)
            + sum(ch.wire.drops for ch in self._channels.values() if ch.wire is not None),
            "closed_clients": closed,
            "faults": {"active": self.faults.active, "commands": self.faults.commands,
                       "refused": self.faults.refused, "injected": self.faults.injected,
                       "dropped": self.faults.dropped, "delayed": self.faults.delayed},
        }

    # ----------------------------------------------------------------- the loop
    def _run(self) -> None:
        # select(2) takes its timeout in microseconds (epoll and poll round up to whole
        # milliseconds): delayed frames (fault injection) leave when they are due, and the
        # wire's frames at the end of their time on the wire. The kernel's default timer
        # slack (50 us for a normal thread) would add up to that to every wake-up: 1 us here.
        _set_timer_slack_ns(1000)
        sel = selectors.SelectSelector()
        self._sel = sel
        sel.register(self._lsock, selectors.EVENT_READ, None)
        sel.register(self._wake_r, selectors.EVENT_READ, False)
        held: list[_Client] = []
        self._held = held
        dirty: set[_Client] = set()
        self._dirty = dirty
        next_snap = time.monotonic() + SNAPSHOT_S
        try:
            while not self._stopping:
                now = time.monotonic()
                timeout = next_snap - now
                if held:
                    timeout = min(timeout, min(c.hold_until for c in held) - now)
                if self._delayed:
                    timeout = min(timeout, self._delayed[0][0] - now)
                if self.faults.active:
                    nd = self.faults.next_due(now)
                    if nd is not None:
                        timeout = min(timeout, nd)
                if self.wire_time:
                    for ch in self._channels.values():
                        due = ch.wire.next_due_s()
                        if due is not None and due - now < timeout:
                            timeout = due - now
                events = sel.select(max(timeout, 0.0))
                for key, mask in events:
                    c = key.data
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
                            if mask & selectors.EVENT_READ and c.state != _ST_CLOSING:
                                self._on_readable(c)
                            if mask & selectors.EVENT_WRITE and c.state != _ST_CLOSING:
                                dirty.add(c)
                        except Exception:     # one client's trouble never stops the bus
                            _log.exception("vbus: client %s: unexpected error, closing it", c.peer)
                            self._close(c)
                now = time.monotonic()
                if self._delayed or self.faults.active:
                    self._release_faulty(now)
                if self.wire_time:
                    self._advance_wires(time.monotonic())
                if held:
                    for c in [c for c in held if c.hold_until <= now]:
                        held.remove(c)
                        c.hold_until = 0.0
                        dirty.add(c)
                if dirty:
                    for c in list(dirty):
                        if c.state != _ST_CLOSING:
                            try:
                                self._flush(c)
                            except Exception:
                                _log.exception("vbus: client %s: unexpected error, closing it", c.peer)
                                self._close(c)
                    dirty.clear()
                if now >= next_snap:
                    self._wall_off = time.time() - time.monotonic()
                    with self._lock:
                        for ch in self._channels.values():
                            ch.snaps.append((now, ch.frames, ch.bits))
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
                self._rejected += 1
                with contextlib.suppress(OSError):
                    sock.send(b"< error too many clients >")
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
            c = _Client(sock, self._next_id, f"{addr[0]}:{addr[1]}")
            self._next_id += 1
            self._accepted += 1
            with self._lock:
                self._clients[c.fd] = c
            self._sel.register(sock, selectors.EVENT_READ, c)
            try:
                sock.send(_HI)   # a fresh socket's buffer is empty: this never blocks
            except OSError:
                self._close(c)

    def _close(self, c: _Client, count: bool = True) -> None:
        if c.state == _ST_CLOSING:
            return
        c.state = _ST_CLOSING
        with contextlib.suppress(Exception):
            self._sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()
        with self._lock:
            self._clients.pop(c.fd, None)
            if c.channel is not None and c in c.channel.clients:
                c.channel.clients.remove(c)
            self._malformed_closed += c.malformed
            self._drops_closed += c.drops
            if c.channel is not None:
                info = c.info()
                info["state"] = "closed"
                info["queued"] = 0
                self._closed_info.append(info)
        if c in self._held:
            self._held.remove(c)
        c.out.clear()
        c.pending = 0
        if count:
            self._disconnects += 1

    def _reply(self, c: _Client, msg: bytes) -> None:
        c.out.append((msg, 0))
        self._dirty.add(c)

    def _on_readable(self, c: _Client) -> None:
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
        data = c.inbuf + chunk if c.inbuf else chunk
        if c.discarding:
            i = data.find(b">")
            if i < 0:
                c.inbuf = b""
                return
            data = data[i + 1:]
            c.discarding = False
        parts = data.split(b">")
        rest = parts.pop()
        if len(rest) > MAX_LINE:
            rest = b""
            c.discarding = True
            c.malformed += 1
        c.inbuf = rest
        if c.state == _ST_RAW or c.state == _ST_OPEN:
            self._on_lines(c, parts)
        else:
            for i, p in enumerate(parts):
                self._on_handshake_line(c, p)
                if c.close_after_flush:
                    return
                if c.state != _ST_HI:        # opened: the rest goes the raw path
                    if c.state in (_ST_OPEN, _ST_RAW):
                        self._on_lines(c, parts[i + 1:])
                    return

    def _split_line(self, c: _Client, p: bytes) -> list[bytes] | None:
        """Tokens of one ``< ... `` segment (the ``>`` already removed), or None."""
        i = p.find(b"<")
        if i != 0:
            if i < 0:
                if p.strip():
                    c.malformed += 1
                return None
            if p[:i].strip():
                c.malformed += 1     # garbage before the '<': count it, keep the command
        toks = p[i + 1:].split()
        if not toks:
            c.malformed += 1
            return None
        return toks

    def _on_handshake_line(self, c: _Client, p: bytes) -> None:
        toks = self._split_line(c, p)
        if toks is None:
            return
        cmd = toks[0]
        if cmd == b"open" and len(toks) == 2:
            ch = self._channels.get(toks[1])
            if ch is None:
                c.malformed += 1
                self._reply(c, b"< error unknown channel " + toks[1][:64].replace(b"<", b"").replace(b">", b"") + b" >")
                return
            c.channel = ch
            c.state = _ST_OPEN
            self._reply(c, _OK)
        elif cmd == b"stats" and len(toks) == 1:
            self._reply(c, json.dumps(self.stats()).encode() + b"\n")
            c.close_after_flush = True   # closed once the answer is out
            c.inbuf = b""
            self._flush(c)
        elif cmd == b"echo" and len(toks) == 1:
            self._reply(c, _ECHO)
        elif cmd == b"fault" and len(toks) >= 2:
            raw = p[p.find(b"fault") + 5:].strip()
            try:
                obj = json.loads(raw.decode("utf-8"))
            except (ValueError, UnicodeDecodeError) as exc:
                self.faults.refused += 1
                ans = {"ok": False, "error": f"command: not JSON: {exc}"}
            else:
                ans = self._fault_command(obj)
            self._reply(c, json.dumps(ans).encode() + b"\n")
            c.close_after_flush = True
            c.inbuf = b""
            self._flush(c)
        else:
            c.malformed += 1
            self._reply(c, b"< error unknown command >")

    def _on_lines(self, c: _Client, parts: list[bytes]) -> None:
        ch = c.channel
        frames: list[bytes] = []
        bits = 0
        n_ext = 0
        ts = b""
        idcache = self._idcache
        BYTE = _BYTE
        wire = ch.wire if ch is not None else None
        t_arr = time.monotonic() if wire is not None else 0.0
        for p in parts:
            if p.startswith(b"< send "):
                toks = p[2:].split()
            else:
                toks = self._split_line(c, p)
                if toks is None:
                    continue
            cmd = toks[0]
            if cmd == b"send":
                if len(toks) < 3:
                    c.malformed += 1
                    continue
                idt = idcache.get(toks[1])
                if idt is None:
                    idt = self._parse_id(toks[1])
                    if idt is None:
                        c.malformed += 1
                        continue
                n = _DLC.get(toks[2])
                if n is None or len(toks) != 3 + n:
                    c.malformed += 1
                    continue
                try:
                    hexb = b"".join([BYTE[t] for t in toks[3:]])
                except KeyError:
                    c.malformed += 1
                    continue
                idb, ext, key = idt
                if self.faults.active and not ext:
                    r = self.faults.filter(ch.name, int(idb, 16), hexb, time.monotonic())
                    if r is None:
                        continue
                    due, hexb = r
                    n = len(hexb) // 2
                    if due:
                        self._delay_seq += 1
                        heapq.heappush(self._delayed, (due, self._delay_seq, ch, idb, n, hexb, c))
                        continue
                if wire is not None:
                    wire.offer(t_arr, key, _BITS[ext][n], (c, idb, hexb, n, ext))
                    continue
                if not ts:
                    ts = b"%.6f" % time.time()
                frames.append(b" ".join((b"< frame", idb, ts, hexb, b">")))
                bits += _BITS[ext][n]
                n_ext += ext
            elif cmd == b"rawmode" and len(toks) == 1 and c.state == _ST_OPEN:
                if frames:                     # frames before the mode switch
                    self._fanout(c, ch, frames, bits, n_ext)
                    frames, bits, n_ext = [], 0, 0
                self._reply(c, _OK)
                self._flush(c)
                if c.state == _ST_CLOSING:
                    return
                c.state = _ST_RAW
                c.hold_until = time.monotonic() + self.hold_s
                self._held.append(c)
                with self._lock:
                    ch.clients.append(c)
            elif cmd == b"bcmmode" and len(toks) == 1 and c.state == _ST_OPEN:
                self._reply(c, _OK)
            elif cmd == b"echo" and len(toks) == 1:
                self._reply(c, _ECHO)
            else:
                c.malformed += 1
                if c.state == _ST_OPEN:        # still in the handshake: say so
                    self._reply(c, b"< error unknown command >")
        if frames:
            self._fanout(c, ch, frames, bits, n_ext)

    def _parse_id(self, tok: bytes) -> tuple[bytes, int, int] | None:
        if not tok or tok.strip(_HEX) or len(tok) > 8:
            return None
        v = int(tok, 16)
        if len(tok) <= 3:
            if v > 0x7FF:
                return None
            r = (b"%03X" % v, 0, arbitration_key(v, False))
        else:
            if v > 0x1FFFFFFF:
                return None
            r = (b"%08X" % v, 1, arbitration_key(v, True))
        if len(self._idcache) > 8192:
            self._idcache.clear()
        self._idcache[tok] = r
        return r

    def _fault_command(self, obj: Any) -> dict[str, Any]:
        with self._lock:
            load = {}
            now = time.monotonic()
            for ch in self._channels.values():
                t_ref, _, b_ref = ch.snaps[0]
                for t, _f, b in ch.snaps:
                    if t <= now - 1.0:
                        t_ref, b_ref = t, b
                load[ch.name] = (ch.bits - b_ref) / max(now - t_ref, 1e-9) / self.bitrate
        return self.faults.command(obj, self.channel_names, time.monotonic(), load, self.bitrate)

    def _release_faulty(self, now: float) -> None:
        """Deliver the delayed frames that are due and the frames the fault rules inject."""
        batches: dict[tuple[int, int], tuple[_Channel, _Client | None, list[bytes], list[int]]] = {}
        ts = b"%.6f" % time.time()
        dl = self._delayed
        while dl and dl[0][0] <= now:
            _due, _seq, ch, idb, n, hexb, src = heapq.heappop(dl)
            if ch.wire is not None:
                ch.wire.offer(now, arbitration_key(int(idb, 16), False), _BITS[0][n], (src, idb, hexb, n, 0))
                continue
            b = batches.setdefault((id(ch), id(src)), (ch, src, [], [0]))
            b[2].append(b" ".join((b"< frame", idb, ts, hexb, b">")))
            b[3][0] += _BITS[0][n]
        if self.faults.active:
            by_name = {c.name: c for c in self._channels.values()}
            for name, frames in self.faults.due(now).items():
                ch = by_name[name]
                b = batches.setdefault((id(ch), 0), (ch, None, [], [0]))
                for cob, hexb in frames:
                    if ch.wire is not None:
                        n = len(hexb) // 2
                        ch.wire.offer(now, arbitration_key(cob, False), _BITS[0][n], (None, b"%03X" % cob, hexb, n, 0))
                        continue
                    b[2].append(b" ".join((b"< frame", b"%03X" % cob, ts, hexb, b">")))
                    b[3][0] += _BITS[0][len(hexb) // 2]
        for ch, src, frames, bits in batches.values():
            if frames:
                self._fanout(src, ch, frames, bits[0], 0)

    def _advance_wires(self, now: float) -> None:
        """Deliver every frame whose time on the wire has ended, stamped with its end time;
        consecutive frames of one sender go out as one batch (the order is the wire's)."""
        off = self._wall_off
        for ch in self._channels.values():
            done = ch.wire.advance(now)
            if not done:
                continue
            src = done[0][1][0]
            frames: list[bytes] = []
            bits = n_ext = 0
            for t_end, (c, idb, hexb, n, ext) in done:
                if c is not src:
                    self._fanout(src, ch, frames, bits, n_ext)
                    src, frames, bits, n_ext = c, [], 0, 0
                frames.append(b" ".join((b"< frame", idb, b"%.6f" % (t_end + off), hexb, b">")))
                bits += _BITS[ext][n]
                n_ext += ext
            self._fanout(src, ch, frames, bits, n_ext)

    def _fanout(self, src: _Client | None, ch: _Channel, frames: list[bytes], bits: int, n_ext: int) -> None:
        n = len(frames)
        if src is not None:
            src.frames_in += n
        ch.frames += n
        ch.bits += bits
        ch.frames_ext += n_ext
        blob = None
        qmax = self.queue_frames
        dirty = self._dirty
        for c in ch.clients:
            if c is src:
                continue
            space = qmax - c.pending
            if space >= n:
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

    def _flush(self, c: _Client) -> None:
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
                self._close(c)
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
                self._close(c)


# --------------------------------------------------------------------- command line
def _format_stats(st: dict[str, Any]) -> str:
    rows = []
    for name, ch in st["channels"].items():
        rows.append(f"{name}: {ch['frames_s']:.0f} frames/s, {ch['bits_s'] / 1e3:.1f} kbit/s, "
                    f"load {ch['load_pct']:.1f} % of {st['bitrate'] / 1e3:g} kbit/s, "
                    f"{ch['clients']} clients, {ch['frames']} frames")
    rows.append(f"clients {len(st['clients'])}, drops {st['drops']}, malformed {st['malformed']}, "
                f"disconnects {st['disconnects']}")
    return "; ".join(rows)


DESCRIPTION = ("Cross-process virtual CAN bus: a socketcand-compatible server on loopback. Attach with "
               "python-can: can.Bus(interface='socketcand', host=HOST, port=PORT, channel=CH).")


def add_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``hil bus`` options, onto ``ap`` (a parser or a subparser); see :func:`run`."""
    ap.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default 127.0.0.1; "
                    "0.0.0.0 only if you mean every interface)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0: any free)")
    ap.add_argument("--channels", default="vcan0", help="comma-separated channel names (default vcan0)")
    ap.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE,
                    help="bitrate of every channel, bit/s: the wire time and the load figure (default 1000000)")
    ap.add_argument("--no-wire-time", dest="wire_time", action="store_false",
                    help="deliver frames as fast as the sockets allow, without serialising them at the bitrate "
                         "in arbitration order (throughput tests)")
    ap.add_argument("--stats-interval", type=float, default=0.0, metavar="S",
                    help="print the bus statistics every S seconds (default: never)")
    ap.add_argument("--queue-frames", type=int, default=DEFAULT_QUEUE_FRAMES, metavar="N",
                    help=f"per-client send queue, frames (default {DEFAULT_QUEUE_FRAMES})")
    ap.add_argument("--query", action="store_true",
                    help="print the statistics of the server running at --host/--port as JSON and exit")
    from hil.link.rt import add_rt_argument

    add_rt_argument(ap)
    return ap


def _parser(prog: str = "hil bus") -> argparse.ArgumentParser:
    return add_arguments(argparse.ArgumentParser(prog=prog, description=DESCRIPTION))


def main(argv: Sequence[str] | None = None, prog: str = "hil bus") -> int:
    """``hil bus``: run the virtual bus until SIGINT/SIGTERM (exit 0), or ``--query`` it."""
    return run(_parser(prog).parse_args(argv), prog)


def run(a: argparse.Namespace, prog: str = "hil bus") -> int:
    """Run what :func:`add_arguments` parsed: the server until SIGINT/SIGTERM, or ``--query``.

    Exit codes: 0 stopped cleanly (or query answered), 1 no server to query / the
    loop failed, 2 bad arguments or the address is taken.
    """
    if a.query:
        try:
            print(json.dumps(query_stats(a.host, a.port), indent=2))
        except OSError as exc:
            print(f"{prog}: no server at {a.host}:{a.port}: {exc}", file=sys.stderr)
            return 1
        return 0
    if a.rt_priority:
        from hil.link.rt import apply_rt_priority

        note = apply_rt_priority(a.rt_priority, prog)      # before the server's thread: it inherits it
        if note:
            print(note, file=sys.stderr, flush=True)
    try:
        server = VirtualBusServer(host=a.host, port=a.port, channels=a.channels, bitrate=a.bitrate,
                                  queue_frames=a.queue_frames, wire_time=a.wire_time)
        server.start()
    except (ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    old = {}
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, on_signal)
    try:
        print(f"{prog}: listening on {server.host}:{server.port}, channels {','.join(server.channel_names)}, "
              f"bitrate {server.bitrate} bit/s, wire time {'on' if server.wire_time else 'off'}", flush=True)
        next_print = time.monotonic() + a.stats_interval if a.stats_interval > 0 else None
        while not stop.is_set() and server.running:
            wait = 0.5 if next_print is None else max(0.0, min(0.5, next_print - time.monotonic()))
            stop.wait(wait)
            if next_print is not None and time.monotonic() >= next_print:
                print(_format_stats(server.stats()), flush=True)
                next_print += a.stats_interval
    except KeyboardInterrupt:
        pass
    finally:
        final = server.stats()
        server.stop()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"{prog}: stopped; " + _format_stats(final), flush=True)
    return 0 if server._error is None else 1


if __name__ == "__main__":
    sys.exit(main(prog="python -m simulated_bus.vbus"))
