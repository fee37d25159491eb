"""Where an MRU's bytes come from: a UDP port (a lab or vessel network, or loopback) or a serial
port, each read in its own loop until stopped, handing every read to a callback with the time it
arrived.

UDP: ``--udp HOST:PORT`` binds HOST (127.0.0.1 by default; a non-loopback address only when
allowed, as ``hil dashboard --allow-non-loopback``). A datagram's time is the kernel's arrival
stamp (``SO_TIMESTAMPNS``, Linux), so a reader that was late to run does not shift it; where the
kernel gives none, the time of the read.

Serial: ``--serial DEVICE --baud B`` with pyserial, an optional dependency (``pip install
'heave-hil[serial]'``), imported only here and only then. A read's time is taken when it
returns (a read ends a short pause after the bytes stop: between two frames); the bridge dates
each frame back from it to the frame's first byte, at 10 bits a byte (8N1).

The loops wait at most :data:`POLL_S` for bytes before looking at their stop event: no busy
wait, and a stop is seen within that time.
"""

from __future__ import annotations

import contextlib
import ipaddress
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable

from hil.core.errors import ConfigError

__all__ = ["POLL_S", "SerialReader", "UdpReader", "free_udp_port", "parse_udp_endpoint"]

POLL_S = 0.2
_SO_TIMESTAMPNS = 35        # Linux asm-generic: SO_TIMESTAMPNS_OLD, and SCM_TIMESTAMPNS with it
OnBytes = Callable[[bytes, float, float, bool], None]   # (data, t_read_s, byte_s, datagram)


def parse_udp_endpoint(text: str, allow_non_loopback: bool = False, option: str = "--udp") -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6; ``:PORT`` or ``PORT`` is 127.0.0.1) as (host,
    port); ConfigError naming ``option``: not an address and port, or not loopback unless allowed."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"{option}: {text!r} is not HOST:PORT (port {port_text!r} is not a number)") from None
    if not 1 <= port <= 65535:
        raise ConfigError(f"{option}: port {port} must be in 1..65535")
    try:
        addr = ipaddress.ip_address("127.0.0.1" if host == "localhost" else host)
    except ValueError:
        raise ConfigError(f"{option}: {host!r} is not an IP address (give the address, e.g. 127.0.0.1)") from None
    if not addr.is_loopback and not allow_non_loopback:
        raise ConfigError(f"{option}: {host} is not a loopback address: use 127.0.0.1, or pass --allow-non-loopback "
                          "to take an MRU's stream from a lab network")
    return str(addr), port


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free on ``host`` a moment ago (racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class UdpReader:
    """A bound UDP socket read datagram by datagram (module docstring); ConfigError if it cannot bind."""

    def __init__(self, host: str, port: int, bufsize: int = 65535) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise ConfigError(f"--udp: cannot bind {host}:{port} ({exc.strerror})") from None
        self.sock.settimeout(POLL_S)
        self.bufsize = bufsize
        self.kernel_stamps = False
        if sys.platform.startswith("linux"):
            with contextlib.suppress(OSError):
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
        self.datagrams = 0
        self.stamped = 0                   # datagrams dated by the kernel's stamp (the rest: the read's time)

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()[:2]
        return host, port

    def _stamp(self, ancdata: list) -> float | None:
        for level, kind, data in ancdata:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = struct.unpack_from("qq", data)
                return sec + nsec * 1e-9
        return None

    def run(self, on_bytes: OnBytes, stop: threading.Event) -> None:
        """Read until ``stop`` is set; each datagram to ``on_bytes(data, t_s, 0.0, True)``."""
        anc = socket.CMSG_SPACE(16) if self.kernel_stamps else 0
        while not stop.is_set():
            try:
                data, ancdata, _flags, _addr = self.sock.recvmsg(self.bufsize, anc)
            except TimeoutError:
                continue
            except OSError:
                if stop.is_set():
                    return
                raise
            t = self._stamp(ancdata) if ancdata else None
            self.datagrams += 1
            self.stamped += t is not None
            on_bytes(data, t if t is not None else time.time(), 0.0, True)

    def close(self) -> None:
        self.sock.close()


class SerialReader:
    """A serial port read as it comes (module docstring). ConfigError (exit 2) if pyserial is not
    installed or the port cannot be opened."""

    def __init__(self, device: str, baud: int) -> None:
        try:
            import serial
        except ImportError:
            raise ConfigError("--serial: needs pyserial, which is not installed (pip install pyserial, or "
                              "pip install 'heave-hil[serial]')") from None
        if not 50 <= baud <= 10_000_000:
            raise ConfigError(f"--baud: {baud} must be in 50..10000000")
        self.byte_s = 10.0 / baud          # start, 8 data bits, stop
        self.gap_s = max(0.002, 30 * self.byte_s)
        try:
            self.port = serial.Serial(device, baudrate=baud, timeout=POLL_S, inter_byte_timeout=self.gap_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ConfigError(f"--serial: cannot open {device} at {baud} baud ({exc})") from None
        self.device = device
        self.baud = baud
        self.reads = 0

    def run(self, on_bytes: OnBytes, stop: threading.Event) -> None:
        """Read until ``stop`` is set; each read to ``on_bytes(data, t_s, byte_s, False)``, ``t_s`` the
        arrival of its last byte: a read returns ``gap_s`` after the bytes stop coming (a pause
        between frames), or when its buffer is full."""
        size = 4096
        while not stop.is_set():
            data = self.port.read(size)
            if not data:
                continue
            t = time.time() - (self.gap_s if len(data) < size else 0.0)
            self.reads += 1
            on_bytes(data, t, self.byte_s, False)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.port.close()
