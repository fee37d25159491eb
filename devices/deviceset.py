"""The gateway's device set: NMT master, SYNC producer, heartbeat and EMCY watcher,
and the two calls the control loop makes each cycle.

    ds = DeviceSet(load_rig_config(path)); ds.open(); ds.start_up()
    every cycle:  ds.sync(); ds.wait(deadline_s); inputs = ds.read(); ds.write(u, state)
    at the end:   ds.neutral(); ds.close()

Frames are routed by COB-id through a ``canopen.Network`` (its notifier thread
calls our subscribers), SDO start-up uses canopen's SDO client against the
devices' EDS files, and the per-cycle PDO path is plain ``struct``
(:mod:`devices.pdo`). Bad frames (wrong DLC, undecodable payloads) and unknown
COB-ids are counted and dropped: nothing from the bus raises into the loop.

One master per bus. CAN has no sender address: the only defence is that the master
watches for its own identifiers (SYNC, its heartbeat, the NMT command id 0x000,
its valves' RPDOs, its SDO requests) coming from someone else. The gateway never
receives its own frames: python-can interfaces deliver a bus's own frames back only
with ``receive_own_messages``, and then mark them ``is_rx = False`` (socketcan,
virtual, kvaser, pcan), which :class:`_Counter` skips; the project's virtual bus and
a socketcand daemon send a client's frames to every *other* client, never back
(``tests/test_one_master.py``). :meth:`DeviceSet.open` listens first and refuses to start
(:class:`AnotherMasterError`) if such frames are on the bus before the first frame
of its own; while running, the first one is a fault naming it (latched by the loop
until the operator's reset) and each is counted (``BusStats.foreign``).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import can
import canopen

from devices.analog import AnalogDriver
from devices.busload import cycle_budget
from devices.cia301 import (
    HB_BOOTUP,
    HB_OPERATIONAL,
    HB_STATES,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    FrameError,
    cob_emcy,
    cob_heartbeat,
    cob_sdo_tx,
    decode_emcy,
    decode_heartbeat,
    nmt_frame,
)
from devices.config import ConfigError, Device, RigConfig
from devices.encoder import EncoderDriver
from devices.node import DeviceDriver, DeviceError
from devices.socketcand import SocketcandBus
from devices.valve import STATE_HOLD, SW_FAULT, ValveDriver, ValveStatus
from hil.core.clock import WALL, Clock
from hil.link.faults import Fault, FaultKind

__all__ = ["AnotherMasterError", "BusOpenError", "BusStats", "CycleInputs", "DeviceSet", "FrameRecorder", "eds_path",
           "gateway_filters", "make_driver", "open_bus"]

_log = logging.getLogger(__name__)
_EDS = {"cia406": "cia406_encoder.eds", "cia404": "cia404_analog.eds", "cia408": "cia408_valve.eds"}
_DRIVERS = {"cia406": EncoderDriver, "cia404": AnalogDriver, "cia408": ValveDriver}


def eds_path(profile: str) -> str:
    """Path of the shipped EDS file for a device profile."""
    return str(resources.files("devices").joinpath("eds", _EDS[profile]))


def make_driver(dev: Device) -> DeviceDriver:
    return _DRIVERS[dev.profile](dev)


class ClockedSdoClient(canopen.sdo.SdoClient):
    """canopen's SDO client waiting for its answer on a simulated clock: the answer is an
    event of the same thread, so the wait runs virtual time until it is there (or the
    client's ``RESPONSE_TIMEOUT`` of virtual time has passed) instead of blocking."""

    def __init__(self, rx_cobid: int, tx_cobid: int, od, clock: Clock) -> None:
        super().__init__(rx_cobid, tx_cobid, od)
        self._clock = clock

    def read_response(self):
        self._clock.wait_until(lambda: not self.responses.empty(), self.RESPONSE_TIMEOUT)
        return super().read_response()      # an answer is there, or this raises at once


class BusOpenError(can.CanInitializationError):
    """The bus could not be opened; ``str()`` is one line: interface, channel, the error
    and what to check. A ``can.CanInitializationError``, so code that retries on
    ``can.CanError`` (the rig's reconnect, the gateway's bus reopen) keeps working."""


class AnotherMasterError(RuntimeError):
    """Someone else speaks with the gateway's voice (SYNC, its heartbeat, NMT, its
    RPDOs or SDO requests) before start-up; ``str()`` is one line naming what was heard."""


def _bus_hint(rig: RigConfig) -> str:
    b = rig.bus
    if b.interface == "socketcand":
        host, port = b.options.get("host", "127.0.0.1"), b.options.get("port", 29536)
        return (f"is `hil bus` (or a socketcand daemon) running on {host}:{port} with channel {b.channel}? "
                "(bus.options.host / port in the rig file)")
    if b.interface == "socketcan":
        return (f"does `ip link show {b.channel}` list it UP, bitrate set "
                f"(`ip link set {b.channel} up type can bitrate {b.bitrate}`; vcan: `ip link add dev {b.channel} "
                f"type vcan`)? does this kernel have SocketCAN?")
    return (f"is the {b.interface} adapter connected, its driver and vendor library installed, channel "
            f"{b.channel!r} right and bitrate {b.bitrate} that of the bus?")


def open_bus(rig: RigConfig, can_filters: list[dict] | None = None) -> can.BusABC:
    """A python-can bus from the configuration (any interface python-can knows; for
    ``socketcand`` this project's client, :mod:`devices.socketcand`). On ``socketcan`` the
    socket never receives its own frames (``receive_own_messages`` off) and ``can_filters``
    (python-can's form, e.g. :func:`gateway_filters`) are set in the kernel; elsewhere they
    are not applied: what arrives is counted (unknown ids), not dropped unseen.

    Raises :class:`BusOpenError` (one line: interface, channel, error, what to check)
    whatever the interface raised (python-can's errors, ``OSError``, a missing vendor
    library's ``ImportError``, a bad argument's ``ValueError``/``TypeError``)."""
    kwargs = dict(rig.bus.options)
    # python-can's interfaces log why they cannot work (e.g. "Kvaser canlib is unavailable.")
    # when imported: held back here and made part of the one line if the open fails
    held = _HeldWarnings()
    can_log = logging.getLogger("can")
    propagate = can_log.propagate
    can_log.addHandler(held)
    can_log.propagate = False
    try:
        if rig.bus.interface == "socketcand":
            return SocketcandBus(channel=rig.bus.channel, **kwargs)
        if rig.bus.interface == "socketcan":
            kwargs.setdefault("receive_own_messages", False)
            if can_filters is not None:
                kwargs.setdefault("can_filters", can_filters)
        elif rig.bus.interface != "virtual":
            kwargs.setdefault("bitrate", rig.bus.bitrate)
        return can.Bus(interface=rig.bus.interface, channel=rig.bus.channel, **kwargs)
    except Exception as exc:  # noqa: BLE001 - every interface fails in its own way: one line for all
        err = "; ".join(" ".join(t.split()) for t in (str(exc) or type(exc).__name__, *held.texts))
        held.texts.clear()
        raise BusOpenError(f"bus {rig.bus.interface} {rig.bus.channel}: cannot open ({err}); "
                           f"check: {_bus_hint(rig)}") from exc
    finally:
        can_log.removeHandler(held)
        can_log.propagate = propagate
        for text in held.texts:              # the bus opened: say them as python-can would have
            _log.warning("%s", text)


def gateway_filters(rig: RigConfig) -> list[dict]:
    """Kernel filters for the gateway's socket (python-can's ``can_filters``), standard
    frames only: the exact COB-ids it uses (the devices' TPDOs and SDO answers, and, to
    hear another master, its valves' RPDOs and its SDO requests), NMT (0x000), SYNC and
    EMCY (0x080-0x0FF) and every heartbeat (0x700-0x77F). The rest of a busy bus stays
    in the kernel and costs the gateway's Python nothing."""
    exact = {p.cob_id for d in rig.devices for p in (*d.tpdos, *d.rpdos)}
    exact |= {c for d in rig.devices for c in (cob_sdo_tx(d.node_id), 0x600 + d.node_id)}
    out = [{"can_id": c, "can_mask": 0x7FF, "extended": False} for c in sorted(exact)]
    out += [{"can_id": 0x000, "can_mask": 0x7FF, "extended": False},
            {"can_id": 0x080, "can_mask": 0x780, "extended": False},
            {"can_id": 0x700, "can_mask": 0x780, "extended": False}]
    return out


class _HeldWarnings(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.texts: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.texts.append(record.getMessage())


def send_frames(bus: can.BusABC, lock: threading.Lock, frames: list[tuple[int, bytes]],
                timeout_s: float | None = None) -> None:
    """Send standard-id frames back to back. On socketcand they go out in one TCP write
    (the protocol allows several ``< send ... >`` in a row): one system call, and the
    virtual bus and its other clients see them in one read; a bus that says ``sends_many``
    (the simulated one) takes them as raw pairs too. Elsewhere one send each,
    each waiting at most ``timeout_s`` for room in the transmit queue (None: not at all,
    python-can's default: a full queue raises at once)."""
    with lock:
        if isinstance(bus, SocketcandBus) or getattr(bus, "sends_many", False):
            bus.send_many(frames)
        else:
            for c, d in frames:
                bus.send(can.Message(arbitration_id=c, data=d, is_extended_id=False), timeout=timeout_s)


def _word(raw: float) -> int:
    return int(raw) if math.isfinite(raw) else 0


def disconnect(network: canopen.Network, own_bus: can.BusABC | None) -> None:
    """Stop a network's notifier (bounded) and shut ``own_bus`` down if we opened it."""
    if network.notifier is not None:
        network.notifier.stop(2.0)
        network.notifier = None
    if own_bus is not None:
        own_bus.shutdown()
    network.bus = None


class FrameRecorder(can.Listener):
    """Record every frame to a python-can log file (.blf, .asc, .log, ...) from a writer
    thread: ``on_message_received`` and ``record_sent`` only enqueue, so recording
    never blocks the cycle. ``stop()`` writes what is queued and closes the file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._writer = can.Logger(str(self.path))
        self._q: queue.SimpleQueue[can.Message | None] = queue.SimpleQueue()
        self.count = 0
        self._stopped = False
        self._thread = WALL.start_thread(self._run, "can-recorder")   # a file writer: always a real thread

    def on_message_received(self, msg: can.Message) -> None:
        self._q.put(msg)

    def record_sent(self, msg: can.Message) -> None:
        self._q.put(msg)

    def _run(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                break
            self._writer.on_message_received(msg)
            self.count += 1

    def stop(self) -> None:
        """Write what is queued and close the file (idempotent: the notifier stops its listeners too)."""
        if self._stopped:
            return
        self._stopped = True
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout=10.0)
        self._writer.stop()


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


@dataclass
class CycleInputs:
    """What one cycle read: values by signal name (SI), and what was missing."""

    values: dict[str, float]
    missing: dict[str, float]         # "device TPDOn" not received this cycle -> s since its last frame
    sync_time_s: float                # time.monotonic() at SYNC
    arrival_s: tuple[float, ...]      # time.monotonic() of each TPDO's arrival (nan if missing)
    faults: tuple[Fault, ...] = field(default=())   # hil.link.faults: the bus's first, then foreign frames, ...


class _Slot:
    __slots__ = ("arrived", "codec", "frame_time", "indices", "label", "ranges", "stamp")

    def __init__(self, label, codec, indices, ranges=()):
        self.label = label
        self.codec = codec
        self.indices = indices
        self.ranges = ranges          # ((position in the decoded tuple, (min, max)), name) per bounded signal
        self.arrived = False
        self.stamp = math.nan
        self.frame_time = math.nan


class DeviceSet:
    """Every configured device behind one object: start-up, SYNC, read, write, safe state."""

    def __init__(self, rig: RigConfig, bus: can.BusABC | None = None, recorder: FrameRecorder | None = None,
                 heartbeat_timeout_factor: float = 3.0, clock: Clock = WALL) -> None:
        self.rig = rig
        self.clock = clock                  # every time and wait of the device set (hil.core.clock)
        self.drivers = tuple(make_driver(d) for d in rig.devices)
        self.valves = tuple(d for d in self.drivers if isinstance(d, ValveDriver))
        self.stats = BusStats()
        self.recorder = recorder
        self._bus = bus
        self._own_bus = bus is None
        self.network = canopen.Network()
        self._hb_factor = heartbeat_timeout_factor
        names = [s.name for d in rig.devices for p in d.tpdos for s in p.signals]
        self.signal_names = tuple(names)
        self._index = {n: i for i, n in enumerate(names)}
        self.values = [math.nan] * len(names)
        self._slots: dict[int, _Slot] = {}
        for drv in self.drivers:
            for codec in drv.tpdo_codecs:
                ranges = tuple((j, (sig.min, sig.max), sig.name) for j, sig in enumerate(codec.pdo.signals)
                               if sig.min > -math.inf or sig.max < math.inf)
                self._slots[codec.pdo.cob_id] = _Slot(f"{drv.dev.name} TPDO{codec.pdo.number}", codec,
                                                      tuple(self._index[n] for n in codec.names), ranges)
        self._n_slots = len(self._slots)
        self._got = 0
        self._lock = threading.Lock()
        self._event = threading.Event()
        self._sync_time = math.nan
        self._sync_wall = -math.inf        # clock.time() when the cycle's SYNC was sent
        self._reading_done = True
        # heartbeat and EMCY bookkeeping, by node id
        self._by_node = {d.node_id: d for d in rig.devices}
        self._node_of = {d.name: d.node_id for d in rig.devices}
        self._hb_last: dict[int, float] = {}
        self._hb_state: dict[int, int] = {}
        self._faults: list[Fault] = []      # EMCY and NMT state faults since the last reset (receive path)
        self._running = False
        self._inline = False
        self._hb_task = None
        self._hb_next = math.inf            # monotonic time of the next master heartbeat sent by sync()
        self.lost: str | None = None        # why the bus connection is gone (None while it works)
        self._known = set(self._slots)
        for d in rig.devices:
            self._known.update((cob_heartbeat(d.node_id), cob_emcy(d.node_id), cob_sdo_tx(d.node_id)))
        # the gateway's own voice: COB-ids only it produces -> what they are (see the module docstring)
        gw = rig.gateway
        self._own: dict[int, str] = {gw.sync_cob_id: f"SYNC 0x{gw.sync_cob_id:03X}",
                                     cob_heartbeat(gw.node_id): f"heartbeat of node {gw.node_id} (the gateway's, "
                                                                f"0x{cob_heartbeat(gw.node_id):03X})",
                                     0x000: "NMT command"}
        for v in self.valves:
            for p in v.dev.rpdos:
                self._own[p.cob_id] = f"{v.dev.name} RPDO 0x{p.cob_id:03X}"
        for d in rig.devices:
            self._own[0x600 + d.node_id] = f"{d.name} SDO request 0x{0x600 + d.node_id:03X}"
        self._foreign_first: dict[int, tuple[float, str]] = {}    # cob -> (time.time(), text) of the first frame
        self._voice_faults: dict[int, Fault] = {}  # cob -> its fault, since the last reset (while running)
        self._voice_events: list[dict] = []        # health events not yet taken by pending_events()
        self._unknown_new: list[int] = []          # unknown heartbeat nodes not yet reported

    # ------------------------------------------------------------------ bus

    def open(self, listen_s: float | None = None) -> None:
        """Check the bus budget, open the bus (unless one was given), listen, and start
        routing frames.

        The listen: ``listen_s`` (default ``gateway.listen_before_start_s``; 0: none) in
        the caller's thread, before any frame of our own, then everything that arrived
        by then; a frame on a COB-id only this gateway produces raises
        :class:`AnotherMasterError` naming what was heard (someone else is the master;
        nothing was sent). Heartbeats heard are kept (the census of :meth:`nodes_found`).
        Raises ConfigError if one cycle's frames exceed bus.max_load_frac at the
        configured rate and bitrate.
        """
        budget = cycle_budget(self.rig)
        if not budget.ok:
            raise ConfigError(f"bus.max_load_frac: the cycle's {budget.frames_per_cycle} frames "
                              f"({budget.bits_per_cycle} bits) load the bus {100 * budget.load_frac:.0f} % at "
                              f"{budget.rate_hz:g} Hz and {budget.bitrate} bit/s, above "
                              f"{100 * budget.max_load_frac:.0f} %")
        if self._bus is None:
            self._bus = open_bus(self.rig, can_filters=gateway_filters(self.rig))
        self.network.bus = self._bus
        self.network.listeners.append(_Counter(self))
        if self.recorder is not None:
            self.network.listeners.append(self.recorder)
        if self.recorder is not None:              # canopen's SDO client sends through network.send_message
            send_message, recorder = self.network.send_message, self.recorder

            def send_and_record(can_id: int, data: bytes, remote: bool = False) -> None:
                send_message(can_id, data, remote)
                recorder.record_sent(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False,
                                                 is_remote_frame=remote, timestamp=self.clock.time()))

            self.network.send_message = send_and_record
        for cob in self._slots:
            self.network.subscribe(cob, self._on_tpdo)
        for d in self.rig.devices:
            self.network.subscribe(cob_heartbeat(d.node_id), self._on_heartbeat)
            self.network.subscribe(cob_emcy(d.node_id), self._on_emcy)
        if listen_s is None:
            listen_s = self.rig.gateway.listen_before_start_s
        if listen_s > 0:
            self._listen(listen_s)
        self.network.notifier = self.clock.listen(self._bus, self.network.listeners)   # canopen's connect()

    def send(self, cob_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        with self.network.send_lock:
            self._bus.send(msg)
        if self.recorder is not None:
            msg.timestamp = self.clock.time()
            self.recorder.record_sent(msg)

    # ------------------------------------------------------------------ one master per bus

    def _listen(self, duration_s: float) -> None:
        """Receive and route frames in the caller's thread for ``duration_s``, then what is
        already there (not left to a notifier thread's scheduling on a loaded machine:
        every frame that reached us by the deadline is judged); AnotherMasterError if one
        was on our own COB-ids. Sends nothing."""
        bus, listeners, clock = self._bus, self.network.listeners, self.clock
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
        self._refuse_if_foreign(f"in {duration_s:.2f} s of listening before start-up")

    def _refuse_if_foreign(self, when: str) -> None:
        with self._lock:
            order = list(self._own)          # SYNC, our heartbeat, NMT, the RPDOs, SDO requests
            heard = sorted(((cob, self.stats.foreign.get(f"0x{cob:03X}", 0), text)
                            for cob, (_t, text) in self._foreign_first.items()), key=lambda h: order.index(h[0]))
        if heard:
            what = ", ".join(f"{text} x{n}" for _cob, n, text in heard)
            raise AnotherMasterError(f"another master on bus {self.rig.bus.channel}: {what} {when}; not starting "
                                     "(another `hil run` or a service tool on this bus? stop it first)")

    def _foreign(self, msg: can.Message) -> None:
        """A frame on one of our own COB-ids from someone else (the receive path's thread)."""
        cob = msg.arbitration_id
        text = self._own[cob]
        if cob == 0x000:
            data = bytes(msg.data)
            cs = data[0] if data else -1
            node = data[1] if len(data) > 1 else -1
            cmd = {NMT_START: "start", NMT_STOP: "stop", NMT_PRE_OPERATIONAL: "pre-operational",
                   NMT_RESET_NODE: "reset node", NMT_RESET_COMMUNICATION: "reset communication"}.get(
                cs, f"command 0x{cs & 0xFF:02X}")
            dev = self._by_node.get(node)
            target = "all nodes" if node == 0 else (f"{dev.name} (node {node})" if dev else f"node {node}")
            text = f"NMT {cmd} to {target}"
        key = f"0x{cob:03X}"
        now = self.clock.time()
        with self._lock:
            st = self.stats
            st.foreign_frames += 1
            n = st.foreign[key] = st.foreign.get(key, 0) + 1
            if cob not in self._foreign_first:
                self._foreign_first[cob] = (now, text)
            if self._running and cob not in self._voice_faults:
                how = "written by" if cob in self._own and " RPDO " in self._own[cob] else "from"
                fault = Fault(key, FaultKind.FOREIGN_MASTER, f"{text} {how} someone else", now)
                self._voice_faults[cob] = fault
                self._voice_events.append({"t_s": now, "event": "foreign_frames", "cob_id": key, "count": n,
                                           "first_t_s": self._foreign_first[cob][0], **fault.event_fields()})

    def _unknown_heartbeat(self, msg: can.Message) -> None:
        node = msg.arbitration_id - 0x700
        data = bytes(msg.data)
        state = HB_STATES.get(data[0] & 0x7F, f"0x{data[0]:02X}") if len(data) == 1 else f"bad heartbeat {data.hex()}"
        with self._lock:
            if node not in self.stats.unknown_nodes:
                self._unknown_new.append(node)
            self.stats.unknown_nodes[node] = state

    def pending_events(self) -> list[dict]:
        """Health events of the receive path not yet taken: ``foreign_frames`` (the first
        frame on each of our own COB-ids since the last reset: COB-id, count, time) and
        ``unknown_node`` (a heartbeat from a node the rig file does not name)."""
        if not self._voice_events and not self._unknown_new:
            return []
        with self._lock:
            out, self._voice_events = self._voice_events, []
            for node in self._unknown_new:
                out.append({"t_s": self.clock.time(), "event": "unknown_node", "node_id": node,
                            "state": self.stats.unknown_nodes[node],
                            "detail": f"node {node} produces a heartbeat but is not in the rig file"})
            self._unknown_new = []
        return out

    def nodes_found(self) -> list[dict]:
        """Every node heard on the bus: the configured ones (id, name, identity as checked
        at start-up, last heartbeat state) and those not in the rig file (``known`` False)."""
        with self._lock:
            out = [{"node_id": d.node_id, "name": d.name, "known": True, "profile": d.profile,
                    "identity": {"vendor_id": d.identity.vendor_id, "product_code": d.identity.product_code,
                                 "revision": d.identity.revision},
                    "state": HB_STATES.get(self._hb_state.get(d.node_id, -1), "silent")} for d in self.rig.devices]
            out += [{"node_id": n, "name": None, "known": False, "state": st}
                    for n, st in sorted(self.stats.unknown_nodes.items())]
        return out

    # ------------------------------------------------------------------ start-up

    def start_up(self) -> None:
        """NMT master start-up (after :meth:`open`, which listened for another master):
        pre-operational, SDO configuration of every device (identity checked), master
        heartbeat on, NMT start, and wait until every device reports OPERATIONAL in its
        heartbeat. Raises DeviceError naming the device at fault, AnotherMasterError if
        another master was heard meanwhile."""
        gw = self.rig.gateway
        clock = self.clock
        self.send(0x000, nmt_frame(NMT_PRE_OPERATIONAL, 0))
        clock.sleep(0.02)
        for drv in self.drivers:
            node = canopen.RemoteNode(drv.dev.node_id, eds_path(drv.dev.profile))
            if clock.simulated:                  # its answer comes as an event: wait in virtual time
                node.sdo = node.sdo_channels[0] = ClockedSdoClient(node.sdo.rx_cobid, node.sdo.tx_cobid,
                                                                   node.object_dictionary, clock)
            node.sdo.RESPONSE_TIMEOUT = gw.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1
            self.network.add_node(node)
            drv.configure(node.sdo, gw.node_id)
        self._hb_task = _Heartbeat(self, cob_heartbeat(gw.node_id), gw.heartbeat_ms / 1000.0)
        self.send(0x000, nmt_frame(NMT_START, 0))
        # three heartbeat periods, and never less than the answer time the rig file allows a
        # device (gateway.sdo_timeout_s: a rig file for a loaded machine raises both together)
        hb_s = 3.0 * max(d.heartbeat_ms for d in self.rig.devices) / 1000.0
        deadline = clock.monotonic() + max(hb_s, gw.sdo_timeout_s, 0.5)
        while True:
            waiting = [d.name for d in self.rig.devices if self._hb_state.get(d.node_id) != HB_OPERATIONAL]
            if not waiting:
                break
            if clock.monotonic() > deadline:
                raise DeviceError(f"devices.{waiting[0]}: no OPERATIONAL heartbeat after NMT start "
                                  f"({', '.join(waiting)} still waiting)")
            clock.sleep(0.005)
        # one SYNC so that every value holds a reading before the first control cycle
        self.sync()
        if not self.wait(1.0):
            missing = [s.label for s in self._slots.values() if not s.arrived]
            raise DeviceError(f"devices: no answer to the first SYNC from {', '.join(missing)}")
        inp = self.read()
        self._reset_edge(inp.values)
        self.neutral()
        self._refuse_if_foreign("during start-up")     # someone else began meanwhile: not two masters
        with self._lock:
            self._faults.clear()
        self._running = True

    def _reset_edge(self, values: dict[str, float]) -> list[str]:
        """Send the CiA 408 fault reset (control word bit 3, a rising edge: the next
        write clears it) to every valve whose status word reports a fault; returns their names."""
        faulted = [v for v in self.valves if ValveStatus(_word(values[v.status_signal])).fault]
        if faulted:
            self._send_cycle([(v.dev.rpdos[0].cob_id, v.encode_command(STATE_HOLD, 0.0, reset=True))
                              for v in faulted])
        return [v.dev.name for v in faulted]

    def reset_faults(self) -> list[str]:
        """The operator's reset: forget the device faults seen so far (EMCY, heartbeat
        states) and send the fault reset to every valve in a fault state (neutral spool,
        HOLD). Returns the valves reset. Faults still present come back at the next read."""
        with self._lock:
            self._faults.clear()
            self._voice_faults.clear()          # a foreign frame after this is a new fault
            values = dict(zip(self.signal_names, self.values))
        return self._reset_edge(values)

    def not_operational(self) -> list[str]:
        """Devices whose last heartbeat is not OPERATIONAL (reset, pre-operational, stopped)."""
        with self._lock:
            return [d.name for d in self.rig.devices if self._hb_state.get(d.node_id) != HB_OPERATIONAL]

    # ------------------------------------------------------------------ receive path (notifier thread)

    def _on_tpdo(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        slot = self._slots[cob_id]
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
        earlier = timestamp < self._sync_wall and abs(self.clock.time() - timestamp) < 1.0
        with self._lock:
            if self._reading_done or earlier:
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
                self._got += 1
                if self._got == self._n_slots:
                    self._event.set()

    def _on_heartbeat(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        node = cob_id - 0x700
        try:
            state = decode_heartbeat(bytes(data))
        except FrameError as exc:
            self.stats.bad_frames += 1
            self.stats.last_bad = f"node {node} {exc}"
            return
        with self._lock:
            self._hb_last[node] = self.clock.monotonic()
            self._hb_state[node] = state
            if self._running and state != HB_OPERATIONAL:
                name = self._by_node[node].name
                what = "reset (boot-up message) mid-run" if state == HB_BOOTUP else f"left OPERATIONAL: {HB_STATES[state]}"
                self._faults.append(Fault(name, FaultKind.NMT_STATE, what, self.clock.time()))

    def _on_emcy(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        node = cob_id - 0x80
        try:
            e = decode_emcy(bytes(data))
        except FrameError as exc:
            self.stats.bad_frames += 1
            self.stats.last_bad = f"node {node} {exc}"
            return
        self.stats.emcy += 1
        if e.code == 0x0000:  # error reset
            return
        with self._lock:
            self._faults.append(Fault(self._by_node[node].name, FaultKind.EMCY, e.text, self.clock.time()))

    # ------------------------------------------------------------------ the cycle

    def sync(self) -> float:
        """Start a cycle: clear arrivals, send SYNC (and, once the cycle's thread owns the
        bus, the master heartbeat when it is due, in the same write); returns
        clock.monotonic() at SYNC."""
        with self._lock:
            for s in self._slots.values():
                s.arrived = False
            self._got = 0
            self._event.clear()
            self._reading_done = False
            self._sync_time = now = self.clock.monotonic()
            self._sync_wall = self.clock.time()
        frames = [(self.rig.gateway.sync_cob_id, b"")]
        if now >= self._hb_next:
            gw = self.rig.gateway
            frames.append((cob_heartbeat(gw.node_id), bytes((HB_OPERATIONAL,))))
            self._hb_next = max(self._hb_next + gw.heartbeat_ms / 1000.0, now)
        self._send_cycle(frames)
        return self._sync_time

    def _send_cycle(self, frames: list[tuple[int, bytes]]) -> None:
        """The cycle's frames in one write; after start-up a failed send marks the bus lost
        (the loop then reads the fault) instead of raising into the cycle."""
        if self.lost is not None:
            return
        try:
            send_frames(self._bus, self.network.send_lock, frames)
        except (can.CanError, OSError) as exc:
            if not self._running:
                raise
            self._lose(f"send: {exc}")
            return
        if self.recorder is not None:
            now = self.clock.time()
            for cob, data in frames:
                self.recorder.record_sent(can.Message(arbitration_id=cob, data=data, is_extended_id=False,
                                                      timestamp=now))

    def _lose(self, why: str) -> None:
        if self.lost is None:
            self.lost = why

    def receive_inline(self) -> None:
        """Stop the notifier thread: from now on :meth:`wait` and :meth:`read` receive and
        route the frames themselves, in the caller's thread.

        For the control loop after start-up: one thread owns the bus, so the cycle
        never waits for the interpreter while a notifier parses frames, and frames
        are handled when the cycle needs them. Frames arriving between cycles
        (heartbeats, late TPDOs) queue in the interface and are routed at the next
        wait/read, so heartbeat ages are known to within a period.

        The master heartbeat moves into the cycle too (:meth:`sync` sends it when
        due): it then says that the control loop runs, not merely that a thread of
        the process does, and it stops the moment the loop does.
        """
        notifier = self.network.notifier
        if notifier is not None:
            # python-can's Notifier.stop() stops its listeners too (the frame recorder
            # among them): hand them an empty list first; _pump calls them from now on
            notifier.listeners = []
            notifier.stop(2.0)
            self.network.notifier = None
        if self._hb_task is not None:
            self._hb_task.stop()
            self._hb_task = None
        self._hb_next = self.clock.monotonic()
        self._inline = True

    def _pump(self, timeout_s: float) -> bool:
        """Receive and route frames until every TPDO of the cycle arrived or ``timeout_s``."""
        if self.lost is not None:
            return False
        bus, listeners, clock = self._bus, self.network.listeners, self.clock
        end = clock.monotonic() + timeout_s
        while True:
            if self._got == self._n_slots:
                timeout = 0.0                      # complete: only drain what is already there
            else:
                timeout = end - clock.monotonic()
                timeout = max(timeout, 0.0)
            try:
                msg = bus.recv(timeout)
            except (can.CanError, OSError) as exc:
                if not self._running:
                    raise
                self._lose(f"receive: {exc}")
                return False
            if msg is None:
                return self._got == self._n_slots
            for listener in listeners:
                listener.on_message_received(msg)

    def wait(self, timeout_s: float) -> bool:
        """Wait until every TPDO of this cycle arrived, at most ``timeout_s``; True if all did."""
        if self._inline:
            return self._pump(timeout_s)
        return self.clock.wait(self._event, timeout_s)

    def read(self) -> CycleInputs:
        """This cycle's values (the last received where a TPDO is missing), and faults."""
        if self._inline:
            self._pump(0.0)
        now = self.clock.monotonic()
        wall = self.clock.time()
        with self._lock:
            self._reading_done = True
            missing = {s.label: (now - s.stamp if s.stamp == s.stamp else math.inf)
                       for s in self._slots.values() if not s.arrived}
            self.stats.missing_tpdos += len(missing)
            values = dict(zip(self.signal_names, self.values))
            arrival = tuple(s.stamp if s.arrived else math.nan for s in self._slots.values())
            faults = [*self._voice_faults.values(), *self._faults] if self._voice_faults else list(self._faults)
        hb_last, factor = self._hb_last, self._hb_factor
        for d in self.rig.devices:
            ms = d.heartbeat_ms
            if ms:
                last = hb_last.get(d.node_id)
                limit = factor * ms / 1000.0
                if last is None or now - last > limit:
                    faults.append(Fault(d.name, FaultKind.HEARTBEAT_LOST,
                                        f"heartbeat silent for more than {1e3 * limit:.0f} ms", wall))
        for v in self.valves:
            word = _word(values[v.status_signal])
            if word & SW_FAULT:                    # ValveStatus(word).fault, without building one each cycle
                faults.append(Fault(v.dev.name, FaultKind.VALVE_FAULT, f"valve in {ValveStatus(word).text}",
                                    wall))
        if self.lost is not None:
            faults.insert(0, Fault(self.rig.bus.channel, FaultKind.BUS_LOST, f"connection lost ({self.lost})",
                                   wall))
        return CycleInputs(values, missing, self._sync_time, arrival, tuple(faults))

    def write(self, spool_frac: tuple[float, ...], state: str) -> None:
        """One RPDO per valve: control word for ``state`` and its spool setpoint (fraction)."""
        self._send_cycle([(v.dev.rpdos[0].cob_id, v.encode_command(state, u))
                          for v, u in zip(self.valves, spool_frac)])

    def neutral(self, state: str = STATE_HOLD) -> None:
        """Safe state: every valve to HOLD (neutral spool)."""
        self.write((0.0,) * len(self.valves), state)

    def valve_states(self) -> dict[str, str]:
        """Last reported state of each valve (from its status word)."""
        with self._lock:
            out = {}
            for v in self.valves:
                out[v.dev.name] = ValveStatus(_word(self.values[self._index[v.status_signal]])).state
        return out

    def node_operational(self, name: str) -> bool:
        """True if the device's last heartbeat said OPERATIONAL (one dict read: cycle-safe)."""
        return self._hb_state.get(self._node_of[name]) == HB_OPERATIONAL

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()
            self._voice_faults.clear()

    # ------------------------------------------------------------------ shutdown

    def close(self, stop_recorder: bool = True) -> None:
        """Stop the master heartbeat and the notifier, close the bus we opened, and stop
        the recorder unless ``stop_recorder`` is False (a successor device set shares it)."""
        self._running = False
        if self._hb_task is not None:
            self._hb_task.stop()
            self._hb_task = None
        disconnect(self.network, self._bus if self._own_bus else None)
        self._bus = None
        if self.recorder is not None and stop_recorder:
            self.recorder.stop()


class _Heartbeat:
    """The master heartbeat during start-up, on a timer of the device set's clock (through
    :meth:`DeviceSet.send`, so recorded like every frame sent); the control cycle
    takes it over (:meth:`DeviceSet.receive_inline`). A failed send ends it: the
    devices then see the master go silent, which is the truth."""

    def __init__(self, ds: DeviceSet, cob_id: int, period_s: float) -> None:
        def beat() -> bool:
            try:
                ds.send(cob_id, bytes((HB_OPERATIONAL,)))
            except (can.CanError, OSError):
                return False
            return True

        self._timer = ds.clock.call_every(period_s, beat, "master-heartbeat")

    def stop(self) -> None:
        self._timer.cancel()


class _Counter(can.Listener):
    """Counts every received frame and the ones with an id no subscriber knows; a data
    frame on one of the gateway's own COB-ids (``DeviceSet._own``) is someone else's
    (an echo of our own, ``is_rx`` False, is skipped); a heartbeat of a node the rig
    file does not name is kept for the census."""

    def __init__(self, ds: DeviceSet) -> None:
        self.ds = ds
        self.own = ds._own

    def on_message_received(self, msg: can.Message) -> None:
        ds = self.ds
        st = ds.stats
        st.frames += 1
        cob = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or cob not in ds._known:
            if not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id):
                if cob in self.own:
                    if msg.is_rx:                  # not an echo of our own frame
                        ds._foreign(msg)
                    return
                if 0x701 <= cob <= 0x77F:
                    ds._unknown_heartbeat(msg)
            st.unknown_ids += 1
