"""A lean socketcand client (rawmode) for the gateway and the simulated rig.

python-can's stock ``socketcand`` interface talks to the same servers (our virtual
bus, a real socketcand daemon) and stays the one for python-can's tools
(``can.logger``, ``can.player``, ``can.viewer``). The programs of this project use
this one instead, for what a control loop needs of its bus:

- a connection the server closes is an error (:class:`can.CanOperationError`),
  where python-can 4.6's client reads end-of-file as "no frame" and returns at once,
  for ever, so a killed bus looks like silent devices on a busy loop;
- connecting fails at once when nothing listens (python-can's retries for 10 s
  without sleeping, which at real-time priority starves the machine);
- a failed ``send`` raises :class:`can.CanOperationError`, not a bare ``OSError``;
- frames are parsed as bytes, several per read, and :meth:`send_many` writes a
  cycle's frames in one TCP write (the protocol allows back-to-back commands);
- :meth:`SocketcandBus.arm` leaves frames in the virtual bus's transmit mailbox, to be sent
  by the next SYNC on its wire without a round trip to this process, as a CANopen device's
  controller sends a TPDO prepared before the SYNC (``hil bus`` only:
  :mod:`simulated_bus.vbus_wire`); the SYNC that sent them arrives as a :class:`FiredFrame`.

Protocol (socketcand rawmode): server ``< hi >``; client ``< open CH >``; server
``< ok >``; client ``< rawmode >``; server ``< ok >``; then the client sends
``< send ID DLC b0 b1 ... >`` and receives ``< frame ID SECS.USECS HEXDATA >``
(an id of more than 3 hex digits is extended). Anything else the server sends
(``< error ... >``, ``< ok >``) is counted in :attr:`SocketcandBus.other_lines`. The
virtual bus's extensions: ``< arm TRIG NOT_BEFORE NOT_AFTER ID HEXDATA >``,
``< disarm TRIG >``, and ``< fired ID SECS.USECS HEXDATA >`` (a frame line).
"""

from __future__ import annotations

import binascii
import collections
import select
import socket
import threading
import time
from collections.abc import Iterable

import can

__all__ = ["FiredFrame", "SocketcandBus", "format_send"]

_BYTE_SP = tuple(b"%x " % b for b in range(256))     # a data byte of a send command, and its space
_new_message = can.Message.__new__
_IDS: dict[bytes, tuple[int, bool]] = {}            # an ID token of a frame line -> (id, extended)
_unhex = binascii.unhexlify


class FiredFrame(can.Message):
    """A received frame (a SYNC) that sent what this client had armed for it (``< fired ... >``)."""

    __slots__ = ()


def format_send(arbitration_id: int, data: bytes, extended: bool = False) -> bytes:
    """One ``< send ID DLC b0 ... >`` command (id %03X standard, %08X extended)."""
    ident = b"%08X" % arbitration_id if extended else b"%03X" % arbitration_id
    return b"< send %s %d %s>" % (ident, len(data), b"".join([_BYTE_SP[b] for b in data]))


def _message(cls: type, stamp_s: float, can_id: int, extended: bool, data: bytearray, channel: str) -> can.Message:
    """A received data frame, without python-can's constructor (its checks and copies cost more
    than the parse): the fields it would set."""
    m = _new_message(cls)
    m.timestamp, m.arbitration_id, m.is_extended_id, m.data, m.dlc = stamp_s, can_id, extended, data, len(data)
    m.channel, m.is_rx = channel, True
    m.is_remote_frame = m.is_error_frame = m.is_fd = m.bitrate_switch = m.error_state_indicator = False
    return m


class SocketcandBus(can.BusABC):
    """python-can bus over a socketcand server's rawmode.

    :param channel: the server's CAN channel (``vcan0``, ``can0``)
    :param host: server address (default 127.0.0.1)
    :param port: server TCP port
    :param tcp_tune: TCP_NODELAY (lower latency for small frames)
    :param connect_timeout_s: how long to wait for the TCP connection and each
        handshake reply (s); a refused connection fails at once
    """

    fired = 0            # frames received as ``< fired ... >``
    arms = 0             # frames armed (:meth:`arm`)

    def __init__(self, channel: str = "vcan0", host: str = "127.0.0.1", port: int = 29536, tcp_tune: bool = True,
                 connect_timeout_s: float = 2.0, **kwargs) -> None:
        self.channel = channel
        self.channel_info = f"socketcand {channel}@{host}:{port}"
        self._where = f"socketcand {host}:{port} {channel}"
        self.other_lines = 0
        self._send_lock = threading.Lock()   # one command at a time on the socket (heartbeat threads send too)
        self._frames: collections.deque[can.Message] = collections.deque()
        self._buf = b""
        self._closed = False
        try:
            sock = socket.create_connection((host, int(port)), timeout=connect_timeout_s)
        except OSError as exc:
            raise can.CanInitializationError(f"{self._where}: cannot connect: {exc}") from exc
        try:
            if tcp_tune:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock = sock
            self._expect(b"< hi >")
            sock.sendall(f"< open {channel} >".encode("ascii"))
            self._expect(b"< ok >")
            sock.sendall(b"< rawmode >")
            self._expect(b"< ok >")
            sock.settimeout(None)
            self._parse()                     # frames that came with the last reply
        except (OSError, can.CanError) as exc:
            sock.close()
            if isinstance(exc, can.CanError):
                raise
            raise can.CanInitializationError(f"{self._where}: handshake failed: {exc}") from exc
        super().__init__(channel=channel, **kwargs)

    def _expect(self, reply: bytes) -> None:
        """Read one ``< ... >`` reply and compare it; bytes after it stay buffered as frames."""
        while b">" not in self._buf:
            data = self._sock.recv(4096)
            if not data:
                raise can.CanInitializationError(f"{self._where}: closed during the handshake")
            self._buf += data
        end = self._buf.index(b">") + 1
        got, self._buf = self._buf[:end].strip(), self._buf[end:]
        if got != reply:
            raise can.CanInitializationError(f"{self._where}: expected {reply!r}, got {got!r}")

    # ------------------------------------------------------------------ receive

    def _parse(self) -> None:
        """Move every complete ``< frame ... >`` (and ``< fired ... >``) of the buffer to the frame queue."""
        buf = self._buf
        if b">" not in buf:
            if len(buf) > 4096:              # no '>' in 4 KiB: not the protocol; drop it
                self.other_lines += 1
                self._buf = b""
            return
        segs = buf.split(b">")
        rest = segs.pop()
        frames, channel = self._frames, self.channel
        bad = 0
        for line in segs:
            lt = line.find(b"<")
            parts = line[lt + 1:].split() if lt >= 0 else ()
            if len(parts) < 3 or len(parts) > 4:
                bad += 1
                continue
            verb = parts[0]
            if verb == b"frame":
                cls = can.Message
            elif verb == b"fired":
                cls = FiredFrame
                self.fired += 1
            else:
                bad += 1
                continue
            try:
                ident = _IDS.get(parts[1])
                if ident is None:
                    if len(_IDS) > 4096:
                        _IDS.clear()
                    ident = _IDS[parts[1]] = (int(parts[1], 16), len(parts[1]) > 3)
                frames.append(_message(cls, float(parts[2]), ident[0], ident[1],
                                       bytearray(_unhex(parts[3])) if len(parts) > 3 else bytearray(), channel))
            except (ValueError, binascii.Error):
                bad += 1
        if bad:
            self.other_lines += bad
        self._buf = rest
        if len(rest) > 4096:                 # no '>' in 4 KiB: not the protocol; drop it
            self.other_lines += 1
            self._buf = b""

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._frames:
            return self._frames.popleft(), False
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if end is None else max(end - time.monotonic(), 0.0)
            try:
                ready, _, _ = select.select((self._sock,), (), (), wait)
                if not ready:
                    return None, False
                data = self._sock.recv(65536)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"{self._where}: receive failed: {exc}") from exc
            if not data:
                raise can.CanOperationError(f"{self._where}: connection closed by the server")
            self._buf += data
            self._parse()
            if self._frames:
                return self._frames.popleft(), False
            if end is not None and time.monotonic() >= end:
                return None, False

    # ------------------------------------------------------------------ send

    def _write(self, payload: bytes) -> None:
        try:
            with self._send_lock:
                self._sock.sendall(payload)
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"{self._where}: send failed: {exc}") from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._write(format_send(msg.arbitration_id, bytes(msg.data), msg.is_extended_id))

    def send_many(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Send standard-id frames ``(cob_id, data)`` back to back in one TCP write."""
        self._write(b"".join([format_send(c, d) for c, d in frames]))

    def arm(self, trigger_id: int, not_before_s: float, not_after_s: float,
            frames: Iterable[tuple[int, bytes]]) -> None:
        """Leave standard frames ``(cob_id, data)`` in the virtual bus's transmit mailbox: the
        first frame ``trigger_id`` that ends on its wire with a stamp in ``[not_before_s,
        not_after_s]`` (s since the epoch, the stamps' clock) sends them at that instant, and
        reaches this client as a :class:`FiredFrame`; they are dropped once the window has
        passed. One TCP write. Only ``hil bus`` knows the command (another server ignores it or
        answers with an error line, counted in :attr:`other_lines`)."""
        head = b"< arm %03X %.6f %.6f " % (trigger_id, not_before_s, not_after_s)
        lines = [head + b"%03X %s >" % (c, d.hex().encode() if d else b"-") for c, d in frames]
        self.arms += len(lines)
        self._write(b"".join(lines))

    def disarm(self, trigger_id: int) -> None:
        """Empty this client's mailbox for ``trigger_id``."""
        self._write(b"< disarm %03X >" % trigger_id)

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass
