"""Fault release on the virtual bus: holding the frames the fault rules delay until they
are due, then releasing them and the frames the rules inject, onto the wire or straight to
the channel's clients.

The rules themselves (what to drop, delay, corrupt or inject, and the ``< fault JSON >``
command language) are :class:`simulated_bus.faults.BusFaults`; this module applies its
answers in the server's loop. Only standard frames go through the rules. A delayed frame
keeps its sender (it is not echoed back to it); an injected frame comes from the bus itself.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Iterable, Mapping
from typing import Any

from simulated_bus.faults import BusFaults
from simulated_bus.vbus_fanout import Channel, Client
from simulated_bus.vbus_protocol import frame_line, stamp
from simulated_bus.vbus_wire import BITS, Deliver, offer
from simulated_bus.wire import arbitration_key

__all__ = ["FaultRelease"]


class FaultRelease:
    """The bus's fault rules (:attr:`faults`) and the frames they hold back.

    The loop asks :attr:`busy` whether there is anything to release, :meth:`next_due_s`
    how long it may sleep, and calls :meth:`release` each turn while busy.
    """

    def __init__(self) -> None:
        self.faults = BusFaults()          # fault rules (``< fault JSON >``; simulated_bus.faults)
        self._delayed: list[tuple[float, int, Channel, bytes, int, bytes, Client | None]] = []
        self._delay_seq = 0

    @property
    def busy(self) -> bool:
        """Delayed frames are waiting, or rules are active."""
        return bool(self._delayed) or self.faults.active

    def next_due_s(self, now: float, timeout: float) -> float:
        """``timeout`` (s from monotonic ``now``), shortened to the next delayed or injected frame."""
        if self._delayed:
            timeout = min(timeout, self._delayed[0][0] - now)
        if self.faults.active:
            nd = self.faults.next_due(now)
            if nd is not None:
                timeout = min(timeout, nd)
        return timeout

    def filter(self, ch: Channel, src: Client, id_hex: bytes, data_hex: bytes, now: float) -> bytes | None:
        """One standard frame of ``src`` through the rules (call only while ``faults.active``):
        its payload to send now (maybe changed), or None if dropped or held back until due."""
        r = self.faults.filter(ch.name, int(id_hex, 16), data_hex, now)
        if r is None:
            return None
        due, data_hex = r
        if due:
            self._delay_seq += 1
            heapq.heappush(self._delayed, (due, self._delay_seq, ch, id_hex, len(data_hex) // 2, data_hex, src))
            return None
        return data_hex

    def release(self, now: float, channels: Iterable[Channel], deliver: Deliver) -> None:
        """Deliver the delayed frames that are due and the frames the fault rules inject."""
        batches: dict[tuple[int, int], tuple[Channel, Client | None, list[bytes], list[int]]] = {}
        ts = stamp(time.time())
        dl = self._delayed
        while dl and dl[0][0] <= now:
            _due, _seq, ch, idb, n, hexb, src = heapq.heappop(dl)
            if ch.wire is not None:
                offer(ch.wire, now, arbitration_key(int(idb, 16), False), src, idb, hexb, n, 0)
                continue
            b = batches.setdefault((id(ch), id(src)), (ch, src, [], [0]))
            b[2].append(frame_line(idb, ts, hexb))
            b[3][0] += BITS[0][n]
        if self.faults.active:
            by_name = {c.name: c for c in channels}
            for name, frames in self.faults.due(now).items():
                ch = by_name[name]
                b = batches.setdefault((id(ch), 0), (ch, None, [], [0]))
                for cob, hexb in frames:
                    if ch.wire is not None:
                        offer(ch.wire, now, arbitration_key(cob, False), None, b"%03X" % cob, hexb, len(hexb) // 2, 0)
                        continue
                    b[2].append(frame_line(b"%03X" % cob, ts, hexb))
                    b[3][0] += BITS[0][len(hexb) // 2]
        for ch, src, frames, bits in batches.values():
            if frames:
                deliver(src, ch, frames, bits[0], 0)

    def command(self, obj: Any, channels: tuple[str, ...], now: float, load_frac: Mapping[str, float],
                bitrate: int) -> dict[str, Any]:
        """Apply one ``< fault JSON >`` command; its answer (``load_frac``: each channel's load)."""
        return self.faults.command(obj, channels, now, load_frac, bitrate)

    def refuse(self, error: str) -> dict[str, Any]:
        """Count a command that could not be read and return its answer."""
        self.faults.refused += 1
        return {"ok": False, "error": error}

    def counters(self) -> dict[str, Any]:
        """The fault rules' counters, as :meth:`VirtualBusServer.stats` reports them."""
        f = self.faults
        return {"active": f.active, "commands": f.commands, "refused": f.refused, "injected": f.injected,
                "dropped": f.dropped, "delayed": f.delayed}
