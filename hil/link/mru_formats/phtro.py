"""iXblue / Exail ``$PHTRO`` (pitch and roll) with ``$PHLIN`` (surge, sway, heave), paired into
one sample.

    $PHTRO,x.xx,a,y.yy,b*hh      pitch x.xx deg, a = M bow up | P bow down;
                                 roll  y.yy deg, b = B port down | T port up
    $PHLIN,x.xxx,y.yyy,z.zzz*hh  surge, sway, heave (m, signed, in the unit's vessel frame:
                                 forward, port, up, so heave positive up)

The two sentences come one after the other each epoch; a sample is published when both have
come since the last one. A sentence that is replaced by another of its kind before its partner
came is counted (unpaired). ``$HEHDT`` heading, ``$PHINF`` status and ``$PHSPD`` speeds of the
same output are ignored. No rates, no time: the bridge differentiates and uses the receive time
of the sentence that completes the pair. Ranges: pitch and roll magnitudes <= 180 deg, |heave| <=
99.99 m.
"""

from __future__ import annotations

from hil.link.mru_formats.motion import BadInput, Ignored, VesselMotion
from hil.link.mru_formats.nmea import fields_of, number, sentence

__all__ = ["PhtroPairing", "decode_phlin", "decode_phtro", "encode"]

_IGNORED = {"HEHDT", "PHINF", "PHSPD"}


def decode_phtro(f: list[str]) -> tuple[float, float]:
    """The fields of a ``$PHTRO`` -> (pitch deg bow up, roll deg port up)."""
    if len(f) != 5:
        raise BadInput("truncated" if len(f) < 5 else "malformed", f"$PHTRO has {len(f) - 1} of 4 fields")
    pitch, roll = number(f, 1, "pitch", "$PHTRO"), number(f, 3, "roll", "$PHTRO")
    ps, rs = f[2].strip(), f[4].strip()
    if ps not in ("M", "P") or rs not in ("B", "T"):
        raise BadInput("malformed", f"$PHTRO direction letters {ps[:2]!r}, {rs[:2]!r} are not M|P and B|T")
    if abs(pitch) > 180.0 or abs(roll) > 180.0:
        raise BadInput("range", f"$PHTRO pitch {pitch:g}, roll {roll:g}: beyond 180 deg")
    return (pitch if ps == "M" else -pitch), (roll if rs == "T" else -roll)


def decode_phlin(f: list[str]) -> float:
    """The fields of a ``$PHLIN`` -> heave m, positive up."""
    if len(f) != 4:
        raise BadInput("truncated" if len(f) < 4 else "malformed", f"$PHLIN has {len(f) - 1} of 3 fields")
    heave = number(f, 3, "heave", "$PHLIN")
    if abs(heave) > 99.99:
        raise BadInput("range", f"$PHLIN heave {heave:g} m: beyond +-99.99 m")
    return heave


class PhtroPairing:
    """Pairs ``$PHTRO`` and ``$PHLIN``: ``decode(line)`` returns the VesselMotion once both have
    come, None while one waits for its partner; BadInput or Ignored otherwise."""

    def __init__(self) -> None:
        self._tro: tuple[float, float] | None = None
        self._lin: float | None = None

    def decode(self, line: bytes) -> VesselMotion | None:
        f = fields_of(line)
        kind = f[0]
        if kind == "PHTRO":
            tro = decode_phtro(f)
            replaced, self._tro = self._tro is not None, tro
            if replaced:
                raise BadInput("unpaired", "$PHTRO replaced before its $PHLIN came")
        elif kind == "PHLIN":
            lin = decode_phlin(f)
            replaced, self._lin = self._lin is not None, lin
            if replaced:
                raise BadInput("unpaired", "$PHLIN replaced before its $PHTRO came")
        elif kind in _IGNORED:
            raise Ignored(f"${kind}")
        else:
            raise BadInput("unknown", f"${kind[:8]}: not $PHTRO or $PHLIN")
        if self._tro is None or self._lin is None:
            return None
        (pitch, roll), heave = self._tro, self._lin
        self._tro = self._lin = None
        return VesselMotion(roll_deg=roll, pitch_deg=pitch, heave_m=heave)


def encode(m: VesselMotion) -> bytes:
    """``$PHTRO`` then ``$PHLIN`` of ``m`` (surge and sway 0)."""
    tro = sentence(["PHTRO", f"{abs(m.pitch_deg):.4f}", "M" if m.pitch_deg >= 0.0 else "P",
                    f"{abs(m.roll_deg):.4f}", "T" if m.roll_deg >= 0.0 else "B"])
    return tro + sentence(["PHLIN", "0.0000", "0.0000", f"{m.heave_m:.4f}"])
