"""PDO codecs: frame bytes <-> engineering values, the one place raw <-> SI scaling lives.

A codec is built once from a configured :class:`devices.config.Pdo` and then
runs per cycle with ``struct`` on precomputed formats (no per-frame allocation
beyond the unpacked tuple). Decoding checks the DLC; encoding clips to the raw
range of each type and counts it.
"""

from __future__ import annotations

import math
import struct

from devices.cia301 import FrameError
from devices.config import Pdo

__all__ = ["PdoCodec"]


class PdoCodec:
    """Decode a TPDO into SI values, or encode SI values into an RPDO."""

    __slots__ = ("_hi", "_lo", "_offset", "_scale", "_st", "clipped", "dlc", "names", "pdo")

    def __init__(self, pdo: Pdo) -> None:
        self.pdo = pdo
        self.names = tuple(s.name for s in pdo.signals)
        self.dlc = pdo.dlc
        self._st = struct.Struct(pdo.struct_format)
        self._scale = tuple(s.scale for s in pdo.signals)
        self._offset = tuple(s.offset for s in pdo.signals)
        self._lo = tuple(s.raw_range[0] for s in pdo.signals)
        self._hi = tuple(s.raw_range[1] for s in pdo.signals)
        self.clipped = 0

    def decode(self, data: bytes) -> list[float]:
        """SI values of the mapped signals; FrameError on a wrong DLC."""
        if len(data) != self.dlc:
            raise FrameError(f"PDO 0x{self.pdo.cob_id:03X}: DLC {len(data)} != {self.dlc}")
        raw = self._st.unpack(data)
        return [o + k * r for o, k, r in zip(self._offset, self._scale, raw)]

    def decode_raw(self, data: bytes) -> tuple[int, ...]:
        if len(data) != self.dlc:
            raise FrameError(f"PDO 0x{self.pdo.cob_id:03X}: DLC {len(data)} != {self.dlc}")
        return self._st.unpack(data)

    def encode(self, values) -> bytes:
        """Bytes of the PDO for SI ``values`` (in mapping order). Non-finite -> the raw 0."""
        raws = []
        for v, o, k, lo, hi in zip(values, self._offset, self._scale, self._lo, self._hi):
            if not math.isfinite(v):
                r = 0
                self.clipped += 1
            else:
                f = (v - o) / k
                if not math.isfinite(f):            # a finite v so large that v / scale overflows
                    f = float(hi + 1) if f > 0 else float(lo - 1)
                r = round(f)
                if r < lo:
                    r = lo
                    self.clipped += 1
                elif r > hi:
                    r = hi
                    self.clipped += 1
            raws.append(r)
        return self._st.pack(*raws)

    def encode_raw(self, raws) -> bytes:
        return self._st.pack(*raws)
