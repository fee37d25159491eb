"""Cutting an MRU's byte stream into frames: text lines (NMEA and TSS1) and the two binary
layouts (EM Attitude 3000's 10 bytes, KM Binary's ``#KMB`` datagram), whatever the chunks the
bytes arrive in.

A serial port delivers a stream cut anywhere, and may be opened in the middle of a frame; a
UDP datagram carries whole frames, so the bridge calls :meth:`flush` after each datagram and
whatever is left is a frame cut short. ``feed(data)`` returns the frames completed by
``data``, each as ``(frame_bytes, after)`` where ``after`` is how many bytes of ``data``
followed its last byte (the bridge dates a frame on a serial line by it), and, in place of a
frame, a :class:`~hil.link.mru_formats.motion.BadInput` for bytes that make no frame: a line
without its start (truncated), bytes between frames (unknown, once per run of them), a
frame cut short (truncated). Nothing here raises.
"""

from __future__ import annotations

import struct

from hil.link.mru_formats.motion import BadInput

__all__ = ["Em3000Framer", "Item", "KmbFramer", "LineFramer"]

Item = tuple["bytes | BadInput", int]


class LineFramer:
    """Lines ending in LF (CR LF) that start with ``start`` (``$`` for NMEA, ``:`` for TSS1).

    A line without ``start`` is the tail of a frame (the port was opened mid-line) and a line
    with a second ``start`` inside holds a frame cut short before it: both truncated. More
    than ``max_bytes`` without a line end is truncated and dropped."""

    def __init__(self, start: bytes, max_bytes: int = 256) -> None:
        self.start = start
        self.max_bytes = max_bytes
        self._buf = bytearray()

    def _line(self, line: bytes, after: int) -> list[Item]:
        line = line.rstrip(b"\r")
        if not line.strip():
            return []
        i = line.find(self.start)
        if i < 0:
            return [(BadInput("truncated", f"{bytes(line[:20])!r}...: a line without its start {self.start!r}"),
                     after)]
        out: list[Item] = []
        if line[:i].strip():
            out.append((BadInput("truncated", f"{bytes(line[:min(i, 20)])!r}: bytes before the start"), after))
        rest = line[i:]
        j = rest.find(self.start, 1)
        while j > 0:
            out.append((BadInput("truncated", f"{bytes(rest[:20])!r}...: cut short by the next start"), after))
            rest = rest[j:]
            j = rest.find(self.start, 1)
        out.append((bytes(rest), after))
        return out

    def feed(self, data: bytes) -> list[Item]:
        self._buf += data
        out: list[Item] = []
        while True:
            nl = self._buf.find(b"\n")
            if nl < 0:
                break
            line = bytes(self._buf[:nl])
            del self._buf[:nl + 1]
            out += self._line(line, len(self._buf))
        if len(self._buf) > self.max_bytes:
            out.append((BadInput("truncated", f"no line end within {self.max_bytes} bytes"), 0))
            self._buf.clear()
        return out

    def flush(self) -> list[Item]:
        """The end of a datagram: what is left is a line without its line end."""
        line = bytes(self._buf)
        self._buf.clear()
        return self._line(line, 0)


def _em3000_sync(b0: int, b1: int) -> bool:
    return b1 == 0x90 and (b0 == 0x00 or 0x90 <= b0 <= 0xAF)


class Em3000Framer:
    """10-byte EM Attitude 3000 frames: byte 0 the sensor status (0x00, or 0x90-0xAF), byte 1
    always 0x90. Once in step, a frame is taken every 10 bytes; bytes that do not start a
    frame are skipped to the next status/0x90 pair and counted once per run (unknown)."""

    SIZE = 10

    def __init__(self) -> None:
        self._buf = bytearray()
        self._junk = False

    def feed(self, data: bytes) -> list[Item]:
        buf = self._buf
        buf += data
        out: list[Item] = []
        while len(buf) >= 2:
            if _em3000_sync(buf[0], buf[1]):
                if len(buf) < self.SIZE:
                    break
                out.append((bytes(buf[:self.SIZE]), len(buf) - self.SIZE))
                del buf[:self.SIZE]
                self._junk = False
                continue
            k = 1
            while k + 1 < len(buf) and not _em3000_sync(buf[k], buf[k + 1]):
                k += 1
            if not self._junk:
                out.append((BadInput("unknown", f"{bytes(buf[:min(k, 8)]).hex()}: bytes that start no EM3000 "
                                                "frame (status, 0x90)"), len(buf) - k))
                self._junk = True
            del buf[:k]
        return out

    def flush(self) -> list[Item]:
        out: list[Item] = []
        if self._buf:
            what = "truncated" if len(self._buf) < 2 or _em3000_sync(self._buf[0], self._buf[1]) else "unknown"
            out.append((BadInput(what, f"{len(self._buf)} bytes left of an EM3000 frame of {self.SIZE}"), 0))
        self._buf.clear()
        self._junk = False
        return out


class KmbFramer:
    """KM Binary datagrams: ``#KMB``, then the datagram's length in bytes (uint16, little-endian,
    the whole datagram) and the rest. A length below :data:`MIN_BYTES` (version 1's layout) or
    above :data:`MAX_BYTES` is malformed; a ``#KMB`` inside a datagram means the one before
    it was cut short (truncated)."""

    SYNC = b"#KMB"
    MIN_BYTES = 132
    MAX_BYTES = 4096

    def __init__(self) -> None:
        self._buf = bytearray()
        self._junk = False

    def _unknown(self, n: int, after: int) -> list[Item]:
        if self._junk or n <= 0:
            return []
        self._junk = True
        return [(BadInput("unknown", f"{n} bytes that start no #KMB datagram"), after)]

    def feed(self, data: bytes) -> list[Item]:
        buf = self._buf
        buf += data
        out: list[Item] = []
        while True:
            i = buf.find(self.SYNC)
            if i < 0:
                keep = 3 if len(buf) >= 3 else len(buf)        # a "#KM" that the next chunk completes
                out += self._unknown(len(buf) - keep, len(buf) - keep)
                del buf[:len(buf) - keep]
                break
            out += self._unknown(i, len(buf) - i)
            del buf[:i]
            if len(buf) < 8:
                break
            (n,) = struct.unpack_from("<H", buf, 4)
            if not self.MIN_BYTES <= n <= self.MAX_BYTES:
                out.append((BadInput("malformed", f"#KMB length {n} is outside {self.MIN_BYTES}..{self.MAX_BYTES}"),
                            len(buf) - 4))
                del buf[:4]
                continue
            inner = buf.find(self.SYNC, 4, n)
            if inner > 0:
                out.append((BadInput("truncated", f"#KMB datagram cut short after {inner} of {n} bytes"),
                            len(buf) - inner))
                del buf[:inner]
                continue
            if len(buf) < n:
                break
            out.append((bytes(buf[:n]), len(buf) - n))
            del buf[:n]
            self._junk = False
        return out

    def flush(self) -> list[Item]:
        out: list[Item] = []
        if self._buf.startswith(self.SYNC):
            out.append((BadInput("truncated", f"#KMB datagram cut short at {len(self._buf)} bytes"), 0))
        else:
            out += self._unknown(len(self._buf), 0)
        self._buf.clear()
        self._junk = False
        return out
