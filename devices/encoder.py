"""Rotary encoder, CiA 406: position value 0x6004 (counts) in a synchronous TPDO.

Before writing anything the driver reads 0x6001 (measuring units per
revolution) and refuses a configuration whose position scale is not
2 pi / (units per rev) rad per count, to 1e-9 (a geared joint is not supported).
"""

from __future__ import annotations

import math

from devices.node import DeviceDriver, DeviceError, SdoLike

__all__ = ["EncoderDriver"]


class EncoderDriver(DeviceDriver):
    profile = "cia406"

    def check_profile(self, sdo: SdoLike) -> None:
        cpr = self._read(sdo, 0x6001, 0, "<I")
        sig = self.dev.tpdos[0].signals[0]
        if cpr == 0:
            raise DeviceError(f"{self.where}: 0x6001 measuring units per revolution is 0")
        want = 2.0 * math.pi / cpr
        if abs(sig.scale - want) > 1e-9 * want:
            raise DeviceError(f"{self.where}.tpdo[0].signals[0].scale: {sig.scale!r} rad/count, but the encoder "
                              f"reports {cpr} counts/rev (0x6001), i.e. {want!r}")
