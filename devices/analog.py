"""Measuring amplifier, CiA 404: analogue input process values 0x7130 (INT16) or
0x9130 (INT32) per channel, mapped into synchronous TPDOs (four INT16 channels per
frame). The raw -> SI scaling of each channel is in the rig configuration: the
potentiometer of joint 3 and the pressure transducers are both such channels.
"""

from __future__ import annotations

from devices.node import DeviceDriver

__all__ = ["AnalogDriver"]


class AnalogDriver(DeviceDriver):
    profile = "cia404"
