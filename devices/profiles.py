"""Which driver class and which shipped EDS file serve each device profile of the rig file
(``devices.config.PROFILES``): the one table to extend for a new profile.
"""

from __future__ import annotations

from importlib import resources

from devices.analog import AnalogDriver
from devices.config import Device
from devices.encoder import EncoderDriver
from devices.node import DeviceDriver
from devices.valve import ValveDriver

__all__ = ["eds_path", "make_driver"]

_EDS = {"cia406": "cia406_encoder.eds", "cia404": "cia404_analog.eds", "cia408": "cia408_valve.eds"}
_DRIVERS = {"cia406": EncoderDriver, "cia404": AnalogDriver, "cia408": ValveDriver}


def eds_path(profile: str) -> str:
    """Path of the shipped EDS file for a device profile."""
    return str(resources.files("devices").joinpath("eds", _EDS[profile]))


def make_driver(dev: Device) -> DeviceDriver:
    """The driver of a configured device, by its profile."""
    return _DRIVERS[dev.profile](dev)
