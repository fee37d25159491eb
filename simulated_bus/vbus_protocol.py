"""The socketcand ASCII protocol as the virtual bus speaks it: cutting a client's byte stream
into lines, reading their tokens, identifiers and data bytes, and building and parsing the
``< frame ID SECS.USECS HEXDATA >`` line.

What python-can 4.6's client does, matched exactly:

* on connect the server sends ``< hi >``; the client sends ``< open CH >``,
  the server answers ``< ok >``; the client sends ``< rawmode >``, the server
  answers ``< ok >``. The client reads each answer with a single ``recv`` and
  compares it exactly, so nothing may follow an ``< ok >`` in the same read
  (the server holds a new raw client's frames for a while, see
  :mod:`simulated_bus.vbus_server`).
* the client sends ``< send ID DLC b0 b1 ... >`` (``ID`` ``%03X`` standard or
  ``%08X`` extended; 1-3 hex digits are taken as standard, 4-8 as extended);
  the server sends every *other* raw client on the same channel
  ``< frame ID SECS.USECS HEXDATA >``; the ID's length (3 or 8) tells standard
  from extended; an empty payload gives two spaces before ``>``.
* ``< echo >`` is answered with ``< echo >`` (as socketcand does).
* extensions: ``< stats >`` or ``< fault JSON >`` sent instead of ``< open CH >``
  is answered with one line of JSON and the server closes the connection (so is ``< probe JSON >``,
  the SYNC -> RPDO latency measured by the bus itself); in raw mode
  ``< arm TRIG NOT_BEFORE NOT_AFTER ID HEXDATA >`` and ``< disarm TRIG >`` fill and empty the
  client's transmit mailbox (:mod:`simulated_bus.vbus_wire`), read by :func:`read_arm`, and
  a trigger that sent the mailbox reaches its client as ``< fired ID SECS.USECS HEXDATA >``
  (:func:`fired_line`).

The frame line is built by :func:`frame_line` and parsed by :func:`parse_frame_line`, and
nowhere else in the vbus modules, so the format has one definition. This module knows
nothing of sockets, channels or what frames mean.
"""

from __future__ import annotations

import json
from typing import Any

from simulated_bus.wire import arbitration_key

__all__ = ["ECHO", "GREETING", "MAX_LINE", "OK", "LineBuffer", "SendReader", "error_line", "fault_request",
           "fired_line", "frame_line", "json_answer", "json_request", "parse_frame_line", "read_arm", "split_segment",
           "stamp"]

MAX_LINE = 512           # longest accepted line, bytes (a full 8-byte send is ~40)
MAX_CACHED_IDS = 8192    # identifier tokens remembered by a SendReader before it starts afresh

#: the socketcand server's greeting, the first thing a client reads
GREETING = b"< hi >"
OK = b"< ok >"
ECHO = b"< echo >"

_HEX = b"0123456789abcdefABCDEF"
# data-byte token (1-2 hex digits, either case) -> two upper-case hex digits
_BYTE: dict[bytes, bytes] = {}
for _i in range(256):
    _out = b"%02X" % _i
    for _t in {b"%x" % _i, b"%X" % _i, b"%02x" % _i, _out}:
        _BYTE[_t] = _out
_DLC = {b"%d" % n: n for n in range(9)}
_DLC.update({b"0%d" % n: n for n in range(9)})


# ------------------------------------------------------------------ the frame line
def stamp(t_s: float) -> bytes:
    """The ``SECS.USECS`` field of a frame line for wall-clock time ``t_s`` (s).

    Apart from :func:`frame_line` so that a batch of frames received together is stamped
    once and the text reused.
    """
    return b"%.6f" % t_s


def frame_line(id_hex: bytes, stamp_field: bytes, data_hex: bytes) -> bytes:
    """``< frame ID SECS.USECS HEXDATA >``: the one place the server builds a frame line.

    ``id_hex`` is ``%03X`` (standard) or ``%08X`` (extended), ``stamp_field`` comes from
    :func:`stamp`, ``data_hex`` is two upper-case hex digits per byte (empty: the line has
    two spaces before ``>``, as socketcand sends it).
    """
    return b" ".join((b"< frame", id_hex, stamp_field, data_hex, b">"))


def fired_line(id_hex: bytes, stamp_field: bytes, data_hex: bytes) -> bytes:
    """``< fired ID SECS.USECS HEXDATA >``: a frame line for the client whose transmit mailbox
    this frame sent (:mod:`simulated_bus.vbus_wire`); the fields are :func:`frame_line`'s."""
    return b" ".join((b"< fired", id_hex, stamp_field, data_hex, b">"))


def parse_frame_line(line: bytes) -> tuple[int, bool, float, bytes] | None:
    """``< frame ID SECS.USECS HEXDATA >`` (the ``>`` may be missing) -> ``(can_id, extended,
    t_s, data)``, or None if it is not a well-formed frame line.

    ``extended`` is the ID's length: more than 3 hex digits (the server sends 8).
    """
    toks = line.split()
    if toks and toks[-1] == b">":
        toks.pop()
    if len(toks) < 4 or toks[0] != b"<" or toks[1] != b"frame" or len(toks) > 5:
        return None
    try:
        can_id = int(toks[2], 16)
        t_s = float(toks[3])
        data = bytes.fromhex(toks[4].decode("ascii")) if len(toks) > 4 else b""
    except (ValueError, UnicodeDecodeError):
        return None
    return can_id, len(toks[2]) > 3, t_s, data


# ------------------------------------------------------------------ the client's lines
class LineBuffer:
    """Cuts one client's byte stream into ``< ... `` segments (each without its ``>``).

    The tail after the last ``>`` waits for the next chunk. A tail longer than
    :data:`MAX_LINE` bytes is discarded up to its ``>`` and counted once as malformed.
    """

    __slots__ = ("discarding", "tail")

    def __init__(self) -> None:
        self.tail = b""           # bytes after the last '>', waiting for the rest of the line
        self.discarding = False   # inside an over-long line: skip up to its '>'

    def feed(self, chunk: bytes) -> tuple[list[bytes], int]:
        """The complete segments of ``tail + chunk``, and how many over-long lines were cut."""
        data = self.tail + chunk if self.tail else chunk
        if self.discarding:
            i = data.find(b">")
            if i < 0:
                self.tail = b""
                return [], 0
            data = data[i + 1:]
            self.discarding = False
        parts = data.split(b">")
        rest = parts.pop()
        bad = 0
        if len(rest) > MAX_LINE:
            rest = b""
            self.discarding = True
            bad = 1
        self.tail = rest
        return parts, bad

    def clear(self) -> None:
        """Forget the waiting tail (the connection answers once and closes)."""
        self.tail = b""


def split_segment(p: bytes) -> tuple[list[bytes] | None, int]:
    """Tokens of one ``< ... `` segment (the ``>`` already removed), or None; and how many
    malformed things it held (garbage before the ``<`` is counted and the command kept)."""
    if p.startswith(b"< send "):           # the common case, without the checks below
        return p[2:].split(), 0
    bad = 0
    i = p.find(b"<")
    if i != 0:
        if i < 0:
            return None, 1 if p.strip() else 0
        if p[:i].strip():
            bad = 1
    toks = p[i + 1:].split()
    if not toks:
        return None, bad + 1
    return toks, bad


def _parse_id(tok: bytes) -> tuple[bytes, int, int] | None:
    """An ID token -> (canonical ``%03X`` / ``%08X``, extended 0/1, arbitration key), or None."""
    if not tok or tok.strip(_HEX) or len(tok) > 8:
        return None
    v = int(tok, 16)
    if len(tok) <= 3:
        if v > 0x7FF:
            return None
        return b"%03X" % v, 0, arbitration_key(v, False)
    if v > 0x1FFFFFFF:
        return None
    return b"%08X" % v, 1, arbitration_key(v, True)


class SendReader:
    """Reads the tokens of ``send ID DLC b0 b1 ...`` into what the server moves.

    Parsed identifiers are cached by their token (a bus carries few distinct IDs); the
    arbitration key is cached with them because the wire sorts every frame by it.
    """

    __slots__ = ("_ids",)

    def __init__(self) -> None:
        self._ids: dict[bytes, tuple[bytes, int, int]] = {}   # token -> (id, extended, arbitration key)

    def _id(self, tok: bytes) -> tuple[bytes, int, int] | None:
        idt = self._ids.get(tok)
        if idt is None:
            idt = _parse_id(tok)
            if idt is None:
                return None
            if len(self._ids) > MAX_CACHED_IDS:
                self._ids.clear()
            self._ids[tok] = idt
        return idt

    def read(self, toks: list[bytes]) -> tuple[bytes, int, int, int, bytes] | None:
        """``toks`` of a ``send`` line -> ``(id_hex, extended, arbitration key, length,
        data_hex)``, or None if malformed (bad ID, length or byte, or bytes not matching it)."""
        if len(toks) < 3:
            return None
        idt = self._id(toks[1])
        if idt is None:
            return None
        n = _DLC.get(toks[2])
        if n is None or len(toks) != 3 + n:
            return None
        try:
            hexb = b"".join([_BYTE[t] for t in toks[3:]])
        except KeyError:
            return None
        return idt[0], idt[1], idt[2], n, hexb

    def arm(self, toks: list[bytes]) -> tuple[bytes, float, float, bytes, int, int, bytes] | None:
        """``toks`` of an ``arm`` line, as :func:`read_arm` reads them (identifiers cached)."""
        if len(toks) != 6:
            return None
        trig, ident = self._id(toks[1]), self._id(toks[4])
        if trig is None or ident is None or trig[1] or ident[1]:
            return None
        try:
            nb, na = float(toks[2]), float(toks[3])
        except ValueError:
            return None
        hexb = b"" if toks[5] == b"-" else toks[5].upper()
        if len(hexb) % 2 or len(hexb) > 16 or hexb.strip(_HEX) or not nb <= na:
            return None
        return trig[0], nb, na, ident[0], ident[2], len(hexb) // 2, hexb


_ARMS = SendReader()


def read_arm(toks: list[bytes]) -> tuple[bytes, float, float, bytes, int, int, bytes] | None:
    """``toks`` of an ``arm TRIG NOT_BEFORE NOT_AFTER ID HEXDATA`` line -> ``(trigger id_hex,
    not_before_s, not_after_s, id_hex, arbitration key, length, data_hex)``, or None if
    malformed (standard ids only; HEXDATA ``-`` for no data, at most 8 bytes)."""
    return _ARMS.arm(toks)


# ------------------------------------------------------------------ answers and extensions
def error_line(text: bytes) -> bytes:
    """``< error TEXT >``, with any ``<`` or ``>`` of ``text`` removed."""
    return b"< error " + text.replace(b"<", b"").replace(b">", b"") + b" >"


def fault_request(p: bytes) -> Any:
    """The JSON object of a ``< fault JSON`` segment; raises ValueError (or
    UnicodeDecodeError) when it is not JSON."""
    return json.loads(p[p.find(b"fault") + 5:].strip().decode("utf-8"))


def json_request(p: bytes, word: bytes) -> Any:
    """The JSON object of a ``< WORD JSON`` segment (``< probe {...} >``); raises ValueError (or
    UnicodeDecodeError) when it is not JSON."""
    return json.loads(p[p.find(word) + len(word):].strip().decode("utf-8"))


def json_answer(obj: Any) -> bytes:
    """One line of JSON: the answer to ``< stats >`` and ``< fault ... >``."""
    return json.dumps(obj).encode() + b"\n"
