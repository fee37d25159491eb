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
the monotonic clock by its owner, the virtual bus server (:mod:`simulated_bus.vbus`). The
owner is a select loop, so a frame leaves within that loop's timer resolution after its
end time; ``bench/wire_time.py`` measures that resolution.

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
    """One CAN channel's wire: a queue in arbitration order, and the frames on the wire.

    :meth:`offer` a frame when it arrives (monotonic time ``t_s``). :meth:`advance` to
    ``now_s`` then starts every frame whose turn has come and returns those whose last bit
    has been sent, in wire order, each as ``(t_end_s, item)``. :meth:`next_due_s` is the
    next time at which :meth:`advance` has something to do.
    """

    __slots__ = ("bit_s", "busy_s", "busy_until_s", "delivered", "drops", "inflight", "max_queue",
                 "max_queue_seen", "max_wait_s", "pending", "queued", "seq")

    def __init__(self, bitrate: int, max_queue: int) -> None:
        if bitrate <= 0:
            raise ValueError(f"bitrate {bitrate} must be > 0")
        self.bit_s = 1.0 / bitrate
        self.max_queue = int(max_queue)
        self.pending: list[tuple[int, int, float, int, Any]] = []    # (key, seq, t_arrival, bits, item)
        self.inflight: deque[tuple[float, Any]] = deque()             # (t_end, item), in wire order
        self.busy_until_s = 0.0
        self.seq = 0
        self.busy_s = 0.0          # time the wire carried frames
        self.delivered = 0
        self.queued = 0            # frames that had to wait for the wire to be free
        self.max_wait_s = 0.0
        self.max_queue_seen = 0
        self.drops = 0             # frames refused because max_queue were waiting

    def offer(self, t_s: float, key: int, bits: int, item: Any) -> bool:
        """Queue a frame that arrived at ``t_s``; False (and counted) if the queue is full."""
        if len(self.pending) >= self.max_queue:
            self.drops += 1
            return False
        self.seq += 1
        heapq.heappush(self.pending, (key, self.seq, t_s, bits, item))
        if len(self.pending) > self.max_queue_seen:
            self.max_queue_seen = len(self.pending)
        return True

    def advance(self, now_s: float) -> list[tuple[float, Any]]:
        """Start the frames whose turn has come by ``now_s``; return the finished ones."""
        pending, inflight = self.pending, self.inflight
        while pending:
            key, _seq, t_arr, bits, item = pending[0]
            start = t_arr if t_arr > self.busy_until_s else self.busy_until_s
            if start > now_s:
                break
            heapq.heappop(pending)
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
            t_arr = self.pending[0][2]
            return t_arr if t_arr > self.busy_until_s else self.busy_until_s
        return None

    def stats(self) -> dict[str, Any]:
        return {"busy_s": round(self.busy_s, 6), "delivered": self.delivered, "queued": self.queued,
                "waiting": len(self.pending), "max_waiting": self.max_queue_seen,
                "max_wait_us": round(self.max_wait_s * 1e6, 1), "drops": self.drops}
