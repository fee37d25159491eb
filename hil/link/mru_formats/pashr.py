"""``$PASHR`` (Applanix POS MV, Trimble, NovAtel SPAN): attitude and heave in one NMEA sentence.

    $PASHR,hhmmss.sss,hhh.hh,T,rrr.rr,ppp.pp,xxx.xx,a.aaa,b.bbb,c.ccc,d[,e]*hh<CR><LF>
         UTC time of day, true heading (deg) and its T flag,
         roll  deg, positive port side up    (the TSS convention of this sentence)
         pitch deg, positive bow up
         heave m,   positive up
         roll, pitch and heading accuracy (deg), the aiding flag d and (newer units) the IMU flag e

The time is of day only (no date), so the bridge uses the receive time; the accuracy and the
flags are not used (their meaning differs from vendor to vendor). An empty heave field (units
that do not compute heave leave it empty) is invalid. No rates: the bridge differentiates.
Ranges (POS MV's): |roll|, |pitch| <= 90 deg, |heave| <= 99 m.
"""

from __future__ import annotations

import math

from hil.link.mru_formats.motion import BadInput, VesselMotion
from hil.link.mru_formats.nmea import fields_of, number, sentence

__all__ = ["decode", "encode"]


def decode(line: bytes) -> VesselMotion:
    """One ``$PASHR`` line (CR LF stripped) -> VesselMotion."""
    f = fields_of(line)
    if f[0] != "PASHR":
        raise BadInput("unknown", f"${f[0][:8]}: not a $PASHR sentence")
    if len(f) < 11:
        raise BadInput("truncated", f"$PASHR has {len(f) - 1} of 10 or 11 fields")
    if len(f) > 12:
        raise BadInput("malformed", f"$PASHR has {len(f) - 1} fields, not 10 or 11")
    roll, pitch = number(f, 4, "roll", "$PASHR"), number(f, 5, "pitch", "$PASHR")
    heave = number(f, 6, "heave", "$PASHR")
    heading = number(f, 2, "heading", "$PASHR") if f[2].strip() else math.nan
    if abs(roll) > 90.0 or abs(pitch) > 90.0 or abs(heave) > 99.0:
        raise BadInput("range", f"$PASHR roll {roll:g}, pitch {pitch:g}, heave {heave:g}: beyond +-90 deg, +-99 m")
    return VesselMotion(roll_deg=roll, pitch_deg=pitch, heave_m=heave, heading_deg=heading)


def encode(m: VesselMotion) -> bytes:
    """The ``$PASHR`` sentence of ``m``, its time of day from ``m.sender_time_s`` (UTC)."""
    t = m.sender_time_s if m.sender_time_s is not None else 0.0
    day = t % 86400.0
    hh, rest = divmod(day, 3600.0)
    mm, ss = divmod(rest, 60.0)
    heading = 0.0 if math.isnan(m.heading_deg) else m.heading_deg % 360.0
    return sentence(["PASHR", f"{int(hh):02d}{int(mm):02d}{ss:06.3f}", f"{heading:.2f}", "T", f"{m.roll_deg:+.4f}",
                     f"{m.pitch_deg:+.4f}", f"{m.heave_m:+.4f}", "0.010", "0.010", "0.050", "2", "1"])
