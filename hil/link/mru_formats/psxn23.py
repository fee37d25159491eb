"""Kongsberg Seapath / MRU ``$PSXN,23``: roll, pitch, heading and heave in one NMEA sentence.

    $PSXN,23,rr.rr,pp.pp,hhh.hh,mm.mm*hh<CR><LF>
         roll  deg, positive port side up
         pitch deg, positive bow up
         heading deg true, 0..360 (may be empty)
         heave m, positive DOWN

The sentence carries no rates and no time: the bridge differentiates and uses the receive time.
Other ``$PSXN`` sentences of the same unit (20 quality, 21 event, 22 gyro calibration, 24 rates)
are ignored; anything else is an unknown sentence. Ranges: |roll| <= 180, |pitch| <= 90,
|heave| <= 99.99 m, heading in [0, 360].
"""

from __future__ import annotations

import math

from hil.link.mru_formats.motion import BadInput, Ignored, VesselMotion
from hil.link.mru_formats.nmea import fields_of, number, sentence

__all__ = ["decode", "encode"]

_OTHER_PSXN = {"20", "21", "22", "24"}


def decode(line: bytes) -> VesselMotion:
    """One ``$PSXN,23`` line (CR LF stripped) -> VesselMotion (heave turned positive up)."""
    f = fields_of(line)
    if f[0] != "PSXN":
        raise BadInput("unknown", f"${f[0][:8]}: not a $PSXN sentence")
    if len(f) < 2 or f[1] != "23":
        if len(f) >= 2 and f[1] in _OTHER_PSXN:
            raise Ignored(f"$PSXN,{f[1]}")
        raise BadInput("unknown", f"$PSXN,{(f[1] if len(f) > 1 else '')[:4]}: not sentence 23")
    if len(f) < 6:
        raise BadInput("truncated", f"$PSXN,23 has {len(f) - 2} of 4 fields")
    if len(f) > 6:
        raise BadInput("malformed", f"$PSXN,23 has {len(f) - 2} fields, not 4")
    roll, pitch = number(f, 2, "roll", "$PSXN,23"), number(f, 3, "pitch", "$PSXN,23")
    heading = number(f, 4, "heading", "$PSXN,23") if f[4].strip() else math.nan
    heave_down = number(f, 5, "heave", "$PSXN,23")
    if abs(roll) > 180.0 or abs(pitch) > 90.0 or abs(heave_down) > 99.99 or not (math.isnan(heading)
                                                                                   or 0.0 <= heading <= 360.0):
        raise BadInput("range", f"$PSXN,23 roll {roll:g}, pitch {pitch:g}, heading {heading:g}, heave {heave_down:g}: "
                                "beyond +-180, +-90, 0..360 deg, +-99.99 m")
    return VesselMotion(roll_deg=roll, pitch_deg=pitch, heave_m=-heave_down, heading_deg=heading)


def encode(m: VesselMotion) -> bytes:
    """The ``$PSXN,23`` sentence of ``m`` (4 decimals: NMEA fields are free-length)."""
    heading = 0.0 if math.isnan(m.heading_deg) else m.heading_deg % 360.0
    return sentence(["PSXN", "23", f"{m.roll_deg:.4f}", f"{m.pitch_deg:.4f}", f"{heading:.2f}", f"{-m.heave_m:.4f}"])
