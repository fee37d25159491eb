"""A passive listener on the virtual CAN bus: counts every frame, keeps the ones that
tell what the devices do (EMCY, heartbeats, valve status words) with their bus times.
It keeps the most recent ``keep_max`` of those (a ring: at 500 Hz the valve TPDOs alone
are 1,500 frames/s, so a long-lived listener drops its oldest, never its newest);
``evicted`` counts the frames the ring let go.

    with BusWatch("127.0.0.1", port, valve_tpdo_ids=(0x195, 0x196, 0x197)) as w:
        ...; w.frames; w.count(0x18B); w.emcy_since(t_s); w.local_port

``probe`` (optional) sees every frame's (COB-id, bus time), e.g.
:meth:`devices.busload.SyncToRpdo.feed` for the SYNC -> RPDO latency.

It speaks the socketcand protocol itself (no python-can: it needs its own socket's
local port to find itself in the bus server's per-client statistics, and a clean
reconnect when the server restarts). It never sends a frame. When the server goes
away it reconnects by itself (every ``retry_s``); ``connections`` counts the
sessions and ``frames`` restarts at 0 on each, so it matches the server's
``frames_out`` for this client (see :meth:`delivered_ok`).

Frame times are the server's stamps (``time.time()`` of the bus process), s: the end of the
frame's time on the wire with wire time on, its receipt without.
"""

from __future__ import annotations

import contextlib
import socket
import threading
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

from simulated_bus.vbus_client import raw_session
from simulated_bus.vbus_protocol import parse_frame_line

__all__ = ["BusFrame", "BusWatch"]


@dataclass(frozen=True, slots=True)
class BusFrame:
    """One kept frame: bus time (s), COB-id, payload."""

    t_s: float
    cob_id: int
    data: bytes


def _is_kept(cob_id: int, valve_ids: frozenset[int]) -> bool:
    """EMCY (0x081-0x0FF), heartbeat / boot-up (0x701-0x77F), NMT (0x000) and valve TPDOs."""
    return cob_id == 0 or 0x081 <= cob_id <= 0x0FF or 0x701 <= cob_id <= 0x77F or cob_id in valve_ids


class BusWatch:
    """Passive socketcand client in a background thread (see the module docstring)."""

    def __init__(self, host: str, port: int, channel: str = "vcan0",
                 valve_tpdo_ids: tuple[int, ...] = (), retry_s: float = 0.1, keep_max: int = 200_000,
                 probe: Callable[[int, float], None] | None = None) -> None:
        self.host, self.port, self.channel = host, port, channel
        self.probe = probe                 # called with (COB-id, bus time) for every frame, in bus order
        self.valve_ids = frozenset(valve_tpdo_ids)
        self.retry_s = retry_s
        self.keep_max = keep_max
        self.lock = threading.Lock()
        self.frames = 0                    # frames on the current connection
        self.frames_total = 0              # over every connection
        self.malformed = 0
        self.connections = 0
        self.local_port: int | None = None
        self.by_id: Counter[int] = Counter()
        self.kept: deque[BusFrame] = deque(maxlen=keep_max)
        self.evicted = 0                   # kept frames pushed out of the ring by newer ones
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread = threading.Thread(target=self._run, name="buswatch", daemon=True)

    def start(self, timeout_s: float = 5.0) -> BusWatch:
        self._thread.start()
        if not self._connected.wait(timeout_s):
            raise ConnectionError(f"buswatch: no socketcand session with {self.host}:{self.port} in {timeout_s} s")
        return self

    def __enter__(self) -> BusWatch:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    # ------------------------------------------------------------------ queries
    def count(self, cob_id: int) -> int:
        with self.lock:
            return self.by_id[cob_id]

    def kept_since(self, t_s: float, cob_ids: tuple[int, ...] | None = None) -> list[BusFrame]:
        """Kept frames with bus time >= ``t_s`` (optionally only these COB-ids), oldest first.

        Only the ring's frames: a ``t_s`` older than its oldest (see ``evicted``) sees the rest."""
        with self.lock:
            snap = list(self.kept)             # one C-level copy; the filtering outside the lock
        return [f for f in snap if f.t_s >= t_s and (cob_ids is None or f.cob_id in cob_ids)]

    def emcy_since(self, t_s: float, code: int | None = None) -> list[BusFrame]:
        """EMCY frames since ``t_s``, optionally with this error code (CiA 301: bytes 0-1, LE)."""
        out = [f for f in self.kept_since(t_s) if 0x081 <= f.cob_id <= 0x0FF and len(f.data) >= 2]
        return out if code is None else [f for f in out if int.from_bytes(f.data[:2], "little") == code]

    # ------------------------------------------------------------------ the thread
    def _session(self) -> socket.socket | None:
        try:
            s = raw_session(self.host, self.port, self.channel, timeout_s=1.0)
        except OSError:                        # ConnectionError included: tried again
            return None
        s.settimeout(0.2)
        return s

    def _run(self) -> None:
        while not self._stop.is_set():
            s = self._session()
            if s is None:
                self._stop.wait(self.retry_s)
                continue
            with self.lock:
                self.frames = 0
                self.connections += 1
                self.local_port = s.getsockname()[1]
            self._connected.set()
            try:
                self._read(s)
            finally:
                self._connected.clear()
                with contextlib.suppress(OSError):
                    s.close()

    def _read(self, s: socket.socket) -> None:
        buf = b""
        valve_ids = self.valve_ids
        keep = self.keep_max > 0
        while not self._stop.is_set():
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            parts = buf.split(b">")
            buf = parts.pop()
            parsed = []
            bad = 0
            for p in parts:
                f = parse_frame_line(p)
                if f is None:
                    bad += 1
                else:
                    parsed.append((f[0], f[2], f[3]))       # id, bus time, data
            with self.lock:
                self.malformed += bad
                self.frames += len(parsed)
                self.frames_total += len(parsed)
                for cob, t_s, data in parsed:
                    self.by_id[cob] += 1
                    if self.probe is not None:
                        self.probe(cob, t_s)
                    if keep and _is_kept(cob, valve_ids):
                        if len(self.kept) == self.keep_max:
                            self.evicted += 1
                        self.kept.append(BusFrame(t_s, cob, data))
