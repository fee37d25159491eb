"""The hardware contract of the control loop: what the loop calls on its hardware and what a read gives.

:class:`Hardware` is every call :class:`hil.gateway.loop.ControlLoop` makes, all from its thread,
in the manner of ros2_control's hardware interface (read, write, and the cycle's start); the
CANopen device set (:class:`hil.gateway.process.DeviceSetHardware`) and the rig model's mock
(:class:`simulated_bus.mock_hardware.SimHardware`) both implement it, and the loop never sees which.
:class:`Measurement` is one cycle's inputs in SI units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from hil.core.faults import Fault

__all__ = ["Hardware", "Measurement"]


@dataclass(slots=True)
class Measurement:
    """One cycle's inputs in SI units."""

    q: tuple[float, float, float]
    pa: tuple[float, float, float]
    pb: tuple[float, float, float]
    ps_pa: float
    spool: tuple[float, float, float]          # valves' reported spool positions (fraction)
    missing: dict[str, float]                  # frames not arrived this cycle -> seconds since their last one
    faults: tuple[Fault, ...]                  # device faults (EMCY, heartbeat, valve fault states, the bus)
    valves_neutral: bool                       # every valve reports a neutral state and spool
    stale: tuple[str, ...] = ()                # inputs (INPUTS names) whose value is not this cycle's


class Hardware(Protocol):
    """Every call the loop makes on its hardware, all from the loop's thread."""

    def start_cycle(self) -> None:
        """Start a cycle (SYNC out)."""

    def wait_inputs(self, timeout_s: float) -> bool:
        """Wait at most ``timeout_s`` (s) for this cycle's inputs; True if all came."""

    def read(self) -> Measurement:
        """This cycle's inputs (SI), what is missing or stale, and the device faults."""

    def write(self, u: tuple[float, float, float], active: bool) -> None:
        """Spool commands (fraction of stroke); ``active`` False: valves held neutral."""

    def reset_faults(self) -> str:
        """The operator's reset in the safe state: clear the devices' faults (valve fault
        reset, re-initialisation); returns what was done, for the health event."""
