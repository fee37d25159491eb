"""The gateway's device set: the one object through which the gateway runs the CAN bus, from
opening it and starting the devices up to the two calls the control loop makes each cycle
and the safe state at the end.

    ds = DeviceSet(load_rig_config(path)); ds.open(); ds.start_up()
    every cycle:  ds.sync(); ds.wait(deadline_s); inputs = ds.read(); ds.write(u, state)
    at the end:   ds.neutral(); ds.close()

:class:`DeviceSet` is a façade composed of one piece per job:

- :mod:`devices.bus`: opening the bus (one-line errors), kernel filters, sending, closing;
- :mod:`devices.receive`: what each received TPDO, heartbeat and EMCY does (``receiver``);
- :mod:`devices.one_master`: frames on the gateway's own COB-ids from someone else (``voice``);
- :mod:`devices.startup`: the SDO configuration and the start-up heartbeat;
- :mod:`devices.recorder`: the CAN log file; :mod:`devices.profiles`: the driver per profile.

Frames are routed by COB-id through a ``canopen.Network`` (its notifier thread, started on
the device set's clock, calls the subscribers until :meth:`DeviceSet.receive_inline` hands
receiving to the cycle's thread), SDO start-up uses canopen's SDO client against the
devices' EDS files, and the per-cycle PDO path is plain ``struct`` (:mod:`devices.pdo`).
Nothing from the bus raises into the loop: bad frames and unknown COB-ids are counted and
dropped, a lost bus becomes a fault of the next read.

The names other modules import from here (the bus helpers, the recorder, the errors, the
profile table) are re-exported from their pieces, so ``devices.deviceset`` stays the one
address of the device set.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import can
import canopen

from devices.bus import BusOpenError, disconnect, gateway_filters, open_bus, send_frames
from devices.busload import cycle_budget
from devices.cia301 import HB_OPERATIONAL, HB_STATES, NMT_PRE_OPERATIONAL, NMT_START, cob_heartbeat, nmt_frame
from devices.config import ConfigError, RigConfig
from devices.node import DeviceError
from devices.one_master import AnotherMasterError, FrameCounter, OneMaster
from devices.profiles import eds_path, make_driver
from devices.receive import BusStats, ReceivePath
from devices.recorder import FrameRecorder
from devices.startup import ClockedSdoClient, MasterHeartbeat, configure_devices, wait_operational
from devices.valve import STATE_HOLD, SW_FAULT, ValveDriver, ValveStatus
from hil.core.clock import WALL, Clock
from hil.core.faults import Fault, FaultKind

__all__ = ["AnotherMasterError", "BusOpenError", "BusStats", "ClockedSdoClient", "CycleInputs", "DeviceSet",
           "FrameRecorder", "disconnect", "eds_path", "gateway_filters", "make_driver", "open_bus", "send_frames"]


def _word(raw: float) -> int:
    """A status word received as a float signal, as the integer it is (0 if none arrived yet)."""
    return int(raw) if math.isfinite(raw) else 0


@dataclass
class CycleInputs:
    """What one cycle read: values by signal name (SI), and what was missing."""

    values: dict[str, float]
    missing: dict[str, float]         # "device TPDOn" not received this cycle -> s since its last frame
    sync_time_s: float                # time.monotonic() at SYNC
    arrival_s: tuple[float, ...]      # time.monotonic() of each TPDO's arrival (nan if missing)
    faults: tuple[Fault, ...] = field(default=())   # hil.core.faults: the bus's first, then foreign frames, ...


class _OnPiece:
    """An attribute of the device set that lives on one of its public pieces, kept under the
    name by which tests and bench scripts reach the receive path's state and callbacks."""

    def __init__(self, piece: str, name: str) -> None:
        self.piece = piece
        self.name = name

    def __get__(self, ds: DeviceSet | None, owner: type | None = None) -> Any:
        if ds is None:
            return self
        return getattr(getattr(ds, self.piece), self.name)

    def __set__(self, ds: DeviceSet, value: Any) -> None:
        setattr(getattr(ds, self.piece), self.name, value)


class DeviceSet:
    """Every configured device behind one object: start-up, SYNC, read, write, safe state."""

    _slots = _OnPiece("receiver", "slots")
    _got = _OnPiece("receiver", "got")
    _sync_wall = _OnPiece("receiver", "sync_wall_s")
    _reading_done = _OnPiece("receiver", "reading_done")
    _on_tpdo = _OnPiece("receiver", "on_tpdo")
    _on_heartbeat = _OnPiece("receiver", "on_heartbeat")
    _on_emcy = _OnPiece("receiver", "on_emcy")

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
        self._lock = threading.Lock()       # shared by the receive path and the foreign-frame bookkeeping
        self._running = False               # start-up is over: what the bus shows now is a fault

        def running() -> bool:
            return self._running

        self.receiver = ReceivePath(rig, self.drivers, self.stats, self._lock, clock, running)
        self.voice = OneMaster(rig, tuple(v.dev for v in self.valves), self.stats, self._lock, clock, running)
        self.signal_names = self.receiver.signal_names
        self.values = self.receiver.values  # the receive path's list, updated in place
        self._node_of = {d.name: d.node_id for d in rig.devices}
        self._inline = False
        self._hb_task: MasterHeartbeat | None = None
        self._hb_next = math.inf            # monotonic time of the next master heartbeat sent by sync()
        self.lost: str | None = None        # why the bus connection is gone (None while it works)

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
        self.network.listeners.append(FrameCounter(self.stats, self.receiver.known, self.voice))
        if self.recorder is not None:
            self.network.listeners.append(self.recorder)
        if self.recorder is not None:              # canopen's SDO client sends through network.send_message
            send_message, recorder = self.network.send_message, self.recorder

            def send_and_record(can_id: int, data: bytes, remote: bool = False) -> None:
                send_message(can_id, data, remote)
                recorder.record_sent(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False,
                                                 is_remote_frame=remote, timestamp=self.clock.time()))

            self.network.send_message = send_and_record
        self.receiver.subscribe(self.network)
        if listen_s is None:
            listen_s = self.rig.gateway.listen_before_start_s
        if listen_s > 0:
            self.voice.listen(self._bus, self.network.listeners, listen_s)
        self.network.notifier = self.clock.listen(self._bus, self.network.listeners)   # canopen's connect()

    def send(self, cob_id: int, data: bytes) -> None:
        """Send one standard frame now (and record it): start-up's NMT and heartbeat frames."""
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        with self.network.send_lock:
            self._bus.send(msg)
        if self.recorder is not None:
            msg.timestamp = self.clock.time()
            self.recorder.record_sent(msg)

    # ------------------------------------------------------------------ one master per bus, census

    def pending_events(self) -> list[dict]:
        """Health events of the receive path not yet taken: ``foreign_frames`` (the first
        frame on each of our own COB-ids since the last reset: COB-id, count, time) and
        ``unknown_node`` (a heartbeat from a node the rig file does not name)."""
        return self.voice.pending_events()

    def nodes_found(self) -> list[dict]:
        """Every node heard on the bus: the configured ones (id, name, identity as checked
        at start-up, last heartbeat state) and those not in the rig file (``known`` False)."""
        hb_state = self.receiver.hb_state
        with self._lock:
            out = [{"node_id": d.node_id, "name": d.name, "known": True, "profile": d.profile,
                    "identity": {"vendor_id": d.identity.vendor_id, "product_code": d.identity.product_code,
                                 "revision": d.identity.revision},
                    "state": HB_STATES.get(hb_state.get(d.node_id, -1), "silent")} for d in self.rig.devices]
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
        configure_devices(self.network, self.drivers, gw, clock)
        self._hb_task = MasterHeartbeat(self.send, clock, cob_heartbeat(gw.node_id), gw.heartbeat_ms / 1000.0)
        self.send(0x000, nmt_frame(NMT_START, 0))
        wait_operational(self.rig.devices, self.receiver.hb_state, gw, clock)
        # one SYNC so that every value holds a reading before the first control cycle
        self.sync()
        if not self.wait(1.0):
            missing = [s.label for s in self.receiver.slots.values() if not s.arrived]
            raise DeviceError(f"devices: no answer to the first SYNC from {', '.join(missing)}")
        inp = self.read()
        self._reset_edge(inp.values)
        self.neutral()
        self.voice.refuse_if_foreign("during start-up")     # someone else began meanwhile: not two masters
        with self._lock:
            self.receiver.faults.clear()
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
            self.receiver.faults.clear()
            self.voice.faults.clear()          # a foreign frame after this is a new fault
            values = dict(zip(self.signal_names, self.values))
        return self._reset_edge(values)

    def not_operational(self) -> list[str]:
        """Devices whose last heartbeat is not OPERATIONAL (reset, pre-operational, stopped)."""
        hb_state = self.receiver.hb_state
        with self._lock:
            return [d.name for d in self.rig.devices if hb_state.get(d.node_id) != HB_OPERATIONAL]

    # ------------------------------------------------------------------ the cycle

    def sync(self) -> float:
        """Start a cycle: clear arrivals, send SYNC (and, once the cycle's thread owns the
        bus, the master heartbeat when it is due, in the same write); returns
        clock.monotonic() at SYNC."""
        rx = self.receiver
        rx.start_cycle()
        now = rx.sync_time_s
        frames = [(self.rig.gateway.sync_cob_id, b"")]
        if now >= self._hb_next:
            gw = self.rig.gateway
            frames.append((cob_heartbeat(gw.node_id), bytes((HB_OPERATIONAL,))))
            self._hb_next = max(self._hb_next + gw.heartbeat_ms / 1000.0, now)
        self._send_cycle(frames)
        return rx.sync_time_s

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
        bus, listeners, clock, rx = self._bus, self.network.listeners, self.clock, self.receiver
        end = clock.monotonic() + timeout_s
        while True:
            if rx.got == rx.n_slots:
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
                return rx.got == rx.n_slots
            for listener in listeners:
                listener.on_message_received(msg)

    def wait(self, timeout_s: float) -> bool:
        """Wait until every TPDO of this cycle arrived, at most ``timeout_s``; True if all did."""
        if self._inline:
            return self._pump(timeout_s)
        return self.clock.wait(self.receiver.complete, timeout_s)

    def read(self) -> CycleInputs:
        """This cycle's values (the last received where a TPDO is missing), and faults."""
        if self._inline:
            self._pump(0.0)
        rx = self.receiver
        now = self.clock.monotonic()
        wall = self.clock.time()
        with self._lock:
            rx.reading_done = True
            slots = rx.slots.values()
            missing = {s.label: (now - s.stamp if s.stamp == s.stamp else math.inf) for s in slots if not s.arrived}
            self.stats.missing_tpdos += len(missing)
            values = dict(zip(self.signal_names, self.values))
            arrival = tuple(s.stamp if s.arrived else math.nan for s in slots)
            voice = self.voice.faults
            faults = [*voice.values(), *rx.faults] if voice else list(rx.faults)
        hb_last, factor = rx.hb_last, self._hb_factor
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
        return CycleInputs(values, missing, rx.sync_time_s, arrival, tuple(faults))

    def write(self, spool_frac: tuple[float, ...], state: str) -> None:
        """One RPDO per valve: control word for ``state`` and its spool setpoint (fraction)."""
        self._send_cycle([(v.dev.rpdos[0].cob_id, v.encode_command(state, u))
                          for v, u in zip(self.valves, spool_frac)])

    def neutral(self, state: str = STATE_HOLD) -> None:
        """Safe state: every valve to HOLD (neutral spool)."""
        self.write((0.0,) * len(self.valves), state)

    def valve_states(self) -> dict[str, str]:
        """Last reported state of each valve (from its status word)."""
        index = self.receiver.index
        with self._lock:
            out = {}
            for v in self.valves:
                out[v.dev.name] = ValveStatus(_word(self.values[index[v.status_signal]])).state
        return out

    def node_operational(self, name: str) -> bool:
        """True if the device's last heartbeat said OPERATIONAL (one dict read: cycle-safe)."""
        return self.receiver.hb_state.get(self._node_of[name]) == HB_OPERATIONAL

    def clear_faults(self) -> None:
        """Forget the device and foreign-frame faults seen so far, without resetting any valve."""
        with self._lock:
            self.receiver.faults.clear()
            self.voice.faults.clear()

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
