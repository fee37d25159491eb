"""What an MRU format's decoder hands on: one epoch of vessel motion in one convention for all
formats (roll positive port side up, pitch positive bow up, heave positive up, degrees and
metres at the MRU's monitoring point), and the one exception a decoder raises for bad input.

Each format module turns its own signs and units into this convention, and back (its
encoder); :mod:`hil.link.mru_formats.paper_frame` turns it into the paper's base motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["REASONS", "BadInput", "Ignored", "VesselMotion"]

#: why an input is not published, one counter each (docs/mru.md)
REASONS = (
    "checksum",    # an NMEA sentence whose *hh does not match its bytes
    "truncated",   # a sentence or frame cut short (no checksum, too few fields or bytes, a tail)
    "unknown",     # a sentence or bytes that are not of the format
    "malformed",   # a field that does not parse (not a number, a wrong letter, a bad length)
    "range",       # a value outside the format's range or the gateway's [mru] limits
    "invalid",     # the unit itself says the data is not valid (status, empty field)
    "unpaired",    # a PHTRO or PHLIN replaced before its partner came
    "time",        # a sender time that does not move forward
)


class BadInput(ValueError):
    """One input that is not published, with its reason (one of :data:`REASONS`) and a detail."""

    def __init__(self, reason: str, detail: str) -> None:
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class Ignored(Exception):
    """A well-formed sentence of the unit's family that carries nothing the bridge uses
    (e.g. ``$PSXN,20`` quality, ``$HEHDT`` heading): counted apart, not an error."""


@dataclass(frozen=True, slots=True)
class VesselMotion:
    """One epoch of the MRU's output at its monitoring point, in one convention.

    Rates are None where the format does not carry them (the bridge differentiates);
    ``sender_time_s`` (UNIX s) is None where the format carries no full time;
    ``degraded``: the unit reports valid data of reduced accuracy."""

    roll_deg: float                      # positive port side up
    pitch_deg: float                     # positive bow up
    heave_m: float                       # positive up
    heading_deg: float = math.nan        # clockwise from north; not used
    roll_rate_deg_s: float | None = None
    pitch_rate_deg_s: float | None = None
    heave_rate_m_s: float | None = None  # positive up
    sender_time_s: float | None = None
    degraded: bool = False

    @property
    def has_rates(self) -> bool:
        return None not in (self.roll_rate_deg_s, self.pitch_rate_deg_s, self.heave_rate_m_s)
