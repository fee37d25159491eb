"""Kongsberg "KM Binary" (``#KMB``): the MRU's full state in one little-endian datagram, with the
sender's UTC time and the rates.

    offset  type     field
    0       char[4]  "#KMB"
    4       uint16   datagram length, bytes (132 for version 1; later versions append fields)
    6       uint16   datagram version
    8       uint32   UTC seconds (UNIX)          12  uint32  UTC nanoseconds
    16      uint32   status word
    20      float64  latitude deg                28  float64 longitude deg
    36      float32  ellipsoid height m
    40      float32  roll deg (positive port side up)     44  pitch deg (positive bow up)
    48      float32  heading deg                          52  heave m (positive DOWN)
    56      float32  roll rate deg/s    60 pitch rate deg/s    64 yaw rate deg/s
    68      float32  north, east, down velocity m/s (68, 72, 76)
    80      float32  latitude, longitude, height error m; roll, pitch, heading error deg; heave
                     error m (80 ... 104)
    108     float32  north, east, down acceleration m/s^2 (108, 112, 116)
    120     uint32   delayed heave UTC seconds, 124 uint32 nanoseconds, 128 float32 delayed heave m

Status word: bit 0 horizontal position and velocity, 1 roll and pitch, 2 heading, 3 heave and
vertical velocity, 4 acceleration, 5 delayed heave not valid; bits 16-21 the same items valid
with reduced performance. Bit 1 or 3 set is invalid; bit 17 or 19 is published as degraded.
The sample's time is the sender's; the rates are the stream's: roll and pitch rate, and the
heave rate is minus the down velocity. No checksum. Ranges: |roll| <= 180, |pitch| <= 90,
|heave| <= 100 m, rates <= 1000 deg/s, |down velocity| <= 100 m/s, nanoseconds < 1e9.
"""

from __future__ import annotations

import math
import struct

from hil.link.mru_formats.motion import BadInput, VesselMotion

__all__ = ["SIZE", "decode", "encode"]

_LAYOUT = struct.Struct("<4sHHIIIddf4f3f3f7f3fIIf")
SIZE = _LAYOUT.size            # 132
assert SIZE == 132
_INVALID_ROLL_PITCH, _INVALID_HEAVE = 1 << 1, 1 << 3
_REDUCED_ROLL_PITCH, _REDUCED_HEAVE = 1 << 17, 1 << 19


def decode(frame: bytes) -> VesselMotion:
    """One ``#KMB`` datagram (the framer checked its start and length) -> VesselMotion with the
    sender's time and the stream's rates."""
    if len(frame) < SIZE:
        raise BadInput("truncated", f"#KMB datagram of {len(frame)} bytes, fewer than {SIZE}")
    v = _LAYOUT.unpack_from(frame)
    sync, length, _version, sec, nsec, status = v[:6]
    if sync != b"#KMB":
        raise BadInput("unknown", f"{sync!r}: not a #KMB datagram")
    if length != len(frame):
        raise BadInput("malformed", f"#KMB length field {length} but {len(frame)} bytes")
    roll, pitch, _heading, heave_down, roll_rate, pitch_rate, _yaw_rate = v[9:16]
    v_down = v[18]
    if status & (_INVALID_ROLL_PITCH | _INVALID_HEAVE):
        raise BadInput("invalid", f"#KMB status 0x{status:08X}: roll and pitch or heave not valid")
    used = (roll, pitch, heave_down, roll_rate, pitch_rate, v_down)
    if not all(math.isfinite(x) for x in used):
        raise BadInput("range", f"#KMB roll, pitch, heave, rates, down velocity {used}: not all finite")
    if (abs(roll) > 180.0 or abs(pitch) > 90.0 or abs(heave_down) > 100.0 or abs(roll_rate) > 1000.0
            or abs(pitch_rate) > 1000.0 or abs(v_down) > 100.0 or nsec >= 1_000_000_000):
        raise BadInput("range", f"#KMB roll {roll:g}, pitch {pitch:g}, heave {heave_down:g}, rates {roll_rate:g}, "
                                f"{pitch_rate:g}, down velocity {v_down:g}, ns {nsec}: out of range")
    return VesselMotion(roll_deg=roll, pitch_deg=pitch, heave_m=-heave_down, heading_deg=v[11],
                        roll_rate_deg_s=roll_rate, pitch_rate_deg_s=pitch_rate, heave_rate_m_s=-v_down,
                        sender_time_s=sec + nsec * 1e-9,
                        degraded=bool(status & (_REDUCED_ROLL_PITCH | _REDUCED_HEAVE)))


def encode(m: VesselMotion) -> bytes:
    """The version 1 ``#KMB`` datagram of ``m`` (status 0, position and errors 0), its time
    ``m.sender_time_s`` (UNIX s), its rates those of ``m`` (0 where None)."""
    t = m.sender_time_s if m.sender_time_s is not None else 0.0
    sec = int(math.floor(t))
    nsec = min(999_999_999, int(round((t - sec) * 1e9)))
    heading = 0.0 if math.isnan(m.heading_deg) else m.heading_deg % 360.0
    rr, pr, hr = (x if x is not None else 0.0 for x in (m.roll_rate_deg_s, m.pitch_rate_deg_s, m.heave_rate_m_s))
    return _LAYOUT.pack(b"#KMB", SIZE, 1, sec, nsec, 0, 0.0, 0.0, 0.0,
                        m.roll_deg, m.pitch_deg, heading, -m.heave_m, rr, pr, 0.0, 0.0, 0.0, -hr,
                        *([0.0] * 7), 0.0, 0.0, 0.0, sec, nsec, -m.heave_m)
