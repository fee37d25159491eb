"""CAN wire time: one channel's frames serialised at its bitrate, in arbitration order.

A frame occupies the wire for its length in bits divided by the bitrate. The length is
the worst-case stuffed count of :func:`devices.busload.frame_bits`, the same count that
``hil busload`` and the gateway's budget check use. The real stuffed length of a given
frame is shorter by up to about 20 %, so the wire here is slightly pessimistic.

Frames that wait at the same time go out lowest arbitration key first, as CAN
arbitrates (:func:`arbitration_key`). A frame that has started is never pre-empted.
Each frame is delivered no earlier than the end of its time on the wire, and is stamped
with that end time.

The model knows nothing of sockets or of what frames mean. :class:`Wire` is advanced with
the monotonic clock by its owner: the virtual bus server (:mod:`simulated_bus.vbus`), a select
loop that advances it only when it delivers (bursts: :mod:`simulated_bus.vbus_wire`), so a
frame leaves within that loop's timer resolution after its delivery time
(``bench/wire_time.py`` measures that resolution); or :mod:`simulated_bus.simbus` in virtual
time, at every boundary. Either way each frame starts and ends at the same instants.

Frames beyond ``max_queue`` waiting for the wire are dropped and counted. Nothing is
dropped silently.
"""

from __future__ import annotations

import heapq
from collections import deque
from typing import Any

__all__ = ["Wire", "arbitration_key"]


def arbitration_key(can_id: int, extended: bool) -> int:
    """Sort key of a data frame in CAN arbitration: the lower key wins the bus.

    The 11-bit base identifier is compared first. A standard frame beats an extended
    frame with the same base identifier: its RTR bit is dominant where the extended
    frame's SRR bit is recessive. Between extended frames, the 18-bit extension decides.
    """
    if extended:
        return ((can_id >> 18) << 19) | (1 << 18) | (can_id & 0x3FFFF)
    return can_id << 19


class Wire:
    """One CAN channel's wire: the frames waiting for it, in arbitration order, and the frames on it.

    :meth:`offer` a frame when it arrives (monotonic time ``t_s``, in the order of arrival).
    :meth:`advance` to ``now_s`` then runs the wire up to ``now_s``: at each instant the wire
    falls free it starts the frame with the lowest key among those that had arrived by then,
    and it returns those whose last bit has been sent, in wire order, each as
    ``(t_end_s, item)``. The result does not depend on how often it is called: called late
    (once for a whole burst), it starts each frame at the instant it would have started had it
    been called at every frame boundary (what had arrived by each boundary competes there).
    :meth:`next_due_s` is the next time at which :meth:`advance` has something to do;
    :meth:`idle_at_s` the time the wire falls idle if nothing else arrives.

    ``on_end(t_end_s, item)``, if set, is called as each frame's last bit is sent, before the
    wire arbitrates the next one, and may :meth:`offer` frames that arrive at that instant
    (a device's transmit mailbox that a SYNC on the wire sends, as a CAN controller does).
    """

    __slots__ = ("_end_due", "_last_bits", "_waiting_bits", "arrivals", "bit_s", "busy_s", "busy_until_s", "delivered",
                 "drops", "inflight", "max_queue", "max_queue_seen", "max_wait_s", "on_end", "pending", "queued", "seq")

    def __init__(self, bitrate: int, max_queue: int) -> None:
        if bitrate <= 0:
            raise ValueError(f"bitrate {bitrate} must be > 0")
        self.bit_s = 1.0 / bitrate
        self.max_queue = int(max_queue)
        self.pending: list[tuple[int, int, float, int, Any]] = []    # (key, seq, t_arrival, bits, item): arrived
        #                                                              by the wire's last boundary, by key
        self.arrivals: deque[tuple[float, int, int, int, Any]] = deque()   # (t_arrival, key, seq, bits, item), after it
        self.inflight: deque[tuple[float, Any]] = deque()             # (t_end, item), in wire order
        self.busy_until_s = 0.0
        self.seq = 0
        self.busy_s = 0.0          # time the wire carried frames
        self.delivered = 0
        self.queued = 0            # frames that had to wait for the wire to be free
        self.max_wait_s = 0.0
        self.max_queue_seen = 0
        self.drops = 0             # frames refused because max_queue were waiting
        self.on_end = None         # (t_end_s, item) -> None, as each frame ends (see the class docstring)
        self._end_due = None       # the item on the wire whose end has not been handed to on_end yet
        self._waiting_bits = 0     # bits of the frames waiting (pending and arrivals)
        self._last_bits = 0        # bits of the frame started last

    @property
    def waiting(self) -> int:
        """Frames waiting for the wire."""
        return len(self.pending) + len(self.arrivals)

    def offer(self, t_s: float, key: int, bits: int, item: Any) -> bool:
        """Queue a frame that arrived at ``t_s``; False (and counted) if the queue is full."""
        arrivals = self.arrivals
        n = len(self.pending) + len(arrivals)
        if n >= self.max_queue:
            self.drops += 1
            return False
        self.seq += 1
        if t_s <= self.busy_until_s and not arrivals:   # the wire is busy: it competes when it falls free
            heapq.heappush(self.pending, (key, self.seq, t_s, bits, item))
        elif arrivals and t_s < arrivals[-1][0]:        # out of order (a caller's own times): keep them sorted
            k = len(arrivals)
            while k and arrivals[k - 1][0] > t_s:
                k -= 1
            arrivals.insert(k, (t_s, key, self.seq, bits, item))
        else:
            arrivals.append((t_s, key, self.seq, bits, item))
        self._waiting_bits += bits
        if n + 1 > self.max_queue_seen:
            self.max_queue_seen = n + 1
        return True

    def _admit(self, t_s: float) -> None:
        """Every frame arrived by ``t_s`` competes from now on."""
        arrivals, pending = self.arrivals, self.pending
        while arrivals and arrivals[0][0] <= t_s:
            t_arr, key, seq, bits, item = arrivals.popleft()
            heapq.heappush(pending, (key, seq, t_arr, bits, item))

    def advance(self, now_s: float) -> list[tuple[float, Any]]:
        """Run the wire up to ``now_s``: start the frames whose turn has come, in turn; return
        the finished ones."""
        pending, arrivals, inflight = self.pending, self.arrivals, self.inflight
        push, pop = heapq.heappush, heapq.heappop
        while True:
            b = self.busy_until_s
            if self._end_due is not None:            # the frame on the wire ends at b
                if b > now_s:
                    break
                item, self._end_due = self._end_due, None
                if self.on_end is not None:
                    self.on_end(b, item)
            while arrivals and arrivals[0][0] <= b:  # what arrived by b competes at b
                t_arr, key, seq, bits, item = arrivals.popleft()
                push(pending, (key, seq, t_arr, bits, item))
            if pending:
                start = b                          # the wire is free at b and frames wait
            elif arrivals:
                start = arrivals[0][0]             # idle until the next arrival
                if start > now_s:
                    break
                self._admit(start)
            else:
                break
            key, _seq, t_arr, bits, item = pop(pending)
            self._waiting_bits -= bits
            dur = bits * self.bit_s
            end = start + dur
            self.busy_until_s = end
            self.busy_s += dur
            wait = start - t_arr
            if wait > 0.0:
                self.queued += 1
                if wait > self.max_wait_s:
                    self.max_wait_s = wait
            inflight.append((end, item))
            self._end_due = item
            self._last_bits = bits
        if arrivals:
            self._admit(now_s)                     # what came by now competes when the wire falls free
        if not inflight or inflight[0][0] > now_s:
            return []
        out: list[tuple[float, Any]] = []
        while inflight and inflight[0][0] <= now_s:
            out.append(inflight.popleft())
        self.delivered += len(out)
        return out

    def next_due_s(self) -> float | None:
        """When :meth:`advance` next has work: the end of the frame on the wire, or the start
        of the next waiting one; None if the wire is idle and nothing waits."""
        if self.inflight:
            return self.inflight[0][0]
        if self.pending:
            return self.busy_until_s
        if self.arrivals:
            t_arr = self.arrivals[0][0]
            return t_arr if t_arr > self.busy_until_s else self.busy_until_s
        return None

    def idle_at_s(self) -> float | None:
        """When the wire falls idle if nothing else arrives (the end of the frames on it and of
        those waiting, back to back); None if it is idle and nothing waits."""
        if not self.inflight and not self.pending and not self.arrivals:
            return None
        t = self.busy_until_s
        if self.arrivals and self.arrivals[0][0] > t and not self.pending:
            t = self.arrivals[0][0]
        return t + self._waiting_bits * self.bit_s

    def last_start_s(self, most: int = 16) -> float | None:
        """When the last of the frames now on or waiting for the wire starts, if nothing else
        arrives (the highest key waiting goes last); None if the wire is idle and nothing
        waits, or more than ``most`` wait (not worth the search)."""
        pending, arrivals = self.pending, self.arrivals
        if not pending and not arrivals:
            if not self.inflight:
                return None
            return self.busy_until_s - self._last_bits * self.bit_s
        if len(pending) + len(arrivals) > most:
            return None
        last = max([(e[0], e[1], e[3]) for e in pending] + [(e[1], e[2], e[3]) for e in arrivals])
        return self.idle_at_s() - last[2] * self.bit_s

    def stats(self) -> dict[str, Any]:
        return {"busy_s": round(self.busy_s, 6), "delivered": self.delivered, "queued": self.queued,
                "waiting": self.waiting, "max_waiting": self.max_queue_seen,
                "max_wait_us": round(self.max_wait_s * 1e6, 1), "drops": self.drops}
