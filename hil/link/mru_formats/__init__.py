"""The real MRU output formats the bridge reads and the simulated platform writes: one module a
format (decoder and encoder of its byte layout), the framing of a byte stream, the conversion to
the paper's frame and the rates a stream lacks. Pure: no sockets, no Zenoh, no clocks.

    psxn23   Kongsberg Seapath/MRU $PSXN,23                      (psxn23.py)
    phtro    iXblue/Exail $PHTRO with $PHLIN                      (phtro.py)
    pashr    $PASHR (POS MV, Trimble, NovAtel)                    (pashr.py)
    em3000   Kongsberg EM Attitude 3000, 10 bytes binary          (em3000.py)
    kmb      Kongsberg KM Binary #KMB, sender time and rates      (kmb.py)
    tss1     TSS1, 27 characters                                  (tss1.py)

:data:`FORMATS` maps each name to its :class:`MruFormat`: how to cut a stream into frames, a
decoder (``decode(frame) -> VesselMotion | None``, raising BadInput or Ignored) and an encoder.
docs/mru.md has the conventions of each.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from hil.link.mru_formats import em3000, kmb, pashr, phtro, psxn23, tss1
from hil.link.mru_formats.framing import Em3000Framer, Item, KmbFramer, LineFramer
from hil.link.mru_formats.motion import REASONS, BadInput, Ignored, VesselMotion

__all__ = ["FORMATS", "REASONS", "BadInput", "Ignored", "MruFormat", "VesselMotion", "format_named"]


class Framer(Protocol):
    def feed(self, data: bytes) -> list[Item]: ...

    def flush(self) -> list[Item]: ...


class Decoder(Protocol):
    def decode(self, frame: bytes) -> VesselMotion | None: ...


class _Stateless:
    """A decoder of one frame at a time."""

    def __init__(self, fn: Callable[[bytes], VesselMotion]) -> None:
        self.decode = fn


@dataclass(frozen=True)
class MruFormat:
    """One format: its name, a line of description, its framer and decoder factories, its encoder,
    whether it carries rates and the sender's time, and whether its heave comes in coarse (1 cm)
    steps by its layout (the bridge then differentiates through a lower cut-off)."""

    name: str
    description: str
    make_framer: Callable[[], Framer]
    make_decoder: Callable[[], Decoder]
    encode: Callable[[VesselMotion], bytes]
    carries_rates: bool = False
    carries_time: bool = False
    coarse: bool = False


FORMATS: dict[str, MruFormat] = {f.name: f for f in (
    MruFormat("psxn23", "Kongsberg Seapath/MRU $PSXN,23 (NMEA)", lambda: LineFramer(b"$"),
              lambda: _Stateless(psxn23.decode), psxn23.encode),
    MruFormat("phtro", "iXblue/Exail $PHTRO + $PHLIN (NMEA)", lambda: LineFramer(b"$"), phtro.PhtroPairing,
              phtro.encode),
    MruFormat("pashr", "$PASHR attitude and heave (NMEA)", lambda: LineFramer(b"$"),
              lambda: _Stateless(pashr.decode), pashr.encode),
    MruFormat("em3000", "Kongsberg EM Attitude 3000 (10 bytes binary)", Em3000Framer,
              lambda: _Stateless(em3000.decode), em3000.encode, coarse=True),
    MruFormat("kmb", "Kongsberg KM Binary #KMB (sender time, rates)", KmbFramer, lambda: _Stateless(kmb.decode),
              kmb.encode, carries_rates=True, carries_time=True),
    MruFormat("tss1", "TSS1 (27 ASCII characters)", lambda: LineFramer(b":"), lambda: _Stateless(tss1.decode),
              tss1.encode, coarse=True),
)}


def format_named(name: str) -> MruFormat:
    """The format ``name``; ValueError naming the known ones."""
    try:
        return FORMATS[name]
    except KeyError:
        raise ValueError(f"{name!r} is not one of {', '.join(FORMATS)}") from None

