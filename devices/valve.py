"""Servo valve, CiA 408: control word 0x6040, status word 0x6041, device mode 0x6042,
device control mode 0x6043, spool setpoint 0x6300:1 and actual value 0x6301:1
(16384 = 100 % stroke).

Device state machine (the subset of CiA 408 these valves implement; bits of the
control word request a state, the status word reports it):

    control word  bit 0 D enable, bit 1 H hold, bit 2 M device mode active, bit 3 R fault reset
    status word   bit 0 D, bit 1 H, bit 2 M (the state reached), bit 3 F fault,
                  bit 4 master heartbeat lost, bit 5 setpoint (RPDO) timeout,
                  bit 15 ready (spool following the setpoint)

    DISABLED --D--> HOLD --D+H+M--> ACTIVE (follows 0x6300)
    ACTIVE --M=0--> HOLD,  any --D=0--> DISABLED
    any --fault (master heartbeat or setpoints stop)--> FAULT_HOLD: spool neutral,
        EMCY 0x8130 (heartbeat) or 0x8250 (RPDO timeout); --R, cause gone--> DISABLED

In every state but ACTIVE the spool is held at neutral (0). At start-up the
driver sets device mode 1 (setpoint from the bus), control mode 1 (spool position),
the master heartbeat consumer 0x1016 and the setpoint timeout 0x2000.
"""

from __future__ import annotations

from dataclasses import dataclass

from devices.config import VALVE_SPOOL_ACTUAL, VALVE_STATUS_WORD, Device
from devices.node import TRANSMISSION_ASYNC, DeviceDriver, SdoLike

__all__ = [
    "CW_ACTIVE",
    "CW_ENABLE",
    "CW_HOLD",
    "CW_RESET",
    "NEUTRAL_SPOOL",
    "STATE_ACTIVE",
    "STATE_DISABLED",
    "STATE_FAULT_HOLD",
    "STATE_HOLD",
    "SW_FAULT",
    "SW_HB_LOST",
    "SW_READY",
    "SW_SETPOINT_TIMEOUT",
    "ValveDriver",
    "ValveStatus",
    "control_word",
    "state_from_status",
    "spool_neutral",
    "status_word",
]

CW_ENABLE = 0x0001
CW_HOLD = 0x0002
CW_ACTIVE = 0x0004
CW_RESET = 0x0008

SW_FAULT = 0x0008
SW_HB_LOST = 0x0010
SW_SETPOINT_TIMEOUT = 0x0020
SW_READY = 0x8000

STATE_DISABLED = "DISABLED"
STATE_HOLD = "HOLD"
STATE_ACTIVE = "ACTIVE"
STATE_FAULT_HOLD = "FAULT_HOLD"

NEUTRAL_SPOOL = 0.01
"""|spool| (fraction of full stroke) below which a valve counts as neutral: the actual value's
quantisation and noise stay below it, a spool that still meters flow does not."""

DEVICE_MODE_BUS_SETPOINT = 1
CONTROL_MODE_SPOOL_POSITION = 1


def spool_neutral(spool: float) -> bool:
    """The spool is at neutral (:data:`NEUTRAL_SPOOL`): the one test of it, for the gateway's
    reading of a valve's actual spool and for mock hardware's model spool alike."""
    return abs(spool) < NEUTRAL_SPOOL


def control_word(state: str, reset: bool = False) -> int:
    """Control word requesting ``state`` (DISABLED, HOLD or ACTIVE), optionally with fault reset."""
    cw = {STATE_DISABLED: 0, STATE_HOLD: CW_ENABLE | CW_HOLD,
          STATE_ACTIVE: CW_ENABLE | CW_HOLD | CW_ACTIVE}[state]
    return cw | (CW_RESET if reset else 0)


def status_word(state: str, hb_lost: bool = False, setpoint_timeout: bool = False) -> int:
    """Status word a valve in ``state`` reports."""
    sw = {STATE_DISABLED: 0, STATE_HOLD: 0x0003, STATE_ACTIVE: 0x0007 | SW_READY, STATE_FAULT_HOLD: SW_FAULT}[state]
    return sw | (SW_HB_LOST if hb_lost else 0) | (SW_SETPOINT_TIMEOUT if setpoint_timeout else 0)


def state_from_status(sw: int) -> str:
    if sw & SW_FAULT:
        return STATE_FAULT_HOLD
    if sw & 0x0007 == 0x0007:
        return STATE_ACTIVE
    if sw & 0x0003 == 0x0003:
        return STATE_HOLD
    return STATE_DISABLED


@dataclass(frozen=True, slots=True)
class ValveStatus:
    word: int

    @property
    def state(self) -> str:
        return state_from_status(self.word)

    @property
    def fault(self) -> bool:
        return bool(self.word & SW_FAULT)

    @property
    def text(self) -> str:
        causes = [n for bit, n in ((SW_HB_LOST, "master heartbeat lost"),
                                   (SW_SETPOINT_TIMEOUT, "setpoint timeout")) if self.word & bit]
        return self.state + (f" ({', '.join(causes)})" if causes else "")


class ValveDriver(DeviceDriver):
    """A CiA 408 valve. ``status_signal`` and ``spool_signal`` are the names (in the rig
    configuration) of its status word (0x6041) and actual spool (0x6301:1), found by object."""

    profile = "cia408"

    def __init__(self, dev: Device) -> None:
        super().__init__(dev)
        self.status_signal = dev.signal_at(VALVE_STATUS_WORD).name
        self.spool_signal = dev.signal_at(VALVE_SPOOL_ACTUAL).name

    def configure_profile(self, sdo: SdoLike, master_node_id: int) -> None:
        d = self.dev
        # HOLD with a zero setpoint first: a valve re-configured while it is still ACTIVE (the
        # bus came back after a loss) would otherwise apply its last setpoint again at NMT start
        self._write(sdo, 0x6300, 1, "<h", 0)
        self._write(sdo, 0x6040, 0, "<H", control_word(STATE_HOLD))
        self._write(sdo, 0x6042, 0, "<b", DEVICE_MODE_BUS_SETPOINT)
        self._write(sdo, 0x6043, 0, "<b", CONTROL_MODE_SPOOL_POSITION)
        self._write(sdo, 0x2000, 0, "<H", d.setpoint_timeout_ms)
        self._write(sdo, 0x1016, 1, "<I", (master_node_id << 16) | d.consumer_heartbeat_ms)
        p = d.rpdos[0]
        self.configure_pdo(sdo, 0x1400 + p.number - 1, 0x1600 + p.number - 1, p, TRANSMISSION_ASYNC)

    def encode_command(self, state: str, spool_frac: float, reset: bool = False) -> bytes:
        """RPDO bytes: control word for ``state`` and the setpoint (0 unless ACTIVE)."""
        return self.rpdo_codecs[0].encode((control_word(state, reset), spool_frac if state == STATE_ACTIVE else 0.0))
