"""Kongsberg "EM Attitude 3000": a 10-byte binary frame, little-endian (LSB first).

    byte 0     sensor status: 0x00 (no status: the older EM 1000 layout), 0x90 valid with full
               accuracy, 0x91-0x99 valid with reduced accuracy, 0x9A-0x9F not valid (e.g.
               calibration), 0xA0-0xAF sensor error
    byte 1     0x90
    bytes 2-3  roll,    int16, 0.01 deg, positive port side up, +-179.99
    bytes 4-5  pitch,   int16, 0.01 deg, positive bow up, +-179.99
    bytes 6-7  heave,   int16, 1 cm, positive up, +-9.99 m
    bytes 8-9  heading, 0.01 deg, 0..359.99

Status 0x9A-0xAF is invalid; 0x91-0x99 is published and counted as degraded. No checksum, no
rates, no time: the bridge differentiates and uses the receive time. Its 1 cm heave and 0.01 deg
steps are the format's own resolution.
"""

from __future__ import annotations

import math
import struct

from hil.link.mru_formats.motion import BadInput, VesselMotion

__all__ = ["SIZE", "decode", "encode"]

SIZE = 10
_LAYOUT = struct.Struct("<BBhhhH")


def decode(frame: bytes) -> VesselMotion:
    """One 10-byte frame -> VesselMotion."""
    if len(frame) != SIZE:
        raise BadInput("truncated" if len(frame) < SIZE else "malformed", f"EM3000 frame of {len(frame)} bytes, not 10")
    status, sync, roll, pitch, heave, heading = _LAYOUT.unpack(frame)
    if sync != 0x90 or not (status == 0x00 or 0x90 <= status <= 0xAF):
        raise BadInput("unknown", f"{frame[:2].hex()}: not an EM3000 frame start (status, 0x90)")
    if status >= 0x9A:
        what = "sensor error" if status >= 0xA0 else "data not valid"
        raise BadInput("invalid", f"EM3000 status 0x{status:02X}: {what}")
    if abs(roll) > 17999 or abs(pitch) > 17999 or abs(heave) > 999 or heading > 35999:
        raise BadInput("range", f"EM3000 roll {roll}, pitch {pitch}, heave {heave}, heading {heading}: beyond "
                                "+-17999, +-17999 (0.01 deg), +-999 cm, 0..35999")
    return VesselMotion(roll_deg=roll / 100.0, pitch_deg=pitch / 100.0, heave_m=heave / 100.0,
                        heading_deg=heading / 100.0, degraded=0x91 <= status <= 0x99)


def _q(v: float, lim: int) -> int:
    return max(-lim, min(lim, round(v)))


def encode(m: VesselMotion) -> bytes:
    """The 10-byte frame of ``m`` (status 0x90), rounded to 0.01 deg and 1 cm."""
    heading = 0.0 if math.isnan(m.heading_deg) else m.heading_deg % 360.0
    return _LAYOUT.pack(0x90, 0x90, _q(m.roll_deg * 100.0, 17999), _q(m.pitch_deg * 100.0, 17999),
                        _q(m.heave_m * 100.0, 999), min(35999, round(heading * 100.0)))
