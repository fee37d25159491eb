"""TSS1 (TSS "Sounder" protocol with status): 27 fixed ASCII characters.

    :aabbbb shhhhxsrrrr spppp<CR><LF>
     aa     horizontal (sway) acceleration, 2 hex digits, 3.83 cm/s^2
     bbbb   vertical acceleration, 4 hex digits, two's complement, 0.0625 cm/s^2
     s hhhh heave, sign (space or -) and 4 digits, cm, positive up (above datum)
     x      status: U unaided, G velocity aided, H heading aided, F fully aided, settled;
            lower case: the same, still settling (unstable data)
     s rrrr roll, sign and 4 digits, 0.01 deg, positive port side up
     s pppp pitch, sign and 4 digits, 0.01 deg, positive bow up

A lower-case status (settling) is invalid. The accelerations are not used. No rates, no
time: the bridge differentiates and uses the receive time. Its 1 cm heave and 0.01 deg steps are
the format's own resolution. Ranges: |roll|, |pitch| <= 90 deg.
"""

from __future__ import annotations

import re

from hil.link.mru_formats.motion import BadInput, VesselMotion

__all__ = ["LENGTH", "decode", "encode"]

LENGTH = 25                      # without CR LF
_LAYOUT = re.compile(r":([0-9A-Fa-f]{2})([0-9A-Fa-f]{4}) ([ -])(\d{4})([A-Za-z])([ -])(\d{4}) ([ -])(\d{4})")
_SETTLED, _SETTLING = "UGHF", "ughf"


def decode(line: bytes) -> VesselMotion:
    """One TSS1 line (CR LF stripped) -> VesselMotion."""
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise BadInput("malformed", f"{line[:12]!r}...: bytes that are not ASCII") from None
    if len(text) < LENGTH:
        raise BadInput("truncated", f"TSS1 line of {len(text)} characters, not {LENGTH}")
    if len(text) > LENGTH:
        raise BadInput("malformed", f"TSS1 line of {len(text)} characters, not {LENGTH}")
    m = _LAYOUT.fullmatch(text)
    if m is None:
        raise BadInput("malformed", f"{text!r}: not the TSS1 layout ':aabbbb shhhhxsrrrr spppp'")
    _aa, _bbbb, hs, hv, status, rs, rv, ps, pv = m.groups()
    if status in _SETTLING:
        raise BadInput("invalid", f"TSS1 status {status!r}: still settling (unstable data)")
    if status not in _SETTLED:
        raise BadInput("malformed", f"TSS1 status {status!r} is not one of {_SETTLED + _SETTLING}")
    heave, roll, pitch = (int(v) * (-1 if s == "-" else 1) for s, v in ((hs, hv), (rs, rv), (ps, pv)))
    if abs(roll) > 9000 or abs(pitch) > 9000:
        raise BadInput("range", f"TSS1 roll {roll / 100:g}, pitch {pitch / 100:g}: beyond +-90 deg")
    return VesselMotion(roll_deg=roll / 100.0, pitch_deg=pitch / 100.0, heave_m=heave / 100.0)


def _signed(v: float) -> str:
    q = max(-9999, min(9999, round(v)))
    return f"{'-' if q < 0 else ' '}{abs(q):04d}"


def encode(m: VesselMotion) -> bytes:
    """The TSS1 line of ``m`` (accelerations 0, status F), rounded to 1 cm and 0.01 deg."""
    return (f":000000 {_signed(m.heave_m * 100.0)}F{_signed(m.roll_deg * 100.0)} {_signed(m.pitch_deg * 100.0)}"
            "\r\n").encode("ascii")
