"""The device set's receive path: what each TPDO, heartbeat and EMCY frame of a configured
device does to the cycle's inputs, in whichever thread routes it (canopen's notifier during
start-up, the control cycle's own thread after :meth:`devices.deviceset.DeviceSet.receive_inline`).

A bad frame (wrong DLC, undecodable payload) or an implausible value is counted and dropped,
never raised: nothing from the bus raises into the loop. Everything here is guarded by the
device set's lock, which it shares with :mod:`devices.one_master`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import canopen

from devices.cia301 import (
    HB_BOOTUP,
    HB_OPERATIONAL,
    HB_STATES,
    FrameError,
    cob_emcy,
    cob_heartbeat,
    cob_sdo_tx,
    decode_emcy,
    decode_heartbeat,
)
from devices.config import RigConfig
from devices.node import DeviceDriver
from devices.pdo import PdoCodec
from hil.core.clock import Clock
from hil.core.faults import Fault, FaultKind

__all__ = ["BusStats", "ReceivePath", "TpdoSlot"]


@dataclass
class BusStats:
    """Counters of the receive path (never reset while running)."""

    frames: int = 0
    unknown_ids: int = 0
    bad_frames: int = 0
    late_tpdos: int = 0          # arrived after the cycle's read
    missing_tpdos: int = 0       # not there at the cycle's read
    emcy: int = 0
    implausible: int = 0         # TPDOs dropped for a value outside its signal's [min, max]
    last_bad: str = ""
    foreign_frames: int = 0      # frames on a COB-id only the gateway produces: someone else sent them
    foreign: dict = field(default_factory=dict)        # "0x080" -> count
    unknown_nodes: dict = field(default_factory=dict)  # node id -> last heartbeat state, nodes not in the rig file

    def as_dict(self) -> dict:
        return {"frames": self.frames, "bad_frames": self.bad_frames, "unknown_ids": self.unknown_ids,
                "late_tpdos": self.late_tpdos, "missing_tpdos": self.missing_tpdos, "emcy": self.emcy,
                "implausible": self.implausible, "last_bad": self.last_bad,
                "foreign_frames": self.foreign_frames, "foreign": dict(self.foreign),
                "unknown_nodes": {str(k): v for k, v in list(self.unknown_nodes.items())}}


class TpdoSlot:
    """One configured TPDO: its codec, where its signals go in the value list, their
    plausible ranges, and whether (and when) it arrived this cycle."""

    __slots__ = ("arrived", "codec", "frame_time", "indices", "label", "ranges", "stamp")

    def __init__(self, label: str, codec: PdoCodec, indices: tuple[int, ...],
                 ranges: tuple[tuple[int, tuple[float, float], str], ...] = ()) -> None:
        self.label = label
        self.codec = codec
        self.indices = indices
        self.ranges = ranges          # ((position in the decoded tuple, (min, max)), name) per bounded signal
        self.arrived = False
        self.stamp = math.nan         # clock.monotonic() of its last arrival
        self.frame_time = math.nan    # the bus's timestamp of its last frame (UNIX time)


class ReceivePath:
    """The state the received frames write and the cycle reads: the value of every signal,
    one :class:`TpdoSlot` per TPDO, the devices' heartbeat ages and states, and the device
    faults (EMCY, NMT state) since the last reset.

    ``running`` says whether start-up is over: only then is a device leaving OPERATIONAL a
    fault (during start-up the devices pass through the other states on purpose).
    """

    def __init__(self, rig: RigConfig, drivers: tuple[DeviceDriver, ...], stats: BusStats, lock: threading.Lock,
                 clock: Clock, running: Callable[[], bool]) -> None:
        self.stats = stats
        self.lock = lock
        self.clock = clock
        self._running = running
        names = [s.name for d in rig.devices for p in d.tpdos for s in p.signals]
        self.signal_names = tuple(names)
        self.index = {n: i for i, n in enumerate(names)}
        self.values = [math.nan] * len(names)      # SI, by position in signal_names; updated in place
        self.slots: dict[int, TpdoSlot] = {}       # TPDO COB-id -> its slot, in the rig file's order
        for drv in drivers:
            for codec in drv.tpdo_codecs:
                ranges = tuple((j, (sig.min, sig.max), sig.name) for j, sig in enumerate(codec.pdo.signals)
                               if sig.min > -math.inf or sig.max < math.inf)
                self.slots[codec.pdo.cob_id] = TpdoSlot(f"{drv.dev.name} TPDO{codec.pdo.number}", codec,
                                                        tuple(self.index[n] for n in codec.names), ranges)
        self.n_slots = len(self.slots)
        self.got = 0                               # slots arrived this cycle
        self.complete = threading.Event()          # set when every slot arrived this cycle
        self.sync_time_s = math.nan                # clock.monotonic() when the cycle's SYNC was sent
        self.sync_wall_s = -math.inf               # clock.time() when the cycle's SYNC was sent
        self.reading_done = True                   # the cycle's read is over: what arrives now is late
        self.devices = rig.devices
        self.by_node = {d.node_id: d for d in rig.devices}
        self.hb_last: dict[int, float] = {}        # node id -> clock.monotonic() of its last heartbeat
        self.hb_state: dict[int, int] = {}         # node id -> its last heartbeat state
        self.faults: list[Fault] = []              # EMCY and NMT state faults since the last reset
        # the COB-ids with a subscriber here or in canopen's SDO client: any other is unknown
        self.known: set[int] = set(self.slots)
        for d in rig.devices:
            self.known.update((cob_heartbeat(d.node_id), cob_emcy(d.node_id), cob_sdo_tx(d.node_id)))

    def subscribe(self, network: canopen.Network) -> None:
        """Route every TPDO, heartbeat and EMCY of the configured devices here."""
        for cob in self.slots:
            network.subscribe(cob, self.on_tpdo)
        for d in self.devices:
            network.subscribe(cob_heartbeat(d.node_id), self.on_heartbeat)
            network.subscribe(cob_emcy(d.node_id), self.on_emcy)

    def start_cycle(self) -> None:
        """A SYNC goes out now: no TPDO has arrived for it yet, and none stamped before it counts."""
        with self.lock:
            for s in self.slots.values():
                s.arrived = False
            self.got = 0
            self.complete.clear()
            self.reading_done = False
            self.sync_time_s = self.clock.monotonic()
            self.sync_wall_s = self.clock.time()

    def on_tpdo(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        slot = self.slots[cob_id]
        try:
            vals = slot.codec.decode(bytes(data))
        except FrameError as exc:
            self.stats.bad_frames += 1
            self.stats.last_bad = str(exc)
            return
        for v, (lo, hi), name in slot.ranges:
            if not lo <= vals[v] <= hi:       # the whole frame is dropped: the slot stays missing
                self.stats.implausible += 1
                self.stats.last_bad = f"{slot.label}: {name} = {vals[v]:.6g} outside its plausible [{lo:g}, {hi:g}]"
                return
        now = self.clock.monotonic()
        # stamped (by the bus: kernel or socketcand server, UNIX time) before this cycle's
        # SYNC went out: an answer to an earlier SYNC, however late it is received here.
        # Its values are the newest there are, but they are not this cycle's.
        earlier = timestamp < self.sync_wall_s and abs(self.clock.time() - timestamp) < 1.0
        with self.lock:
            if self.reading_done or earlier:
                self.stats.late_tpdos += 1
            values = self.values
            for i, v in zip(slot.indices, vals):
                values[i] = v
            slot.stamp = now
            slot.frame_time = timestamp
            if earlier:
                return
            if not slot.arrived:
                slot.arrived = True
                self.got += 1
                if self.got == self.n_slots:
                    self.complete.set()

    def bad_frame(self, node: int, exc: FrameError) -> None:
        """Count a heartbeat or EMCY frame of ``node`` that does not decode (never fatal)."""
        self.stats.bad_frames += 1
        self.stats.last_bad = f"node {node} {exc}"

    def on_heartbeat(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        node = cob_id - cob_heartbeat(0)
        try:
            state = decode_heartbeat(bytes(data))
        except FrameError as exc:
            self.bad_frame(node, exc)
            return
        with self.lock:
            self.hb_last[node] = self.clock.monotonic()
            self.hb_state[node] = state
            if self._running() and state != HB_OPERATIONAL:
                name = self.by_node[node].name
                what = "reset (boot-up message) mid-run" if state == HB_BOOTUP else f"left OPERATIONAL: {HB_STATES[state]}"
                self.faults.append(Fault(name, FaultKind.NMT_STATE, what, self.clock.time()))

    def on_emcy(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        node = cob_id - cob_emcy(0)
        try:
            e = decode_emcy(bytes(data))
        except FrameError as exc:
            self.bad_frame(node, exc)
            return
        self.stats.emcy += 1
        if e.code == 0x0000:  # error reset
            return
        with self.lock:
            self.faults.append(Fault(self.by_node[node].name, FaultKind.EMCY, e.text, self.clock.time()))
