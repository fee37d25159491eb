"""NMEA 0183 sentences: the checksum, splitting a checked sentence into its fields, writing one,
and reading a number field; shared by the ``$PSXN``, ``$PHTRO``/``$PHLIN`` and ``$PASHR`` formats.

A sentence is ``$`` + comma-separated fields + ``*hh`` + CR LF, where ``hh`` is the XOR of every
byte between ``$`` and ``*`` in two hexadecimal digits. These few sentences and this checksum
are all the bridge needs, so they are parsed here rather than with a third-party parser (see
docs/mru.md).
"""

from __future__ import annotations

import math
import re

from hil.link.mru_formats.motion import BadInput

__all__ = ["MAX_SENTENCE_BYTES", "checksum", "fields_of", "number", "sentence"]

#: NMEA 0183 allows 82 characters; proprietary sentences of some units run longer
MAX_SENTENCE_BYTES = 200
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)")
_HEX2 = re.compile(rb"[0-9A-Fa-f]{2}")


def checksum(body: bytes) -> int:
    """XOR of the bytes between ``$`` and ``*``."""
    c = 0
    for b in body:
        c ^= b
    return c


def fields_of(line: bytes) -> list[str]:
    """The fields of one sentence line (CR LF already stripped), its checksum checked:
    ``b"$PSXN,23,1.0,...*4A"`` -> ``["PSXN", "23", "1.0", ...]``. BadInput: no ``$`` start or no
    ``*hh`` (truncated), a checksum that is not two hexadecimal digits or bytes that are not
    ASCII (malformed), a checksum that does not match (checksum)."""
    if not line.startswith(b"$"):
        raise BadInput("truncated", f"{line[:20]!r}...: no '$' start")
    star = line.rfind(b"*")
    if star < 0:
        raise BadInput("truncated", f"{line[:20]!r}...: no *hh checksum")
    body, hh = line[1:star], line[star + 1:].strip()
    if len(hh) < 2:
        raise BadInput("truncated", f"{line[:20]!r}...: checksum cut short")
    if not _HEX2.fullmatch(hh):
        raise BadInput("malformed", f"{line[:20]!r}...: checksum {hh[:4]!r} is not two hex digits")
    want, got = int(hh, 16), checksum(body)
    if want != got:
        raise BadInput("checksum", f"{line[:20]!r}...: *{hh.decode()} but the bytes give {got:02X}")
    try:
        return body.decode("ascii").split(",")
    except UnicodeDecodeError:
        raise BadInput("malformed", f"{line[:20]!r}...: bytes that are not ASCII") from None


def sentence(fields: list[str]) -> bytes:
    """``$`` + the fields + ``*hh`` + CR LF."""
    body = ",".join(fields).encode("ascii")
    return b"$" + body + b"*%02X\r\n" % checksum(body)


def number(fields: list[str], i: int, name: str, what: str) -> float:
    """Field ``i`` as a finite number; BadInput naming ``what`` (the sentence) and ``name`` (the
    field): an empty field is the unit saying it has no valid value (invalid), anything
    else that is not a decimal number is malformed."""
    text = fields[i].strip()
    if not text:
        raise BadInput("invalid", f"{what} {name}: empty (no valid value)")
    if not _NUMBER.fullmatch(text):
        raise BadInput("malformed", f"{what} {name}: {text[:12]!r} is not a number")
    v = float(text)
    if not math.isfinite(v):           # hundreds of digits overflow to inf
        raise BadInput("malformed", f"{what} {name}: {text[:12]!r} is not finite")
    return v
