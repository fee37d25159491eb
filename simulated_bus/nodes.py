"""Simulated CANopen devices: the rig model behind the same protocol as the real ones.

Each node is a ``canopen.LocalNode`` built from the EDS file the driver uses
(``devices/eds``), so device and emulation share one object dictionary: SDO
server, NMT slave and heartbeat producer come from canopen. On top:

- sensors answer SYNC with their synchronous TPDOs while OPERATIONAL, packing
  the objects the master mapped (read back from 0x1800/0x1A00, as configured over
  SDO) with the rig's current raw readings;
- valves take their RPDO (control word + setpoint, mapping from 0x1400/0x1600),
  run the CiA 408 state machine of :mod:`devices.valve`, report status word and
  actual spool in their TPDO, consume the master's heartbeat (0x1016) and watch
  their setpoints (0x2000): when either stops they go to the neutral spool,
  set the fault bits and send EMCY 0x8130 or 0x8250, as CiA 408 devices do.

When and how the nodes' answers to a SYNC are sent is :mod:`simulated_bus.sync_responder`.

This is the only place that imports both the device layer and the rig model.
Which physical reading feeds which object is the rig's wiring: it follows the
signal names of the rig configuration (hil.core.signals: ``q1_rad`` -> encoder counts of
joint 1, ``pa2_pa`` -> chamber A pressure of cylinder 2, ...); a valve's objects are its
CiA 408 ones (devices.config.VALVE_STATUS_WORD, ...).
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable

import canopen

from devices.cia301 import HB_OPERATIONAL, cob_emcy, cob_heartbeat, encode_emcy
from devices.config import VALVE_CONTROL_WORD, VALVE_SETPOINT, VALVE_SPOOL_ACTUAL, VALVE_STATUS_WORD, Device, RigConfig
from devices.deviceset import eds_path
from devices.valve import (
    CW_ACTIVE,
    CW_ENABLE,
    CW_HOLD,
    CW_RESET,
    STATE_ACTIVE,
    STATE_DISABLED,
    STATE_FAULT_HOLD,
    STATE_HOLD,
    status_word,
)
from hil.core.clock import WALL, Clock
from hil.core.signals import SENSOR_READINGS
from simulated_bus.sync_responder import SyncResponder

__all__ = ["SENSOR_WIRING", "SPOOL_FULL_SCALE", "SimulatedNode", "SimulatedSensor", "SimulatedValve", "build_nodes"]

SPOOL_FULL_SCALE = 16384  # CiA 408: 0x4000 = 100 %

# signal name -> index into SensorModel.raw()'s flat tuple (e1, e2, pot, pA1, pB1, pA2, pB2, pA3, pB3, p_supply)
SENSOR_WIRING = {name: i for i, name in enumerate(SENSOR_READINGS)}

_TYPE_CODE = {(8, True): "b", (8, False): "B", (16, True): "h", (16, False): "H", (32, True): "i", (32, False): "I"}


class SimulatedNode:
    """A LocalNode with its identity set from the configuration and PDO maps cached."""

    def __init__(self, dev: Device, network: canopen.Network, clock: Clock = WALL) -> None:
        self.dev = dev
        self.network = network
        self.clock = clock
        self.node = canopen.LocalNode(dev.node_id, eds_path(dev.profile))
        ident = dev.identity
        for sub, val in ((1, ident.vendor_id), (2, ident.product_code), (3, ident.revision),
                         (4, ident.serial or 0)):
            self.node.set_data(0x1018, sub, struct.pack("<I", val))
        self._dirty = True
        self._tpdos: list[tuple[int, struct.Struct, tuple[tuple[int, int], ...]]] = []
        self.node.add_write_callback(self._on_write)
        network.add_node(self.node)
        self.sent = 0
        # fault injection (simulated_bus.faults): stop answering SYNC / stop the heartbeat
        self.silent = False
        self.silent_heartbeat = False
        self.send_errors = 0               # frames the bus refused (e.g. while it is down)
        self.resets = 0
        self.on_change: Callable[[], None] | None = None   # what it would answer the next SYNC changed

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if 0x1400 <= index <= 0x1BFF or index in (0x1016, 0x2000):
            self._dirty = True

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def _u32(self, index: int, sub: int) -> int:
        return struct.unpack("<I", self.node.get_data(index, sub))[0]

    def _u8(self, index: int, sub: int) -> int:
        return self.node.get_data(index, sub)[0]

    def _read_map(self, comm: int, mapping: int):
        """(COB-id, struct, ((index, sub), ...)) of a PDO as configured, or None if disabled."""
        cob = self._u32(comm, 1)
        if cob & 0x80000000:
            return None
        n = self._u8(mapping, 0)
        fmt, objs = "<", []
        for i in range(1, n + 1):
            e = self._u32(mapping, i)
            index, sub, bits = e >> 16, (e >> 8) & 0xFF, e & 0xFF
            obj = self.node.object_dictionary[index]
            var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
            signed = var.data_type in canopen.objectdictionary.SIGNED_TYPES
            fmt += _TYPE_CODE[(bits, signed)]
            objs.append((index, sub))
        return cob & 0x7FF, struct.Struct(fmt), tuple(objs)

    def refresh_maps(self) -> None:
        self._tpdos = []
        for k in range(4):
            if 0x1800 + k in self.node.object_dictionary:
                m = self._read_map(0x1800 + k, 0x1A00 + k)
                if m is not None:
                    self._tpdos.append(m)
        self._dirty = False

    def collect_tpdos(self, value_of, out: list[tuple[int, bytes]]) -> None:
        """Append every enabled TPDO, packed with ``value_of((index, sub)) -> raw int``, to ``out``."""
        if self._dirty:
            self.refresh_maps()
        for cob, st, objs in self._tpdos:
            out.append((cob, st.pack(*[value_of(o) for o in objs])))
            self.sent += 1

    def emcy(self, code: int, register: int = 0x11) -> None:
        """Send an EMCY frame; a bus that refuses it (down, reconnecting) is counted, not raised."""
        try:
            self.network.send_message(cob_emcy(self.dev.node_id), encode_emcy(code, register))
        except Exception:  # noqa: BLE001 - the bus is down: a real node's frame would be lost too
            self.send_errors += 1

    def heartbeat_ms(self) -> int:
        """The producer heartbeat time in 0x1017, ms (0: off)."""
        return struct.unpack("<H", self.node.get_data(0x1017, 0))[0]

    def restart_heartbeat(self) -> None:
        """Start the heartbeat again from 0x1017 (after a reconnect), unless silenced or off."""
        if not self.silent_heartbeat and self.node.nmt.state != "INITIALISING":
            self.node.nmt.start_heartbeat(self.heartbeat_ms())

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()

    def set_silent(self, pdo: bool, heartbeat: bool) -> None:
        """Fault injection: stop (or resume) the TPDOs and the heartbeat. A silenced node
        still answers SDO requests (its start-up by the master restarts no heartbeat)."""
        self.silent = pdo
        self.silent_heartbeat = heartbeat
        self._changed()
        if heartbeat:
            self.node.nmt.stop_heartbeat()
        else:
            self.restart_heartbeat()

    def reset_node(self, keep_config: bool = False) -> None:
        """NMT reset as a real node does it: heartbeat stops, the object dictionary returns
        to its defaults (unless ``keep_config``: parameters stored in the device), the
        boot-up message goes out and the node enters PRE-OPERATIONAL (heartbeat from 0x1017,
        off by default)."""
        self.node.nmt.stop_heartbeat()
        if not keep_config:
            ident = {s: self.node.get_data(0x1018, s) for s in (1, 2, 3, 4)}
            self.node.data_store.clear()
            for s, v in ident.items():
                self.node.set_data(0x1018, s, v)
        self._dirty = True
        self._reset_application()
        self.resets += 1
        self._changed()
        try:
            self.node.nmt.send_command(0x81)   # reset: state INITIALISING, boot-up message
            self.node.nmt.send_command(0x80)   # -> PRE-OPERATIONAL, heartbeat from 0x1017
        except Exception:  # noqa: BLE001 - bus down: the boot-up message is lost
            self.send_errors += 1

    def _reset_application(self) -> None:
        """Device-specific state back to power-on (valves override this)."""


class SimulatedSensor(SimulatedNode):
    """Encoder or measuring amplifier: raw readings from the rig, TPDOs on SYNC."""

    def __init__(self, dev: Device, network: canopen.Network, raw_source, clock: Clock = WALL) -> None:
        super().__init__(dev, network, clock)
        self._raw_source = raw_source      # () -> flat tuple of raw readings
        self._wiring: dict[tuple[int, int], int] = {}
        for p in dev.tpdos:
            for s in p.signals:
                if s.name not in SENSOR_WIRING:
                    raise ValueError(f"devices.{dev.name}: no rig reading is wired to signal {s.name!r}")
                self._wiring[(s.index, s.subindex)] = SENSOR_WIRING[s.name]

    def on_sync(self, out: list[tuple[int, bytes]]) -> None:
        if self.silent or not self.operational:
            return
        raw = self._raw_source()
        wiring = self._wiring
        self.collect_tpdos(lambda o: raw[wiring[o]] if o in wiring else 0, out)


class SimulatedValve(SimulatedNode):
    """CiA 408 valve: state machine, neutral on lost master heartbeat or setpoints."""

    def __init__(self, dev: Device, network: canopen.Network, spool_actual, clock: Clock = WALL) -> None:
        super().__init__(dev, network, clock)
        self._spool_actual = spool_actual  # () -> spool position fraction of the rig
        self.state = STATE_DISABLED
        self.hb_lost = False
        self.setpoint_timeout = False
        self.setpoint_frac = 0.0
        self._last_cw = 0
        self._rpdo = None
        self._last_rpdo = clock.monotonic()
        self._master_last = clock.monotonic()
        self._lock = threading.Lock()
        self.emcy_sent: list[int] = []
        self._rpdo_cob = None
        self._master_cob = None
        self._master_id = 0

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        """An SDO write: the control word and the setpoint act as their RPDO would (CiA 408)."""
        super()._on_write(index, subindex, od, data)
        if index == 0x6040 and len(data) >= 2:
            cw = struct.unpack_from("<H", data)[0]
            with self._lock:
                self._apply_control_word(cw)
                self._last_cw = cw
        elif index == 0x6300 and subindex == 1 and len(data) >= 2:
            with self._lock:
                self.setpoint_frac = struct.unpack_from("<h", data)[0] / SPOOL_FULL_SCALE

    def _reset_application(self) -> None:
        with self._lock:
            self.state = STATE_DISABLED
            self.hb_lost = self.setpoint_timeout = False
            self.setpoint_frac = 0.0
            self._last_cw = 0

    def internal_fault(self, code: int) -> None:
        """Fault injection: an internal fault (e.g. 0x5000 device hardware): FAULT_HOLD
        (neutral spool), EMCY with ``code``; cleared by the control word's reset bit."""
        with self._lock:
            self._fault(code)
        self._changed()

    # --- configuration read back from the OD
    def refresh_maps(self) -> None:
        super().refresh_maps()
        old = self._rpdo_cob
        m = self._read_map(0x1400, 0x1600)
        if old is not None:
            self.network.unsubscribe(old, self.on_rpdo)
        self._rpdo = m
        self._rpdo_cob = None
        if m is not None:
            self._rpdo_cob = m[0]
            self.network.subscribe(m[0], self.on_rpdo)
        hb = self._u32(0x1016, 1)
        if self._master_cob is not None:
            self.network.unsubscribe(self._master_cob, self.on_master_heartbeat)
            self._master_cob = None
        self._master_id = (hb >> 16) & 0x7F
        self._master_timeout_s = (hb & 0xFFFF) / 1000.0
        if self._master_id:
            self._master_cob = cob_heartbeat(self._master_id)
            self.network.subscribe(self._master_cob, self.on_master_heartbeat)
        self._setpoint_timeout_s = struct.unpack("<H", self.node.get_data(0x2000, 0))[0] / 1000.0
        now = self.clock.monotonic()
        self._master_last = self._last_rpdo = now   # watchdogs start from the new configuration

    def on_master_heartbeat(self, can_id: int, data, timestamp: float) -> None:
        if len(data) == 1 and data[0] & 0x7F == HB_OPERATIONAL:
            self._master_last = self.clock.monotonic()

    def before_command(self, timestamp: float) -> None:
        """Called before a new setpoint takes effect, with its frame's stamp (s since the
        epoch): the rig runner brings its model up to this instant, so the old command holds
        exactly until the RPDO's end on the wire."""

    on_command: Callable[[SimulatedValve], None] | None = None
    """Called after a new setpoint took effect (the rig runner prepares the next SYNC's answer
    once every valve has its command)."""

    @property
    def takes_rpdo(self) -> bool:
        """OPERATIONAL with an RPDO mapped: a command is expected every cycle."""
        return self._rpdo is not None and self.operational

    def on_rpdo(self, can_id: int, data, timestamp: float) -> None:
        m = self._rpdo
        if m is None or len(data) != m[1].size or not self.operational:
            return
        self.before_command(timestamp)
        vals = dict(zip(m[2], m[1].unpack(bytes(data))))
        cw = vals.get(VALVE_CONTROL_WORD, 0)
        sp = vals.get(VALVE_SETPOINT, 0)
        with self._lock:
            self._last_rpdo = self.clock.monotonic()
            self._apply_control_word(cw)
            self.setpoint_frac = sp / SPOOL_FULL_SCALE
            self._last_cw = cw
        if self.on_command is not None:
            self.on_command(self)

    def _apply_control_word(self, cw: int) -> None:
        if self.state == STATE_FAULT_HOLD:
            if cw & CW_RESET and not self._last_cw & CW_RESET:
                self.hb_lost = self.setpoint_timeout = False
                self.state = STATE_DISABLED
                self.emcy(0x0000, 0x00)
            return
        if not cw & CW_ENABLE:
            self.state = STATE_DISABLED
        elif cw & (CW_HOLD | CW_ACTIVE) == (CW_HOLD | CW_ACTIVE):
            if self.state != STATE_ACTIVE:
                self._last_rpdo = self.clock.monotonic()
            self.state = STATE_ACTIVE
        else:
            self.state = STATE_HOLD

    def _fault(self, code: int) -> None:
        self.state = STATE_FAULT_HOLD
        self.emcy(code)
        self.emcy_sent.append(code)

    def tick(self, now: float) -> None:
        """Watchdogs; called by the rig runner every few ms."""
        if not self.operational:
            return
        if self._dirty:
            self.refresh_maps()
        with self._lock:
            if self.state == STATE_FAULT_HOLD:
                return
            if self._master_id and self._master_timeout_s > 0 and now - self._master_last > self._master_timeout_s:
                self.hb_lost = True
                self._fault(0x8130)
            elif (self.state == STATE_ACTIVE and self._setpoint_timeout_s > 0
                  and now - self._last_rpdo > self._setpoint_timeout_s):
                self.setpoint_timeout = True
                self._fault(0x8250)

    @property
    def command(self) -> float:
        """The spool command the valve's own electronics apply (fraction): 0 unless ACTIVE and
        OPERATIONAL (a CiA 408 valve outside OPERATIONAL has its output stage off, as the
        gateway assumes: hil.gateway.process.DeviceSetHardware.read)."""
        return self.setpoint_frac if self.state == STATE_ACTIVE and self.operational else 0.0

    @property
    def status(self) -> int:
        return status_word(self.state, self.hb_lost, self.setpoint_timeout)

    def on_sync(self, out: list[tuple[int, bytes]]) -> None:
        if self.silent or not self.operational:
            return
        actual = round(self._spool_actual() * SPOOL_FULL_SCALE)
        actual = max(-32768, min(32767, actual))
        status = self.status
        self.collect_tpdos(lambda o: status if o == VALVE_STATUS_WORD else (actual if o == VALVE_SPOOL_ACTUAL else 0),
                           out)


def build_nodes(rig: RigConfig, network: canopen.Network, raw_source, spool_actual, clock: Clock = WALL,
                answer_delay_s: Callable[[object], float] | None = None):
    """Simulated nodes for every configured device: (sensors, valves in configuration order,
    the :class:`SyncResponder` answering the configured SYNC for all of them; on a simulated
    clock each node answers ``answer_delay_s(node)`` after the SYNC).

    ``raw_source()`` gives the rig's flat raw reading tuple (see SENSOR_WIRING);
    ``spool_actual(i)`` the spool position fraction of valve i (0-based).
    """
    sensors, valves = [], []
    for d in rig.devices:
        if d.profile == "cia408":
            i = len(valves)
            valves.append(SimulatedValve(d, network, lambda i=i: spool_actual(i), clock))
        else:
            sensors.append(SimulatedSensor(d, network, raw_source, clock))
    return sensors, valves, SyncResponder(network, [*sensors, *valves], rig.gateway.sync_cob_id, clock,
                                          answer_delay_s)
