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
"""

from __future__ import annotations

import math
import queue
import threading
import time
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
    NMT_START,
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
from devices.valve import STATE_HOLD, ValveDriver, ValveStatus

__all__ = ["BusStats", "CycleInputs", "DeviceSet", "FrameRecorder", "eds_path", "make_driver", "open_bus"]

_EDS = {"cia406": "cia406_encoder.eds", "cia404": "cia404_analog.eds", "cia408": "cia408_valve.eds"}
_DRIVERS = {"cia406": EncoderDriver, "cia404": AnalogDriver, "cia408": ValveDriver}


def eds_path(profile: str) -> str:
    """Path of the shipped EDS file for a device profile."""
    return str(resources.files("devices").joinpath("eds", _EDS[profile]))


def make_driver(dev: Device) -> DeviceDriver:
    return _DRIVERS[dev.profile](dev)


def open_bus(rig: RigConfig) -> can.BusABC:
    """A python-can bus from the configuration (any interface python-can knows; for
    ``socketcand`` this project's client, :mod:`devices.socketcand`)."""
    kwargs = dict(rig.bus.options)
    if rig.bus.interface == "socketcand":
        return SocketcandBus(channel=rig.bus.channel, **kwargs)
    if rig.bus.interface not in ("virtual", "socketcan"):
        kwargs.setdefault("bitrate", rig.bus.bitrate)
    return can.Bus(interface=rig.bus.interface, channel=rig.bus.channel, **kwargs)


def send_frames(bus: can.BusABC, lock: threading.Lock, frames: list[tuple[int, bytes]]) -> None:
    """Send standard-id frames back to back. On socketcand they go out in one TCP write
    (the protocol allows several ``< send ... >`` in a row): one system call, and the
    virtual bus and its other clients see them in one read. Elsewhere one send each."""
    with lock:
        if isinstance(bus, SocketcandBus):
            bus.send_many(frames)
        else:
            for c, d in frames:
                bus.send(can.Message(arbitration_id=c, data=d, is_extended_id=False))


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
        self._thread = threading.Thread(target=self._run, name="can-recorder", daemon=True)
        self._thread.start()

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

    def as_dict(self) -> dict:
        return {"frames": self.frames, "bad_frames": self.bad_frames, "unknown_ids": self.unknown_ids,
                "late_tpdos": self.late_tpdos, "missing_tpdos": self.missing_tpdos, "emcy": self.emcy,
                "implausible": self.implausible, "last_bad": self.last_bad}


@dataclass
class CycleInputs:
    """What one cycle read: values by signal name (SI), and what was missing."""

    values: dict[str, float]
    missing: dict[str, float]         # "device TPDOn" not received this cycle -> s since its last frame
    sync_time_s: float                # time.monotonic() at SYNC
    arrival_s: tuple[float, ...]      # time.monotonic() of each TPDO's arrival (nan if missing)
    faults: tuple[str, ...] = field(default=())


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
                 heartbeat_timeout_factor: float = 3.0) -> None:
        self.rig = rig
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
        self._sync_wall = -math.inf        # time.time() when the cycle's SYNC was sent
        self._reading_done = True
        # heartbeat and EMCY bookkeeping, by node id
        self._by_node = {d.node_id: d for d in rig.devices}
        self._node_of = {d.name: d.node_id for d in rig.devices}
        self._hb_last: dict[int, float] = {}
        self._hb_state: dict[int, int] = {}
        self._faults: list[str] = []
        self._running = False
        self._inline = False
        self._hb_task = None
        self._hb_next = math.inf            # monotonic time of the next master heartbeat sent by sync()
        self.lost: str | None = None        # why the bus connection is gone (None while it works)
        self._known = set(self._slots)
        for d in rig.devices:
            self._known.update((cob_heartbeat(d.node_id), cob_emcy(d.node_id), cob_sdo_tx(d.node_id)))
        self._valve_slot = {v.dev.name: self._slots[v.dev.tpdos[0].cob_id] for v in self.valves}

    # ------------------------------------------------------------------ bus

    def open(self) -> None:
        """Check the bus budget, open the bus (unless one was given) and start routing frames.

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
            self._bus = open_bus(self.rig)
        self.network.bus = self._bus
        self.network.listeners.append(_Counter(self))
        if self.recorder is not None:
            self.network.listeners.append(self.recorder)
        if self.recorder is not None:              # canopen's SDO client sends through network.send_message
            send_message, recorder = self.network.send_message, self.recorder

            def send_and_record(can_id: int, data: bytes, remote: bool = False) -> None:
                send_message(can_id, data, remote)
                recorder.record_sent(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False,
                                                 is_remote_frame=remote, timestamp=time.time()))

            self.network.send_message = send_and_record
        for cob in self._slots:
            self.network.subscribe(cob, self._on_tpdo)
        for d in self.rig.devices:
            self.network.subscribe(cob_heartbeat(d.node_id), self._on_heartbeat)
            self.network.subscribe(cob_emcy(d.node_id), self._on_emcy)
        self.network.connect()

    def send(self, cob_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        with self.network.send_lock:
            self._bus.send(msg)
        if self.recorder is not None:
            msg.timestamp = time.time()
            self.recorder.record_sent(msg)

    # ------------------------------------------------------------------ start-up

    def start_up(self) -> None:
        """NMT master start-up: pre-operational, SDO configuration of every device (identity
        checked), master heartbeat on, NMT start, and wait until every device reports
        OPERATIONAL in its heartbeat. Raises DeviceError naming the device at fault."""
        gw = self.rig.gateway
        self.send(0x000, nmt_frame(NMT_PRE_OPERATIONAL, 0))
        time.sleep(0.02)
        for drv in self.drivers:
            node = canopen.RemoteNode(drv.dev.node_id, eds_path(drv.dev.profile))
            node.sdo.RESPONSE_TIMEOUT = gw.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1
            self.network.add_node(node)
            drv.configure(node.sdo, gw.node_id)
        self._hb_task = _Heartbeat(self, cob_heartbeat(gw.node_id), gw.heartbeat_ms / 1000.0)
        self.send(0x000, nmt_frame(NMT_START, 0))
        deadline = time.monotonic() + max(3.0 * max(d.heartbeat_ms for d in self.rig.devices) / 1000.0, 0.5)
        while True:
            waiting = [d.name for d in self.rig.devices if self._hb_state.get(d.node_id) != HB_OPERATIONAL]
            if not waiting:
                break
            if time.monotonic() > deadline:
                raise DeviceError(f"devices.{waiting[0]}: no OPERATIONAL heartbeat after NMT start "
                                  f"({', '.join(waiting)} still waiting)")
            time.sleep(0.005)
        # one SYNC so that every value holds a reading before the first control cycle
        self.sync()
        if not self.wait(1.0):
            missing = [s.label for s in self._slots.values() if not s.arrived]
            raise DeviceError(f"devices: no answer to the first SYNC from {', '.join(missing)}")
        inp = self.read()
        self._reset_edge(inp.values)
        self.neutral()
        with self._lock:
            self._faults.clear()
        self._running = True

    def _reset_edge(self, values: dict[str, float]) -> list[str]:
        """Send the CiA 408 fault reset (control word bit 3, a rising edge: the next
        write clears it) to every valve whose status word reports a fault; returns their names."""
        faulted = [v for v in self.valves if ValveStatus(_word(values[v.dev.tpdos[0].signals[0].name])).fault]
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
        now = time.monotonic()
        # stamped (by the bus: kernel or socketcand server, UNIX time) before this cycle's
        # SYNC went out: an answer to an earlier SYNC, however late it is received here.
        # Its values are the newest there are, but they are not this cycle's.
        earlier = timestamp < self._sync_wall and abs(time.time() - timestamp) < 1.0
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
            self._hb_last[node] = time.monotonic()
            self._hb_state[node] = state
            if self._running and state != HB_OPERATIONAL:
                name = self._by_node[node].name
                what = "reset (boot-up message) mid-run" if state == HB_BOOTUP else f"left OPERATIONAL: {HB_STATES[state]}"
                self._faults.append(f"devices.{name}: {what}")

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
            self._faults.append(f"devices.{self._by_node[node].name}: {e.text}")

    # ------------------------------------------------------------------ the cycle

    def sync(self) -> float:
        """Start a cycle: clear arrivals, send SYNC (and, once the cycle's thread owns the
        bus, the master heartbeat when it is due, in the same write); returns
        time.monotonic() at SYNC."""
        with self._lock:
            for s in self._slots.values():
                s.arrived = False
            self._got = 0
            self._event.clear()
            self._reading_done = False
            self._sync_time = now = time.monotonic()
            self._sync_wall = time.time()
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
            now = time.time()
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
        self._hb_next = time.monotonic()
        self._inline = True

    def _pump(self, timeout_s: float) -> bool:
        """Receive and route frames until every TPDO of the cycle arrived or ``timeout_s``."""
        if self.lost is not None:
            return False
        bus, listeners = self._bus, self.network.listeners
        end = time.monotonic() + timeout_s
        while True:
            if self._got == self._n_slots:
                timeout = 0.0                      # complete: only drain what is already there
            else:
                timeout = end - time.monotonic()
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
        return self._event.wait(timeout_s)

    def read(self) -> CycleInputs:
        """This cycle's values (the last received where a TPDO is missing), and faults."""
        if self._inline:
            self._pump(0.0)
        now = time.monotonic()
        with self._lock:
            self._reading_done = True
            missing = {s.label: (now - s.stamp if s.stamp == s.stamp else math.inf)
                       for s in self._slots.values() if not s.arrived}
            self.stats.missing_tpdos += len(missing)
            values = dict(zip(self.signal_names, self.values))
            arrival = tuple(s.stamp if s.arrived else math.nan for s in self._slots.values())
            faults = list(self._faults)
        for d in self.rig.devices:
            last = self._hb_last.get(d.node_id)
            limit = self._hb_factor * d.heartbeat_ms / 1000.0
            if d.heartbeat_ms and (last is None or now - last > limit):
                faults.append(f"devices.{d.name}: heartbeat silent for more than {1e3 * limit:.0f} ms")
        for v in self.valves:
            st = ValveStatus(int(values[v.dev.tpdos[0].signals[0].name]) if not math.isnan(
                values[v.dev.tpdos[0].signals[0].name]) else 0)
            if st.fault:
                faults.append(f"devices.{v.dev.name}: valve in {st.text}")
        if self.lost is not None:
            faults.insert(0, f"bus {self.rig.bus.channel}: connection lost ({self.lost})")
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
                raw = self.values[self._index[v.dev.tpdos[0].signals[0].name]]
                out[v.dev.name] = ValveStatus(0 if math.isnan(raw) else int(raw)).state
        return out

    def node_operational(self, name: str) -> bool:
        """True if the device's last heartbeat said OPERATIONAL (one dict read: cycle-safe)."""
        return self._hb_state.get(self._node_of[name]) == HB_OPERATIONAL

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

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
    """The master heartbeat during start-up, from a thread of its own (through
    :meth:`DeviceSet.send`, so recorded like every frame sent); the control cycle
    takes it over (:meth:`DeviceSet.receive_inline`). A failed send ends the thread:
    the devices then see the master go silent, which is the truth."""

    def __init__(self, ds: DeviceSet, cob_id: int, period_s: float) -> None:
        self._stop = threading.Event()

        def run() -> None:
            while not self._stop.is_set():
                try:
                    ds.send(cob_id, bytes((HB_OPERATIONAL,)))
                except (can.CanError, OSError):
                    return
                self._stop.wait(period_s)

        self._thread = threading.Thread(target=run, name="master-heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


class _Counter(can.Listener):
    """Counts every received frame and the ones with an id no subscriber knows."""

    def __init__(self, ds: DeviceSet) -> None:
        self.ds = ds

    def on_message_received(self, msg: can.Message) -> None:
        st = self.ds.stats
        st.frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.arbitration_id not in self.ds._known:
            st.unknown_ids += 1
