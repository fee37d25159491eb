"""The simulated nodes' answer to SYNC: when and how every node's synchronous TPDOs go on the bus.

:class:`SyncResponder` subscribes to the configured SYNC and, for the nodes of
:mod:`simulated_bus.nodes`, packs each node's synchronous TPDOs and sends them, at once on the
machine's clock or at each node's own seeded answer time (:func:`answer_time`) on a simulated
one; :class:`SyncLedger` is its record of SYNCs handled and answers sent or refused.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import NamedTuple

import canopen

from devices.deviceset import send_frames
from hil.core.clock import WALL, Clock

__all__ = ["ANSWER_TIME_S", "SYNC_SEND_TIMEOUT_S", "SyncLedger", "SyncResponder", "answer_time"]

SYNC_SEND_TIMEOUT_S = 0.005
"""How long one TPDO of a SYNC answer may wait for room in the transmit queue (s): a real
node's CAN controller queues its frame in a mailbox rather than drop it at once."""


class SyncLedger(NamedTuple):
    """What a :class:`SyncResponder` has done, replaced whole after each SYNC (so that a
    reader in another thread always gets one consistent record).

    ``syncs`` SYNCs handled; ``answers`` answers the bus took; ``refused`` answers it
    refused (``syncs - answers - refused`` had nothing to send: every node silent or
    not OPERATIONAL); ``last_sync_stamp_s`` the receive stamp of the last SYNC handled
    (the bus's ``Message.timestamp``: the kernel's on SocketCAN, s since the epoch);
    ``last_answer_s`` ``time.time()`` just after the last answer was sent (s); both None
    before the first. On one host's clock a recording's frames stamped up to
    ``last_answer_s`` hold exactly the ``answers`` counted so far (a SocketCAN frame is
    stamped as it is sent, before ``send`` returns): tests/vcan/test_vcan_gateway.py counts
    them in candump.
    """

    syncs: int = 0
    answers: int = 0
    refused: int = 0
    last_sync_stamp_s: float | None = None
    last_answer_s: float | None = None


ANSWER_TIME_S = (0.0001, 0.0005)
"""The span (s) in which a simulated node answers a SYNC on a simulated clock: a CiA 406/404/408
device's CAN controller sends its synchronous TPDO some 0.1-0.5 ms after the SYNC (its
firmware's sampling and PDO build); each answer draws its own time, uniformly, from a seeded
generator."""


def answer_time(seed: int, span_s: tuple[float, float] = ANSWER_TIME_S) -> Callable[[object], float]:
    """A seeded draw of a node's SYNC answer time (s), uniform in ``span_s``."""
    lo, hi = span_s
    if not 0.0 <= lo <= hi:
        raise ValueError(f"answer time span {span_s!r}: need 0 <= low <= high (s)")
    rng = random.Random(seed)
    return lambda node: lo + (hi - lo) * rng.random()


class SyncResponder:
    """Answers each SYNC for every node. On the machine's clock (``answer_delay_s`` None) the
    nodes' synchronous TPDOs are packed and sent back to back at once (one TCP write on
    socketcand: see devices.deviceset.send_frames); on a simulated clock each node's are
    packed at the SYNC (its sampling instant) and sent ``answer_delay_s(node)`` later, as a
    real device's controller does. An answer the bus refuses is lost, as a real node's
    would be, and counted in the ``send_errors`` of every node that had a frame in it.
    :attr:`ledger` counts them all."""

    def __init__(self, network: canopen.Network, nodes, sync_cob_id: int, clock: Clock = WALL,
                 answer_delay_s: Callable[[object], float] | None = None) -> None:
        self.network = network
        self.nodes = nodes
        self.clock = clock
        self.answer_delay_s = answer_delay_s
        self.answering = False         # an answer is being packed and sent (the rig's model thread yields)
        self.ledger = SyncLedger()
        self.answered_by_mailbox = False   # this SYNC already sent the answer armed for it (see pack)
        network.subscribe(sync_cob_id, self.on_sync)

    def pack(self) -> tuple[list, list[tuple[int, bytes]]]:
        """Every node's answer to a SYNC now (the nodes that answer, their frames), without
        sending it: the rig runner arms it in the bus's transmit mailbox for the next SYNC."""
        out: list[tuple[int, bytes]] = []
        senders = []
        for n in self.nodes:
            k = len(out)
            n.on_sync(out)
            if len(out) > k:
                senders.append(n)
        return senders, out

    def on_sync(self, can_id: int, data, timestamp: float) -> None:
        if self.answered_by_mailbox:         # the bus sent the armed answer at the SYNC's end
            self.answered_by_mailbox = False
            sent: bool | None = True
        else:
            self.answering = True
            try:
                sent = self._answer() if self.answer_delay_s is None else self._answer_later()
            finally:
                self.answering = False
        led = self.ledger._replace(syncs=self.ledger.syncs + 1, last_sync_stamp_s=timestamp)
        if sent:
            led = led._replace(answers=led.answers + 1, last_answer_s=self.clock.time())
        elif sent is False:
            led = led._replace(refused=led.refused + 1)
        self.ledger = led

    def _answer(self) -> bool | None:
        """Send this SYNC's answer: True if the bus took it, False if it refused it, None if
        there was nothing to send."""
        senders, out = self.pack()
        if not out:
            return None
        return self._send(senders, out)

    def _send(self, senders, out: list[tuple[int, bytes]]) -> bool:
        try:
            send_frames(self.network.bus, self.network.send_lock, out, timeout_s=SYNC_SEND_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - the bus refused (full, down, reconnecting): counted, not raised
            for n in senders:
                n.send_errors += 1
            return False
        return True

    def _answer_later(self) -> bool | None:
        """Pack each node's answer now and send it at its own answer time (a simulated clock)."""
        clock, now, delay = self.clock, self.clock.monotonic(), self.answer_delay_s
        any_sent = None
        for n in self.nodes:
            out: list[tuple[int, bytes]] = []
            n.on_sync(out)
            if out:
                any_sent = True
                clock.call_at(now + delay(n), lambda n=n, out=out: self._send((n,), out))
        return any_sent
