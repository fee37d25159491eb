"""Clients of a running virtual bus (:mod:`simulated_bus.vbus`): one control command over its
TCP port (``< stats >``, ``< fault {...} >``, ``< probe {...} >``), its statistics, a bare rawmode session (a socket
for benches and passive listeners that read the frame lines themselves, with
:func:`simulated_bus.vbus_protocol.parse_frame_line`), the server as a child process for tests
and benches, and quieting python-can's socketcand client logger. The server's defaults live
here, and the server imports them; the protocol's lines are :mod:`simulated_bus.vbus_protocol`'s.

python-can's socketcand client logs a warning ("Got incomplete message") every time a ``recv``
ends inside a frame, which under load is most reads. Processes that use it should call
:func:`quiet_socketcand_logger` (the tests and the benches do); the logger is named after the
module, ``can.interfaces.socketcand.socketcand``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

from simulated_bus.proc import python_cmd, run_process
from simulated_bus.vbus_protocol import GREETING, OK

__all__ = ["DEFAULT_BITRATE", "DEFAULT_HOST", "DEFAULT_PORT", "GREETING", "SOCKETCAND_LOGGER", "ServerProcess",
           "control_request", "query_stats", "quiet_socketcand_logger", "raw_session", "run_server_process",
           "start_probe"]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
DEFAULT_BITRATE = 1_000_000

#: python-can's socketcand client logger (named after its module).
SOCKETCAND_LOGGER = "can.interfaces.socketcand.socketcand"


def quiet_socketcand_logger(level: int = logging.ERROR) -> None:
    """Lower python-can's socketcand client logger to ``level`` (default ERROR).

    Its "Got incomplete message => waiting for more data" warning fires whenever a
    ``recv`` ends inside a frame, i.e. on most reads under load, and with no logging
    configured Python's last-resort handler prints every one to stderr.
    ``can.socketcand`` is set too, in case a python-can version names it so.
    """
    for name in (SOCKETCAND_LOGGER, "can.socketcand"):
        logging.getLogger(name).setLevel(level)


def raw_session(host: str, port: int, channel: str, timeout_s: float = 1.0) -> socket.socket:
    """A socket in rawmode on ``channel``: ``< hi >``, ``< open CH >`` / ``< ok >``,
    ``< rawmode >`` / ``< ok >``, each reply checked (the server sends no frame before
    its last ``< ok >``). TCP_NODELAY on; the socket keeps ``timeout_s`` (s), the bound of
    the handshake, for the caller to change. Raises ConnectionError (or OSError) naming
    the reply at fault; the socket is closed then."""
    s = socket.create_connection((host, port), timeout=timeout_s)
    try:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for send, expect in ((None, GREETING), (f"< open {channel} >", OK), ("< rawmode >", OK)):
            if send is not None:
                s.sendall(send.encode())
            got = b""
            while not got.endswith(b">"):
                chunk = s.recv(256)
                if not chunk:
                    raise ConnectionError(f"{host}:{port} {channel}: closed during the handshake")
                got += chunk
            if got.strip() != expect:
                raise ConnectionError(f"{host}:{port} {channel}: expected {expect!r}, got {got!r}")
        return s
    except BaseException:
        s.close()
        raise


def control_request(host: str, port: int, request: bytes, timeout: float = 5.0) -> bytes:
    """One control command to a running server (``< stats >``, ``< fault {...} >``) in
    place of ``< open CH >``: waits for the greeting, sends ``request``, returns the
    one-line answer (the server closes after it), bounded by ``timeout``."""
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.settimeout(timeout)
        buf = b""
        deadline = time.monotonic() + timeout
        while GREETING not in buf:
            chunk = s.recv(256)
            if not chunk or time.monotonic() > deadline:
                raise ConnectionError(f"no socketcand greeting from {host}:{port}")
            buf += chunk
        s.sendall(request)
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
            if time.monotonic() > deadline:
                raise TimeoutError(f"{request[:20]!r} to {host}:{port} timed out")
    return buf


def start_probe(host: str, port: int, channel: str, probe: Any, timeout: float = 5.0) -> dict[str, Any]:
    """Have the running server measure SYNC -> first RPDO on ``channel`` from its own stamps, as
    ``probe`` (a :class:`devices.busload.SyncToRpdo`, e.g. ``cycle_budget(rig).latency_probe()``)
    would from every frame: ``< probe JSON >``. Its figures are then under ``probes[channel]``
    of :func:`query_stats` (``percentiles_us()``'s keys). Returns the answer."""
    req = {"channel": channel, "sync_id": probe.sync_id, "rpdo_ids": sorted(probe.rpdo_ids),
           "sync_duration_s": probe.sync_duration_s, "durations_s": {str(k): v for k, v in probe.durations_s.items()}}
    return json.loads(control_request(host, port, b"< probe " + json.dumps(req).encode() + b" >", timeout))


def query_stats(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, timeout: float = 5.0) -> dict[str, Any]:
    """Ask a running server for :meth:`VirtualBusServer.stats` over TCP (``< stats >``)."""
    return json.loads(control_request(host, port, b"< stats >", timeout))


class ServerProcess:
    """A ``python -m simulated_bus.vbus`` child (see :func:`run_server_process`)."""

    def __init__(self, child, host: str, port: int) -> None:
        self.child = child
        self.proc = child.proc
        self.host = host
        self.port = port
        self.lines = child.lines     # its stdout and stderr, line by line, as they come

    @property
    def pid(self) -> int:
        return self.child.pid

    def stats(self, timeout: float = 5.0) -> dict[str, Any]:
        return query_stats(self.host, self.port, timeout)

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGTERM, wait up to ``timeout``, then SIGKILL. Returns the exit code."""
        return self.child.stop(timeout)


@contextlib.contextmanager
def run_server_process(port: int = 0, channels: Iterable[str] = ("vcan0",), host: str = DEFAULT_HOST,
                       bitrate: int = DEFAULT_BITRATE, extra_args: Sequence[str] = (),
                       start_timeout: float = 10.0, stop_timeout: float = 5.0) -> Iterator[ServerProcess]:
    """Run the bus as a subprocess for tests and benches; yields a :class:`ServerProcess`.

    Returns once the server listens (it prints ``listening on HOST:PORT`` after
    ``listen()``; with ``port=0`` that line gives the port). On exit the process is
    stopped by its pid: SIGTERM, then SIGKILL after ``stop_timeout``.
    """
    cmd = python_cmd("-m", "simulated_bus.vbus", "--host", host, "--port", str(port),
                     "--channels", ",".join(channels), "--bitrate", str(bitrate), *extra_args)
    with run_process(cmd, r"listening on (\S+):(\d+)", start_timeout, stop_timeout) as child:
        yield ServerProcess(child, child.match.group(1), int(child.match.group(2)))
