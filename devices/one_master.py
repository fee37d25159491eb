"""One master per bus: telling frames on the gateway's own COB-ids sent by someone else from
the gateway's own, refusing to start over another master, and reporting one heard mid-run.

CAN has no sender address: the only defence is that the master watches for its own
identifiers (SYNC, its heartbeat, the NMT command id 0x000, its valves' RPDOs, its SDO
requests) coming from someone else. The gateway never receives its own frames: python-can
interfaces deliver a bus's own frames back only with ``receive_own_messages``, and then mark
them ``is_rx = False`` (socketcan, virtual, kvaser, pcan), which :class:`FrameCounter` skips;
the project's virtual bus and a socketcand daemon send a client's frames to every *other*
client, never back (``tests/test_one_master.py``). Before start-up :meth:`OneMaster.listen`
refuses to start (:class:`AnotherMasterError`) if such frames are on the bus; while running,
the first one on each COB-id is a fault naming it (latched by the loop until the operator's
reset) and each is counted (``BusStats.foreign``).

The same listener keeps the census of nodes the rig file does not name (their heartbeats).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import can

from devices.cia301 import (
    HB_STATES,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    cob_heartbeat,
    cob_sdo_rx,
)
from devices.config import Device, RigConfig
from devices.receive import BusStats
from hil.core.clock import Clock
from hil.core.faults import Fault, FaultKind

__all__ = ["AnotherMasterError", "FrameCounter", "OneMaster"]

_NMT_COMMANDS = {NMT_START: "start", NMT_STOP: "stop", NMT_PRE_OPERATIONAL: "pre-operational",
                 NMT_RESET_NODE: "reset node", NMT_RESET_COMMUNICATION: "reset communication"}


class AnotherMasterError(RuntimeError):
    """Someone else speaks with the gateway's voice (SYNC, its heartbeat, NMT, its
    RPDOs or SDO requests) before start-up; ``str()`` is one line naming what was heard."""


class OneMaster:
    """The gateway's own voice on the bus and what was heard of it from someone else.

    ``own`` maps each COB-id only this gateway produces to what it is (in the order a
    refusal names them: SYNC, its heartbeat, NMT, the valves' RPDOs, the SDO requests);
    ``faults`` holds the fault of each such COB-id heard since the last reset while running
    (the device set reads and clears it under the shared ``lock``). ``running`` says
    whether start-up is over: before, a foreign frame refuses the start; after, it is a fault.
    """

    def __init__(self, rig: RigConfig, valve_devices: Sequence[Device], stats: BusStats, lock: threading.Lock,
                 clock: Clock, running: Callable[[], bool]) -> None:
        self.channel = rig.bus.channel
        self.stats = stats
        self.lock = lock
        self.clock = clock
        self._running = running
        self._by_node = {d.node_id: d for d in rig.devices}
        gw = rig.gateway
        self.own: dict[int, str] = {gw.sync_cob_id: f"SYNC 0x{gw.sync_cob_id:03X}",
                                    cob_heartbeat(gw.node_id): f"heartbeat of node {gw.node_id} (the gateway's, "
                                                               f"0x{cob_heartbeat(gw.node_id):03X})",
                                    0x000: "NMT command"}
        for dev in valve_devices:
            for p in dev.rpdos:
                self.own[p.cob_id] = f"{dev.name} RPDO 0x{p.cob_id:03X}"
        for d in rig.devices:
            self.own[cob_sdo_rx(d.node_id)] = f"{d.name} SDO request 0x{cob_sdo_rx(d.node_id):03X}"
        self.faults: dict[int, Fault] = {}         # cob -> its fault, since the last reset (while running)
        self._first: dict[int, tuple[float, str]] = {}   # cob -> (clock.time(), text) of the first frame
        self._events: list[dict] = []              # health events not yet taken by pending_events()
        self._unknown_new: list[int] = []          # unknown heartbeat nodes not yet reported

    def listen(self, bus: can.BusABC, listeners: Sequence[can.Listener], duration_s: float) -> None:
        """Receive and route frames in the caller's thread for ``duration_s``, then what is
        already there (not left to a notifier thread's scheduling on a loaded machine:
        every frame that reached us by the deadline is judged); AnotherMasterError if one
        was on our own COB-ids. Sends nothing."""
        clock = self.clock
        end = clock.monotonic() + duration_s
        drain_end = end + duration_s        # bounded: a starved process on a busy bus never catches up
        while True:
            now = clock.monotonic()
            msg = bus.recv(max(end - now, 0.0)) if now < drain_end else None
            if msg is None:
                if clock.monotonic() >= end:
                    break
                continue
            for listener in listeners:
                listener.on_message_received(msg)
        self.refuse_if_foreign(f"in {duration_s:.2f} s of listening before start-up")

    def refuse_if_foreign(self, when: str) -> None:
        """Raise AnotherMasterError naming every own COB-id heard from someone else so far
        (with its count), ``when`` saying at which step of the start."""
        with self.lock:
            order = list(self.own)          # SYNC, our heartbeat, NMT, the RPDOs, SDO requests
            heard = sorted(((cob, self.stats.foreign.get(f"0x{cob:03X}", 0), text)
                            for cob, (_t, text) in self._first.items()), key=lambda h: order.index(h[0]))
        if heard:
            what = ", ".join(f"{text} x{n}" for _cob, n, text in heard)
            raise AnotherMasterError(f"another master on bus {self.channel}: {what} {when}; not starting "
                                     "(another `hil run` or a service tool on this bus? stop it first)")

    def foreign(self, msg: can.Message) -> None:
        """A frame on one of our own COB-ids from someone else (the receive path's thread)."""
        cob = msg.arbitration_id
        text = self.own[cob]
        if cob == 0x000:
            data = bytes(msg.data)
            cs = data[0] if data else -1
            node = data[1] if len(data) > 1 else -1
            cmd = _NMT_COMMANDS.get(cs, f"command 0x{cs & 0xFF:02X}")
            dev = self._by_node.get(node)
            target = "all nodes" if node == 0 else (f"{dev.name} (node {node})" if dev else f"node {node}")
            text = f"NMT {cmd} to {target}"
        key = f"0x{cob:03X}"
        now = self.clock.time()
        with self.lock:
            st = self.stats
            st.foreign_frames += 1
            n = st.foreign[key] = st.foreign.get(key, 0) + 1
            if cob not in self._first:
                self._first[cob] = (now, text)
            if self._running() and cob not in self.faults:
                how = "written by" if cob in self.own and " RPDO " in self.own[cob] else "from"
                fault = Fault(key, FaultKind.FOREIGN_MASTER, f"{text} {how} someone else", now)
                self.faults[cob] = fault
                self._events.append({"t_s": now, "event": "foreign_frames", "cob_id": key, "count": n,
                                     "first_t_s": self._first[cob][0], **fault.event_fields()})

    def unknown_heartbeat(self, msg: can.Message) -> None:
        """A heartbeat of a node the rig file does not name: kept for the census."""
        node = msg.arbitration_id - 0x700
        data = bytes(msg.data)
        state = HB_STATES.get(data[0] & 0x7F, f"0x{data[0]:02X}") if len(data) == 1 else f"bad heartbeat {data.hex()}"
        with self.lock:
            if node not in self.stats.unknown_nodes:
                self._unknown_new.append(node)
            self.stats.unknown_nodes[node] = state

    def pending_events(self) -> list[dict]:
        """Health events not yet taken: ``foreign_frames`` (the first frame on each of our
        own COB-ids since the last reset: COB-id, count, time) and ``unknown_node`` (a
        heartbeat from a node the rig file does not name)."""
        if not self._events and not self._unknown_new:
            return []
        with self.lock:
            out, self._events = self._events, []
            for node in self._unknown_new:
                out.append({"t_s": self.clock.time(), "event": "unknown_node", "node_id": node,
                            "state": self.stats.unknown_nodes[node],
                            "detail": f"node {node} produces a heartbeat but is not in the rig file"})
            self._unknown_new = []
        return out


class FrameCounter(can.Listener):
    """The first listener of every received frame: counts it, and the ones with an id no
    subscriber knows (``known``); a data frame on one of the gateway's own COB-ids
    (``OneMaster.own``) is someone else's (an echo of our own, ``is_rx`` False, is
    skipped); a heartbeat of a node the rig file does not name is kept for the census."""

    def __init__(self, stats: BusStats, known: set[int], voice: OneMaster) -> None:
        self.stats = stats
        self.known = known
        self.voice = voice
        self.own = voice.own

    def on_message_received(self, msg: can.Message) -> None:
        st = self.stats
        st.frames += 1
        cob = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or cob not in self.known:
            if not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id):
                if cob in self.own:
                    if msg.is_rx:                  # not an echo of our own frame
                        self.voice.foreign(msg)
                    return
                if 0x701 <= cob <= 0x77F:
                    self.voice.unknown_heartbeat(msg)
            st.unknown_ids += 1
