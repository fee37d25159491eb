"""CiA 301 basics shared by the drivers and the simulated devices: COB-ids, NMT
commands, heartbeat states, EMCY frames. Pure functions on bytes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = [
    "COB_NMT",
    "EMCY_TEXT",
    "HB_BOOTUP",
    "HB_OPERATIONAL",
    "HB_PRE_OPERATIONAL",
    "HB_STATES",
    "HB_STOPPED",
    "NMT_PRE_OPERATIONAL",
    "NMT_RESET_COMMUNICATION",
    "NMT_RESET_NODE",
    "NMT_START",
    "NMT_STOP",
    "Emcy",
    "FrameError",
    "cob_emcy",
    "cob_heartbeat",
    "cob_sdo_rx",
    "cob_sdo_tx",
    "decode_emcy",
    "decode_heartbeat",
    "encode_emcy",
    "nmt_frame",
    "service_cob_ids",
]

COB_NMT = 0x000
"""The NMT command's COB-id (the master's, to every node)."""

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F
HB_STATES = {HB_BOOTUP: "BOOTUP", HB_STOPPED: "STOPPED", HB_OPERATIONAL: "OPERATIONAL",
             HB_PRE_OPERATIONAL: "PRE-OPERATIONAL"}

# Emergency error codes (CiA 301 table 21, CiA 408 additions), the ones this project meets.
EMCY_TEXT = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x3000: "voltage",
    0x4000: "temperature",
    0x5000: "device hardware",
    0x6000: "device software",
    0x7000: "additional modules",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8200: "protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8250: "RPDO timeout",
    0x9000: "external error",
    0xFF00: "device specific",
}


class FrameError(ValueError):
    """A frame that cannot be decoded (wrong DLC, value out of range). Counted, never fatal."""


def cob_emcy(node_id: int) -> int:
    return 0x080 + node_id


def cob_heartbeat(node_id: int) -> int:
    return 0x700 + node_id


def cob_sdo_tx(node_id: int) -> int:
    """Server -> client (the device's answers)."""
    return 0x580 + node_id


def cob_sdo_rx(node_id: int) -> int:
    """Client -> server (requests to the device)."""
    return 0x600 + node_id


def service_cob_ids(node_id: int) -> tuple[int, int, int, int]:
    """The COB-ids of a node's own services: EMCY, SDO answer, SDO request, heartbeat."""
    return cob_emcy(node_id), cob_sdo_tx(node_id), cob_sdo_rx(node_id), cob_heartbeat(node_id)


def nmt_frame(command: int, node_id: int = 0) -> bytes:
    """Data of an NMT command frame (COB-id 0x000); node_id 0 addresses every node."""
    return bytes((command, node_id))


@dataclass(frozen=True, slots=True)
class Emcy:
    """A decoded emergency message."""

    code: int
    register: int
    data: bytes

    @property
    def text(self) -> str:
        desc = EMCY_TEXT.get(self.code) or EMCY_TEXT.get(self.code & 0xFF00) or EMCY_TEXT.get(
            self.code & 0xF000, "unknown")
        return f"EMCY 0x{self.code:04X} ({desc}), error register 0x{self.register:02X}, data {self.data.hex()}"


def decode_emcy(data: bytes) -> Emcy:
    """EMCY payload: error code (u16 LE), error register (u8), 5 manufacturer bytes."""
    if len(data) != 8:
        raise FrameError(f"EMCY: DLC {len(data)} != 8")
    code, reg = struct.unpack_from("<HB", data)
    return Emcy(code, reg, bytes(data[3:8]))


def encode_emcy(code: int, register: int, data: bytes = b"") -> bytes:
    return struct.pack("<HB", code, register) + bytes(data[:5]).ljust(5, b"\0")


def decode_heartbeat(data: bytes) -> int:
    """Heartbeat payload: one byte of NMT state (bit 7, the toggle bit, ignored)."""
    if len(data) != 1:
        raise FrameError(f"heartbeat: DLC {len(data)} != 1")
    state = data[0] & 0x7F
    if state not in HB_STATES:
        raise FrameError(f"heartbeat: state 0x{state:02X} is not a CiA 301 NMT state")
    return state
